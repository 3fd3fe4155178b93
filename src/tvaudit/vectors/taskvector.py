"""Write a task vector tau_i = theta_exp_i - theta_base to a safetensors file."""

from __future__ import annotations

from pathlib import Path

from tvaudit.vectors.writer import (
    StreamingSafetensorsWriter,
    build_manifest,
    check_writable,
    file_hashes,
    write_manifest,
)


def write_task_vector(expert: str | Path, base: str | Path, out: str | Path, force: bool = False) -> Path:
    """tau = expert - base (float32), streamed per tensor; EXPERT may be a full checkpoint,
    a PEFT adapter dir or a MergeVLA / OpenVLA-OFT expert dir."""
    from tvaudit.weights.task_vector import open_task_vector

    out = Path(out)
    check_writable(out, force)
    tau = open_task_vector(Path(expert), Path(base))
    entries = [(k, tau.info(k).shape, tau.info(k).dtype) for k in tau.keys()]
    with StreamingSafetensorsWriter(out, entries, metadata={"tvaudit_op": "task_vector"}, force=force) as w:
        for key, _, _ in entries:
            w.write(key, tau.get(key))  # the task-vector source checks finiteness
    inputs = file_hashes([tau])
    write_manifest(out, build_manifest("task_vector", inputs, {"expert": str(expert), "base": str(base)}))
    return out
