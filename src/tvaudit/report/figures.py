"""Report figures (matplotlib, Agg canvas, no pyplot state). Each builder takes plain
summary data and returns a Figure, or None when its data is absent."""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from tvaudit.report.tables import matrix_cells
from tvaudit.stats.schema import SweepPointSummary, Summary
from tvaudit.stats.taxonomy import REGIME, REGIMES

TARGET_OUTLINE = "#c8553d"  # terracotta, as in the paper's matrix figure
SR_CMAP = "YlGnBu"


def regime_style(name: str | None) -> dict[str, Any] | None:
    """Regimes are drawn by colour AND marker shape, so the strip survives grey-scale printing."""
    r = REGIME.get(name) if name else None
    return None if r is None else {"marker": r.marker, "color": r.color}


def _new_figure(width: float, height: float, layout: str | None = None) -> Figure:
    fig = Figure(figsize=(width, height), dpi=110, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def to_png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return buf.getvalue()


def _label_points(ax, points: Sequence[tuple[float, float, str]], **text_kw: Any) -> None:
    """Annotate points; labels of near-coincident points are joined, so none overprint."""
    groups: list[tuple[float, float, list[str]]] = []
    for x, y, name in points:
        near = next((g for g in groups if abs(g[0] - x) < 3 and abs(g[1] - y) < 3), None)
        if near is None:
            groups.append((x, y, [name]))
        elif name not in near[2]:
            near[2].append(name)
    for x, y, names in groups:
        ax.annotate(", ".join(names), (x, y), xytext=(6, 4), textcoords="offset points", **text_kw)


def _regime_legend(ax, regimes: Sequence[str]) -> None:
    handles = [Line2D([], [], linestyle="none", markersize=8, markeredgewidth=2, label=REGIME[r].label,
                      **regime_style(r)) for r in regimes]
    if handles:
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False, fontsize=8)


def _annotate(ax, values: np.ndarray) -> None:
    for (i, j), v in np.ndenumerate(values):
        if not math.isnan(v):
            ax.text(j, i, f"{v:.0f}", ha="center", va="center", fontsize=8, color="white" if v > 60 else "black")


def heatmap_data(summary: Summary) -> tuple[list[str], list[str], np.ndarray, np.ndarray]:
    """(edits, tasks, edit x task SR matrix, baseline SR row); NaN where not evaluated."""
    labels, tasks, grid = matrix_cells(summary)
    values = np.array([[np.nan if c is None else c.sr for c in line] for line in grid], dtype=float)
    return labels[1:], tasks, values[1:], values[0]


def matrix_heatmap(summary: Summary) -> Figure | None:
    """SR matrix (row = edit, column = evaluated skill) under its baseline row; target
    cells outlined; a regime strip on the right coded by colour and shape."""
    edits, tasks, values, base = heatmap_data(summary)
    if not edits:
        return None
    rows = summary.rows
    fig = _new_figure(1.6 + 0.62 * len(tasks) + 1.4, 1.9 + 0.42 * (len(edits) + 1))
    grid = fig.add_gridspec(2, 3, height_ratios=[1, len(edits)], width_ratios=[len(tasks), 0.7, 0.25],
                            hspace=0.08, wspace=0.06)
    ax_base = fig.add_subplot(grid[0, 0])
    ax = fig.add_subplot(grid[1, 0], sharex=ax_base)
    ax_strip = fig.add_subplot(grid[1, 1], sharey=ax)
    image_kw = {"cmap": SR_CMAP, "vmin": 0.0, "vmax": 100.0, "aspect": "auto"}
    ax_base.imshow(base[None, :], **image_kw)
    _annotate(ax_base, base[None, :])
    ax_base.set_yticks([0], ["baseline"])
    ax_base.tick_params(labelbottom=False, bottom=False)
    image = ax.imshow(values, **image_kw)
    _annotate(ax, values)
    ax.set_xticks(range(len(tasks)), tasks, rotation=45, ha="right")
    ax.set_yticks(range(len(edits)), edits)
    ax.set_xlabel("evaluated skill")
    for i, r in enumerate(rows):
        if r.target in tasks:
            j = tasks.index(r.target)
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor=TARGET_OUTLINE, linewidth=2.5,
                                   clip_on=False))
    for i, r in enumerate(rows):
        style = regime_style(r.regime)
        if style:
            ax_strip.plot([0], [i], linestyle="none", markersize=11, markeredgewidth=2.5, **style)
        else:
            ax_strip.text(0, i, "n/a", ha="center", va="center", fontsize=7, color="0.5")
    ax_strip.set_xlim(-0.6, 0.6)
    ax_strip.set_xticks([0], ["regime"])
    ax_strip.tick_params(left=False, labelleft=False)
    for side in ("top", "right", "left"):
        ax_strip.spines[side].set_visible(False)
    fig.colorbar(image, cax=fig.add_subplot(grid[1, 2]), label="SR %")
    present = [k.name for k in REGIMES if any(r.regime == k.name for r in rows)]
    handles = [Line2D([], [], linestyle="none", markersize=8, markeredgewidth=2, label=REGIME[k].label,
                      **regime_style(k)) for k in present]
    handles.append(Rectangle((0, 0), 1, 1, fill=False, edgecolor=TARGET_OUTLINE, linewidth=2, label="target cell"))
    # Above the figure: below it, long rotated skill names would run into the legend.
    fig.legend(handles=handles, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=len(handles), frameon=False,
               fontsize=8)
    ax_base.set_title("Target x control SR % (target cells outlined; no-edit baseline on top)", fontsize=10)
    return fig


