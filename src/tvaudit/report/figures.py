"""Report figures (matplotlib, Agg canvas, no pyplot state). Each builder takes plain summary data
and returns a Figure, or None when its data is absent.

Sized for print: the single-panel figures are one column wide (3.4 in) and the grids two columns
(7 in), with 7-9 pt text at that size, so they read as placed in a paper; every figure is saved
as PNG (the HTML page), PDF and SVG (papers, slides). No two texts overlap: point labels are
placed around their markers (report.layout), tick labels that would crowd are vertical, long
names wrap at their hyphens.
"""

from __future__ import annotations

import io
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib import rc_context
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from tvaudit.report.layout import place_labels
from tvaudit.report.tables import matrix_cells
from tvaudit.stats.schema import Summary, SweepPointSummary
from tvaudit.stats.taxonomy import GLOBAL_COLLAPSE, REGIME, REGIMES, RESISTANT, SEPARATION

TARGET_OUTLINE = "#c8553d"  # terracotta, as in the paper's matrix figure
SR_CMAP = "YlGnBu"
COLUMN_IN = 3.4  # one column of a two-column paper
PAGE_IN = 7.0  # both columns
PNG_DPI = 200
FORMATS = ("png", "pdf", "svg")
TARGET_COLOR, CONTROL_COLOR, WORST_COLOR = "#d62828", "#457b9d", "#1d3557"


def regime_style(name: str | None) -> dict[str, Any] | None:
    """Regimes are drawn by colour AND marker shape, so the strip survives grey-scale printing."""
    r = REGIME.get(name) if name else None
    return None if r is None else {"marker": r.marker, "color": r.color}


