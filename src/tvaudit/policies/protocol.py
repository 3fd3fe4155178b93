"""Wire format of the policy server: msgpack bodies with numpy arrays inside.

An array travels as {"__ndarray__": True, "dtype": "<f4", "shape": [..], "data": bytes}
(little/big endian kept in the dtype string). Every request and reply carries
the protocol version, so a client and a server from different tvaudit
versions fail with a message instead of misreading each other.

The observation spec is what a policy declares it reads: key -> (shape without
the batch axis, dtype). The server checks every batch against it before the
policy sees it, and checks the episode seeds of /reset and the slots of /infer
(base.py: slot s of a lockstep batch draws its noise from seeds[s]).

A server started with a shared token answers only requests that carry it in
`Authorization: Bearer <token>`; both sides read it from TOKEN_ENV by default.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from tvaudit.errors import TvauditError

PROTOCOL_VERSION = 2  # 2: per-episode seeds (/reset) and slots (/infer), token, stochastic in /health
CONTENT_TYPE = "application/msgpack"
TOKEN_ENV = "TVAUDIT_SERVE_TOKEN"
SEED_LIMIT = 2**63  # seeds are ints in [0, 2**63): every RNG the policies seed takes them
DEFAULT_MAX_BATCH = 256  # most rows a server takes in one /infer
_ND = "__ndarray__"


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise TvauditError(f"cannot send an object array (dtype {obj.dtype}); send numeric arrays")
        return {_ND: True, "dtype": obj.dtype.str, "shape": list(obj.shape), "data": np.ascontiguousarray(obj).tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _object_hook(d: dict) -> Any:
    if d.get(_ND) is not True:
        return d
    try:  # a malformed array is the client's error (400), whatever part of it is wrong
        dtype = np.dtype(d["dtype"])
        shape = tuple(int(s) for s in d["shape"])
        data = d["data"]
        if dtype.hasobject or not isinstance(data, bytes) or any(n < 0 for n in shape):
            raise ValueError("numeric dtype, non-negative shape and bytes data expected")
    except (KeyError, TypeError, ValueError) as e:
        raise TvauditError(f"malformed array in message ({type(e).__name__}: {e}); an array is "
                           f"{{{_ND}: true, dtype, shape, data}}") from None
    if len(data) != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize:
        raise TvauditError(f"corrupt array in message: {len(data)} bytes for shape {shape} dtype {dtype}")
    # copy: frombuffer over bytes is read-only, and policies may write into their inputs
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def encode(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def decode(body: bytes | bytearray) -> Any:
    try:
        return msgpack.unpackb(body, object_hook=_object_hook, raw=False, strict_map_key=False)
    except (msgpack.UnpackException, ValueError, TypeError) as e:
        raise TvauditError(f"message is not valid msgpack ({type(e).__name__}: {e})") from e


def check_version(peer_version: Any, peer: str) -> None:
    if peer_version != PROTOCOL_VERSION:
        raise TvauditError(
            f"protocol mismatch: {peer} speaks tvaudit policy protocol {peer_version!r}, this side speaks "
            f"{PROTOCOL_VERSION}; install the same tvaudit version on the client and the server"
        )


def resolve_token(token: str | None) -> str | None:
    """The shared token: the one given, else TOKEN_ENV's value; None (or empty) means no token."""
    token = os.environ.get(TOKEN_ENV) if token is None else token
    return token or None


def bearer(token: str | None) -> dict[str, str]:
    """The request header that carries `token` (none without a token)."""
    return {} if token is None else {"Authorization": f"Bearer {token}"}


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def validate_seeds(seeds: Any) -> list[int] | None:
    """/reset's `seeds`: None, or one int in [0, 2**63) per episode slot of the lockstep batch."""
    if seeds is None:
        return None
    if not isinstance(seeds, list):
        raise TvauditError(f"seeds must be a list of ints (one per episode slot) or null, got {type(seeds).__name__}")
    for i, x in enumerate(seeds):
        if not _is_int(x) or not 0 <= x < SEED_LIMIT:
            raise TvauditError(f"seeds[{i}] is {x!r}; every seed must be an int in [0, 2**63)")
    return seeds