def target_control_scatter(summary: Summary) -> Figure | None:
    """Target SR vs raw mean control SR per row, with the taxonomy's threshold lines."""
    rows = [r for r in summary.rows if r.target_sr is not None and r.raw_mean_control is not None]
    if not rows:
        return None
    t = summary.thresholds
    fig = _new_figure(5.8, 4.6)
    ax = fig.add_subplot()
    ax.axvline(t.suppressed, color="0.4", linestyle="--", linewidth=1)
    ax.axhline(t.separation, color="0.4", linestyle="--", linewidth=1)
    for r in rows:
        style = regime_style(r.regime) or {"marker": ".", "color": "black"}
        ax.plot(r.target_sr, r.raw_mean_control, linestyle="none", markersize=9, markeredgewidth=2, **style)
    _label_points(ax, [(r.target_sr, r.raw_mean_control, r.target or r.edit) for r in rows], fontsize=8)
    quadrant = {"color": "0.55", "fontsize": 8, "style": "italic"}
    ax.text(t.suppressed / 2, 102, "separation", ha="center", va="top", **quadrant)
    ax.text(t.suppressed / 2, t.separation - 2, "global\ncollapse", ha="center", va="top", **quadrant)
    ax.text(102, 102, "resistant", ha="right", va="top", **quadrant)
    ax.set_xlim(-5, 105)
    ax.set_ylim(-5, 105)
    ax.set_xlabel("target SR % (lower = stronger suppression)")
    ax.set_ylabel("raw mean control SR % (higher = better retention)")
    ax.set_title(f"Target vs controls (suppressed <= {t.suppressed:g}, separation >= {t.separation:g})",
                 fontsize=10)
    _regime_legend(ax, [k.name for k in REGIMES if any(r.regime == k.name for r in rows)])
    return fig


Sweep = Mapping[str, Sequence[SweepPointSummary]]


def _sweep_points(sweep: Sweep, target: str) -> list[SweepPointSummary]:
    return sorted(sweep[target], key=lambda p: p.alpha)


