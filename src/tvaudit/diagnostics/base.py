"""What a diagnostic plan entry is: an entry kind that rolls nothing out.

A diagnostic reads the run's weights (theta_goal, tau_i, theta_base), the policy's hidden states
and teacher-forced loss on demonstration data, and the audit's stored outcomes; `tvaudit diagnose`
(and `tvaudit audit`, after the rollouts) computes it into one section of diagnostics.json. The
entry says what it needs from the policy (`check`, before anything runs), what it computes
(`compute`, a call of this module's pure probe function) and what the report shows
(`sections`, from that section alone).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from tvaudit.audit.kinds.base import Entry, Seed, Trials

if TYPE_CHECKING:
    from tvaudit.diagnostics.inputs import Inputs
    from tvaudit.diagnostics.run import DiagnoseRun
    from tvaudit.report.sections import Section
    from tvaudit.stats.schema import Summary

Tick = Callable[[], None]
DIAGNOSTICS_SECTION = "diagnostics"  # the key of diagnostics.json's copy inside summary.json


class Diagnostic(Entry):
    unique: ClassVar[bool] = True
    section: ClassVar[str]  # its section of diagnostics.json
    needs_matrix: ClassVar[bool] = False  # reads the matrix's outcomes (the plan must have a matrix entry)

    def edited_skills(self, skills: Sequence[str]) -> list[str]:
        return list(skills)  # every probe reads every tau_i

    def check_plan(self, plan: Any) -> None:
        if self.needs_matrix and plan.first("matrix") is None:
            raise ValueError(f"a `{self.kind}` entry reads the negation matrix; the plan needs a `matrix` entry")

    def check(self, inputs: Inputs, where: str) -> None:
        """Refuse (TvauditError naming `where`) what the policy or its data cannot give."""

    def config(self) -> dict[str, Any]:
        return self.model_dump(mode="json")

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

    samples: Trials = 128  # demonstration rows per skill
    seed: Seed = 0  # which rows

    def data_settings(self) -> tuple[int, int]:
        return self.samples, self.seed
