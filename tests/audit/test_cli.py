import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from audit.test_audit import plan_dict
from tvaudit.rollout.store import ResultsStore

TESTS_DIR = str(Path(__file__).resolve().parents[1])
TVAUDIT = [sys.executable, "-c", "from tvaudit.cli import main; main()"]


def cli(*args, check=True, env=None, timeout=300, **kw):
    env = {**os.environ, **(env or {}), "PYTHONPATH": TESTS_DIR + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([*TVAUDIT, *map(str, args)], capture_output=True, text=True, env=env, timeout=timeout, **kw)
    if check:
        assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def write_plan(tmp_path, **over) -> Path:
    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(plan_dict(tmp_path, **over), sort_keys=False))
    return path


def episodes(run):
    with ResultsStore(run / "store.sqlite") as s:
        return sorted((e.key, e.success, e.steps, e.error, e.attempt) for e in s.episodes())


@pytest.mark.slow
def test_audit_report_resume(tmp_path):
    plan = write_plan(tmp_path, entries=[{"kind": "matrix"}, {"kind": "sweep", "alphas": [0.5, 1.0]},
                                         {"kind": "heldout"}], trials=4, heldout_trials=2)
    run = tmp_path / "run"
    out = cli("audit", plan, "--run-dir", run, "--threads", "1")
    assert "Rows: each edit on its target and controls" in out.stdout and "alpha*" in out.stdout
    for f in ("store.sqlite", "cells.csv", "summary.json", "heldout.csv", "sweep.csv", "report.md", "index.html"):
        assert (run / f).exists(), f
    summary = json.loads((run / "summary.json").read_text())
    assert summary["run"]["torch_threads"] == 1
    with open(run / "cells.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 4 + 4 + 16  # baseline, theta_base, 4 rows of 4 cells
    before = episodes(run)
    (run / "index.html").unlink()
    cli("report", run)
    assert (run / "index.html").exists()
    cli("resume", run)
    assert episodes(run) == before


def test_bad_plan_exits_2_with_the_file_and_field(tmp_path):
    plan = write_plan(tmp_path, trials=-2)
    proc = cli("audit", plan, "--run-dir", tmp_path / "run", check=False)
    assert proc.returncode == 2
    assert "plan.yaml:" in proc.stderr and "`trials`" in proc.stderr
    assert not (tmp_path / "run").exists()


def test_report_of_an_interrupted_run_says_resume(tmp_path):
    ResultsStore(tmp_path / "store.sqlite").close()
    proc = cli("report", tmp_path, check=False)
    assert proc.returncode == 2 and "tvaudit resume" in proc.stderr


@pytest.mark.slow
def test_kill_9_mid_audit_then_resume_equals_uninterrupted(tmp_path):
    from tvaudit.audit.plan import parse_plan
    from tvaudit.audit.runner import Audit

    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}, {"kind": "sweep", "alphas": [0.5, 0.8]}], trials=5)
    d["batch_episodes"] = 4
    slow = {**d, "runtime": {**d["runtime"], "kwargs": {**d["runtime"]["kwargs"], "step_sleep": 0.002}}}
    plan = tmp_path / "plan.yaml"
    plan.write_text(yaml.safe_dump(slow))
    killed = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": TESTS_DIR + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([*TVAUDIT, "audit", str(plan), "--run-dir", str(killed)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    n, deadline = 0, time.time() + 120
    while time.time() < deadline and proc.poll() is None and n < 20:
        time.sleep(0.05)
        if (killed / "store.sqlite").exists():
            try:
                with ResultsStore(killed / "store.sqlite") as s:
                    n = s.count()
            except Exception:  # noqa: BLE001 - the store may be mid-creation
                n = 0
    assert proc.poll() is None, "the audit ended before the kill; raise step_sleep"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (killed / "cells.csv").exists()
    cli("resume", killed)
    # the uninterrupted reference, in-process and without the slowdown (same policy, same condition ids)
    clean = tmp_path / "clean"
    Audit(parse_plan(d), clean, report=False).run()
    assert episodes(killed) == episodes(clean)
    assert (killed / "cells.csv").read_text() == (clean / "cells.csv").read_text()
    s_k, s_c = (json.loads((r / "summary.json").read_text()) for r in (killed, clean))
    assert s_k["rows"] == s_c["rows"] and s_k["sweep"] == s_c["sweep"]


