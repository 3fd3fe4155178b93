"""Wire format of the policy server: msgpack bodies with numpy arrays inside.

An array travels as {"__ndarray__": True, "dtype": "<f4", "shape": [..], "data": bytes}
(little/big endian kept in the dtype string). Every request and reply carries
the protocol version, so a client and a server from different tvaudit
versions fail with a message instead of misreading each other.

The observation spec is what a policy declares it reads: key -> (shape without
the batch axis, dtype). The server checks every batch against it before the
policy sees it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from tvaudit.errors import TvauditError

PROTOCOL_VERSION = 1
CONTENT_TYPE = "application/msgpack"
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
    dtype = np.dtype(d["dtype"])
    shape = tuple(int(s) for s in d["shape"])
    data = d["data"]
    if len(data) != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize:
        raise TvauditError(f"corrupt array in message: {len(data)} bytes for shape {shape} dtype {dtype}")
    # copy: frombuffer over bytes is read-only, and policies may write into their inputs
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def encode(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def decode(body: bytes) -> Any:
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
