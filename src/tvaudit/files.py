"""Atomic file writes: every output tvaudit writes goes through here.

A file is written to a uniquely named temporary sibling, flushed to disk and
renamed over its destination, so a crash or a kill never leaves half a file and
two processes writing the same output never share a temporary. The temporary
gets the mode of any new file (0666 minus the user's umask), so outputs on a
shared filesystem are readable the way the user's other files are.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from tvaudit.errors import TvauditError


def _fsync_dir(d: Path) -> None:
    # makes the rename itself durable (POSIX); some platforms cannot open a directory
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _current_umask() -> int:
    mask = os.umask(0)  # the only way to read it; set back at once (module import is single-threaded)
    os.umask(mask)
    return mask


_MODE = 0o666 & ~_current_umask()  # what `open()` would give a new file


def _temporary(path: Path) -> Path:
    return path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a fresh temporary path next to `path`; when the block ends without an exception the
    temporary (which the block must have written) is fsynced and renamed to `path`, else removed."""
    path = Path(path)
    tmp = _temporary(path)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, _MODE)  # writers that create the file themselves (safetensors) make it 0600
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


@contextmanager
def atomic_open(path: str | os.PathLike[str]) -> Iterator[IO[bytes]]:
    """A binary file handle whose contents replace `path` atomically when the block ends cleanly."""
    with atomic_path(path) as tmp, open(tmp, "xb") as fh:
        yield fh
        fh.flush()


def write_atomic(path: str | os.PathLike[str], data: bytes | str) -> Path:
    """Write `data` (str as UTF-8) to `path` atomically; the parent directory is created if missing."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path) as fh:
        fh.write(data.encode("utf-8") if isinstance(data, str) else data)
    return path


def _partial_prefix(final: Path) -> str:
    # the host is in the name: a cache on a shared filesystem sees other hosts' builds, whose pids mean nothing here
    return f".{final.name}.partial-{socket.gethostname()}-"


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


@contextmanager
def staged_dir(final: str | os.PathLike[str]) -> Iterator[Path]:
    """A fresh, empty directory beside `final` to build it in, `.<name>.partial-<host>-<pid>`, removed when the
    block ends (`publish_dir` moves it into place first). Partial directories of `final` left by processes of
    this host that no longer run (a killed build) are removed first."""
    final = Path(final)
    prefix = _partial_prefix(final)
    tmp = final.with_name(f"{prefix}{os.getpid()}")
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        for old in final.parent.glob(f"{prefix}*"):
            pid = old.name[len(prefix):]
            if pid.isdigit() and (int(pid) == os.getpid() or not _running(int(pid))):
                shutil.rmtree(old, ignore_errors=True)
        tmp.mkdir()
    except OSError as e:
        raise TvauditError(f"cannot create the build directory {tmp} ({e.strerror or e}); set TVAUDIT_CACHE to a "
                           "writable directory") from e
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def publish_dir(built: Path, final: Path) -> None:
    """Rename the built directory to `final`, in place of an existing one (damaged, or rebuilt by force)."""
    shutil.rmtree(final, ignore_errors=True)  # gone already where another process published meanwhile
    os.replace(built, final)


def write_json(path: str | os.PathLike[str], value: Any, *, indent: int | None = 1, sort_keys: bool = False) -> Path:
    """`value` as JSON (non-JSON values through str), newline-terminated, written atomically."""
    return write_atomic(path, json.dumps(value, indent=indent, sort_keys=sort_keys, default=str) + "\n")


def same_file(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    """Whether `a` and `b` name one file: the same resolved path, or the same inode on the same
    device (a hard link, or a symlink that stat follows)."""
    a, b = Path(a), Path(b)
    if a.resolve() == b.resolve():
        return True
    try:
        sa, sb = a.stat(), b.stat()
    except OSError:
        return False
    return (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino)


def check_output(path: str | os.PathLike[str], *, force: bool = False, inputs=(), create_parents: bool = False) -> Path:
    """Refuse, before anything is written, an output that cannot or must not be written: a
    directory, one of the command's `inputs` (overwriting it would also falsify the input hashes),
    an existing file without `force`, a missing or unwritable directory (with `create_parents`,
    the nearest existing ancestor must be writable)."""
    path = Path(path)
    if path.is_dir():
        raise TvauditError(f"{path} is a directory; give a file path for the output")
    for source in inputs:
        if same_file(path, source):
            raise TvauditError(f"{path} is one of the inputs ({source}); writing it would destroy the input and "
                               "falsify its recorded hash: write the output to another file")
    if path.exists() and not force:
        raise TvauditError(f"{path} already exists; pass --force (force=True) to overwrite it")
    parent = path.parent
    while create_parents and not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise TvauditError(f"{path.parent}: output directory does not exist; create it first")
    probe = _temporary(parent / path.name)  # permissions alone do not tell (root, read-only mounts, ACLs)
    try:
        open(probe, "xb").close()
        probe.unlink()
    except OSError as e:
        raise TvauditError(
            f"{parent}: cannot write the output there ({e.strerror or e}); choose a writable directory"
        ) from e
    return path
