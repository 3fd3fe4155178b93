"""sha256 of input files for manifests, remembered per (path, size, mtime, inode).

Edits of the same multi-GB inputs (an alpha sweep written to files, many
conditions on one goal) would otherwise re-hash gigabytes every time. The cache
is a small sqlite table in tvaudit.paths.cache_dir(); a file whose size, mtime
(ns) or inode changed is hashed again.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterable
from pathlib import Path

from tvaudit.errors import TvauditError
from tvaudit.provenance import file_sha256 as _hash

_DB = "sha256-cache.sqlite"


def _db() -> sqlite3.Connection | None:
    from tvaudit.paths import cache_dir

    try:
        con = sqlite3.connect(cache_dir() / _DB, timeout=30)
        con.execute("CREATE TABLE IF NOT EXISTS sha (path TEXT PRIMARY KEY, size INT, mtime_ns INT, ino INT, hex TEXT)")
        return con
    except (TvauditError, sqlite3.Error):
        return None  # no usable cache dir: hash without remembering


def file_sha256(path: str | Path) -> str:
    path = Path(path).resolve()
    st = path.stat()
    sig = (st.st_size, st.st_mtime_ns, st.st_ino)
    con = _db()
    if con is None:
        return _hash(path)
    try:
        row = con.execute("SELECT size, mtime_ns, ino, hex FROM sha WHERE path = ?", (str(path),)).fetchone()
        if row is not None and tuple(row[:3]) == sig:
            return row[3]
        hex_ = _hash(path)
        with con:
            con.execute("INSERT OR REPLACE INTO sha VALUES (?, ?, ?, ?, ?)", (str(path), *sig, hex_))
        return hex_
    except sqlite3.Error:
        return _hash(path)
    finally:
        con.close()


def file_hashes(sources: Iterable) -> dict[str, str]:
    """sha256 of every file the given tensor sources read, keyed by path."""
    out: dict[str, str] = {}
    for src in sources:
        for f in src.files():
            if str(f) not in out:
                out[str(f)] = file_sha256(f)
    return out
