"""The typed summary (schema `tvaudit.summary/1`): what `summarize` produces from a counts table,
what an audit extends with its sections, and what the report and the CLI read.

Rates are percent (0-100), TE / Sel percentage points, relative drops fractions (UNITS). A
summary read back from summary.json is validated against these models, so a reader never checks
keys by hand. An audit's entry kinds may add sections of their own (extra top-level keys), which
their own report code reads.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from tvaudit.stats.taxonomy import Thresholds

SCHEMA = "tvaudit.summary/1"
UNITS = {
    "rates": "percent (0-100): sr, ci, target_sr, target_ci, raw_mean_control, worst_control, offdiag_mean",
    "retention": "percent (0-100, uncapped): normalized_retention, wcr, separation_cr_mean",
    "effects": "percentage points: te, sel, paired_tests mean_gap and bootstrap_ci",
    "relative_drop": "fraction (e_ij = 1 - SR_ij / b_j, 1.0 = fully suppressed; null where b_j = 0)",
}


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class CellCounts(_Model):
    successes: int
    trials: int
    sr: float
    ci: tuple[float, float]


class Counts(_Model):
    """x/n with its SR and Wilson interval (percent) as `stats.cell_counts` gives them: None without a trial."""

    successes: int
    trials: int
    sr: float | None
    ci: tuple[float, float] | None


class CellSummary(_Model):
    edit: str
    target: str | None
    task: str
    successes: int
    trials: int
    sr: float
    ci: tuple[float, float]
    relative_drop: float | None


class RowSummary(_Model):
    """One edit of a counts table: its target, control retention, selectivity and regime."""

    edit: str
    target: str | None
    target_sr: float | None
    target_ci: tuple[float, float] | None
    target_successes: int | None
    target_trials: int | None
    target_baseline_sr: float | None
    raw_mean_control: float | None
    normalized_retention: float | None
    worst_control: float | None
    worst_control_task: str | None
    wcr: float | None
    te: float | None
    sel: float | None
    regime: str | None
    controls: list[str]
    excluded_controls: list[str]
    missing_controls: list[str] = []  # skills of the baseline with no counted cell in the row: in no control metric
    target_fisher_p: float | None
    target_fisher_q: float | None
    base_sr: float | None = None  # b_base(target): theta_base's SR on the target (None without theta_base cells)
    base_performs: bool | None = None  # base_sr >= taxonomy.BASE_PERFORMS


class PairedTests(_Model):
    n: int
    mean_target: float | None
    mean_control: float | None
    mean_gap: float | None
    bootstrap_ci: tuple[float, float] | None
    d_z: float | None
    cliffs_delta: float | None
    t_p: float | None
    wilcoxon_p: float | None
    seed: int
    n_bootstrap: int


class SensitivityEntry(_Model):
    varied: str
    suppressed: float
    separation: float
    counts: dict[str, int]


class SweepPointSummary(_Model):
    alpha: float
    target_sr: float
    target_ci: tuple[float, float] | None = None
    target_successes: int | None = None
    target_trials: int | None = None
    mean_control_sr: float | None = None  # None where the controls were not rolled out
    selected: bool = False


class CollapseRow(_Model):
    k: int
    set: list[str]
    alpha: float | None
    label: str
    target_sr: float | None
    control_sr: float | None


class ProbeSummary(_Model):
    entry: str
    label: str
    target: str | None
    paraphrase: int | None
    condition_id: str
    spec: dict[str, Any] | None
    cells: dict[str, CellCounts]


class ErroredEpisode(_Model):
    label: str
    condition_id: str
    skill: str
    init_index: int
    seed: int
    error: str


class Summary(BaseModel):
    """A counts table's statistics, plus the sections an audit adds (empty for a table alone)."""

    model_config = ConfigDict(frozen=True, extra="allow", populate_by_name=True)

    schema_: str = Field(SCHEMA, alias="schema")
    units: dict[str, str] = Field(default_factory=lambda: dict(UNITS))
    thresholds: Thresholds
    tasks: list[str]
    baseline: dict[str, CellCounts]
    theta_base: dict[str, CellCounts] | None = None  # b_base per skill, where the table has theta_base's cells
    rows: list[RowSummary]
    cells: list[CellSummary]
    offdiag_mean: float | None
    offdiag_cells: int
    regime_counts: dict[str, int]
    separation_cr_mean: float | None
    threshold_sensitivity: list[SensitivityEntry]
    paired_tests: dict[str, PairedTests]
    # an audit's sections
    alpha_star: dict[str, float] = Field(default_factory=dict)
    alpha_rule: dict[str, Any] | None = None
    sweep: dict[str, list[SweepPointSummary]] = Field(default_factory=dict)
    heldout: list[RowSummary] = Field(default_factory=list)
    heldout_baseline: dict[str, CellCounts] | None = None
    heldout_init_indices: list[int] | None = None
    collapse_k: list[CollapseRow] = Field(default_factory=list)
    probes: list[ProbeSummary] = Field(default_factory=list)
    errors: list[ErroredEpisode] = Field(default_factory=list)
    run: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json", by_alias=True)

    def section(self, name: str) -> Any:
        """An extra section an entry kind added (None if absent)."""
        return (self.model_extra or {}).get(name)
