import base64
import json
import re
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from tvaudit.errors import TvauditError
from tvaudit.report import write_report
from tvaudit.report import figures as F
from tvaudit.report.writer import FIGURES
from tvaudit.stats import read_cells, summarize, wilson_interval, write_cells
from tvaudit.stats.schema import SweepPointSummary

DATA = Path(__file__).parents[1] / "stats" / "data"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# Supp. tab:appendix_sweep (tgt, ctl) for t0 and t3, n=20; None = controls not measured
SWEEP = {
    "t0": [(0.5, 60, 83), (0.6, 10, 77), (0.7, 0, 75), (0.8, 0, 75), (0.9, 0, None), (1.0, 0, 38), (1.5, 0, 0)],
    "t3": [(0.5, 95, 93), (0.6, 85, 97), (0.9, 25, 73), (1.0, 0, 53), (1.1, 0, 30), (1.5, 0, 0)],
}


def sweep_points(points):
    out = []
    for alpha, tgt, ctl in points:
        x = tgt // 5
        out.append({"alpha": alpha, "target_sr": float(tgt), "mean_control_sr": ctl,
                    "target_ci": list(wilson_interval(x, 20))})
    return out


def make_run(tmp_path, *, extras=True):
    run = tmp_path / "run"
    cells = read_cells(DATA / "phase1_cells.csv")
    write_cells(cells, run / "cells.csv")
    summary = summarize(cells, seed=0, n_bootstrap=500).to_json()
    if extras:
        summary["alpha_star"] = {"t0": 0.7, "t3": 1.0}
        summary["sweep"] = {t: sweep_points(p) for t, p in SWEEP.items()}
        summary["heldout"] = summarize(read_cells(DATA / "heldout_goal10_cells.csv"), seed=0,
                                       n_bootstrap=500).to_json()["rows"]
        summary["run"] = {"plan": {"name": "phase1", "entries": [{"kind": "matrix"}, {"kind": "sweep"}]},
                          "config": "phase1.yaml", "seeds": [0], "packages": {"tvaudit": "0.1.0"},
                          "finished": 1767225600.0}
    (run / "summary.json").write_text(json.dumps(summary))
    return run, summary


def test_full_report(tmp_path):
    run, summary = make_run(tmp_path)
    index = write_report(run)
    assert index == run / "index.html"
    for name in FIGURES:
        png = (run / "figures" / f"{name}.png").read_bytes()
        assert png.startswith(PNG_MAGIC)
        image = imread(run / "figures" / f"{name}.png")
        assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 200
        assert image.std() > 0.05  # not blank
        assert (run / "figures" / f"{name}.pdf").read_bytes().startswith(b"%PDF-")
        assert b"<svg" in (run / "figures" / f"{name}.svg").read_bytes()[:2000]
    page = index.read_text()
    # self-contained: every image inline, nothing fetched from elsewhere (links only to the page's own sections)
    embedded = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page)
    assert len(embedded) == len(FIGURES)
    assert all(base64.b64decode(e).startswith(PNG_MAGIC) for e in embedded)
    assert not re.search(r"(src|href)=['\"](?!data:|#)", page)
    assert "<script" not in page and "<link" not in page
    # the header says what was audited; the contents list every section, and every section is listed
    assert "<dt>What</dt><dd>audit plan &#x27;phase1&#x27;: matrix, sweep</dd>" in page
    assert "<dt>n</dt><dd>20 trials per cell" in page and "<dt>Date</dt><dd>2026-01-01 00:00 UTC</dd>" in page
    assert "<dt>tvaudit</dt><dd>0.1.0</dd>" in page and "<h1>tvaudit audit: phase1</h1>" in page
    toc = re.findall(r"<li><a href='#([a-z0-9-]+)'>", page)
    assert toc == re.findall(r"<section id='([a-z0-9-]+)'>", page) and len(toc) == len(set(toc)) >= 6
    # every metric is defined, and the provenance is collapsed
    for metric in ("TE", "Sel", "CR", "WCR", "e_ij", "95% CI"):
        assert f"<dt>{metric}</dt><dd>" in page
    assert "<details><summary>Run record" in page and "phase1.yaml" in page.split("<details>")[1]
    # the tables are inline
    assert re.search(r"<td>neg_t0</td><td>t0</td><td class='num'>0/20</td><td class='num'>0.0 \[0.0, 16.1\]</td>",
                     page)
    assert "<td class='num'><b>0/20 (0%)</b></td>" in page  # a target cell of the matrix
    assert "<td>neg_t6@1.25</td>" in page  # held-out rows present
    md = (run / "report.md").read_text()
    assert md.startswith("# tvaudit audit: phase1\n\n- **What:** audit plan 'phase1': matrix, sweep")
    assert "## Minimum reporting unit" in md and "- **e_ij**: relative drop" in md
    assert "## Held-out validation" in md and "| neg_t0@0.75 | t0 | 0.7 | 0/20 |" in md
    for name in FIGURES:  # report.md links every figure, and its PDF and SVG
        assert f"](figures/{name}.png)" in md and f"(figures/{name}.pdf)" in md and f"(figures/{name}.svg)" in md