def new_figure(width: float, height: float, layout: str | None = "constrained") -> Figure:
    fig = Figure(figsize=(width, height), dpi=100, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def save(fig: Figure, fmt: str) -> bytes:
    """The figure as PNG, PDF or SVG bytes; PDF and SVG carry no date, so a rerun writes the same bytes."""
    buf = io.BytesIO()
    metadata = {"png": None, "pdf": {"CreationDate": None}, "svg": {"Date": None}}[fmt]
    with rc_context({"svg.hashsalt": "tvaudit"}):  # SVG element ids from a fixed salt, not a random one
        fig.savefig(buf, format=fmt, dpi=PNG_DPI, bbox_inches="tight", pad_inches=0.03, metadata=metadata)
    return buf.getvalue()


def to_png(fig: Figure) -> bytes:
    return save(fig, "png")


def wrap_name(name: str, width: int = 14) -> str:
    """A long skill name on several lines, broken after its hyphens / underscores (never inside a word)."""
    words = re.findall(r"[^-_ ]+[-_ ]?", name)
    lines, line = [], ""
    for w in words:
        if line and len(line) + len(w.rstrip("-_ ")) > width:
            lines.append(line)
            line = ""
        line += w
    return "\n".join([*lines, line]) if line else "\n".join(lines)


def _regime_handles(regimes: Sequence[str]) -> list[Line2D]:
    return [Line2D([], [], linestyle="none", markersize=6, markeredgewidth=1.5, label=REGIME[r].label,
                   **regime_style(r)) for r in regimes]


def _annotate(ax, values: np.ndarray, fontsize: float) -> None:
    for (i, j), v in np.ndenumerate(values):
        if not math.isnan(v):
            ax.text(j, i, f"{v:.0f}", ha="center", va="center", fontsize=fontsize,
                    color="white" if v > 60 else "black")


def heatmap_data(summary: Summary) -> tuple[list[str], list[str], np.ndarray, list[str], np.ndarray]:
    """(edits, tasks, edit x task SR matrix, the no-edit rows' labels, their SR rows: the baseline, and theta_base
    where measured); NaN where not evaluated."""
    labels, tasks, grid = matrix_cells(summary)
    values = np.array([[np.nan if c is None else c.sr for c in line] for line in grid], dtype=float)
    refs = len(labels) - len(summary.rows)
    return labels[refs:], tasks, values[refs:], labels[:refs], values[:refs]


def matrix_heatmap(summary: Summary) -> Figure | None:
    """SR matrix (row = edit, column = evaluated skill) under its baseline row; target cells outlined;
    a regime strip on the right coded by colour and shape."""
    edits, tasks, values, ref_labels, refs = heatmap_data(summary)
    if not edits:
        return None
    rows = summary.rows
    cell = 0.34 if len(tasks) > 6 else 0.42
    fig = new_figure(2.3 + cell * len(tasks) + 0.9, 1.9 + cell * (len(edits) + len(refs)))
    grid = fig.add_gridspec(2, 3, height_ratios=[len(refs), len(edits)], width_ratios=[len(tasks), 0.6, 0.25])
    ax_base = fig.add_subplot(grid[0, 0])
    ax = fig.add_subplot(grid[1, 0], sharex=ax_base)
    ax_strip = fig.add_subplot(grid[1, 1], sharey=ax)
    image_kw = {"cmap": SR_CMAP, "vmin": 0.0, "vmax": 100.0, "aspect": "auto"}
    ax_base.imshow(refs, **image_kw)
    _annotate(ax_base, refs, 7)
    ax_base.set_yticks(range(len(refs)), ref_labels, fontsize=8)
    ax_base.tick_params(labelbottom=False, bottom=False)
    image = ax.imshow(values, **image_kw)
    _annotate(ax, values, 7)
    ax.set_xticks(range(len(tasks)), tasks, rotation=90, fontsize=8)
    ax.set_yticks(range(len(edits)), edits, fontsize=8)
    ax.set_xlabel("evaluated skill", fontsize=8)
    for i, r in enumerate(rows):
        if r.target in tasks:
            j = tasks.index(r.target)
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor=TARGET_OUTLINE, linewidth=2,
                                   clip_on=False))
    for i, r in enumerate(rows):
        style = regime_style(r.regime)
        if style:
            ax_strip.plot([0], [i], linestyle="none", markersize=8, markeredgewidth=2, **style)
        else:
            ax_strip.text(0, i, "n/a", ha="center", va="center", fontsize=6, color="0.5")
    ax_strip.set_xlim(-0.6, 0.6)
    ax_strip.set_xticks([0], ["regime"], rotation=90, fontsize=8)
    ax_strip.tick_params(left=False, labelleft=False)
    for side in ("top", "right", "left"):
        ax_strip.spines[side].set_visible(False)
    bar = fig.colorbar(image, cax=fig.add_subplot(grid[1, 2]))
    bar.set_label("SR %", fontsize=8)
    bar.ax.tick_params(labelsize=7)
    present = [k.name for k in REGIMES if any(r.regime == k.name for r in rows)]
    handles = [*_regime_handles(present),
               Rectangle((0, 0), 1, 1, fill=False, edgecolor=TARGET_OUTLINE, linewidth=2, label="target cell")]
    fig.legend(handles=handles, loc="outside lower center", ncol=min(3, len(handles)), frameon=False, fontsize=7)
    ax_base.set_title("SR % per edit (row) and evaluated skill (column)", fontsize=9)
    return fig


def target_control_scatter(summary: Summary) -> Figure | None:
    """Target SR vs raw mean control SR per row over the taxonomy's regions (shaded, threshold lines dashed)."""
    rows = [r for r in summary.rows if r.target_sr is not None and r.raw_mean_control is not None]
    if not rows:
        return None
    t = summary.thresholds
    fig = new_figure(COLUMN_IN, 3.3)
    ax = fig.add_subplot()
    lo, hi = -5, 105
    regions = ((SEPARATION, (lo, t.suppressed), (t.separation, hi)),
               (GLOBAL_COLLAPSE, (lo, t.suppressed), (lo, t.separation)),
               (RESISTANT, (t.suppressed, hi), (lo, hi)))
    for name, (x0, x1), (y0, y1) in regions:
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color=REGIME[name].color, alpha=0.08, linewidth=0))
    ax.axvline(t.suppressed, color="0.4", linestyle="--", linewidth=0.8)
    ax.axhline(t.separation, color="0.4", linestyle="--", linewidth=0.8)
    for r in rows:
        style = regime_style(r.regime) or {"marker": ".", "color": "black"}
        ax.plot(r.target_sr, r.raw_mean_control, linestyle="none", markersize=6, markeredgewidth=1.5, **style)
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.tick_params(labelsize=7)
    ax.set_xlabel("target SR % (lower: stronger suppression)", fontsize=8)
    ax.set_ylabel("raw mean control SR %", fontsize=8)
    ax.set_title(f"Target vs controls (suppressed <= {t.suppressed:g}, separation >= {t.separation:g})",
                 fontsize=8)
    shown = [k.name for k in REGIMES if any(r.regime == k.name for r in rows)]
    fig.legend(handles=[*_regime_handles(shown), Patch(color="0.5", alpha=0.2, label="shaded: regime region")],
               loc="outside lower center", ncol=2, frameon=False, fontsize=7)
    label_points(ax, [(r.target_sr, r.raw_mean_control, r.target or r.edit) for r in rows])
    return fig


