"""`tvaudit study`: a plan validated before any training, one resumable run directory per (head, suite)
pair, a tally that is `tvaudit summarize` of each pair's cells.csv, the same stores on 1 and 2 workers."""

import json
import os
import shutil
import subprocess

import pytest
import yaml

from audit.test_cli import TESTS_DIR, TVAUDIT
from tvaudit.audit.study import load_study
from tvaudit.errors import TvauditError
from tvaudit.rollout.store import ResultsStore
from tvaudit.stats import read_cells, summarize
from tvaudit.stats.tally import tally_row

ENTRIES = [{"kind": "matrix"}, {"kind": "sweep", "alphas": [0.5, 1.0]}, {"kind": "heldout"},
           {"kind": "seeds", "count": 2, "alphas": [0.5, 1.0]}, {"kind": "rank", "ranks": [4, 8]}]


def study_file(tmp_path, name="study.yaml", **over):
    # tiny banks barely succeed: floor 25 (just above `suppressed`, the lowest the taxonomy allows) makes most rows
    # diagnostic, two episode seeds give the flow head's noise more episodes to differ in
    d = {"name": "tiny", "heads": ["flow"], "suites": ["mt10"], "bank": "tiny", "trials": 6, "heldout_trials": 3,
         "seeds": [0, 1], "thresholds": {"floor": 25}, "entries": ENTRIES, **over}
    path = tmp_path / name
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