def test_vector_figures_are_reproducible(tmp_path):
    run, _ = make_run(tmp_path)
    write_report(run)
    first = {p.name: p.read_bytes() for p in (run / "figures").iterdir() if p.suffix in (".pdf", ".svg")}
    write_report(run)
    assert first == {p.name: p.read_bytes() for p in (run / "figures").iterdir() if p.suffix in (".pdf", ".svg")}


def test_markdown_matrix_matches_cells(tmp_path):
    run, _ = make_run(tmp_path, extras=False)
    write_report(run)
    md = (run / "report.md").read_text()
    matrix = md.split("## Target x control matrix")[1].split("\n\n")[1].splitlines()
    tasks = [h.strip() for h in matrix[0].strip("|").split("|")][1:]
    parsed = {}
    for line in matrix[2:]:
        fields = [f.strip().strip("*") for f in line.strip("|").split("|")]
        for task, text in zip(tasks, fields[1:], strict=True):
            x, n = re.match(r"(\d+)/(\d+)", text).groups()
            parsed[(fields[0], task)] = (int(x), int(n))
    cells = {(c.edit, c.task): (c.successes, c.trials) for c in read_cells(DATA / "phase1_cells.csv")}
    assert parsed == cells


def test_heatmap_plots_the_cells():
    cells = read_cells(DATA / "phase1_cells.csv")
    summary = summarize(cells, seed=0, n_bootstrap=100)
    fig = F.matrix_heatmap(summary)
    base_ax, matrix_ax = fig.axes[0], fig.axes[1]
    plotted = np.asarray(matrix_ax.images[0].get_array())
    edits = list(dict.fromkeys(c.edit for c in cells if c.edit != "baseline"))
    tasks = ["t0", "t1", "t2", "t3"]
    by = {(c.edit, c.task): 100 * c.successes / c.trials for c in cells}
    assert np.allclose(plotted, [[by[(e, t)] for t in tasks] for e in edits])
    assert np.allclose(np.asarray(base_ax.images[0].get_array()), [[by[("baseline", t)] for t in tasks]])
    # one outline per row with a target, on the diagonal
    outlines = [(p.get_x() + 0.5, p.get_y() + 0.5) for p in matrix_ax.patches]
    assert outlines == [(i, i) for i in range(4)]
    # regime strip: marker shape per row, in row order
    strip = fig.axes[2]
    assert [line.get_marker() for line in strip.lines] == ["^", "s", "o", "o"]
    assert [t.get_text() for t in strip.texts] == ["n/a"]  # the target-less random row


def test_figures_and_sections_skipped_without_their_data(tmp_path):
    run, _ = make_run(tmp_path, extras=False)
    stale = run / "figures"
    stale.mkdir()
    for ext in ("png", "pdf", "svg"):
        (stale / f"dose_response.{ext}").write_bytes(b"old")
    page = write_report(run).read_text()
    present = sorted(p.name for p in (run / "figures").iterdir())
    assert present == [f"{n}.{e}" for n in ("matrix_heatmap", "target_control_scatter") for e in ("pdf", "png", "svg")]
    assert "not drawn" not in page
    for absent in ("Held-out validation", "alpha sweep", "Provenance", "Rollout clips"):
        assert f">{absent}<" not in page  # neither a section nor a contents entry
    assert len(re.findall("<img ", page)) == 2


def _sweep(points):
    return {t: [SweepPointSummary(**p) for p in pts] for t, pts in points.items()}


