"""The report's diagnostics sections: tables and matplotlib figures (Agg canvas, no pyplot
state), each built from one probe's section of diagnostics.json alone."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from tvaudit.report.figures import label_points, new_figure
from tvaudit.report.sections import Section

SUPPRESSED, KEPT = "#c8553d", "#2a6f97"  # terracotta / blue, as the report's other figures
VARIANT_COLORS = {"absolute": "#6c757d", "adaptive": "#2a6f97", "filter": "#c8553d"}


def num(x: float | None, digits: int = 3) -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}g}"


def interval(ci: Sequence[float] | None) -> str:
    return "—" if ci is None else f"[{num(ci[0])}, {num(ci[1])}]"


def _grid(n: int, cols: int = 5) -> tuple[int, int]:
    cols = min(cols, n)
    return math.ceil(n / cols), cols


# alignment + calibration -----------------------------------------------------------------------
def calibration_table(calibration: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    header = ["Test", "x vs y", "n", "Statistic", "95% CI (bootstrap)", "p", "p method", "q (BH)"]
    rows = []
    for t in calibration["tests"]:
        ci = interval(t["ci"])
        if t.get("bootstrap_undefined"):
            ci += f" ({t['bootstrap_undefined']} undefined resamples left out)"
        rows.append([t["name"], f"{t['x']} vs {t['y']}", str(t["n"]),
                     f"{t.get('statistic_name', '')} {num(t['statistic'])}", ci, num(t["p"]), t["p_method"] or
                     t.get("reason", "—"), num(t["q"])])
    return header, rows


def alignment_section(result: dict[str, Any], calibration: dict[str, Any] | None) -> Section:
    eps = result["eps"]
    header = ["Skill", *[f"AS eps={e:g}" for e in eps], "AS mean"]
    rows = [[s, *[num(v) for v in scores], num(result["mean"][s])] for s, scores in result["scores"].items()]
    tables = [("Alignment score per probe scale (no rollout enters it)", (header, rows))]
    text = (f"AS_i = mean ||dh|| on skill i's demonstrations over the mean on the other skills' under the probe step "
            f"theta_goal - eps * tau_i; h = `{result['layer']}`"
            + (f", probe step restricted to {', '.join(result['components'])}" if result["components"] else "")
            + f"; {next(iter(result['data']['rows'].values()))} demonstration rows per skill (seed "
              f"{result['data']['seed']}). A within-suite ranking of target-suppression susceptibility, not a "
              "threshold, and not a predictor of control retention.")
    figures = []
    if calibration is not None:
        title = (f"Calibration against the audit (matrix alpha {calibration['matrix_alpha']:g}, suppressed = target SR "
                 f"<= {calibration['suppressed_threshold']:g}%, {calibration['n_bootstrap']} bootstrap resamples, seed "
                 f"{calibration['seed']})")
        tables.append((title, calibration_table(calibration)))
        caption = "Alignment score vs the target's SR under its negation (colour: suppressed)"
        figures.append(("diag_alignment_calibration", _alignment_figure(calibration), caption))
    return Section("Diagnostics: alignment score and its calibration", text, tuple(tables), tuple(figures))


def _alignment_figure(calibration: dict[str, Any]) -> Figure:
    fig = new_figure(6.4, 4.2)
    ax = fig.add_subplot()
    for r in calibration["per_skill"].values():
        color = SUPPRESSED if r["suppressed"] else KEPT
        ax.scatter(r["alignment_score"], r["target_sr"], color=color, marker="o" if r["suppressed"] else "s", s=40)
    ax.set_ylim(-5, 115)
    label_points(ax, [(r["alignment_score"], r["target_sr"], s) for s, r in calibration["per_skill"].items()])
    ax.axvline(1.0, color="grey", lw=0.8, ls=":")
    ax.axhline(calibration["suppressed_threshold"], color="grey", lw=0.8, ls="--")
    by = {t["name"]: t for t in calibration["tests"]}
    lines = [f"{t.get('statistic_name', n)} {num(t['statistic'], 2)} {interval(t['ci'])}, q {num(t['q'], 2)}"
             for n, t in by.items() if n in ("auc_suppressed", "spearman_target_sr")]
    ax.set_title("\n".join(lines), fontsize=8)
    ax.set_xlabel("alignment score AS_i (eps mean)")
    ax.set_ylabel("target SR % under -alpha tau_i")
    return fig


# CKA -----------------------------------------------------------------------------------------------
def cka_section(result: dict[str, Any]) -> Section:
    layers = result["layers"]
    fig = new_figure(7.0, 4.0)
    ax = fig.add_subplot()
    for t, r in result["targets"].items():
        ax.plot(range(len(layers)), [np.nan if v is None else v for v in r["values"]], marker="o", ms=3, label=t)
    ax.set_xticks(range(len(layers)), layers, rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("linear CKA (goal vs negated)")
    ax.set_ylim(min(0.0, ax.get_ylim()[0]), 1.02)
    ax.legend(fontsize=7, ncol=2, frameon=False, loc="lower left")
    rows = [[t, num(r["mean"]), num(r["min"]), num(r["max"])] for t, r in result["targets"].items()]
    text = (f"Linear CKA between theta_goal and theta_goal - {result['alpha']:g} tau_i on skill i's demonstrations "
            f"({next(iter(result['data']['rows'].values()))} rows per skill, seed {result['data']['seed']}), at every "
            "hidden state the policy exposes. High CKA with a suppressed target reads as representations kept.")
    return Section("Diagnostics: CKA by layer", text, (("CKA per target over the layers", (["Target", "mean", "min",
                                                                                              "max"], rows)),),
                   (("diag_cka_layers", fig, "Linear CKA per layer, one line per negated target"),))


# sharpness -----------------------------------------------------------------------------------------
def sharpness_section(result: dict[str, Any]) -> Section:
    variants, types = result["variants"], list(result["by_type"])
    fig = new_figure(9.5, 3.6)
    axes = fig.subplots(1, 3)
    width = 0.8 / len(variants)
    for k, v in enumerate(variants):
        xs = np.arange(len(types)) + (k - (len(variants) - 1) / 2) * width
        sens = [result["by_type"][t][v]["sens"] for t in types]
        axes[0].bar(xs, [np.nan if s is None else s for s in sens], width, color=VARIANT_COLORS[v], label=v)
        axes[1].bar(xs, [result["by_type"][t][v]["max_increase"] for t in types], width, color=VARIANT_COLORS[v])
        for t_index, t in enumerate(types):  # every model of the type as a dot
            pts = [r[v]["sens"] for r in result["models"] if r["model"] == t and r[v]["sens"] is not None]
            axes[0].scatter([xs[t_index]] * len(pts), pts, s=6, color="black", zorder=3)
    axes[2].bar(range(len(types)), [result["by_type"][t]["weight_norm"] for t in types], color="#adb5bd")
    for ax, title in zip(axes, ("sens = max_n dL / L", "max_n dL (absolute)", "||theta||"), strict=True):
        ax.set_xticks(range(len(types)), types)
        ax.set_title(title, fontsize=9)
    axes[0].legend(fontsize=7, frameon=False)
    header = ["Model type", "models", "base loss", "||theta||",
              *[f"{v}: sens (range)" for v in variants], *[f"{v}: max dL" for v in variants]]
    rows = []
    for t in types:
        b = result["by_type"][t]
        rows.append([t, str(b["models"]), num(b["loss"]), num(b["weight_norm"], 5),
                     *[f"{num(b[v]['sens'])} {interval(b[v]['sens_range'])}" for v in variants],
                     *[num(b[v]["max_increase"]) for v in variants]])
    text = (f"Sampled perturbation sensitivity: the max over {result['n']} Gaussian perturbations (eps "
            f"{result['eps']:g}, noise seed {result['noise_seed']}) of the relative increase of the teacher-forced "
            f"loss on a fixed minibatch; experts ({result['experts']}) on their own skill, theta_goal on all skills, "
            f"the negated models (alpha {result['alpha']:g}) on their target. A sampled maximum, not a worst case; "
            "correlational.")
    return Section("Diagnostics: sampled perturbation sensitivity (sharpness)", text,
                   (("By model type (means; sens range over the models)", (header, rows)),),
                   (("diag_sharpness", fig, "Sensitivity by model type and variant, absolute increase, weight norm"),))


# action agreement ------------------------------------------------------------------------------------
def action_section(result: dict[str, Any]) -> Section:
    alphas, skills = result["alphas"], list(result["cosine"])
    r, c = _grid(len(skills))
    fig = new_figure(2.2 * c + 0.6, 2.0 * r + 0.4)
    axes = np.atleast_1d(fig.subplots(r, c, squeeze=False)).ravel()
    for ax, s in zip(axes, skills):
        ax.plot(alphas, [np.nan if v is None else v for v in result["cosine"][s]], color=KEPT, marker="o", ms=3)
        ax.set_ylim(-1.05, 1.05)
        ax.set_title(s, fontsize=8)
        twin = ax.twinx()
        twin.plot(alphas, [np.nan if v is None else v for v in result["target_sr"][s]], color=SUPPRESSED,
                  marker="s", ms=3, ls="--")
        twin.set_ylim(-5, 105)
        ax.tick_params(labelsize=6)
        twin.tick_params(labelsize=6)
    for ax in axes[len(skills):]:
        ax.set_visible(False)
    fig.supxlabel("alpha (theta_goal - alpha tau_i)", fontsize=8)
    fig.supylabel("action cosine (blue) / target SR % (red, dashed)", fontsize=8)
    header = ["Skill", *[f"cos a={a:g}" for a in alphas]]
    rows = [[s, *[f"{num(v, 2)} / {num(sr, 3)}%" for v, sr in zip(result["cosine"][s], result["target_sr"][s])]]
            for s in skills]
    text = ("Mean cosine between the predicted and the demonstrator's action on the target's own demonstrations "
            "(open loop), beside the closed-loop target SR stored at the same alpha (— where the audit did not roll "
            f"it out); {next(iter(result['data']['rows'].values()))} rows per skill, seed {result['data']['seed']}.")
    return Section("Diagnostics: open-loop action agreement", text,
                   (("Action cosine / target SR along alpha", (header, rows)),),
                   (("diag_action_agreement", fig, "Action cosine and closed-loop target SR vs alpha"),))


# energy ------------------------------------------------------------------------------------------------
def energy_section(result: dict[str, Any]) -> Section:
    skills, comps = result["skills"], list(result["components"])
    fig = new_figure(max(5.0, 0.6 * len(skills) + 2), 3.6)
    ax = fig.add_subplot()
    bottom = np.zeros(len(skills))
    for comp in comps:
        share = np.array([0.0 if v is None else v for v in result["components"][comp]["energy_share"]])
        ax.bar(range(len(skills)), 100 * share, bottom=100 * bottom, label=comp)
        bottom += share
    ax.set_xticks(range(len(skills)), skills, rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("squared-energy share of tau_i, %")
    ax.legend(fontsize=7, frameon=False, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    header = ["Skill", "||tau||", *[f"{c}: ||tau_c||/||tau||" for c in comps]]
    rows = [[s, num(result["norms"][k]), *[num(result["components"][c]["norm_ratio"][k]) for c in comps]]
            for k, s in enumerate(skills)]
    bands = list(result["depth_bands"])
    band_rows = [[b, *[num(result["depth_bands"][b]["energy_share"][k]) for k in range(len(skills))]] for b in bands]
    text = ("Where each task vector's energy lies: norm ratio per component and squared-energy share (shares add "
            f"up to 1) per component and per depth band (component map `{result['component_map']}`).")
    return Section("Diagnostics: energy concentration", text,
                   (("Norm ratio per component", (header, rows)),
                    ("Squared-energy share per depth band", (["Band", *skills], band_rows))),
                   (("diag_energy", fig, "Squared-energy share of each tau_i per component"),))


# interference -------------------------------------------------------------------------------------------
def interference_section(result: dict[str, Any]) -> Section:
    skills, base, matrix = result["skills"], result["baseline"], result["matrix"]
    n = len(skills)
    drop = np.full((n, n), np.nan)
    for a, i in enumerate(skills):
        for b, j in enumerate(skills):
            if i in matrix and j in matrix[i] and j in base:
                drop[a, b] = base[j] - matrix[i][j]
    fig = new_figure(11.0, 4.8)
    left, right = fig.subplots(1, 2, width_ratios=[1.1, 1.0])
    im = left.imshow(drop, cmap="Reds", vmin=0, vmax=100)
    left.set_xticks(range(n), skills, rotation=90, fontsize=7)
    left.set_yticks(range(n), [f"-tau {s}" for s in skills], fontsize=7)
    for e in result["edges"]:
        a, b = skills.index(e["source"]), skills.index(e["target"])
        left.add_patch(Rectangle((b - 0.5, a - 0.5), 1, 1, fill=False, edgecolor="black", lw=1.6))
    fig.colorbar(im, ax=left, shrink=0.8, label="drop b_j - SR_ij (pp)")
    left.set_title(f"matrix drop; outlined: edges (>= {result['drop']:g} pp)", fontsize=9)
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pos = {s: (np.cos(t), np.sin(t)) for s, t in zip(skills, angle)}
    for e in result["edges"]:
        right.annotate("", xy=pos[e["target"]], xytext=pos[e["source"]],
                       arrowprops={"arrowstyle": "-|>", "color": "#555555", "lw": 0.5 + 2 * e["drop"] / 100,
                                   "shrinkA": 12, "shrinkB": 12, "connectionstyle": "arc3,rad=0.1"})
    hubs = set(result["hubs"])
    for s, (x, y) in pos.items():
        suppressed = result["suppressed"].get(s, False)
        right.scatter([x], [y], s=260 if s in hubs else 140, color=SUPPRESSED if suppressed else KEPT,
                      marker="o" if suppressed else "s", zorder=3)
        right.annotate(s, (x, y), xytext=(0, 11), textcoords="offset points", ha="center", fontsize=7)
    right.set_xlim(-1.4, 1.4)
    right.set_ylim(-1.4, 1.4)
    right.set_axis_off()
    right.set_title("interference graph (red circle: target suppressed; large: hubs)", fontsize=9)
    geo = result["geometry"]["by_component"]
    rows = [[c, num(g["rho"]), num(g["p_permutation"]), str(g["n_cells"]), g.get("reason", "")] for c, g in geo.items()]
    text = (f"Edge i -> j where negating tau_i (alpha {result['matrix_alpha']:g}) drops control j by >= "
            f"{result['drop']:g} points of its baseline, from {'suppressed rows only' if result['sources'] == 'suppressed' else 'every row'}. "
            f"{len(result['edges'])} edges; hubs (highest out-degree): {', '.join(result['hubs']) or 'none'}; clusters: "
            + ("; ".join("{" + ", ".join(c) + "}" for c in result["clusters"]) or "none") + ". Below: does cosine "
            "geometry explain control survival SR_ij / b_j? (Spearman over off-diagonal cells, p from "
            f"{result['geometry']['n_permutations']} skill-label permutations.)")
    return Section("Diagnostics: interference graph", text,
                   (("Cosine geometry vs control survival", (["Cosine of", "Spearman rho", "p (permutation)",
                                                              "cells", "note"], rows)),),
                   (("diag_interference", fig, "The interference graph drawn over the matrix"),))