@pytest.mark.slow
def test_demo_quick_end_to_end(tmp_path):
    """The first-contact path from an empty cache: the quick bank (built on first use) learns, and each row of its
    audit gets the regime its own counts give; the terminal summary reads at 80 columns; a replayed episode
    renders to an MP4 and ends as stored; the report embeds the clips; the bank's weights and the counts tables are
    the committed reference bits of the instruction level (tvaudit.isa); the demo's diagnostics are computed and
    reported, and `export` writes every stored episode of the same run directory."""
    from tvaudit.bank.config import QUICK_SKILLS

    run = tmp_path / "demo"
    env = {"TVAUDIT_CACHE": str(tmp_path / "cache")}  # empty: the bank is built here
    out = cli("demo", "--quick", "--run-dir", run, env=env, timeout=900)
    assert "…" not in out.stdout and max(map(len, out.stdout.splitlines())) <= 80
    summary = json.loads((run / "summary.json").read_text())
    skills = summary["run"]["skills"]
    assert skills == list(QUICK_SKILLS["mt10"]) and summary["tasks"] == skills
    assert all(b["sr"] >= 80 for b in summary["baseline"].values())  # the bank learns its skills
    assert {c["trials"] for c in summary["cells"]} == {5} and len(summary["cells"]) == 4 + 4 + 4 * 4  # and theta_base
    cells = {(c["edit"], c["task"]): 100 * c["successes"] / c["trials"] for c in summary["cells"]}
    for r in summary["rows"]:  # the paper's rule by hand, at its default thresholds
        controls = [cells[r["edit"], task] for task in skills if task != r["target"]]
        target = cells[r["edit"], r["target"]]
        assert r["controls"] == [task for task in skills if task != r["target"]]
        expected = ("non_diagnostic" if summary["baseline"][r["target"]]["sr"] < 50 else "resistant" if target > 20
                    else "separation" if sum(controls) / len(controls) >= 40 else "global_collapse")
        assert r["regime"] == expected, r
    assert set(summary["sweep"]) == set(skills) and {r["target"] for r in summary["heldout"]} == set(summary["alpha_star"])
    with ResultsStore(run / "store.sqlite") as s:
        assert s.count() == summary["run"]["episodes_stored"]
    # a replayed episode: the edited target, rendered
    row = summary["rows"][0]
    replay = json.loads(cli("replay", run, "--condition", row["edit"], "--skill", row["target"], "--init", 0,
                            "-o", tmp_path / "clip.mp4", "--json", env=env).stdout)
    assert replay["matches"] and replay["stored"] == replay["replayed"]
    import imageio_ffmpeg

    frames = imageio_ffmpeg.read_frames(str(tmp_path / "clip.mp4"))
    meta = next(frames)
    assert meta["size"] == (320, 320) and sum(1 for _ in frames) == replay["frames"] == replay["stored"]["steps"] + 1
    # the demo's diagnostics, and `export` of its run directory (each a fresh process reading a plan that names them)
    diagnostics = json.loads((run / "diagnostics.json").read_text())
    assert {"energy", "interference"} <= set(diagnostics) and summary["diagnostics"] == diagnostics
    assert "## Diagnostics: energy concentration" in (run / "report.md").read_text()
    cli("export", run, "-o", tmp_path / "episodes.jsonl", env=env)
    exported = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert len(exported) == summary["run"]["episodes_stored"]
    assert {(e["skill"], e["init_index"]) for e in exported if "baseline" in e["labels"]} >= \
        {(s, k) for s in skills for k in range(5)}
    # the report's clips
    cli("report", run, "--clips", env=env)
    clips = json.loads((run / "clips" / "clips.json").read_text())
    assert len(clips) == 3 and all(c["matches"] for c in clips)
    assert (run / "index.html").read_text().count("<video") == 3
    # the reference bits at the run's instruction level (tests/golden/bits.json): the quick bank's weights, the
    # demo's counts tables
    from bits import check, sha256, weight_digests

    assert summary["run"]["isa_levels"] == [summary["run"]["packages"]["isa"]]
    (bank,) = [p for p in (tmp_path / "cache" / "banks").iterdir() if p.name != "bases"]
    tables = {name: sha256(run / name) for name in ("cells.csv", "sweep.csv", "heldout.csv")}
    check("quick demo", {**weight_digests(bank), **tables}, summary["run"]["packages"])


@pytest.mark.slow
def test_ctrl_c_leaves_a_resumable_run(tmp_path):
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}], trials=5)
    d["batch_episodes"] = 4
    d["runtime"]["kwargs"]["step_sleep"] = 0.002
    plan = tmp_path / "plan.yaml"
    plan.write_text(yaml.safe_dump(d))
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": TESTS_DIR + os.pathsep + os.environ.get("PYTHONPATH", "")}
    # a shell's background job starts with SIGINT ignored, and the child would inherit that: give it the default,
    # as a terminal's Ctrl-C finds it
    proc = subprocess.Popen([*TVAUDIT, "audit", str(plan), "--run-dir", str(run)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    n, deadline = 0, time.time() + 120
    while time.time() < deadline and proc.poll() is None and n < 10:
        time.sleep(0.05)
        if (run / "store.sqlite").exists():
            try:
                with ResultsStore(run / "store.sqlite") as s:
                    n = s.count()
            except Exception:  # noqa: BLE001 - the store may be mid-creation
                n = 0
    assert proc.poll() is None, "the audit ended before the interrupt; raise step_sleep"
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, out
    assert "tvaudit resume" in out
    cli("resume", run)
    with ResultsStore(run / "store.sqlite") as s:
        assert s.count() == (1 + 1 + 4) * 4 * 5  # baseline, theta_base, 4 rows; 4 skills, 5 trials
