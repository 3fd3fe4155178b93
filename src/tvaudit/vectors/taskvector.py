"""Write a task vector tau_i = theta_exp_i - theta_base to a safetensors file."""

from __future__ import annotations

import math
from pathlib import Path

from tvaudit.errors import warn_or_raise
from tvaudit.vectors.gram import sq_distance
from tvaudit.vectors.writer import (
    StreamingSafetensorsWriter,
    build_manifest,
    check_writable,
    file_hashes,
    write_manifest,
)


def write_task_vector(expert: str | Path, base: str | Path, out: str | Path, force: bool = False,
                      strict: bool = False) -> Path:
    """tau = expert - base (float32), streamed per tensor; EXPERT may be a full checkpoint,
    a PEFT adapter dir or a MergeVLA / OpenVLA-OFT expert dir.

    OUT may be none of the files read, and they are hashed before it is written. A zero tau
    (expert == base) warns (TvauditWarning), or with `strict` raises TvauditError and writes
    nothing; the manifest records ||tau||.
    """
    from tvaudit.weights.task_vector import open_task_vector

    out = Path(out)
    tau = open_task_vector(Path(expert), Path(base), strict=strict)
    check_writable(out, force, inputs=tau.files())
    inputs = file_hashes([tau])
    entries = [(k, tau.info(k).shape, tau.info(k).dtype) for k in tau.keys()]
    sq = 0.0
    with StreamingSafetensorsWriter(out, entries, metadata={"tvaudit_op": "task_vector"}, force=force) as w:
        for key, _, _ in entries:
            t = tau.get(key)  # the task-vector source checks finiteness
            sq += float(sq_distance(t))
            w.write(key, t)
        if sq == 0 and not tau.same_files_as_base:  # open_task_vector already said so
            warn_or_raise(f"{out}: the task vector {expert} - {base} is zero (the expert equals the base)", strict)
    params = {"expert": str(expert), "base": str(base), "norm": math.sqrt(sq)}
    write_manifest(out, build_manifest("task_vector", inputs, params))
    return out
