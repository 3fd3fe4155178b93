"""The one way the package starts worker processes: a spawned pool whose workers exit with their driver.

Rollout workers, a bank's parts and variants, checkpoint training jobs and a study's preparation all run on
such a pool. Spawn, not fork: a worker starts without the driver's torch or simulator state. A driver killed
with -9 cannot shut its pool down, so every worker watches its driver and exits when it is gone.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

PARENT_CHECK_S = 0.5  # how often a pool worker checks that its driver is alive


def _exit_with(parent: int) -> None:
    """Exit this worker as soon as `parent` (its driver) is gone: a driver killed with -9 cannot shut its
    pool down, and an orphaned worker would roll out more episodes and then block on its queue forever,
    holding its simulators and the store."""
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_CHECK_S)
        os._exit(1)

    threading.Thread(target=watch, name="tvaudit-driver-watch", daemon=True).start()


def _start_worker(parent: int, initializer: Callable[..., Any] | None, initargs: Sequence[Any]) -> None:
    _exit_with(parent)
    if initializer is not None:
        initializer(*initargs)


def spawn_pool(workers: int, initializer: Callable[..., Any] | None = None,
               initargs: Sequence[Any] = ()) -> ProcessPoolExecutor:
    """`workers` spawned processes, each watching this process (its driver), then running initializer(*initargs)."""
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_start_worker, initargs=(os.getpid(), initializer, tuple(initargs)))


def close_pool(pool: ProcessPoolExecutor, terminate: bool = False) -> None:
    """Shut `pool` down, its queued calls cancelled; terminate: stop the calls under way too (after a failure or
    an interrupt) instead of waiting for them."""
    if terminate:
        for process in list(pool._processes.values()):  # no public terminate before Python 3.14
            process.terminate()
    pool.shutdown(wait=True, cancel_futures=True)
