"""`tvaudit serve` in a child process, as a user starts it."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_oft_adapter import SIZE, build_checkpoint, libero_obs

import tvaudit
from tvaudit.errors import TvauditError
from tvaudit.policies.client import RemotePolicy
from tvaudit.policies.protocol import TOKEN_ENV
from tvaudit.rollout.conditions import FileHasher

CLI = [sys.executable, "-c", "from tvaudit.cli import main; main()", "serve"]
SRC = str(Path(tvaudit.__file__).parents[1])  # the child serves this tvaudit, not whichever is installed


def bare_env(**extra: str) -> dict[str, str]:
    """The test's environment without a token the user may have set, plus `extra`."""
    return {**{k: v for k, v in os.environ.items() if k != TOKEN_ENV}, **extra}


def test_serve_mergevla_dir_and_query_it(tmp_path):
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "elsewhere").mkdir()
    root = build_checkpoint(tmp_path / "ckpt", np.full((8, 7), 0.5))
    proc = subprocess.Popen(
        CLI + ["--policy", "mergevla", "--checkpoint", str(root), "--port", "0", "--image-size", str(SIZE),
               "--device", "cpu", "--action-head-class", "test_oft_adapter:TinyHead",
               "--proprio-projector-class", "test_oft_adapter:TinyProprio"],
        stderr=subprocess.PIPE, text=True,
        env=bare_env(PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), SRC]), **{TOKEN_ENV: "tok-from-env"}),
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
        assert "token required; edits may read only under" in "".join(lines) and "tok-from-env" not in "".join(lines)
        with pytest.raises(TvauditError, match="requires its shared token"):
            RemotePolicy(url, timeout=30, token="")  # an empty token is no token
        remote = RemotePolicy(url, timeout=30, token="tok-from-env")
        with pytest.raises(TvauditError, match=r"elsewhere.* is refused: a served edit may only read files under"):
            remote.apply_edit({"op": "negate", "vectors": [str(tmp_path / "elsewhere")]})  # default: the checkpoint dir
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


def test_a_host_reachable_from_other_machines_needs_a_token_before_anything_loads(tmp_path):
    # tmp_path is no checkpoint: a refusal that came after loading would name the checkpoint instead
    out = subprocess.run(CLI + ["--policy", "mergevla", "--checkpoint", str(tmp_path), "--host", "0.0.0.0"],
                         capture_output=True, text=True, env=bare_env())
    err = " ".join(out.stderr.split())
    assert out.returncode == 2 and f"--host 0.0.0.0 is reachable from other machines: give a shared token with --token or {TOKEN_ENV}" in err
    out = subprocess.run(CLI + ["--policy", "mergevla", "--checkpoint", str(tmp_path), "--allow-dir", str(tmp_path / "x")],
                         capture_output=True, text=True, env=bare_env())
    assert out.returncode == 2 and f"--allow-dir {tmp_path / 'x'}: not a directory" in " ".join(out.stderr.split())
    out = subprocess.run(CLI + ["--policy", "mergevla", "--checkpoint", str(tmp_path), "--max-batch", "0"],
                         capture_output=True, text=True, env=bare_env())
    assert out.returncode == 2 and "--max-batch 0: must be >= 1" in " ".join(out.stderr.split())
    out = subprocess.run(CLI + ["--help"], capture_output=True, text=True, env=bare_env(COLUMNS="200", **{TOKEN_ENV: "hush-hush"}))
    assert out.returncode == 0 and "hush-hush" not in out.stdout and TOKEN_ENV in out.stdout


def test_embedded_family_is_served_with_its_state_input(tmp_path):
    from tvaudit.cli.serve_cmd import _load
    from tvaudit.envs.metaworld import OBS_DIM
    from tvaudit.policies.embedded import (
        EmbeddedPolicy,
        PolicyConfig,
        init_net,
        save_checkpoint,
    )
    from tvaudit.policies.resident import declared_obs_spec
    from tvaudit.policies.server import PolicyServer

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
