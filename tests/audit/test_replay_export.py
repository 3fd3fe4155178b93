"""Replays of stored episodes (same outcome as stored, refusals when the inputs changed) and the
per-episode export, on the point-mass world (deterministic, its answers known)."""

import json

import pytest

from audit.test_audit import SKILLS, expected_count, plan_dict
from audit.test_cli import cli
from tvaudit.audit.export import episode_records, export_episodes
from tvaudit.audit.plan import parse_plan
from tvaudit.audit.replay import ReplayRun
from tvaudit.audit.runner import Audit
from tvaudit.errors import TvauditError
from tvaudit.rollout.store import ResultsStore


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    plan = parse_plan(plan_dict(tmp, entries=[{"kind": "matrix"}, {"kind": "sweep", "alphas": [0.5, 1.0]},
                                              {"kind": "heldout"}], trials=4, heldout_trials=2))
    Audit(plan, tmp / "run", report=False).run()
    return tmp / "run"


def stored(run):
    with ResultsStore(run / "store.sqlite", read_only=True) as s:
        return s.episodes(), s.conditions()


def test_every_stored_episode_replays_to_its_outcome(run):
    episodes, conditions = stored(run)
    with ReplayRun.open(run) as r:
        for e in episodes:
            replay = r.replay(e.condition_id, e.skill, e.init_index, e.seed)
            assert replay.matches and replay.outcome.success == e.success and replay.outcome.steps == e.steps
            assert replay.label == conditions[e.condition_id].label
    # the outcomes are the closed loop's, computed independently
    assert sum(e.success for e in episodes if conditions[e.condition_id].label == "neg_s0" and e.skill == "s1"
               and e.init_index < 4) == expected_count({"s0": 1.0}, "s1", range(4))


def test_a_condition_by_any_of_its_labels(run):
    with ReplayRun.open(run) as r:
        a = r.replay("neg_s2", "s2", 1)
        b = r.replay("neg_s2@a1", "s2", 1)  # the sweep's name for the matrix's condition
        assert a.condition_id == b.condition_id and a.matches and b.matches


def test_refusals_name_what_is_wrong(run, tmp_path):
    with ReplayRun.open(run) as r:
        with pytest.raises(TvauditError, match="no condition 'neg_s9'; stored: baseline, .*neg_s0"):
            r.replay("neg_s9", "s0", 0)
        with pytest.raises(TvauditError, match=r"no stored episode \(s0, init 7, seed 0\).*init indices 0-3, 20-21"):
            r.replay("neg_s0", "s0", 7)
        with pytest.raises(TvauditError, match="cannot render frames"):
            r.replay("neg_s0", "s0", 0, out=tmp_path / "x.mp4")
        with pytest.raises(TvauditError, match="multiple of 16"):
            r.replay("neg_s0", "s0", 0, out=tmp_path / "x.mp4", size=100)
    assert not (tmp_path / "x.mp4").exists()


def test_a_changed_input_file_refuses_the_replay(tmp_path):
    plan = parse_plan(plan_dict(tmp_path, entries=[{"kind": "matrix"}], trials=2))
    Audit(plan, tmp_path / "run", report=False).run()
    import torch
    from safetensors.torch import save_file

    save_file({"head.gain": torch.tensor([0.0, 0.5, 0.0, 0.0])}, str(tmp_path / "tau_s1.safetensors"))
    with ReplayRun.open(tmp_path / "run") as r:
        assert r.replay("neg_s0", "s0", 0).matches  # its inputs are untouched
        with pytest.raises(TvauditError, match="an input file changed since the run"):
            r.replay("neg_s1", "s1", 0)


def test_replay_cli(run):
    out = cli("replay", run, "--condition", "neg_s3", "--skill", "s3", "--init", "2", "--json")
    data = json.loads(out.stdout)
    assert data["matches"] and data["stored"] == data["replayed"] and data["label"] == "neg_s3"
    bad = cli("replay", run, "--condition", "neg_s3", "--skill", "s3", "--init", "2", "-o", run / "clip.gif",
              check=False)
    assert bad.returncode == 2 and "MP4" in bad.stderr and not (run / "clip.gif").exists()


