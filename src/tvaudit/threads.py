"""torch's intra-op thread count, set for a block and restored after it.

Small batched policies on a loaded machine run far faster on one thread: idle torch threads
spin against the simulators for the same cores (a [4, 32] GELU took 8 ms on two threads and
0.14 ms on one under load). Bank builds, rollout workers and instruction encoding use this.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Set torch's intra-op thread count to `n` for the duration of the block (None: leave it)."""
    if n is None:
        yield
        return
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)
