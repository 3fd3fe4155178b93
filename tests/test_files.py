import os
import socket
import subprocess
import sys

import pytest

from tvaudit.errors import TvauditError
from tvaudit.files import publish_dir, staged_dir


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_staged_dir_is_fresh_published_in_place_and_always_removed(tmp_path):
    final = tmp_path / "banks" / "b1"
    with staged_dir(final) as tmp:
        assert tmp.parent == final.parent and list(tmp.iterdir()) == []
        assert tmp.name == f".b1.partial-{socket.gethostname()}-{os.getpid()}"
        (tmp / "x").write_text("new")
        final.mkdir()
        (final / "x").write_text("damaged")
        (final / "old").write_text("damaged")
        publish_dir(tmp, final)
    assert sorted(p.name for p in final.iterdir()) == ["x"] and (final / "x").read_text() == "new"
    assert sorted(p.name for p in final.parent.iterdir()) == ["b1"]

    with pytest.raises(RuntimeError), staged_dir(tmp_path / "banks" / "b2") as tmp:
        (tmp / "half").write_text("a build that failed")
        raise RuntimeError
    assert sorted(p.name for p in final.parent.iterdir()) == ["b1"]  # nothing of b2 left


def test_staged_dir_removes_what_killed_builds_of_this_host_left(tmp_path):
    final = tmp_path / "b"
    host = socket.gethostname()
    dead = tmp_path / f".b.partial-{host}-{_dead_pid()}"
    alive = tmp_path / f".b.partial-{host}-{os.getppid()}"  # a build still running here
    other_host = tmp_path / f".b.partial-{host}x-{_dead_pid()}"  # a pid of another machine means nothing here
    other_bank = tmp_path / f".c.partial-{host}-{_dead_pid()}"
    for d in (dead, alive, other_host, other_bank):
        d.mkdir()
        (d / "f").write_text("left")
    with staged_dir(final) as tmp:
        assert not dead.exists()
        assert alive.exists() and other_host.exists() and other_bank.exists() and tmp.exists()


def test_staged_dir_refuses_a_cache_it_cannot_write_before_building(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(TvauditError, match=r"cannot create the build directory .*file.*TVAUDIT_CACHE"):
        with staged_dir(tmp_path / "file" / "banks" / "b"):
            pytest.fail("the block ran")
