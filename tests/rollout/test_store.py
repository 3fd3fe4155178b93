import multiprocessing
import sqlite3

import pytest

from tvaudit.errors import TvauditError
from tvaudit.rollout.conditions import FileHasher
from tvaudit.rollout.store import ConditionRow, EpisodeRecord, ResultsStore


def rec(cid="c1", skill="s0", init=0, seed=0, success=True, error=None, attempt=1):
    return EpisodeRecord(cid, skill, init, seed, success, 12, 0.01, error, attempt, 40)


def test_roundtrip_and_insert_or_ignore(tmp_path):
    with ResultsStore(tmp_path / "store.sqlite") as store:
        assert store.add_episode(rec(init=0))
        assert store.add_episode(rec(init=1, success=False))
        # the same key again (a rerun): ignored, the first row wins
        assert not store.add_episode(rec(init=0, success=False))
        store.add_condition(ConditionRow("c1", "neg_s0", "s0", '{"edit":null}', {"a.safetensors": "ab"}))
        store.set_meta("config", {"trials": 20})
    with ResultsStore(tmp_path / "store.sqlite", create=False) as store:
        eps = store.episodes()
        assert [(e.init_index, e.success) for e in eps] == [(0, True), (1, False)]
        assert store.count() == 2
        assert store.done_keys("c1") == {("c1", "s0", 0, 0), ("c1", "s0", 1, 0)}
        assert store.conditions()["c1"].inputs == {"a.safetensors": "ab"}
        assert store.get_meta("config") == {"trials": 20}
        mode = store._db.execute("PRAGMA journal_mode").fetchone()[0]
        assert mode == "wal"


def test_missing_store_without_create(tmp_path):
    with pytest.raises(TvauditError, match="no results store"):
        ResultsStore(tmp_path / "nope.sqlite", create=False)


def test_corrupt_store_is_a_clear_error(tmp_path):
    path = tmp_path / "store.sqlite"
    path.write_bytes(b"this is not a database at all" * 100)
    with pytest.raises(TvauditError, match="corrupt or not a tvaudit store"):
        ResultsStore(path)
    # a valid sqlite file with the wrong episodes table is refused too
    other = tmp_path / "other.sqlite"
    db = sqlite3.connect(other)
    db.execute("CREATE TABLE episodes (x INTEGER)")
    db.commit()
    db.close()
    with pytest.raises(TvauditError, match="columns"):
        ResultsStore(other)


def test_truncated_store_is_a_clear_error(tmp_path):
    path = tmp_path / "store.sqlite"
    with ResultsStore(path) as store:
        for i in range(300):
            store.add_episode(rec(init=i))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    for side in ("-wal", "-shm"):
        (tmp_path / f"store.sqlite{side}").unlink(missing_ok=True)
    with pytest.raises(TvauditError, match="corrupt"):
        ResultsStore(path)


def _writer(path, proc, n, barrier):
    barrier.wait()
    with ResultsStore(path) as store:
        for i in range(n):
            # both processes write the shared keys 0..n/2 and their own keys
            store.add_episode(rec(init=i if i < n // 2 else 1000 * (proc + 1) + i))


def test_two_processes_write_one_store(tmp_path):
    path = str(tmp_path / "store.sqlite")
    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Barrier(2)
    n = 60
    procs = [ctx.Process(target=_writer, args=(path, p, n, barrier)) for p in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    with ResultsStore(path) as store:
        keys = [e.init_index for e in store.episodes()]
    # shared keys once, private keys once per process, nothing lost or duplicated
    assert sorted(keys) == sorted(list(range(n // 2)) + [1000 * (p + 1) + i for p in range(2) for i in range(n // 2, n)])


def test_file_hasher_caches_by_size_and_mtime(tmp_path, monkeypatch):
    import hashlib
    import os

    from tvaudit import provenance

    monkeypatch.setenv("TVAUDIT_CACHE", str(tmp_path / "cache"))
    reads = []
    original = provenance.file_sha256
    monkeypatch.setattr(provenance, "file_sha256", lambda p: reads.append(p) or original(p))
    f = tmp_path / "tau.safetensors"
    f.write_bytes(b"abc")
    h = FileHasher()
    assert h(f) == hashlib.sha256(b"abc").hexdigest()
    assert FileHasher()(f) == hashlib.sha256(b"abc").hexdigest() and len(reads) == 1  # remembered in the cache dir
    st = f.stat()
    f.write_bytes(b"abcd")
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert FileHasher()(f) == hashlib.sha256(b"abcd").hexdigest() and len(reads) == 2  # changed: hashed again
    d = tmp_path / "dir"
    d.mkdir()
    (d / "x").write_bytes(b"1")
    expect = hashlib.sha256(b"x" + hashlib.sha256(b"1").hexdigest().encode()).hexdigest()
    assert h(d) == expect
    with pytest.raises(TvauditError, match="does not exist"):
        h(tmp_path / "missing.safetensors")


def test_a_store_that_cannot_be_created_leaves_nothing_behind(tmp_path, monkeypatch):
    """The disk fills while the schema is written: one clear error, no store.sqlite without tables left to block
    the run directory (nor a temporary), and the next run creates the store."""
    import tvaudit.rollout.store as store_mod

    def full(db):
        db.execute("CREATE TABLE half (x)")
        raise sqlite3.OperationalError("database or disk is full")

    path = tmp_path / "run" / "store.sqlite"
    monkeypatch.setattr(store_mod, "_create_schema", full)
    with pytest.raises(TvauditError, match=r"store.sqlite: cannot create the results store \(database or disk is "
                                           r"full\); free some space or choose a writable --run-dir"):
        ResultsStore(path)
    assert list((tmp_path / "run").iterdir()) == []
    monkeypatch.undo()
    with ResultsStore(path) as s:
        assert s.count() == 0 and s.get_meta("schema_version") == store_mod.SCHEMA_VERSION