def test_export_has_one_record_per_stored_episode(run, tmp_path):
    episodes, conditions = stored(run)
    n = export_episodes(run, tmp_path / "e.jsonl")
    lines = [json.loads(x) for x in (tmp_path / "e.jsonl").read_text().splitlines()]
    assert n == len(lines) == len(episodes)
    assert [(r["condition_id"], r["skill"], r["init_index"], r["seed"]) for r in lines] == [e.key for e in episodes]
    assert [(r["success"], r["steps"], r["error"]) for r in lines] == [(e.success, e.steps, e.error) for e in episodes]
    by_label = {}
    for r in lines:
        by_label.setdefault(r["label"], []).append(r)
    assert {r["split"] for r in by_label["baseline"]} == {"selection", "heldout"}
    matrix_row = next(r for r in lines if r["label"] == "neg_s0")
    # one condition, three names: the matrix's, the sweep's at alpha 1, the held-out row's (alpha* is 1)
    assert matrix_row["labels"] == ["neg_s0", "neg_s0@a1", "heldout_neg_s0@a1"] and matrix_row["edit"]["op"] == "negate"
    assert matrix_row["target"] == "s0" and matrix_row["counts"] is True and matrix_row["run"] == "pointmass-audit"
    assert {r["skill"] for r in lines} == set(SKILLS)


def test_parquet_export_equals_the_json_lines(run, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet", reason="Parquet export needs pyarrow (the test extra has it)")
    export_episodes(run, tmp_path / "e.parquet", "parquet")
    table = pq.read_table(tmp_path / "e.parquet").to_pylist()
    records = list(episode_records(run))
    assert [{**r, "edit": r["edit"] and json.loads(r["edit"])} for r in table] == records


def test_export_cli_refuses_to_overwrite(run, tmp_path):
    out = tmp_path / "x.jsonl"
    cli("export", run, "-o", out)
    again = cli("export", run, "-o", out, check=False)
    assert again.returncode == 2 and "exists" in again.stderr
    cli("export", run, "-o", out, "--force")
    assert len(out.read_text().splitlines()) == len(stored(run)[0])


def test_replay_export_and_load_plan_know_the_diagnostic_kinds_in_a_fresh_process(tmp_path):
    """The demo's plan (its diagnostic entries included) recorded in a store: `export`, `replay` and
    `load_plan` in a fresh interpreter that imported nothing of the diagnostics see every kind (the registry
    loads them itself) instead of refusing 'unknown entry kind'."""
    import subprocess
    import sys

    import yaml

    from tvaudit.cli.audit_cmd import demo_plan
    from tvaudit.rollout.store import ResultsStore

    plan = demo_plan(False).model_dump(mode="json")  # the full demo's: every diagnostic kind
    assert {"alignment", "cka", "energy"} <= {e["kind"] for e in plan["entries"]}
    run = tmp_path / "run"
    with ResultsStore(run / "store.sqlite") as store:
        store.set_meta("plan", plan)
        store.set_meta("policy_identity", "sha256:goal")
        store.set_meta("suite", {"name": "mt10", "max_steps": 500, "skills": []})
    (tmp_path / "plan.yaml").write_text(yaml.safe_dump(plan, sort_keys=False))

    def fresh(code: str, *args) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True,
                              timeout=300)

    main = "from tvaudit.cli import main; main()"
    out = fresh(main, "export", run, "-o", tmp_path / "episodes.jsonl")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "episodes.jsonl").read_text() == ""  # no episode stored, none written
    out = fresh(main, "replay", run, "--condition", "baseline", "--skill", "reach", "--init", 0)
    assert "unknown entry kind" not in out.stderr and out.returncode == 2
    out = fresh("import sys; from tvaudit.audit.plan import load_plan; print(len(load_plan(sys.argv[1]).entries))",
                tmp_path / "plan.yaml")
    assert out.returncode == 0 and int(out.stdout) == len(plan["entries"])
