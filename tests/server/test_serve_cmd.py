"""`tvaudit serve` in a child process, as a user starts it."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from test_oft_adapter import SIZE, build_checkpoint, libero_obs

from tvaudit.policies.client import RemotePolicy
from tvaudit.rollout.conditions import FileHasher

CLI = [sys.executable, "-c", "from tvaudit.cli import main; main()", "serve"]


def test_serve_mergevla_dir_and_query_it(tmp_path):
    (tmp_path / "ckpt").mkdir()
    root = build_checkpoint(tmp_path / "ckpt", np.full((8, 7), 0.5))
    proc = subprocess.Popen(
        CLI + ["--policy", "mergevla", "--checkpoint", str(root), "--port", "0", "--image-size", str(SIZE),
               "--device", "cpu", "--action-head-class", "test_oft_adapter:TinyHead",
               "--proprio-projector-class", "test_oft_adapter:TinyProprio"],
        stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(Path(__file__).parent)},
    )
    try:
        url, lines, deadline = None, [], time.time() + 120
        while url is None and time.time() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"at (http://127\.0\.0\.1:\d+)", line)
            url = m and m.group(1)
        assert url, "".join(lines)
        remote = RemotePolicy(url, timeout=30)
        info = remote.health()
        assert info["metadata"]["family"] == "mergevla"
        assert info["metadata"]["identity"] == f"sha256:{FileHasher()(root)}"
        actions = remote.predict(libero_obs(1), ["open the drawer"])
        assert actions.shape == (1, 8, 7)
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_bad_family_is_a_clean_error(tmp_path):
    out = subprocess.run(CLI + ["--policy", "openvla", "--checkpoint", str(tmp_path)], capture_output=True, text=True)
    assert out.returncode == 2 and "--policy 'openvla': choose one of embedded, mergevla, openvla-oft, lerobot" in " ".join(out.stderr.split())
    out = subprocess.run(CLI + ["--policy", "mergevla", "--checkpoint", str(tmp_path / "nope")], capture_output=True,
                         text=True)
    assert out.returncode == 2 and "no such file or directory" in " ".join(out.stderr.split())  # rich wraps lines


def test_embedded_family_is_served_with_its_state_input(tmp_path):
    from tvaudit.cli.serve_cmd import _load
    from tvaudit.envs.metaworld import OBS_DIM
    from tvaudit.policies.embedded import EmbeddedPolicy, PolicyConfig, init_net, save_checkpoint
    from tvaudit.policies.server import PolicyServer, declared_obs_spec

    path = save_checkpoint(init_net(PolicyConfig(width=16, depth=1, proprio_width=8, head_width=16), seed=0),
                           tmp_path / "goal.safetensors")
    policy, override = _load("embedded", path, None, 224, None, True, None, None)
    assert override is None  # the policy declares what it reads; it matches the Meta-World backend's state
    assert {k: (v.shape, v.dtype) for k, v in declared_obs_spec(policy).items()} == {"state": ((OBS_DIM,), "float32")}
    obs = {"state": np.random.default_rng(0).standard_normal((2, OBS_DIM)).astype(np.float32)}
    with PolicyServer(policy) as server:
        remote = RemotePolicy(server.url, timeout=30)
        local = EmbeddedPolicy.from_checkpoint(path)
        got = remote.predict(obs, ["push the puck", "open the door"])
        assert got.tobytes() == local.predict(obs, ["push the puck", "open the door"]).tobytes()
