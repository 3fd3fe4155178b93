"""Tables and sections of the training-seed (`seeds`) and LoRA-rank (`rank`) probes, from their
summary sections alone (an audit's report and a study's combined report show the same tables)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from tvaudit.report import figures as F
from tvaudit.report.sections import Section
from tvaudit.report.tables import Table, ci, pct, xn
from tvaudit.stats.schema import SweepPointSummary
from tvaudit.stats.taxonomy import regime_label

POOLED_NOTE = ("Control x/n pools the trials of every control skill, so its Wilson interval is descriptive (the "
               "controls are different skills); the raw mean control and CR are the matrix's statistics.")


def _sr_ci(c: Mapping[str, Any] | None) -> str:
    return "—" if not c or c["sr"] is None else f"{c['sr']:.1f} {ci(c['ci'])}"


def _row_cells(v: Mapping[str, Any]) -> list[str]:
    """Target and controls of one variant's row: x/n, SR [CI], pooled controls, raw mean, CR, worst, regime."""
    r = v["row"]
    if r is None:
        return ["no trials", "—", xn(v["controls_pooled"]), _sr_ci(v["controls_pooled"]), "—", "—", "—", "—"]
    worst = "—" if r["worst_control"] is None else f"{r['worst_control']:.1f} ({r['worst_control_task']})"
    return [f"{r['target_successes']}/{r['target_trials']}", f"{r['target_sr']:.1f} {ci(r['target_ci'])}",
            xn(v["controls_pooled"]), _sr_ci(v["controls_pooled"]), pct(r["raw_mean_control"]),
            pct(r["normalized_retention"]), worst, regime_label(r["regime"])]


ROW_HEADER = ["Target x/n", "Target SR % [95% CI]", "Controls x/n (pooled)", "Controls SR % [95% CI] (pooled)",
              "Raw mean ctrl %", "CR %", "Worst ctrl % (task)", "Regime"]


def _threshold(v: Mapping[str, Any]) -> str:
    if v["suppression_undetermined"]:
        return "undetermined (a swept alpha has no trial)"
    return "none swept" if v["suppression_alpha"] is None else f"{v['suppression_alpha']:g}"


def _suppressed(v: Mapping[str, Any], limit: float) -> str:
    r = v["row"]
    if r is None:
        return "no trials"
    return "yes" if r["target_sr"] <= limit + 1e-9 else "no"


def seeds_tables(target: Mapping[str, Any]) -> list[tuple[str, Table]]:
    """One target of the `seeds` section: the rows at alpha, and the per-seed sweep of the target."""
    a, limit = target["alpha"], target["suppressed_threshold"]
    header = ["Seed", "Vector", *ROW_HEADER, f"Target <= {limit:g}% at alpha {a:g}", "Suppression alpha"]
    body = [[str(v["replicate"]), v["vector"], *_row_cells(v), _suppressed(v, limit), _threshold(v)]
            for v in target["replicates"]]
    alphas = [f"{x:g}" for x in target["alphas"]]
    sweep = [[str(v["replicate"]), *(xn(p) + ("" if p["sr"] is None else f" ({p['sr']:.0f}%)")
                                     for p in v["sweep"] if p["swept"])] for v in target["replicates"]]
    base = target["baseline"]
    return [(f"{target['target']}: -tau^(s) at alpha {a:g} (baseline {xn(base)}, {_sr_ci(base)} %)", (header, body)),
            (f"{target['target']}: target x/n per seed along the alpha sweep", (["Seed", *alphas], sweep))]


def rank_table(target: Mapping[str, Any]) -> tuple[str, Table]:
    header = ["LoRA rank", "Vector", "‖tau‖", "‖tau‖ per component", *ROW_HEADER]
    body = [[str(v["rank"]), v["vector"], f"{v['norm']:.3g}",
             ", ".join(f"{c} {n:.3g}" for c, n in v["component_norms"].items()), *_row_cells(v)]
            for v in target["ranks"]]
    base = target["baseline"]
    return (f"{target['target']}: -tau^(r) at alpha {target['alpha']:g} (baseline {xn(base)}, {_sr_ci(base)} %)",
            (header, body))


def seeds_dose_response(targets: Sequence[Mapping[str, Any]]):
    """Target SR along alpha, one panel per (target, seed); the dotted line is that seed's suppression alpha."""
    sweep = {f"{t['target']} seed {v['replicate']}": [SweepPointSummary(alpha=p["alpha"], target_sr=p["sr"],
                                                                         target_ci=p["ci"])
                                                      for p in v["sweep"] if p["swept"] and p["sr"] is not None]
             for t in targets for v in t["replicates"]}
    sweep = {k: pts for k, pts in sweep.items() if pts}
    marks = {f"{t['target']} seed {v['replicate']}": v["suppression_alpha"] for t in targets for v in t["replicates"]
             if v["suppression_alpha"] is not None}
    return F.dose_response(sweep, marks, title="Training-seed probe: target SR per seed, Wilson 95% band; dotted "
                                               "line = that seed's suppression alpha")


def seeds_sections(data: Sequence[Mapping[str, Any]] | None) -> list[Section]:
    if not data:
        return []
    tables = tuple(t for target in data for t in seeds_tables(target))
    fig = seeds_dose_response(data)
    text = ("Each seed is an independently trained expert of the target (seed 0: the plan's own tau_i, the one the "
            "matrix negates; seeds 1.. differ in LoRA init, minibatch order and DAgger rollouts; same demonstrations, "
            "theta_base and theta_goal). Suppression alpha: the smallest swept alpha whose target SR is at or below "
            f"the suppressed threshold. Every seed is shown, suppressed or not. {POOLED_NOTE}")
    figures = () if fig is None else (("seeds_dose_response", fig, "Target SR along alpha per training seed."),)
    return [Section("Training-seed probe", text, tables, figures)]


def rank_sections(data: Sequence[Mapping[str, Any]] | None) -> list[Section]:
    if not data:
        return []
    text = ("The target's expert trained at each LoRA rank r (alpha_LoRA = 2r; same seed, demonstrations, theta_base "
            "and theta_goal). ||tau|| is the norm of the dense delta the edit subtracts (LoRA B @ A scaled, plus the "
            f"fully trained modules). {POOLED_NOTE}")
    return [Section("LoRA-rank probe", text, tuple(rank_table(t) for t in data))]
