"""docs/audits.md's Python API block, executed as written on a plan of the point-mass world with diagnostics:
it must run the whole pipeline (check, audit, diagnose, report) and give what summary.json and the store hold."""

import json
import re
from pathlib import Path

import yaml
from audit.test_audit import read_cells
from diagnostics.test_diagnose import world_plan

from tvaudit.rollout.store import ResultsStore

DOCS = Path(__file__).parents[1] / "docs" / "audits.md"
ENTRIES = [{"kind": "matrix"}, {"kind": "sweep", "alphas": [0.5, 1.0]}, {"kind": "energy"},
           {"kind": "alignment", "layer": "embed", "eps": [0.1], "samples": 8},
           {"kind": "calibration", "n_bootstrap": 50, "n_permutations": 50}]


def api_block() -> str:
    text = DOCS.read_text()
    section = text[text.index("**Python API.**"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_documented_api_runs_the_whole_pipeline(tmp_path, monkeypatch, capsys):
    (tmp_path / "plan.yaml").write_text(yaml.safe_dump(world_plan(tmp_path, entries=ENTRIES, trials=4),
                                                       sort_keys=False))
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(api_block(), str(DOCS), "exec"), scope)

    run = tmp_path / "runs" / "my-audit"
    summary = scope["summary"]
    # the summary returned is summary.json as written, diagnostics included
    assert summary.to_json() == json.loads((run / "summary.json").read_text())
    assert set(scope["diagnostics"]) == {"schema", "run", "energy", "alignment", "calibration"}
    assert scope["diagnostics"] == json.loads((run / "diagnostics.json").read_text())
    # the counts are the store's: every matrix cell recounted from the stored episodes
    with ResultsStore(run / "store.sqlite", read_only=True) as store:
        episodes, conditions = store.episodes(), store.conditions()
    for (edit, task), (x, n) in read_cells(run / "cells.csv").items():
        mine = [e for e in episodes if conditions[e.condition_id].label == edit and e.skill == task
                and e.init_index < 4 and e.error is None]
        assert (sum(e.success for e in mine), len(mine)) == (x, n)
    # the report was written once, after the diagnostics: it has their sections
    report = (run / "report.md").read_text()
    assert "## Diagnostics: alignment score and its calibration" in report
    assert "## Diagnostics: energy concentration" in report
    printed = capsys.readouterr().out
    assert str(summary.regime_counts) in printed and str(scope["run"].alpha_star()) in printed
