"""Runtime factories for audit plans: an env backend by name plus a resident policy.

These are the `factory` of a RuntimeSpec, so each rollout worker calls one
to build its own backend and theta_goal policy (for a bank: its theta_goal file).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from tvaudit.errors import TvauditError
from tvaudit.refs import resolve
from tvaudit.rollout.conditions import FileHasher
from tvaudit.rollout.runtime import Runtime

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


def served_runtime(url: str | Sequence[str], suite: str, backend: str = "libero", timeout: float = 120.0,
                   backend_kwargs: Mapping[str, Any] | None = None) -> Runtime:
    """A policy behind `tvaudit serve` plus an env backend: the runtime of plans whose policy is served.

    Use it as the plan's `runtime: {factory: tvaudit.audit.runtimes:served_runtime, kwargs: {url, suite},
    edit_applier: tvaudit.policies.client:apply_edit}`. Each worker claims one server (edits are per server):
    with a list of urls, a worker takes the first one no other worker holds. The policy identity (part of
    every condition id) is the checkpoint hash the server reports; the images the backend renders must
    match the policy's inputs. The servers' shared token comes from TVAUDIT_SERVE_TOKEN (a plan may not
    carry it: a plan is recorded with the run).
    """
    from tvaudit.policies.client import claim_server

    policy = claim_server([url] if isinstance(url, str) else list(url), timeout)
    identity = policy.metadata.get("identity")
    if not identity:
        raise TvauditError(f"the policy server at {policy.url} reports no checkpoint identity; start it with "
                           "`tvaudit serve`, which hashes the checkpoint")
    if backend == "libero":
        from tvaudit.envs.libero import LiberoBackend

        env_backend = LiberoBackend(**dict(backend_kwargs or {}))
    else:
        if backend_kwargs:
            raise TvauditError(f"backend_kwargs are only understood for the libero backend, not {backend!r}")
        env_backend = make_backend(backend)
    size = getattr(env_backend, "image_size", None)
    for key, spec in (policy.obs_spec or {}).items():
        if size is not None and len(spec.shape) == 3 and spec.shape[:2] != (size, size):
            raise TvauditError(f"the served policy reads {key!r} at {spec.shape[:2]}, the {env_backend.name} backend "
                               f"renders {size}x{size}; set backend_kwargs.image_size: {spec.shape[0]}")
    return Runtime(env_backend, env_backend.suite(suite), policy, str(identity))