def validate_slots(slots: Any, rows: int, n_slots: int) -> list[int] | None:
    """/infer's `slots`: None (rows 0..rows-1), or one distinct int in [0, n_slots) per batch row."""
    if slots is None:
        if rows > n_slots:
            raise TvauditError(f"slots: {rows} rows stand for slots 0..{rows - 1}, but only {n_slots} episode "
                               "slots are open; reset(seeds) with one seed per env, or send slots")
        return None
    if not isinstance(slots, list):
        raise TvauditError(f"slots must be a list of ints (one per batch row) or null, got {type(slots).__name__}")
    if len(slots) != rows:
        raise TvauditError(f"slots has {len(slots)} entries for {rows} batch rows; name one slot per row")
    for i, x in enumerate(slots):
        if not _is_int(x) or not 0 <= x < n_slots:
            raise TvauditError(f"slots[{i}] is {x!r}; a slot is an int in [0, {n_slots}): "
                               "one of the episodes the last reset started")
    if len(set(slots)) != rows:
        raise TvauditError("slots repeat an episode slot; each row of a batch is a different episode")
    return slots


@dataclass(frozen=True)
class ArraySpec:
    shape: tuple[int, ...]  # without the batch axis
    dtype: str  # numpy dtype name, e.g. "uint8", "float32"

    def to_wire(self) -> dict:
        return {"shape": list(self.shape), "dtype": self.dtype}

    @classmethod
    def from_wire(cls, d: Mapping) -> ArraySpec:
        return cls(tuple(int(s) for s in d["shape"]), str(np.dtype(d["dtype"])))


ObsSpec = dict[str, ArraySpec]


def obs_spec_to_wire(spec: ObsSpec) -> dict:
    return {k: v.to_wire() for k, v in spec.items()}


def obs_spec_from_wire(d: Mapping) -> ObsSpec:
    return {k: ArraySpec.from_wire(v) for k, v in d.items()}


def validate_obs(obs: Any, instructions: Any, spec: ObsSpec | None) -> tuple[dict[str, np.ndarray], list[str]]:
    """Check a batch against `spec`; returns it with arrays cast to the declared dtypes.

    A float64 proprio for a float32 policy is cast (same kind); an image sent as
    float for a uint8 policy is refused, since that usually means a wrong scale.
    """
    if not isinstance(obs, Mapping) or not obs:
        raise TvauditError("observations must be a non-empty dict of arrays")
    if not isinstance(instructions, Sequence) or isinstance(instructions, str | bytes):
        raise TvauditError("instructions must be a list of strings, one per batch row")
    instructions = list(instructions)
    if not all(isinstance(s, str) for s in instructions):
        raise TvauditError("instructions must be a list of strings, one per batch row")
    for k, v in obs.items():
        if not isinstance(v, np.ndarray):
            raise TvauditError(f"observation {k!r} is a {type(v).__name__}, expected a numpy array")
    b = len(instructions)
    bad_batch = {k: v.shape[:1] for k, v in obs.items() if v.ndim == 0 or v.shape[0] != b}
    if bad_batch:
        raise TvauditError(
            f"batch size mismatch: {b} instructions but leading axes {bad_batch}; every observation needs a batch axis of {b}"
        )
    if spec is None:
        return dict(obs), instructions
    missing, extra = sorted(set(spec) - set(obs)), sorted(set(obs) - set(spec))
    if missing or extra:
        raise TvauditError(
            f"observation keys do not match the policy: missing {missing}, unexpected {extra}; "
            f"the policy reads {sorted(spec)}"
        )
    out = {}
    for k, want in spec.items():
        v = obs[k]
        if tuple(v.shape[1:]) != want.shape:
            raise TvauditError(
                f"observation {k!r} has shape {tuple(v.shape[1:])} per row, the policy expects {want.shape}"
            )
        if v.dtype != np.dtype(want.dtype):
            if not np.can_cast(v.dtype, want.dtype, casting="same_kind"):
                raise TvauditError(f"observation {k!r} has dtype {v.dtype}, the policy expects {want.dtype}")
            v = v.astype(want.dtype)
        out[k] = v
    return out, instructions
