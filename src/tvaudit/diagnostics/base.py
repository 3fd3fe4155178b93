"""What a diagnostic plan entry is: an entry kind that rolls nothing out.

A diagnostic reads the run's weights (theta_goal, tau_i, theta_base), the policy's hidden states
and teacher-forced loss on demonstration data, and the audit's stored outcomes; `tvaudit diagnose`
(and `tvaudit audit`, after the rollouts) computes it into one section of diagnostics.json. The
entry says what it needs from the policy (`check`, before anything runs), what it computes
(`compute`, a call of this module's pure probe function) and what the report shows
(`sections`, from that section alone). It also declares what it reads (`reads`, from READS; the plan
must provide the audit results it names), which other probes' results it reads (`after`: the
runner computes those first) and whether `tvaudit diagnose` runs it on a plan that names no
diagnostic (`default`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from tvaudit.audit.kinds.base import Entry, Seed, Trials

if TYPE_CHECKING:
    from tvaudit.diagnostics.inputs import Inputs
    from tvaudit.diagnostics.view import DiagnoseRun
    from tvaudit.report.sections import Section
    from tvaudit.stats.schema import Summary

Tick = Callable[[], None]
DIAGNOSTICS_SECTION = "diagnostics"  # the key of diagnostics.json's copy inside summary.json
# What a probe may read. Every probe opens the policy's model (Inputs); of the audit's results, the
# matrix must be in the plan, other stored outcomes are read where the audit rolled them out.
READS = {
    "vectors": "the task vectors tau_i (and theta_base)",
    "model": "the policy's hidden states or teacher-forced loss, under edits applied in place",
    "demos": "a fixed, seeded sample of each skill's demonstrations",
    "matrix": "the negation matrix's stored outcomes (the plan needs a `matrix` entry)",
    "outcomes": "the stored closed-loop SRs of the edits it studies, where the audit rolled them out",
}


class Probe:
    """What the runner asks of every probe, a plan entry of its own or derived from another's; its
    `kind` names it in errors and the progress bar."""

    section: ClassVar[str]  # its section of diagnostics.json
    reads: ClassVar[frozenset[str]]  # keys of READS
    after: ClassVar[tuple[str, ...]] = ()  # sections of other probes whose results it reads, where the plan has them
    requires: ClassVar[tuple[str, ...]] = ()  # of those, the ones it cannot do without (the plan must name them)

    def check(self, inputs: Inputs, where: str) -> None:
        """Refuse (TvauditError naming `where`) what the policy or its data cannot give."""

    def config(self) -> dict[str, Any]:
        raise NotImplementedError

    def data_settings(self) -> tuple[int, int] | None:
        """(rows per skill, seed) of the demonstration sample it reads; None if it reads none."""
        return None

    def units(self, run: DiagnoseRun) -> int:
        """Steps of work, for the progress bar."""
        return 1

    def depends(self, run: DiagnoseRun) -> Any:
        """The stored outcomes the result reads (part of its cache key); None for a forward-only probe."""
        return None

    def compute(self, run: DiagnoseRun, tick: Tick) -> dict[str, Any]:
        raise NotImplementedError


DERIVED: dict[str, type[Probe]] = {}  # a rollout entry's kind -> the probe computed from that entry


def derived_from(kind: str):
    """Class decorator: the probe `cls(entry)` runs for every plan entry of `kind` (e.g. the loss along
    the `path` entry's edits), where the policy has a model (its rollouts are audited without one)."""
    def register(cls: type[Probe]) -> type[Probe]:
        DERIVED[kind] = cls
        return cls
    return register


class Diagnostic(Probe, Entry):
    """A probe that is a plan entry of its own (one section of diagnostics.json and of the report)."""

    unique: ClassVar[bool] = True
    default: ClassVar[bool] = True  # run by `tvaudit diagnose` where the plan names no diagnostic (and allows it)

    def edited_skills(self, skills: Sequence[str]) -> list[str]:
        return list(skills)  # every probe reads every tau_i

    def check_plan(self, plan: Any) -> None:
        if "matrix" in self.reads and plan.first("matrix") is None:
            raise ValueError(f"a `{self.kind}` entry reads the negation matrix; the plan needs a `matrix` entry")
        named = {getattr(e, "section", None) for e in plan.entries}
        for section in self.requires:
            if section not in named:
                raise ValueError(f"a `{self.kind}` entry reads the {section} results; the plan needs an `{section}` entry")

    def config(self) -> dict[str, Any]:
        return self.model_dump(mode="json")

    @classmethod
    def sections(cls, result: dict[str, Any], diagnostics: dict[str, Any]) -> list[Section]:
        """Report sections from this probe's result (and the other probes' results beside it)."""
        return []

    @classmethod
    def report_sections(cls, summary: Summary) -> list[Section]:
        diagnostics = summary.section(DIAGNOSTICS_SECTION)
        if not diagnostics or cls.section not in diagnostics:
            return []
        return cls.sections(diagnostics[cls.section], diagnostics)


class DataProbe(Diagnostic):
    """A diagnostic that reads a fixed, seeded sample of each skill's demonstrations."""

    reads: ClassVar[frozenset[str]] = frozenset({"vectors", "model", "demos"})
    samples: Trials = 128  # demonstration rows per skill
    seed: Seed = 0  # which rows

    def data_settings(self) -> tuple[int, int]:
        return self.samples, self.seed
