"""One policy held resident for the policy server: what its endpoints do, apart from how they are reached.

It applies a weights-layer edit in place and reverts it exactly, so an alpha sweep never reloads a
checkpoint. Edits are server-wide state; every infer names the edit id its client expects, so a client
never silently gets actions from a policy another client edited, and while a client holds the claim no
other client may infer, reset or edit. All policy calls are serialized by one lock, so a batch is capped
(max_batch) to bound how long one request holds it. The transport is policies.server.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from tvaudit.errors import TvauditError
from tvaudit.policies.allowed_paths import AllowedDirs
from tvaudit.policies.base import EditablePolicy, Policy
from tvaudit.policies.protocol import (
    DEFAULT_MAX_BATCH,
    ArraySpec,
    ObsSpec,
    obs_spec_to_wire,
    validate_obs,
    validate_seeds,
    validate_slots,
)
from tvaudit.provenance import json_sha256

MIB = 1 << 20


class Refused(TvauditError):
    """A request the server answers with a specific HTTP status (401, 409, 413, 500)."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


class EditHandle(Protocol):
    def revert(self) -> None: ...


# editor(policy, spec as plain dict) -> handle whose revert() restores the weights bitwise
Editor = Callable[[Policy, Mapping[str, Any]], EditHandle]


class WeightsEditor:
    """Apply a tvaudit.vectors EditSpec (paths as seen by the server) to the policy's live weights,
    reading only files under `allowed` (None: any path; only for a server on loopback)."""

    def __init__(self, allowed: AllowedDirs | None):
        self.allowed = allowed

    def __call__(self, policy: Policy, spec: Mapping[str, Any]) -> EditHandle:
        if not isinstance(policy, EditablePolicy):
            raise TvauditError(f"policy {type(policy).__name__} exposes no weights(); it cannot be edited in place")
        try:
            from tvaudit.vectors import apply_inplace
            from tvaudit.vectors.spec import parse_spec
        except ImportError as e:
            raise TvauditError(f"this tvaudit has no weights-layer edits ({e})") from e
        parsed = parse_spec(dict(spec), where="apply_edit")
        if self.allowed is not None:  # before anything is opened: goal and base too, read or not
            named = [getattr(parsed, field, None) for field in ("goal", "base")]
            self.allowed.check([*parsed.inputs(), *(p for p in named if p is not None)], "apply_edit")
        return apply_inplace(policy.weights(), parsed)


def edit_id(spec: Mapping[str, Any]) -> str:
    """Content hash of an edit spec (canonical JSON), to detect a stale client."""
    return json_sha256(spec)[:16]


def declared_obs_spec(policy: Policy) -> ObsSpec | None:
    """The policy's `obs_spec` attribute: key -> ArraySpec or (shape, dtype)."""
    raw = getattr(policy, "obs_spec", None)
    if raw is None:
        return None
    spec = {}
    for k, v in dict(raw).items():
        spec[k] = v if isinstance(v, ArraySpec) else ArraySpec(tuple(int(s) for s in v[0]), str(np.dtype(v[1])))
    return spec


def default_max_body(obs_spec: ObsSpec | None, max_batch: int) -> int:
    """Bytes of a body of `max_batch` rows of the declared observations, twice over (a float32 input
    may arrive as float64 and is cast), plus 1 MiB for instructions and framing; 64 MiB if undeclared."""
    if obs_spec is None:
        return 64 * MIB
    row = sum(int(np.prod(s.shape, dtype=np.int64)) * np.dtype(s.dtype).itemsize for s in obs_spec.values())
    return 2 * max_batch * row + MIB


