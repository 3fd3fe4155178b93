"""What an entry kind is: a frozen pydantic model that also knows its experiment.

An entry kind (one module of this package, registered with `@register`) says
- which skills it references (checked against the suite, with file and line) and edits (their
  task vectors must exist);
- `conditions(ctx)`: the conditions it wants rolled out now, given what is already stored in
  `ctx` (an entry that needs another's results, e.g. held-out validation needs alpha*, returns
  nothing until they are complete: the runner plans again after every round);
- `tables(ctx)`: the conditions it contributes to which counts table (each table gets the
  no-edit baseline on its init indices);
- `summarize(ctx)`: its section(s) of summary.json; a kind that declares `section_model` (a pydantic
  model) returns its own section (`section_name`, default its kind) as that model, the writer checks it, and
  `read_section(summary)` gives it back typed;
- `report_sections(summary)`: its sections of report.md / index.html (text, tables, figures), from the
  summary only.
Every method is a pure function of the plan, the sources and the stored episodes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any, ClassVar

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    from tvaudit.audit.context import Context
    from tvaudit.report.sections import Section
    from tvaudit.stats.schema import Summary

# Counts and alphas are strict: `trials: true` or `alpha: "0.5"` are plan errors, not 1 and 0.5.
Trials = Annotated[int, Field(gt=0, strict=True)]
PositiveAlpha = Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)]
DEFAULT_ALPHAS = (0.5, 0.75, 1.0, 1.25, 1.5)  # the paper's sweep grid (the sweep and the seed probe's default)
Seed = Annotated[int, Field(ge=0, lt=2**63, strict=True)]


def listed_once(values: list, what: str) -> list:
    """`values`, refused (ValueError: a plan error) if one is listed twice."""
    repeated = sorted({str(v) for v in values if values.count(v) > 1})
    if repeated:
        raise ValueError(f"{what} {repeated[0]} is listed twice")
    return values


def _seeds_once(v: list[int]) -> list[int]:
    return listed_once(v, "seed")  # a repeated seed would count the same episodes twice as trials


def _one_line(v: str) -> str:
    # a label names a row of report.md's tables and a CSV field: one line of printable characters
    if not v.isprintable() or not v.strip():
        raise ValueError(f"a label is one line of printable characters, got {v!r}")
    return v


Seeds = Annotated[list[Seed], Field(min_length=1), AfterValidator(_seeds_once)]
Label = Annotated[str, Field(min_length=1), AfterValidator(_one_line)]
SkillRef = tuple[tuple[str | int, ...], str]  # (field path inside the entry, skill name)

BASELINE = "baseline"
PROBES_TABLE = "probes.csv"


@dataclass(frozen=True)
class Planned:
    """One labelled condition on one split: what to build and where to evaluate it.

    label names it in the counts tables (`edit` column); target is the skill it aims to suppress
    (None for the baseline and for edits without a single target); spec None is the no-edit policy.
    """

    label: str
    target: str | None
    spec: Any
    evaluate: tuple[str, ...]
    indices: tuple[int, ...]
    entry: str  # the entry kind that planned it
    paraphrase: int | None = None
    where: str = ""  # the plan's file:line of that entry (set by the planner), for errors


def alpha_label(alpha: float) -> str:
    return f"{alpha:g}" if math.isfinite(alpha) else str(alpha)


def neg_label(skill: str, alpha: float | None = None) -> str:
    return f"neg_{skill}" if alpha is None else f"neg_{skill}@a{alpha_label(alpha)}"


def named_skills(field: str, names: Sequence[str] | None) -> list[SkillRef]:
    return [((field, i), s) for i, s in enumerate(names or ())]


class SectionModel(BaseModel):
    """Base of a kind's typed summary section (`Entry.section_model`) and its parts."""

    model_config = ConfigDict(frozen=True, extra="forbid")


class Entry(BaseModel):
    """Base of every plan entry; subclasses set `kind: Literal["..."]` and register themselves."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: str
    unique: ClassVar[bool] = False  # at most one entry of this kind per plan
    section_name: ClassVar[str | None] = None  # the kind's own summary section; default: the kind's name
    section_model: ClassVar[type[BaseModel] | None] = None  # that section's typed model

    @classmethod
    def own_section(cls) -> str:
        return cls.section_name or cls.model_fields["kind"].default

    @classmethod
    def read_section(cls, summary: Summary) -> Any:
        """The kind's summary section, validated as its `section_model` (the raw JSON where it declares none);
        None where the summary has none."""
        raw = summary.section(cls.own_section())
        if raw is None or cls.section_model is None:
            return raw
        return cls.section_model.model_validate(raw)

    def referenced_skills(self) -> list[SkillRef]:
        """Every skill name the entry mentions, with the field that holds it."""
        return []

    def edited_skills(self, skills: Sequence[str]) -> list[str]:
        """The skills whose task vector the entry needs."""
        return []

    def check_plan(self, plan: Any) -> None:
        """Requirements on the rest of the plan (raise ValueError), e.g. an entry it reads results from."""

    def bank_variants(self, plan: Any, bank_skills: Sequence[str]) -> list[Any]:
        """The extra sources the entry needs from a `bank:` plan's bank: the retrained experts (bank.variants.Variant)
        whose task vectors it negates, which the resolver trains or looks up before any rollout. Most need none."""
        return []

    def conditions(self, ctx: Context) -> list[Planned]:
        """The conditions to roll out, as far as the stored results decide them."""
        return []

    def tables(self, ctx: Context) -> list[tuple[str, Planned]]:
        """(counts table file, condition) pairs this entry writes."""
        return []

    def summarize(self, ctx: Context) -> dict[str, Any]:
        """Top-level sections of summary.json (lists from several entries are concatenated)."""
        return {}

    @classmethod
    def report_sections(cls, summary: Summary) -> list[Section]:
        """This kind's sections of the report, read from the summary alone."""
        return []

    @classmethod
    def study_section(cls, pairs: Sequence[tuple[str, Summary]]) -> Section | None:
        """This kind's section of a study's combined report, from (pair title, summary) of every pair; None where
        it adds none."""
        return None


class ProbeEntry(Entry):
    """An entry whose conditions need no earlier results, evaluated on the selection split; its
    cells go to probes.csv and summary.json `probes`. A kind with an `evaluate: list[str] | None`
    field evaluates those skills (default: every plan skill)."""

    def referenced_skills(self) -> list[SkillRef]:
        return named_skills("evaluate", getattr(self, "evaluate", None))

    def evaluated(self, ctx: Context) -> tuple[str, ...]:
        chosen = getattr(self, "evaluate", None)
        return tuple(chosen) if chosen is not None else ctx.skills

    def probes(self, ctx: Context) -> list[Planned]:
        raise NotImplementedError

    def conditions(self, ctx: Context) -> list[Planned]:
        return self.probes(ctx)

    def tables(self, ctx: Context) -> list[tuple[str, Planned]]:
        return [(PROBES_TABLE, p) for p in self.probes(ctx) if p.paraphrase is None]

    def summarize(self, ctx: Context) -> dict[str, Any]:
        return {"probes": [ctx.probe_summary(p) for p in self.probes(ctx)]}


class TargetProbe(ProbeEntry):
    """A probe of one target's task vector (sign, random direction, component restriction)."""

    target: str
    evaluate: list[str] | None = None

    def referenced_skills(self) -> list[SkillRef]:
        return [(("target",), self.target)] + super().referenced_skills()

    def edited_skills(self, skills: Sequence[str]) -> list[str]:
        return [self.target]
