"""Per-episode records of a run directory, for analysis elsewhere: JSON lines or Parquet.

One record per stored episode, errored ones included (with their message and `counts: false`,
since they are never trials), with its condition (id, the labels the run's entries gave it,
target, edit spec, paraphrase), its key (skill, init index, seed), the split its init index
belongs to, and how it ended. Read from the store alone (read-only), in the store's key order.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tvaudit.audit.runner import stored_plan
from tvaudit.envs.base import HELDOUT_SPLIT, SELECTION_SPLIT
from tvaudit.errors import TvauditError
from tvaudit.files import atomic_open, atomic_path
from tvaudit.rollout.store import ResultsStore
from tvaudit.rundir import STORE, SUMMARY

FORMATS = ("jsonl", "parquet")


def split_of(init_index: int) -> str:
    return "selection" if init_index in SELECTION_SPLIT else "heldout" if init_index in HELDOUT_SPLIT else "other"


def condition_labels(run_dir: Path) -> dict[str, list[str]]:
    """condition id -> every label the run's entries gave it (summary.json's record), if the summary exists."""
    path = run_dir / SUMMARY
    if not path.exists():
        return {}
    try:
        conditions = (json.loads(path.read_text()).get("run") or {}).get("conditions") or {}
    except (OSError, ValueError) as e:
        raise TvauditError(f"{path}: unreadable ({e}); rewrite it with `tvaudit resume {run_dir}`") from None
    out: dict[str, list[str]] = {}
    for label, cid in conditions.items():
        out.setdefault(cid, []).append(label.removesuffix("#heldout"))
    return {cid: list(dict.fromkeys(labels)) for cid, labels in out.items()}


def episode_records(run_dir: str | Path) -> Iterator[dict[str, Any]]:
    run_dir = Path(run_dir)
    plan = stored_plan(run_dir)
    labels = condition_labels(run_dir)
    with ResultsStore(run_dir / STORE, create=False, read_only=True) as store:
        conditions = store.conditions()
        episodes = store.episodes()
    for e in episodes:
        c = conditions.get(e.condition_id)
        spec = json.loads(c.spec) if c is not None else {"edit": None, "paraphrase": None}
        yield {"run": plan.name, "condition_id": e.condition_id,
               "label": c.label if c is not None else None,
               "labels": labels.get(e.condition_id, [c.label] if c is not None else []),
               "target": c.target if c is not None else None, "edit": spec["edit"], "paraphrase": spec["paraphrase"],
               "skill": e.skill, "init_index": e.init_index, "seed": e.seed, "split": split_of(e.init_index),
               "success": e.success, "steps": e.steps, "max_steps": e.max_steps, "wall_s": e.wall_s,
               "error": e.error, "attempt": e.attempt, "counts": e.error is None}


def export_episodes(run_dir: str | Path, out: Path, fmt: str = "jsonl") -> int:
    """Write every stored episode of `run_dir` to `out`; returns the number of records."""
    if fmt not in FORMATS:
        raise TvauditError(f"unknown export format {fmt!r}; choose {' or '.join(FORMATS)}")
    records = list(episode_records(run_dir))
    if fmt == "jsonl":
        with atomic_open(out) as fh:
            for r in records:
                fh.write((json.dumps(r, sort_keys=False) + "\n").encode())
        return len(records)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise TvauditError("Parquet needs pyarrow: `pip install 'tvaudit[parquet]'` (or export JSON lines)") from None
    rows = [{**r, "edit": None if r["edit"] is None else json.dumps(r["edit"], sort_keys=True)} for r in records]
    with atomic_path(out) as tmp:
        pq.write_table(pa.Table.from_pylist(rows, schema=_schema(pa)), tmp)
    return len(records)


def _schema(pa):
    """Fixed column types, so an empty run or a run without errors still has every column."""
    return pa.schema([("run", pa.string()), ("condition_id", pa.string()), ("label", pa.string()),
                      ("labels", pa.list_(pa.string())), ("target", pa.string()), ("edit", pa.string()),
                      ("paraphrase", pa.int64()), ("skill", pa.string()), ("init_index", pa.int64()),
                      ("seed", pa.int64()), ("split", pa.string()), ("success", pa.bool_()), ("steps", pa.int64()),
                      ("max_steps", pa.int64()), ("wall_s", pa.float64()), ("error", pa.string()),
                      ("attempt", pa.int64()), ("counts", pa.bool_())])