class ResidentPolicy:
    """`policy` with its edit, its claim and its lockstep slots.

    token: the shared secret the transport requires of every request but /health (None: none). allow_dirs:
    where the default editor may read edit inputs (None: anywhere). max_batch: rows per infer. max_body:
    bytes per request body (default: default_max_body).
    """

    def __init__(
        self,
        policy: Policy,
        obs_spec: ObsSpec | None = None,
        editor: Editor | None = None,
        metadata: Mapping[str, Any] | None = None,
        lease_s: float = 120.0,
        token: str | None = None,
        allow_dirs: Sequence[str | Path] | None = None,
        max_batch: int = DEFAULT_MAX_BATCH,
        max_body: int | None = None,
    ):
        if max_batch < 1:
            raise TvauditError(f"max_batch must be >= 1, got {max_batch}")
        self.policy = policy
        self.obs_spec = obs_spec if obs_spec is not None else declared_obs_spec(policy)
        self._custom_editor = editor is not None
        self.editor = editor if editor is not None else WeightsEditor(
            None if allow_dirs is None else AllowedDirs(allow_dirs))
        self.metadata = dict(metadata or {})
        self.token = token or None
        self.max_batch = int(max_batch)
        self.max_body = default_max_body(self.obs_spec, self.max_batch) if max_body is None else int(max_body)
        self._lock = threading.Lock()
        self._edit: tuple[str, dict, EditHandle] | None = None
        self._n_slots: int | None = None  # episode slots opened by the last reset(seeds); None: no seeds given
        self._lease_s = float(lease_s)
        self._owner: tuple[str, float] | None = None  # (client id, time of its last request)

    def health(self, authorized: bool = True) -> dict:
        if not authorized:  # open to liveness probes; nothing about the policy, its files or its edit
            return {"authorized": False, "token_required": True}
        with self._lock:
            active = None if self._edit is None else {"edit_id": self._edit[0], "spec": self._edit[1]}
        return {
            "authorized": True,
            "token_required": self.token is not None,
            "policy": type(self.policy).__name__,
            "chunk_size": int(self.policy.chunk_size),
            "action_dim": getattr(self.policy, "action_dim", None),
            "stochastic": bool(getattr(self.policy, "stochastic", False)),
            "obs_spec": None if self.obs_spec is None else obs_spec_to_wire(self.obs_spec),
            "max_batch": self.max_batch,
            "max_body": self.max_body,
            "editable": isinstance(self.policy, EditablePolicy) or self._custom_editor,
            "edit": active,
            "metadata": self.metadata,
        }

    def infer(self, obs: Any, instructions: Any, expected_edit: str | None, slots: Any = None,
              owner: Any = None) -> np.ndarray:
        if isinstance(instructions, list) and len(instructions) > self.max_batch:
            raise Refused(413, f"a batch of {len(instructions)} rows exceeds this server's limit of {self.max_batch} "
                               "(tvaudit serve --max-batch); send smaller batches")
        obs, instructions = validate_obs(obs, instructions, self.obs_spec)
        with self._lock:
            self._admit(owner)
            # without seeds a slot stands for its own index; bounded so that no request opens endless streams
            n_slots = self.max_batch if self._n_slots is None else self._n_slots
            slots = validate_slots(slots, len(instructions), n_slots)
            current = None if self._edit is None else self._edit[0]
            if expected_edit != current:
                raise TvauditError(
                    f"edit mismatch: the client expects edit {expected_edit}, the server has {current}; "
                    "another client changed the server's edit (run one condition per server at a time)"
                )
            actions = np.asarray(self.policy.predict(obs, instructions, slots))
        want = (len(instructions), int(self.policy.chunk_size), getattr(self.policy, "action_dim", None))
        if actions.ndim != 3 or actions.shape[:2] != want[:2] or want[2] not in (None, actions.shape[2]):
            raise TvauditError(
                f"policy {type(self.policy).__name__} returned actions of shape {actions.shape}, expected {want}"
            )
        bad = np.flatnonzero(~np.isfinite(actions).reshape(len(actions), -1).all(axis=1))
        if bad.size:  # never hand NaN / inf to an env: the episodes must end as errors, not as failures
            raise Refused(500, f"policy {type(self.policy).__name__} returned non-finite actions (NaN or inf) in "
                               f"batch rows {bad.tolist()} of {len(actions)}; no actions were returned")
        return actions

    def reset(self, seeds: Any = None, owner: Any = None) -> None:
        seeds = validate_seeds(seeds)
        with self._lock:
            self._admit(owner)
            self.policy.reset(seeds)
            self._n_slots = None if seeds is None else len(seeds)

    def apply_edit(self, spec: Any, owner: Any = None) -> str:
        if not isinstance(spec, Mapping):
            raise TvauditError(f"edit spec must be a dict, got {type(spec).__name__}")
        spec = dict(spec)
        with self._lock:
            self._admit(owner)
            if self._edit is not None:
                raise TvauditError(f"edit {self._edit[0]} is already applied; clear_edit() before applying another")
            handle = self.editor(self.policy, spec)
            eid = edit_id(spec)
            self._edit = (eid, spec, handle)
        return eid

    def clear_edit(self, owner: Any = None) -> bool:
        with self._lock:
            self._admit(owner)
            if self._edit is None:
                return False
            self._edit[2].revert()
            self._edit = None
        return True

    def _admit(self, owner: Any) -> None:
        """Under the lock: refuse a client other than the holder of an unexpired claim; renew the holder's."""
        now = time.monotonic()
        if self._owner is None:
            return
        holder, last = self._owner
        if owner == holder:
            self._owner = (holder, now)
        elif now - last < self._lease_s:
            raise Refused(409, f"claimed by another client (idle {now - last:.0f} s, lease {self._lease_s:g} s); "
                               "run one rollout worker per policy server")

    def claim(self, owner: Any) -> bool:
        """Reserve this server for one client (one rollout worker); a claim idle for lease_s lapses."""
        if not isinstance(owner, str) or not owner:
            raise TvauditError("claim needs an owner id (a non-empty string)")
        with self._lock:
            self._admit(owner)
            self._owner = (owner, time.monotonic())
        return True

    def release(self, owner: Any) -> bool:
        """Give up `owner`'s claim (a client closing); True iff it held the server."""
        with self._lock:
            if self._owner is None or self._owner[0] != owner:
                return False
            self._owner = None
        return True

