"""A LIBERO audit plan end to end: a small torch policy behind the server, a 2-skill negation matrix."""

from __future__ import annotations

import csv

import pytest
import torch
from libero_tiny import IMAGE, RENDER, TinyLiberoPolicy
from safetensors.torch import save_file

from tvaudit.audit.plan import parse_plan
from tvaudit.audit.replay import ReplayRun
from tvaudit.audit.runtimes import served_runtime
from tvaudit.errors import TvauditError
from tvaudit.pipeline import run_audit
from tvaudit.policies.client import RemotePolicy
from tvaudit.policies.server import PolicyServer

pytestmark = pytest.mark.slow
SKILLS = ["open_the_middle_drawer_of_the_cabinet", "put_the_bowl_on_the_stove"]


def test_served_libero_matrix_runs_end_to_end(tmp_path):
    served = TinyLiberoPolicy(seed=2)
    goal = {k: v.detach().clone() for k, v in served.weights().items()}
    save_file(goal, str(tmp_path / "goal.safetensors"))
    g = torch.Generator().manual_seed(4)
    for i, _ in enumerate(SKILLS):
        save_file({k: torch.randn(v.shape, generator=g) for k, v in goal.items()}, str(tmp_path / f"tau{i}.safetensors"))
    with PolicyServer(served, metadata={"identity": "sha256:tiny-libero"}) as server:
        plan = parse_plan({
            "name": "libero-smoke", "backend": "libero", "suite": "libero_goal", "skills": SKILLS, "trials": 2,
            "runtime": {
                "factory": "tvaudit.audit.runtimes:served_runtime",
                "kwargs": {"url": server.url, "suite": "libero_goal", "backend_kwargs": {
                    "image_size": IMAGE, "render_size": RENDER, "max_steps": {"libero_goal": 8}}},
                "edit_applier": "tvaudit.policies.client:apply_edit",
            },
            "checkpoints": {"goal": "goal.safetensors", "vectors": {s: f"tau{i}.safetensors" for i, s in enumerate(SKILLS)}},
            "entries": [{"kind": "matrix", "alpha": 1.0}],
        }, root=tmp_path)
        summary = run_audit(plan, tmp_path / "run").to_json()
        assert RemotePolicy(server.url).health()["edit"] is None  # every edit was reverted on the server
        # a stored episode replays through the server with the agentview camera rendered
        with ReplayRun.open(tmp_path / "run") as r:
            replay = r.replay(f"neg_{SKILLS[0]}", SKILLS[1], 1, out=tmp_path / "clip.mp4", size=64)
        assert replay.matches and replay.outcome.steps == replay.stored.steps
        # a frame after the reset and after every step but the last (the simulator is back in its pool then)
        assert replay.frames == replay.stored.steps and (tmp_path / "clip.mp4").stat().st_size > 0
        assert RemotePolicy(server.url).health()["edit"] is None
    with open(tmp_path / "run" / "cells.csv") as f:
        rows = list(csv.DictReader(f))
    # baseline + one negation per target, each evaluated on both skills, 2 trials per cell
    assert len(rows) == 3 * 2 and all(r["trials"] == "2" for r in rows)
    assert {r["task"] for r in rows} == set(SKILLS)
    assert summary["run"]["max_steps"] == 8 and summary["run"]["policy_identity"] == "sha256:tiny-libero"
    assert summary["errors"] == []


def test_served_runtime_checks_image_size_and_identity():
    with PolicyServer(TinyLiberoPolicy(image_size=IMAGE), metadata={"identity": "x"}) as server:
        with pytest.raises(TvauditError, match=r"renders 48x48; set backend_kwargs.image_size: 32"):
            served_runtime(server.url, "libero_goal", backend_kwargs={"image_size": 48})
    with PolicyServer(TinyLiberoPolicy()) as server:
        with pytest.raises(TvauditError, match="reports no checkpoint identity"):
            served_runtime(server.url, "libero_goal")