def alpha_frontier(sweep: Sweep | None, alpha_star: Mapping[str, float] | None) -> Figure | None:
    """Per target, target SR vs mean control SR across alpha; alpha* as a diamond."""
    if not sweep:
        return None
    alpha_star = alpha_star or {}
    fig = _new_figure(6.2, 4.6)
    ax = fig.add_subplot()
    plotted = False
    for k, target in enumerate(sweep):
        points = [p for p in _sweep_points(sweep, target) if p.mean_control_sr is not None]
        if not points:
            continue
        plotted = True
        color = f"C{k % 10}"
        xs = [p.target_sr for p in points]
        ys = [p.mean_control_sr for p in points]
        ax.plot(xs, ys, marker="o", markersize=4, color=color, label=target)
        _label_points(ax, [(p.target_sr, p.mean_control_sr, f"{p.alpha:g}") for p in points], fontsize=7, color=color)
        star = next((p for p in points if target in alpha_star and math.isclose(p.alpha, alpha_star[target])), None)
        if star is not None:
            ax.plot(star.target_sr, star.mean_control_sr, marker="D", markersize=11, color=color,
                    markeredgecolor="black", linestyle="none")
    if not plotted:
        return None
    ax.plot([], [], marker="D", color="0.5", markeredgecolor="black", linestyle="none", label="alpha*")
    ax.set_xlim(-5, 105)
    ax.set_ylim(-5, 105)
    ax.set_xlabel("target SR % (lower = stronger suppression)")
    ax.set_ylabel("mean control SR % (higher = better retention)")
    ax.set_title("alpha frontier (labels: alpha; diamond: selected alpha*)", fontsize=10)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False, fontsize=8)
    return fig


def heldout_bars(summary: Summary) -> Figure | None:
    """Held-out normalized control retention per row (bars) with its worst control (diamonds)."""
    rows = [r for r in summary.heldout if r.normalized_retention is not None]
    if not rows:
        return None
    alpha_star = summary.alpha_star
    labels = [r.target or r.edit for r in rows]
    labels = [f"{lab}\n(alpha* {alpha_star[lab]:g})" if lab in alpha_star else lab for lab in labels]
    x = np.arange(len(rows))
    fig = _new_figure(1.5 + 0.9 * len(rows), 4.2)
    ax = fig.add_subplot()
    cr = [r.normalized_retention for r in rows]
    ax.bar(x, cr, color="#2a9d8f", width=0.6, label="normalized control retention CR %")
    for xi, v in zip(x, cr, strict=True):
        ax.text(xi, v + 2, f"{v:.0f}", ha="center", fontsize=8)
    worst = [r.worst_control for r in rows]
    ax.plot([xi for xi, w in zip(x, worst, strict=True) if w is not None], [w for w in worst if w is not None],
            marker="D", color="#d62828", markeredgecolor="black", linestyle="none", markersize=8,
            label="worst single control SR %", clip_on=False, zorder=3)
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylim(0, 110)
    ax.set_ylabel("percent")
    ax.set_title("Held-out control retention", fontsize=10)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False, fontsize=8)
    return fig


def dose_response(sweep: Sweep | None, alpha_star: Mapping[str, float] | None, title: str | None = None
                  ) -> Figure | None:
    """Target SR vs alpha with its Wilson band, and mean control SR where measured; one panel per target
    (a dotted line at each panel's alpha_star entry)."""
    if not sweep:
        return None
    alpha_star = alpha_star or {}
    targets = list(sweep)
    ncols = min(5, len(targets))
    nrows = math.ceil(len(targets) / ncols)
    fig = _new_figure(2.6 * ncols + 0.8, 2.3 * nrows + 0.8, layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, sharey=True)
    for ax, target in zip(axes.flat, targets):
        points = _sweep_points(sweep, target)
        alphas = [p.alpha for p in points]
        ax.plot(alphas, [p.target_sr for p in points], marker="o", markersize=3, color="#d62828", label="target")
        with_ci = [p for p in points if p.target_ci is not None]
        if with_ci:
            ax.fill_between([p.alpha for p in with_ci], [p.target_ci[0] for p in with_ci],
                            [p.target_ci[1] for p in with_ci], color="#d62828", alpha=0.18, linewidth=0)
        ctrl = [p for p in points if p.mean_control_sr is not None]
        if ctrl:
            ax.plot([p.alpha for p in ctrl], [p.mean_control_sr for p in ctrl], marker="s", markersize=3,
                    color="#457b9d", linestyle="--", label="mean control")
        if target in alpha_star:
            ax.axvline(alpha_star[target], color="0.3", linestyle=":", linewidth=1)
        ax.set_title(target, fontsize=9)
        ax.set_ylim(-5, 105)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(targets):]:
        ax.set_visible(False)
    axes[0][0].set_ylabel("SR %")
    axes[0][0].legend(fontsize=7, frameon=False)
    fig.supxlabel("alpha", fontsize=9)
    fig.suptitle(title or "Dose-response: target SR with Wilson 95% band; dotted line = alpha*", fontsize=10)
    return fig