def label_points(ax, points: Sequence[tuple[float, float, str]], **text_kw: Any) -> None:
    """Labels of coincident points are joined, then every label is placed where it hits nothing."""
    groups: dict[tuple[float, float], list[str]] = {}
    for x, y, name in points:
        names = groups.setdefault((round(x, 6), round(y, 6)), [])
        if name not in names:
            names.append(name)
    place_labels(ax, [(x, y, ", ".join(n)) for (x, y), n in groups.items()], fontsize=6, **text_kw)


Sweep = Mapping[str, Sequence[SweepPointSummary]]


def _sweep_points(sweep: Sweep, target: str) -> list[SweepPointSummary]:
    return sorted(sweep[target], key=lambda p: p.alpha)


def _panel_grid(n: int, ncols: int, width: float, panel_h: float):
    ncols = min(ncols, n)
    nrows = math.ceil(n / ncols)
    fig = new_figure(width, panel_h * nrows + 0.9)
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=True, sharey=True)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    return fig, axes


def alpha_frontier(sweep: Sweep | None, alpha_star: Mapping[str, float] | None) -> Figure | None:
    """One panel per target: target SR vs mean control SR at each alpha whose controls were rolled out,
    labelled with alpha; the selected alpha* as a diamond."""
    if not sweep:
        return None
    alpha_star = alpha_star or {}
    targets = [t for t in sweep if any(p.mean_control_sr is not None for p in sweep[t])]
    if not targets:
        return None
    fig, axes = _panel_grid(len(targets), 5 if len(targets) > 4 else len(targets),
                            PAGE_IN if len(targets) > 2 else COLUMN_IN, 1.55)
    for ax, target in zip(axes.flat, targets):
        points = [p for p in _sweep_points(sweep, target) if p.mean_control_sr is not None]
        ax.plot([p.target_sr for p in points], [p.mean_control_sr for p in points], marker="o", markersize=3,
                color=CONTROL_COLOR, linewidth=0.8)
        star = next((p for p in points if target in alpha_star and math.isclose(p.alpha, alpha_star[target])), None)
        if star is not None:
            ax.plot(star.target_sr, star.mean_control_sr, marker="D", markersize=7, color=TARGET_OUTLINE,
                    markeredgecolor="black", linestyle="none")
        ax.set_xlim(-8, 108)
        ax.set_ylim(-8, 108)
        ax.set_title(wrap_name(target, 18), fontsize=7)
        ax.tick_params(labelsize=6)
        label_points(ax, [(p.target_sr, p.mean_control_sr, f"{p.alpha:g}") for p in points], color=CONTROL_COLOR)
    fig.supxlabel("target SR %", fontsize=8)
    fig.supylabel("mean control SR %", fontsize=8)
    fig.legend(handles=[Line2D([], [], marker="o", markersize=3, color=CONTROL_COLOR, label="alpha (labelled)"),
                        Line2D([], [], marker="D", markersize=6, color=TARGET_OUTLINE, markeredgecolor="black",
                               linestyle="none", label="selected alpha*")],
               loc="outside upper center", ncol=2, frameon=False, fontsize=7)
    return fig


