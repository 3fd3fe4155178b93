"""Runtime factories for audit plans: an env backend by name plus a resident policy.

These are the `factory` of a RuntimeSpec, so each rollout worker calls one
to build its own backend and theta_goal policy (for a bank: its theta_goal file).
"""

from __future__ import annotations

from pathlib import Path

from tvaudit.errors import TvauditError
from tvaudit.rollout.conditions import FileHasher
from tvaudit.rollout.runtime import Runtime, resolve

BACKENDS = {
    "metaworld": "tvaudit.envs.metaworld:MetaWorldBackend",
    "libero": "tvaudit.envs.libero:LiberoBackend",  # needs the libero extra and a policy that reads images
}


def make_backend(name: str):
    if name not in BACKENDS:
        raise TvauditError(f"unknown env backend {name!r}; known: {', '.join(BACKENDS)} "
                           "(or give the plan a custom `runtime: {factory: ...}`)")
    return resolve(BACKENDS[name])()


def checkpoint_runtime(backend: str, suite: str, goal: str, policy_seed: int = 0) -> Runtime:
    """The embedded policy family loaded from a theta_goal checkpoint file."""
    from tvaudit.policies.embedded import EmbeddedPolicy

    env_backend = make_backend(backend)
    policy = EmbeddedPolicy.from_checkpoint(Path(goal), seed=policy_seed)
    return Runtime(env_backend, env_backend.suite(suite), policy, f"sha256:{FileHasher()(Path(goal))}")