def cli(*args, check=True, env_extra=None):
    env = {**os.environ, "PYTHONPATH": TESTS_DIR + os.pathsep + os.environ.get("PYTHONPATH", ""), **(env_extra or {})}
    proc = subprocess.run([*TVAUDIT, *map(str, args)], capture_output=True, text=True, env=env, timeout=900)
    if check:
        assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def outcomes(run_dir):
    with ResultsStore(run_dir / "store.sqlite", read_only=True) as store:
        return {e.key: (e.success, e.steps, e.error, e.attempt) for e in store.episodes()}


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    """Every test gets an empty cache of its own (and so do the CLI processes it starts), unless it asks for the
    study cache below: none reads or fills the developer's ~/.cache/tvaudit or another test's."""
    monkeypatch.setenv("TVAUDIT_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="session")
def flow_study(tmp_path_factory):
    """(cache, study dir): the flow-head study on mt10 run once per session on one worker, into a cache of its
    own. Tests copy the study dir before changing it; they may add banks to the cache (a bank is built from its
    config alone, so a later test that needs the same one finds the same content), so every test that uses this
    gets the same run whatever the order."""
    cache, tmp = tmp_path_factory.mktemp("study-cache"), tmp_path_factory.mktemp("flow-study")
    mp = pytest.MonkeyPatch()
    mp.setenv("TVAUDIT_CACHE", str(cache))
    try:
        load_study(study_file(tmp)).run(tmp / "w1", executor="process", workers=1, threads=1)
    finally:
        mp.undo()
    return cache, tmp / "w1"


@pytest.mark.parametrize("over, match", [
    ({"heads": ["l1", "flw"]}, r"study\.yaml:\d+: `heads`: unknown head 'flw'; choose from l1, discrete, flow"),
    ({"heads": ["l1", "l1"]}, r"`heads`: 'l1' is listed twice"),
    ({"suites": ["mt10", "mt11"]}, r"`suites`: unknown suite 'mt11'; choose from mt10, button"),
    ({"heads": []}, r"`heads`: List should have at least 1 item"),
    ({"head": ["l1"]}, r"unknown field `head`; known: name, heads"),
    ({"entries": [{"kind": "matrix"}, {"kind": "rank", "ranks": [16, 0]}]},
     r"study\.yaml:\d+: `entries\.1\.ranks\.1`: Input should be greater than 0"),
    ({"entries": [{"kind": "matrix"}, {"kind": "rank", "ranks": [16, 2.5]}]},
     r"`entries\.1\.ranks\.1`: Input should be a valid integer"),
    ({"entries": [{"kind": "matrix"}, {"kind": "seeds", "count": 0}]},
     r"`entries\.1\.count`: Input should be greater than or equal to 1"),
    ({"suites": ["mt10", "button"], "bank": "default", "entries": [{"kind": "seeds", "targets": ["reach"]}]},
     r"`entries\.0\.targets\.0`: unknown skill 'reach' for the flow/button pair"),
])
def test_bad_study_plans_are_refused_before_any_training(tmp_path, monkeypatch, over, match):
    monkeypatch.setenv("TVAUDIT_CACHE", str(tmp_path / "cache"))
    with pytest.raises(TvauditError, match=match):
        load_study(study_file(tmp_path, **over))
    assert not (tmp_path / "cache" / "banks").exists()


def test_the_cli_exits_2_with_one_error_before_writing_anything(tmp_path):
    proc = cli("study", study_file(tmp_path, heads=["l1", "lora"]), "--study-dir", tmp_path / "out", check=False,
               env_extra={"TVAUDIT_CACHE": str(tmp_path / "cache")})
    assert proc.returncode == 2 and "unknown head 'lora'" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists() and not (tmp_path / "cache" / "banks").exists()


def test_a_bad_executor_is_refused_before_the_study_directory_is_written(tmp_path, monkeypatch):
    monkeypatch.setenv("TVAUDIT_CACHE", str(tmp_path / "cache"))
    with pytest.raises(TvauditError, match="unknown executor 'slurm'"):
        load_study(study_file(tmp_path)).run(tmp_path / "out", executor="slurm")
    with pytest.raises(TvauditError, match="--workers must be >= 1"):
        load_study(study_file(tmp_path)).run(tmp_path / "out", workers=0)
    assert not (tmp_path / "out").exists() and not (tmp_path / "cache" / "banks").exists()


def test_report_of_an_unfinished_study_says_rerun(tmp_path):
    (tmp_path / "study.json").write_text(json.dumps({"schema": "tvaudit.study/1", "complete": False, "tally": None}))
    proc = cli("report", tmp_path, check=False)
    assert proc.returncode == 2 and "the study is not finished" in proc.stderr and "tvaudit study" in proc.stderr
    (tmp_path / "study.json").write_text("{}")
    proc = cli("report", tmp_path, check=False)
    assert proc.returncode == 2 and "is not a tvaudit study record" in proc.stderr


@pytest.mark.slow
def test_the_flow_head_study_gives_identical_stores_on_one_and_two_workers(tmp_path, monkeypatch, flow_study):
    cache, w1 = flow_study
    monkeypatch.setenv("TVAUDIT_CACHE", str(cache))
    load_study(study_file(tmp_path)).run(tmp_path / "w2", executor="process", workers=2, threads=1)
    one, two = outcomes(w1 / "flow-mt10"), outcomes(tmp_path / "w2" / "flow-mt10")
    assert one == two
    # not vacuous: the flow head succeeds in some episodes, so their outcomes depend on its noise
    assert any(ok for ok, *_ in one.values()) and len({steps for _, steps, *_ in one.values()}) > 2


@pytest.mark.slow
def test_tally_is_summarize_of_each_pairs_cells_and_the_study_resumes(tmp_path, flow_study):
    cache, w1 = flow_study
    out = tmp_path / "study"
    shutil.copytree(w1 / "flow-mt10", out / "flow-mt10")  # a pair already audited: resumed
    before = outcomes(out / "flow-mt10")
    plan_path = study_file(tmp_path, suites=["mt10", "button"])
    cli("study", plan_path, "--study-dir", out, "--executor", "local", env_extra={"TVAUDIT_CACHE": str(cache)})
    assert outcomes(out / "flow-mt10") == before  # nothing rolled out again
    study = json.loads((out / "study.json").read_text())
    assert [(r["head"], r["suite"], r["run_dir"]) for r in study["tally"]] == [("flow", "mt10", "flow-mt10"),
                                                                               ("flow", "button", "flow-button")]
    for row in study["tally"]:
        run = out / row["run_dir"]
        cli("summarize", run / "cells.csv", "--json", tmp_path / f"{row['run_dir']}.json", "--floor", "25")
        ref = json.loads((tmp_path / f"{row['run_dir']}.json").read_text())
        assert row["regime_counts"] == ref["regime_counts"] and sum(ref["regime_counts"].values()) == row["rows"]
        assert row["offdiag_mean"] == ref["offdiag_mean"] and row["offdiag_cells"] == ref["offdiag_cells"]
        assert row["separation_cr_mean"] == ref["separation_cr_mean"]
        assert row["any_separation"] == (ref["regime_counts"]["separation"] > 0)
        pair = json.loads((run / "summary.json").read_text())
        assert pair["rows"] == ref["rows"] and pair["cells"] == ref["cells"]
        # held-out CR and alpha* from the pair's own sections, by hand
        cr = [r["normalized_retention"] for r in pair["heldout"] if r["normalized_retention"] is not None]
        assert row["heldout_cr"] == {"n": len(cr), "mean": sum(cr) / len(cr) if cr else None,
                                     "min": min(cr, default=None), "max": max(cr, default=None)}
        stars = list(pair["alpha_star"].values())
        assert (row["alpha_star"]["n"], row["alpha_star"]["min"]) == (len(stars), min(stars, default=None))
        assert {"seeds", "rank"} <= set(pair) and (run / "seeds.csv").is_file() and (run / "rank.csv").is_file()
    report = (out / "report.md").read_text()
    assert "## Cross-architecture tally" in report and "### flow / button" in report
    assert "## Training-seed probe" in report and "## LoRA-rank probe" in report
    assert (out / "figures" / "study_matrices.png").is_file() and "<h1>tvaudit study: tiny</h1>" in \
        (out / "index.html").read_text()

    # `tvaudit report` on the study directory rewrites the pairs' reports and the combined one
    for page in (out / "index.html", out / "flow-button" / "index.html"):
        page.unlink()
    cli("report", out, env_extra={"TVAUDIT_CACHE": str(cache)})  # the store is checked against the pairs' banks
    assert (out / "index.html").is_file() and (out / "flow-button" / "index.html").is_file()
    # a tally that is not the pairs' summaries any more is refused
    stale = json.loads((out / "study.json").read_text())
    stale["tally"][1]["offdiag_mean"] = 99.0
    (out / "study.json").write_text(json.dumps(stale))
    proc = cli("report", out, check=False, env_extra={"TVAUDIT_CACHE": str(cache)})
    assert proc.returncode == 2 and "does not match its summary.json (stale)" in proc.stderr
    # another study in the same directory is refused before anything is trained or rolled out
    proc = cli("study", study_file(tmp_path, "other.yaml", trials=5), "--study-dir", out, check=False,
               env_extra={"TVAUDIT_CACHE": str(cache)})
    assert proc.returncode == 2 and "holds another study" in proc.stderr


def test_tally_row_reproduces_the_papers_goal_matrix():
    """MergeVLA-Goal (tab:summary): 5 separation / 3 resistant / 2 global collapse, 37.7 % off-diagonal mean."""
    from pathlib import Path

    cells = read_cells(Path(__file__).parents[1] / "stats" / "data" / "goal10_cells.csv")
    row = tally_row(summarize(cells, n_bootstrap=1))
    assert row["rows"] == 10 and row["any_separation"]
    assert row["regime_counts"] == {"separation": 5, "resistant": 3, "global_collapse": 2, "non_diagnostic": 0}
    assert round(row["offdiag_mean"], 1) == 37.7 and row["offdiag_cells"] == 90
    assert row["heldout_cr"] == {"n": 0, "mean": None, "min": None, "max": None}
