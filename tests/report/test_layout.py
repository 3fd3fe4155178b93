"""No text of any report figure overlaps another, measured with matplotlib's renderer, for small and
large matrices and for short, mt10 and LIBERO skill names."""

from pathlib import Path

import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from tvaudit.report import figures as F
from tvaudit.report.layout import overlapping_texts, place_labels
from tvaudit.report.writer import build_figures
from tvaudit.stats import Cell, read_cells, summarize, wilson_interval

DATA = Path(__file__).parents[1] / "stats" / "data"
MT10 = ["reach", "push", "pick-place", "door-open", "drawer-open", "drawer-close", "button-press-topdown",
        "peg-insert-side", "window-open", "window-close"]
LIBERO_GOAL = ["open_the_middle_drawer_of_the_cabinet", "put_the_bowl_on_the_stove",
               "put_the_wine_bottle_on_top_of_the_cabinet", "open_the_top_drawer_and_put_the_bowl_inside",
               "put_the_bowl_on_top_of_the_cabinet", "push_the_plate_to_the_front_of_the_stove",
               "put_the_cream_cheese_in_the_bowl", "turn_on_the_stove", "put_the_bowl_on_the_plate",
               "put_the_wine_bottle_on_the_rack"]


def renamed(cells, names):
    """The goal10 tables with t0..t9 renamed (edits neg_t<k> -> neg_<name>)."""
    name = {f"t{k}": n for k, n in enumerate(names)}
    return [Cell(c.edit if c.edit == "baseline" else f"neg_{name[c.target]}", c.target and name[c.target],
                 name[c.task], c.successes, c.trials) for c in cells]


def full_summary(names):
    """goal10's matrix and held-out rows under `names`, with a sweep where several alphas coincide."""
    cells = read_cells(DATA / "goal10_cells.csv")
    held = read_cells(DATA / "heldout_goal10_cells.csv")
    if names is not None:
        cells, held = renamed(cells, names), renamed(held, names)
    s = summarize(cells, n_bootstrap=100).to_json()
    h = summarize(held, n_bootstrap=100)
    targets = s["tasks"]
    s["heldout"] = [r.model_dump() for r in h.rows]
    s["heldout_baseline"] = {t: b.model_dump() for t, b in h.baseline.items()}
    s["heldout_init_indices"] = list(range(20, 40))
    s["alpha_star"] = {t: 1.0 if k % 3 else 0.5 for k, t in enumerate(targets)}
    s["sweep"] = {t: [{"alpha": a, "target_sr": tsr, "target_ci": list(wilson_interval(int(tsr) // 5, 20)),
                       "mean_control_sr": ctl}
                      for a, tsr, ctl in ((0.5, 100.0 - 10 * (k % 4), 90.0), (0.75, 40.0, None), (1.0, 0.0, 60.0),
                                          (1.25, 0.0, 60.0), (1.5, 0.0, 5.0 * k))]
                  for k, t in enumerate(targets)}
    return type(summarize(cells, n_bootstrap=10)).model_validate(s)


SUMMARIES = {
    "phase1 4x4": lambda: summarize(read_cells(DATA / "phase1_cells.csv"), n_bootstrap=100),
    "goal10": lambda: full_summary(None),
    "mt10 names": lambda: full_summary(MT10),
    "LIBERO names": lambda: full_summary(LIBERO_GOAL),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(SUMMARIES))
def test_no_text_overlaps_in_any_figure(case):
    figures = {name: fig for name, fig in build_figures(SUMMARIES[case]()).items() if fig is not None}
    assert figures, case
    for name, fig in figures.items():
        assert overlapping_texts(fig) == [], f"{case}: {name}"


def test_the_overlap_check_sees_overlaps():
    fig = Figure(figsize=(3, 2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.text(0.5, 0.5, "first label")
    ax.text(0.52, 0.5, "second label")
    ax.set_xticks([0.2, 0.21], ["tick a", "tick b"])
    found = overlapping_texts(fig)
    assert ("first label", "second label") in found and ("tick a", "tick b") in found


def test_placed_labels_avoid_each_other_and_the_markers():
    fig = Figure(figsize=(3.4, 3))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_xlim(-5, 105)
    ax.set_ylim(-5, 105)
    points = [(0.0, 40.0 + 3 * k, f"skill-number-{k}") for k in range(8)] + [(50.0, 50.0, "alone")]
    ax.plot([p[0] for p in points], [p[1] for p in points], "o")
    texts = place_labels(ax, points, fontsize=6)
    assert [t.get_text() for t in texts] == [p[2] for p in points]
    assert overlapping_texts(fig) == []
    renderer = fig.canvas.get_renderer()
    frame = ax.get_window_extent(renderer)
    for t in texts:  # inside the axes
        box = t.get_window_extent(renderer)
        assert frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0 and box.y1 <= frame.y1


def test_wrap_name_breaks_at_word_joints():
    assert F.wrap_name("button-press-topdown", 14) == "button-press-\ntopdown"
    assert F.wrap_name("put_the_bowl_on_the_stove", 14) == "put_the_bowl_\non_the_stove"
    assert F.wrap_name("reach", 14) == "reach"
