"""The results store: one SQLite file (WAL mode) per run.

One row per finished episode, keyed by (condition_id, skill, init_index, seed)
and inserted with INSERT OR IGNORE, so a rerun or a resume never duplicates an
episode. Every episode is its own transaction, committed the moment the episode
ends: a killed run loses at most the episodes that were still running, and the
file is always consistent. WAL plus a busy timeout lets several processes (the
process-pool workers, or two audits) write one store at once.

Durability: synchronous=NORMAL survives a killed process (the WAL is replayed on
the next open); only an OS crash can lose the last commits, never corrupt them.
"""

from __future__ import annotations

import json
import os
import sqlite3
import time
import uuid
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from tvaudit.errors import TvauditError

SCHEMA_VERSION = 1
BUSY_TIMEOUT_MS = 60_000


def _is_locked(e: sqlite3.OperationalError) -> bool:
    return "locked" in str(e) or "busy" in str(e)


_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS conditions (
    condition_id TEXT PRIMARY KEY,
    label TEXT NOT NULL,
    target TEXT,
    spec TEXT NOT NULL,
    inputs TEXT NOT NULL,
    created REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS episodes (
    condition_id TEXT NOT NULL,
    skill TEXT NOT NULL,
    init_index INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    success INTEGER NOT NULL,
    steps INTEGER NOT NULL,
    wall_s REAL NOT NULL,
    error TEXT,
    attempt INTEGER NOT NULL,
    max_steps INTEGER NOT NULL,
    created REAL NOT NULL,
    UNIQUE (condition_id, skill, init_index, seed)
);
"""

_EPISODE_COLUMNS = (
    "condition_id", "skill", "init_index", "seed", "success", "steps", "wall_s", "error", "attempt", "max_steps", "created"
)


@dataclass(frozen=True)
class EpisodeRecord:
    """One finished episode as stored (success is False for an errored episode)."""

    condition_id: str
    skill: str
    init_index: int
    seed: int
    success: bool
    steps: int
    wall_s: float
    error: str | None
    attempt: int
    max_steps: int

    @property
    def key(self) -> tuple[str, str, int, int]:
        return (self.condition_id, self.skill, self.init_index, self.seed)


@dataclass(frozen=True)
class ConditionRow:
    condition_id: str
    label: str
    target: str | None
    spec: str  # canonical JSON of the edit spec ("null" for the no-edit baseline)
    inputs: dict[str, str]  # input path -> sha256


def sqlite_files(path: Path) -> list[Path]:
    """A SQLite database file and the companions SQLite keeps beside it (WAL, shared memory, rollback journal)."""
    return [Path(f"{path}{suffix}") for suffix in ("", "-wal", "-shm", "-journal")]


def _create_schema(db: sqlite3.Connection) -> None:
    for stmt in filter(str.strip, _SCHEMA.split(";")):
        db.execute(stmt)
    db.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))


class ResultsStore:
    """A handle on one store file; cheap to open, safe to open from many processes."""

    def __init__(self, path: str | Path, create: bool = True, read_only: bool = False):
        """create False: the store must exist and be a valid tvaudit store, checked on a read-only
        connection before anything is written; read_only: never write (e.g. `tvaudit report`)."""
        self.path = Path(path)
        if not self.path.exists() and (not create or read_only):
            raise TvauditError(f"{self.path}: no results store here (expected a run directory made by `tvaudit audit`)")
        if not self.path.exists():
            self._create()
        try:
            if not create or read_only:
                self._db = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro", uri=True,
                                           timeout=BUSY_TIMEOUT_MS / 1000, isolation_level=None)
                self._check()
                if read_only:
                    return
                self._db.close()
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_MS / 1000, isolation_level=None)
            self._db.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
            self._enable_wal()
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._init()
            self._check()
        except sqlite3.DatabaseError as e:
            self._close_quietly()
            if isinstance(e, sqlite3.OperationalError) and _is_locked(e):
                raise TvauditError(
                    f"{self.path}: the results store stayed locked by another process for "
                    f"{BUSY_TIMEOUT_MS // 1000} s; is another audit of this run directory still running?"
                ) from e
            raise TvauditError(
                f"{self.path}: the results store is corrupt or not a tvaudit store ({e}); it was left as it is: "
                "move it away and rerun, or point --run-dir at a fresh directory"
            ) from e

    def _create(self) -> None:
        """Initialise a new store under a temporary name and link it into place complete: a full disk or a kill
        mid-creation leaves no store.sqlite without tables to block the run directory (the temporary goes)."""
        tmp = self.path.with_name(f".{self.path.name}.{uuid.uuid4().hex}.creating")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            db = sqlite3.connect(tmp, isolation_level=None)
            try:
                db.execute("PRAGMA journal_mode=WAL")  # kept in the file's header
                _create_schema(db)
            finally:
                db.close()  # the last connection: its WAL is checkpointed into the file and removed
            try:
                os.link(tmp, self.path)  # never over a store another process created meanwhile
            except FileExistsError:
                pass
            except OSError:  # a filesystem without hard links
                if not self.path.exists():
                    os.replace(tmp, self.path)
        except (OSError, sqlite3.Error) as e:
            raise TvauditError(f"{self.path}: cannot create the results store ({e}); free some space or choose a "
                               f"writable --run-dir") from None
        finally:
            for f in sqlite_files(tmp):
                f.unlink(missing_ok=True)

    def _enable_wal(self) -> None:
        # Switching a new file to WAL needs an exclusive lock that SQLite does not wait for (the busy
        # timeout does not apply), so two processes opening one new store race here: retry until the
        # busy timeout.
        deadline = time.monotonic() + BUSY_TIMEOUT_MS / 1000
        while True:
            try:
                self._db.execute("PRAGMA journal_mode=WAL")
                return
            except sqlite3.OperationalError as e:
                if not _is_locked(e) or time.monotonic() > deadline:
                    raise
                time.sleep(0.02)

    def _close_quietly(self) -> None:
        try:
            self._db.close()
        except Exception:  # noqa: BLE001 - nothing more to report about a broken handle
            pass

    def _init(self) -> None:
        row = self._db.execute("PRAGMA quick_check").fetchone()
        if row is None or row[0] != "ok":
            raise sqlite3.DatabaseError(f"integrity check failed: {row[0] if row else 'no answer'}")
        with self._write():
            _create_schema(self._db)

    def _check(self) -> None:
        """An intact tvaudit store of this schema (raises sqlite3.DatabaseError otherwise)."""
        row = self._db.execute("PRAGMA quick_check").fetchone()
        if row is None or row[0] != "ok":
            raise sqlite3.DatabaseError(f"integrity check failed: {row[0] if row else 'no answer'}")
        tables = {r[0] for r in self._db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not {"meta", "conditions", "episodes"} <= tables:
            raise sqlite3.DatabaseError(f"no tvaudit tables (found {sorted(tables) or 'none'})")
        version = self.get_meta("schema_version")
        if version != SCHEMA_VERSION:
            raise sqlite3.DatabaseError(f"schema version {version}, this tvaudit reads {SCHEMA_VERSION}")
        cols = [r[1] for r in self._db.execute("PRAGMA table_info(episodes)")]
        if tuple(cols) != _EPISODE_COLUMNS:
            raise sqlite3.DatabaseError(f"episodes table has columns {cols}")

    def _write(self):
        """A write transaction that takes the write lock up front (no deadlock between readers upgrading)."""
        db = self._db

        class _Tx:
            def __enter__(self):
                db.execute("BEGIN IMMEDIATE")

            def __exit__(self, exc_type, exc, tb):
                db.execute("ROLLBACK" if exc_type else "COMMIT")
                return False

        return _Tx()

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> ResultsStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # run metadata ---------------------------------------------------------
    def set_meta(self, key: str, value) -> None:
        with self._write():
            self._db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, json.dumps(value, sort_keys=True)))

    def get_meta(self, key: str, default=None):
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return default if row is None else json.loads(row[0])

    # conditions -----------------------------------------------------------
    def add_condition(self, row: ConditionRow) -> None:
        with self._write():
            self._db.execute(
                "INSERT OR IGNORE INTO conditions VALUES (?, ?, ?, ?, ?, ?)",
                (row.condition_id, row.label, row.target, row.spec, json.dumps(row.inputs, sort_keys=True), time.time()),
            )

    def conditions(self) -> dict[str, ConditionRow]:
        rows = self._db.execute("SELECT condition_id, label, target, spec, inputs FROM conditions").fetchall()
        return {r[0]: ConditionRow(r[0], r[1], r[2], r[3], json.loads(r[4])) for r in rows}

    # episodes -------------------------------------------------------------
    def add_episode(self, rec: EpisodeRecord) -> bool:
        """Commit one episode; False if that key was already stored (the stored row wins)."""
        with self._write():
            cur = self._db.execute(
                f"INSERT OR IGNORE INTO episodes ({', '.join(_EPISODE_COLUMNS)}) VALUES ({', '.join('?' * len(_EPISODE_COLUMNS))})",
                (rec.condition_id, rec.skill, rec.init_index, rec.seed, int(rec.success), rec.steps, rec.wall_s,
                 rec.error, rec.attempt, rec.max_steps, time.time()),
            )
        return cur.rowcount == 1

    def done_keys(self, condition_id: str | None = None) -> set[tuple[str, str, int, int]]:
        sql = "SELECT condition_id, skill, init_index, seed FROM episodes"
        rows = self._db.execute(sql + " WHERE condition_id = ?", (condition_id,)) if condition_id else self._db.execute(sql)
        return {tuple(r) for r in rows}  # type: ignore[misc]

    def episodes(self, condition_ids: Iterable[str] | None = None) -> list[EpisodeRecord]:
        sql = f"SELECT {', '.join(_EPISODE_COLUMNS[:-1])} FROM episodes"
        if condition_ids is None:
            rows = self._db.execute(sql + " ORDER BY condition_id, skill, init_index, seed").fetchall()
        else:
            ids = list(condition_ids)
            rows = self._db.execute(
                sql + f" WHERE condition_id IN ({', '.join('?' * len(ids))}) ORDER BY condition_id, skill, init_index, seed", ids
            ).fetchall() if ids else []
        return [EpisodeRecord(r[0], r[1], r[2], r[3], bool(r[4]), r[5], r[6], r[7], r[8], r[9]) for r in rows]

    def count(self) -> int:
        return self._db.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