def test_frontier_marks_alpha_star():
    fig = F.alpha_frontier(_sweep({t: sweep_points(p) for t, p in SWEEP.items()}), {"t0": 0.7})
    panels = {ax.get_title(): ax for ax in fig.axes if ax.get_visible()}
    assert list(panels) == ["t0", "t3"]
    diamonds = [(line.get_xdata()[0], line.get_ydata()[0]) for ax in panels.values() for line in ax.lines
                if line.get_marker() == "D"]
    assert diamonds == [(0.0, 75.0)]  # only t0 has an alpha*
    # points without controls are left off the frontier (t0 at 0.9); every other alpha is labelled
    t0 = panels["t0"].lines[0]
    assert list(t0.get_xdata()) == [60, 10, 0, 0, 0, 0] and list(t0.get_ydata()) == [83, 77, 75, 75, 38, 0]
    labels = sorted(t.get_text() for t in panels["t0"].texts)
    assert labels == ["0.5", "0.6", "0.7, 0.8", "1", "1.5"]  # coincident points share one label
    assert F.alpha_frontier(None, None) is None
    assert F.alpha_frontier(_sweep({"t0": [{"alpha": 1.0, "target_sr": 0.0, "mean_control_sr": None}]}), None) is None


def test_heldout_chart_data():
    held = summarize(read_cells(DATA / "heldout_goal10_cells.csv"), seed=0, n_bootstrap=100)
    summary = held.model_copy(update={"heldout": held.rows, "alpha_star": {"t0": 0.75},
                                      "heldout_baseline": held.baseline})
    ax = F.heldout_chart(summary).axes[0]
    series = {line.get_label(): list(line.get_xdata()) for line in ax.lines if not line.get_label().startswith("_")}
    rows = [r for r in held.rows if r.target_sr is not None]
    assert series["target at alpha*"] == [r.target_sr for r in rows]
    assert series["mean control"] == [r.raw_mean_control for r in rows]
    assert series["worst control"] == [r.worst_control for r in rows]
    assert series["no-edit target baseline"] == [held.baseline[r.target].sr for r in rows]
    assert ax.get_xlabel() == "held-out SR %" and ax.get_xlim() == (-3, 103)
    assert [t.get_text() for t in ax.get_yticklabels()][0] == "t0 (alpha* 0.75)"


def test_bad_run_dirs_leave_nothing(tmp_path):
    with pytest.raises(TvauditError, match="has no cells.csv"):
        write_report(tmp_path)
    run, summary = make_run(tmp_path, extras=False)
    summary["cells"][0]["successes"] = 3
    (run / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(TvauditError, match="stale"):
        write_report(run)
    (run / "summary.json").write_text("{not json")
    with pytest.raises(TvauditError, match="summary.json is not a tvaudit summary"):
        write_report(run)
    (run / "summary.json").write_text(json.dumps({"rows": []}))
    with pytest.raises(TvauditError, match="is not a tvaudit summary .*`thresholds`: Field required"):
        write_report(run)
    summary["cells"][0]["successes"] = 20
    summary["sweep"] = {"t0": [{"target_sr": 0}]}
    (run / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(TvauditError, match=r"`sweep.t0.0.alpha`: Field required"):
        write_report(run)
    assert sorted(p.name for p in run.iterdir()) == ["cells.csv", "summary.json"]


def test_summary_computed_when_absent(tmp_path):
    run, _ = make_run(tmp_path, extras=False)
    (run / "summary.json").unlink()
    page = write_report(run).read_text()
    assert "summary.json was absent" in page
    assert not (run / "summary.json").exists()


def test_optional_sections(tmp_path):
    run, summary = make_run(tmp_path, extras=False)
    summary["collapse_k"] = [{"k": 2, "set": ["t0", "t2"], "alpha": 0.7071, "label": "collapse_k2_t0+t2",
                              "target_sr": 0.0, "control_sr": 10.0}]
    summary["probes"] = [{"entry": "sign_probe", "label": "sign_plus_t0", "target": "t0", "paraphrase": None,
                          "condition_id": "0123456789abcdef", "spec": None,
                          "cells": {"t0": {"successes": 10, "trials": 20, "sr": 50.0, "ci": [29.9, 70.1]},
                                    "t1": {"successes": 18, "trials": 20, "sr": 90.0, "ci": [69.9, 97.2]}}}]
    summary["errors"] = [{"label": "neg_t0", "condition_id": "0123456789abcdef", "skill": "t1", "init_index": 3,
                          "seed": 0, "error": "MuJoCo instability"}]
    summary["heldout"] = summarize(read_cells(DATA / "heldout_goal10_cells.csv"), seed=0,
                                   n_bootstrap=50).to_json()["rows"]
    (run / "summary.json").write_text(json.dumps(summary))
    page = write_report(run).read_text()
    md = (run / "report.md").read_text()
    for text in (page, md):
        assert "t0, t2" in text and "0.71" in text
        assert "t0 10/20 (50%), t1 18/20 (90%)" in text
        assert "1 episode" in text or "error (excluded from trials): 1" in text
    assert "MuJoCo instability" in page and "MuJoCo instability" in md  # each errored episode's message is shown
    assert (run / "figures" / "heldout_chart.png").exists()
