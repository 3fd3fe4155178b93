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
    assert out.returncode == 2 and "--policy 'openvla': choose one of embedded, mergevla, lerobot" in " ".join(out.stderr.split())
    out = subprocess.run(CLI + ["--policy", "mergevla", "--checkpoint", str(tmp_path / "nope")], capture_output=True,
                         text=True)
    assert out.returncode == 2 and "no such file or directory" in " ".join(out.stderr.split())  # rich wraps lines