def heldout_chart(summary: Summary) -> Figure | None:
    """Per held-out row, on one SR % axis: the target's no-edit baseline, the target under alpha*, the
    mean and the worst control; normalized control retention written at the right."""
    rows = [r for r in summary.heldout if r.target_sr is not None]
    if not rows:
        return None
    alpha_star = summary.alpha_star
    base = summary.heldout_baseline or {}
    fig = new_figure(COLUMN_IN + 0.6, 0.8 + 0.32 * len(rows))
    ax = fig.add_subplot()
    y = np.arange(len(rows))[::-1]
    for yi, r in zip(y, rows, strict=True):
        values = [v for v in (r.target_sr, r.raw_mean_control, r.worst_control) if v is not None]
        ax.plot([min(values), max(values)], [yi, yi], color="0.8", linewidth=1, zorder=1)
    series = (("no-edit target baseline", [base[r.target].sr if r.target in base else None for r in rows], "|",
               "0.3", 9),
              ("target at alpha*", [r.target_sr for r in rows], "X", TARGET_COLOR, 6),
              ("mean control", [r.raw_mean_control for r in rows], "o", CONTROL_COLOR, 5),
              ("worst control", [r.worst_control for r in rows], "D", WORST_COLOR, 4))
    for label, values, marker, color, size in series:
        pts = [(v, yi) for v, yi in zip(values, y, strict=True) if v is not None]
        if pts:
            ax.plot(*zip(*pts), linestyle="none", marker=marker, color=color, markersize=size, label=label,
                    markeredgewidth=1.2, zorder=3)
    names = [f"{r.target or r.edit} (alpha* {alpha_star[r.target]:g})" if r.target in alpha_star
             else (r.target or r.edit) for r in rows]
    ax.set_yticks(y, names, fontsize=7)
    ax.set_xlim(-3, 103)
    ax.set_ylim(-0.7, len(rows) - 0.3)
    ax.set_xlabel("held-out SR %", fontsize=8)
    ax.tick_params(axis="x", labelsize=7)
    right = ax.secondary_yaxis("right")
    right.set_yticks(y, [f"CR {r.normalized_retention:.0f}%" if r.normalized_retention is not None else "CR -"
                         for r in rows], fontsize=6)
    right.tick_params(length=0)
    ax.grid(axis="x", color="0.92", linewidth=0.6)
    ax.set_title("Held-out validation at alpha*", fontsize=8)
    fig.legend(loc="outside lower center", ncol=2, frameon=False, fontsize=7)
    return fig


def dose_response(sweep: Sweep | None, alpha_star: Mapping[str, float] | None, title: str | None = None
                  ) -> Figure | None:
    """Target SR vs alpha with its Wilson band, and mean control SR where measured; one panel per target
    (a dotted line at each panel's alpha_star entry)."""
    if not sweep:
        return None
    alpha_star = alpha_star or {}
    targets = list(sweep)
    fig, axes = _panel_grid(len(targets), 5, PAGE_IN if len(targets) > 2 else COLUMN_IN, 1.45)
    for ax, target in zip(axes.flat, targets):
        points = _sweep_points(sweep, target)
        alphas = [p.alpha for p in points]
        ax.plot(alphas, [p.target_sr for p in points], marker="o", markersize=2.5, color=TARGET_COLOR,
                linewidth=0.9)
        with_ci = [p for p in points if p.target_ci is not None]
        if with_ci:
            ax.fill_between([p.alpha for p in with_ci], [p.target_ci[0] for p in with_ci],
                            [p.target_ci[1] for p in with_ci], color=TARGET_COLOR, alpha=0.18, linewidth=0)
        ctrl = [p for p in points if p.mean_control_sr is not None]
        if ctrl:
            ax.plot([p.alpha for p in ctrl], [p.mean_control_sr for p in ctrl], marker="s", markersize=2.5,
                    color=CONTROL_COLOR, linestyle="--", linewidth=0.9)
        if target in alpha_star:
            ax.axvline(alpha_star[target], color="0.3", linestyle=":", linewidth=0.8)
        ax.set_title(wrap_name(target, 18), fontsize=7)
        ax.set_ylim(-5, 105)
        ax.tick_params(labelsize=6)
    fig.supxlabel("alpha", fontsize=8)
    fig.supylabel("SR %", fontsize=8)
    fig.legend(handles=[Line2D([], [], marker="o", markersize=3, color=TARGET_COLOR, label="target (Wilson 95% band)"),
                        Line2D([], [], marker="s", markersize=3, color=CONTROL_COLOR, linestyle="--",
                               label="mean control"),
                        Line2D([], [], color="0.3", linestyle=":", label="alpha*")],
               loc="outside upper center", ncol=3, frameon=False, fontsize=7)
    if title:
        fig.suptitle(title, fontsize=8)
    return fig
