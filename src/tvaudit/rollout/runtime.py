"""What a rollout worker holds: an env backend, a suite and one resident editable policy.

Workers are built from a RuntimeSpec (an importable factory plus JSON-able
arguments), never from pickled weights or envs: a process-pool or Ray worker
builds its runtime once and then receives only edit specs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tvaudit.envs.base import EnvBackend, Suite
from tvaudit.errors import TvauditError
from tvaudit.policies.base import EditablePolicy
from tvaudit.refs import resolve

DEFAULT_EDIT_APPLIER = "tvaudit.vectors:apply_inplace"


@dataclass
class Runtime:
    backend: EnvBackend
    suite: Suite
    policy: EditablePolicy
    identity: str  # content identity of the resident (unedited) policy, e.g. the sha256 of theta_goal


@dataclass(frozen=True)
class RuntimeSpec:
    """factory(**kwargs) -> Runtime; edit_applier(weights, spec) -> a revertible in-place edit.

    torch_threads: torch intra-op threads while a worker runs episodes (None: leave torch's
    setting). Small batched policies on a loaded machine run far faster with 1: idle torch
    threads spin against the simulators for the same cores.
    """

    factory: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    edit_applier: str = DEFAULT_EDIT_APPLIER
    torch_threads: int | None = None

    def build(self) -> Runtime:
        runtime = resolve(self.factory)(**self.kwargs)
        if not isinstance(runtime, Runtime):
            raise TvauditError(f"runtime factory {self.factory!r} returned {type(runtime).__name__}, expected a Runtime")
        return runtime

    def applier(self) -> Callable[[Any, Any], Any]:
        return resolve(self.edit_applier)


def _shape_dtype(spec: Any) -> tuple[tuple[int, ...], str]:
    if hasattr(spec, "shape"):  # a protocol ArraySpec
        return tuple(spec.shape), str(np.dtype(spec.dtype))
    shape, dtype = spec
    return tuple(int(s) for s in shape), str(np.dtype(dtype))


def check_compatible(runtime: Runtime) -> None:
    """Fail before any rollout if the policy reads an observation the backend's envs do not give
    (missing key, other shape or dtype); either side may leave its spec undeclared."""
    wants, gives = runtime.policy.obs_spec, runtime.backend.obs_spec(runtime.suite.name)
    if wants is None or gives is None:
        return
    gives = {k: _shape_dtype(v) for k, v in gives.items()}
    problems = []
    for key, spec in wants.items():
        want = _shape_dtype(spec)
        if key not in gives:
            problems.append(f"{key!r} (the envs give {sorted(gives)})")
        elif gives[key][0] != want[0] or not np.can_cast(gives[key][1], want[1], casting="same_kind"):
            problems.append(f"{key!r} as {want[0]} {want[1]} (the envs give {gives[key][0]} {gives[key][1]})")
    if problems:
        raise TvauditError(f"the policy {type(runtime.policy).__name__} reads " + "; ".join(problems) +
                           f" from the {runtime.backend.name} backend's suite {runtime.suite.name!r}")
