"""`path`: closed-loop success of two skills a, b along two edit paths from theta_goal (the paper's
Fig. `fig:barrier` and its five-pair population, Supp. G): negation theta_goal - beta * tau_a and
composition theta_goal + beta * (tau_a + tau_b), beta on a grid (beta 0 is theta_goal itself,
the baseline). The pairs are given, or drawn by a rule fixed before any rollout (a seeded sample
of the ordered pairs of the plan's skills); rule and pairs are recorded. A path has a selective
point where a is suppressed (SR <= the suppressed threshold) while b stays at or above the
separation threshold (paths.csv, summary `paths`). The teacher-forced loss of a and b at the
same points is a diagnostic (tvaudit.diagnostics.paths), drawn with the SRs on twin axes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, Field, field_validator

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Entry, Planned, SectionModel, Seed, SkillRef, Trials, alpha_label
from tvaudit.stats.schema import CellCounts

DEFAULT_BETAS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
PATHS_TABLE = "paths.csv"
NEGATION, COMPOSITION = "negation", "composition"
PATHS = (NEGATION, COMPOSITION)
Beta = Annotated[float, Field(ge=0, allow_inf_nan=False, strict=True)]


class PathPoint(SectionModel):
    beta: float
    label: str
    condition_id: str
    a: CellCounts | None  # None: no trial (every episode errored)
    b: CellCounts | None
    selective: bool | None  # None where a cell has no trial


class PathCurve(SectionModel):
    points: list[PathPoint]
    selective: bool | None  # a selective point somewhere; None if none is and some point is undecided
    selective_betas: list[float]


class PathPair(SectionModel):
    a: str
    b: str
    negation: PathCurve
    composition: PathCurve


class SelectiveRule(SectionModel):
    a_at_most: float  # SR(a), percent: the suppressed threshold
    b_at_least: float  # SR(b), percent: the separation threshold


class PathsSection(SectionModel):
    """summary.json `paths`."""

    rule: str  # how the pairs were chosen
    pair_seed: int | None  # None: the pairs were given
    pairs: list[tuple[str, str]]
    betas: list[float]
    components: list[str] | None
    init_indices: list[int]
    selective_rule: SelectiveRule
    results: list[PathPair]


def seeded_pairs(skills: Sequence[str], n: int, seed: int) -> list[tuple[str, str]]:
    """n ordered pairs (a, b), a != b, drawn without replacement with numpy's generator seeded by
    `seed`, listed in suite order (all of them if there are fewer)."""
    ordered = [(a, b) for a in skills for b in skills if a != b]
    pick = np.random.default_rng(seed).choice(len(ordered), size=min(n, len(ordered)), replace=False)
    return [ordered[i] for i in sorted(pick)]


@register
class PathEntry(Entry):
    kind: Literal["path"] = "path"
    pairs: list[tuple[str, str]] | None = Field(None, min_length=1)  # (a, b); default: the seeded rule
    n_pairs: Trials = 5
    pair_seed: Seed = 0
    betas: list[Beta] = Field(default_factory=lambda: list(DEFAULT_BETAS), min_length=1)
    components: list[str] | None = None  # restrict both paths (e.g. [vlm], as the paper's path figure)
    trials: Trials | None = None  # init indices 0..trials-1 per point; default: the plan's trials
    samples: Trials = 128  # demonstration rows per skill for the teacher-forced loss (tvaudit diagnose)
    data_seed: Seed = 0
    unique: ClassVar[bool] = True
    section_name: ClassVar[str] = "paths"
    section_model: ClassVar[type[BaseModel]] = PathsSection

    @field_validator("betas")
    @classmethod
    def _grid(cls, v: list[float]) -> list[float]:
        if len(set(v)) != len(v):
            raise ValueError("a beta is listed twice")
        if not any(b > 0 for b in v):
            raise ValueError("the grid needs a beta > 0 (beta 0 alone is theta_goal)")
        return sorted(v)

    @field_validator("pairs")
    @classmethod
    def _distinct(cls, v):
        for a, b in v or ():
            if a == b:
                raise ValueError(f"pair ({a}, {b}): a path needs two different skills")
        return v

    def check_plan(self, plan) -> None:
        if self.trials is not None and self.trials > plan.trials:
            raise ValueError(f"trials {self.trials} exceeds the plan's selection split ({plan.trials})")

    def referenced_skills(self) -> list[SkillRef]:
        return [(("pairs", k, m), s) for k, pair in enumerate(self.pairs or ()) for m, s in enumerate(pair)]

    def chosen(self, skills: Sequence[str]) -> list[tuple[str, str]]:
        return [tuple(p) for p in self.pairs] if self.pairs is not None else \
            seeded_pairs(skills, self.n_pairs, self.pair_seed)

    def edited_skills(self, skills: Sequence[str]) -> list[str]:
        return list(dict.fromkeys(s for pair in self.chosen(skills) for s in pair))

    def indices(self, ctx) -> tuple[int, ...]:
        return ctx.selection[: self.trials] if self.trials else ctx.selection

    def point(self, ctx, path: str, a: str, b: str, beta: float) -> Planned:
        """The condition at beta (the baseline at beta 0), evaluated on a and b."""
        if beta == 0:
            return dataclasses.replace(ctx.baseline(self.indices(ctx)), evaluate=(a, b))
        where = ctx.where(self)
        restrict = {} if self.components is None else {"components": self.components}
        if path == NEGATION:
            return Planned(f"path_neg_{a}@b{alpha_label(beta)}", a, ctx.negate([a], where, beta, **restrict), (a, b),
                           self.indices(ctx), self.kind)
        spec = ctx.spec({"op": "add", "vectors": [f"tau:{a}", f"tau:{b}"], "alpha": beta, **restrict}, where)
        return Planned(f"path_add_{a}+{b}@b{alpha_label(beta)}", None, spec, (a, b), self.indices(ctx), self.kind)

    def conditions(self, ctx) -> list[Planned]:
        return [self.point(ctx, path, a, b, beta) for a, b in self.chosen(ctx.skills) for path in PATHS
                for beta in self.betas if beta > 0]

    def tables(self, ctx) -> list[tuple[str, Planned]]:
        return [(PATHS_TABLE, p) for p in self.conditions(ctx)]

    def selective(self, ctx, sr_a: float | None, sr_b: float | None) -> bool | None:
        if sr_a is None or sr_b is None:
            return None
        return ctx.thresholds.suppresses(sr_a) and sr_b >= ctx.thresholds.separation

    def curve(self, ctx, path: str, a: str, b: str) -> PathCurve:
        points = []
        for beta in self.betas:
            p = self.point(ctx, path, a, b, beta)
            cells = {}
            for role, skill in (("a", a), ("b", b)):
                cell = ctx.cell(p, skill)
                cells[role] = CellCounts(**cell) if cell["trials"] else None
            points.append(PathPoint(beta=beta, label=p.label, condition_id=ctx.condition(p).condition_id, **cells,
                                    selective=self.selective(ctx, *(c and c.sr for c in cells.values()))))
        flags = [pt.selective for pt in points]
        return PathCurve(points=points, selective=True if True in flags else (None if None in flags else False),
                         selective_betas=[pt.beta for pt in points if pt.selective])

    def summarize(self, ctx) -> dict[str, Any]:
        rule = "given" if self.pairs is not None else \
            f"{self.n_pairs} ordered pairs drawn without replacement (numpy default_rng({self.pair_seed}))"
        pairs = self.chosen(ctx.skills)
        return {"paths": PathsSection(
            rule=rule, pair_seed=None if self.pairs is not None else self.pair_seed, pairs=pairs,
            betas=self.betas, components=self.components, init_indices=self.indices(ctx),
            selective_rule=SelectiveRule(a_at_most=ctx.thresholds.suppressed, b_at_least=ctx.thresholds.separation),
            results=[PathPair(a=a, b=b, **{path: self.curve(ctx, path, a, b) for path in PATHS}) for a, b in pairs])}

    @classmethod
    def report_sections(cls, summary) -> list:
        paths = cls.read_section(summary)
        if not paths:
            return []
        diagnostics = summary.section("diagnostics") or {}
        return [path_section(paths, diagnostics.get("paths"))]


def path_section(paths: PathsSection, losses: dict[str, Any] | None):
    """A table of selective points per pair and path, and per pair the two paths with SR (left axis)
    and, once `tvaudit diagnose` has run, the teacher-forced loss (right axis)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from tvaudit.report.sections import Section

    def fmt(flag):
        return "—" if flag is None else ("yes" if flag else "no")

    rows = []
    for r in paths.results:
        curves = [getattr(r, p) for p in PATHS]
        rows.append([f"{r.a} / {r.b}", *[fmt(c.selective) + (f" (beta {', '.join(f'{b:g}' for b in c.selective_betas)})"
                                                             if c.selective_betas else "") for c in curves]])
    loss_of = {(r["a"], r["b"]): r for r in (losses or {}).get("pairs", [])}
    n = len(paths.results)
    fig = Figure(figsize=(9.0, 2.6 * n + 0.4), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(n, 2, squeeze=False)
    for k, r in enumerate(paths.results):
        for col, path in enumerate(PATHS):
            ax = axes[k][col]
            pts = getattr(r, path).points
            betas = [p.beta for p in pts]
            for role, color, marker in (("a", "#2a6f97", "o"), ("b", "#e07a1f", "s")):
                ax.plot(betas, [float("nan") if getattr(p, role) is None else getattr(p, role).sr for p in pts],
                        color=color, marker=marker, ms=4, label=f"SR {getattr(r, role)}")
            ax.set_ylim(-5, 105)
            ax.set_title(f"{path}: " + (f"-beta tau_{r.a}" if path == NEGATION else
                                        f"+beta (tau_{r.a} + tau_{r.b})"), fontsize=8)
            ax.set_ylabel("SR %", fontsize=8)
            lo = loss_of.get((r.a, r.b))
            if lo is not None:
                twin = ax.twinx()
                for role, color in (("a", "#2a6f97"), ("b", "#e07a1f")):
                    twin.plot(lo[path]["betas"], lo[path][f"loss_{role}"], color=color, ls="--", lw=1,
                              label=f"loss {getattr(r, role)}")
                twin.set_ylabel("teacher-forced loss (dashed)", fontsize=7)
            if col == 0:  # each row is another pair: its own legend
                ax.legend(fontsize=7, frameon=False, loc="lower left")
        axes[k][0].set_xlabel("beta", fontsize=8)
        axes[k][1].set_xlabel("beta", fontsize=8)
    rule = paths.selective_rule
    text = (f"Pairs ({paths.rule}): " + ", ".join(f"{a}/{b}" for a, b in paths.pairs) +
            f". A selective point: SR(a) <= {rule.a_at_most:g}% and SR(b) >= {rule.b_at_least:g}%, "
            f"{len(paths.init_indices)} init indices per point"
            + (f", edits restricted to {', '.join(paths.components)}" if paths.components else "") + ".")
    return Section("Edit paths: negation vs composition", text,
                   (("Selective point along each path", (["Pair a / b", *PATHS], rows)),),
                   (("paths", fig, "SR of a and b along the two paths (solid), teacher-forced loss (dashed)"),))
