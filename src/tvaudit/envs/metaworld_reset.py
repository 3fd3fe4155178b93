"""A Meta-World reset put back from what the first reset of its initial state left.

A reset with a frozen random vector depends on nothing but the vector (envs.metaworld_sim.retarget_sim): two
passes of 50 hand-settling steps, about 8 ms, while an audit resets each (skill, init index) once per
condition, tens of times in an audit. So the backend keeps, per initial state, a `ResetSnapshot` of the first
reset's result: the whole MjData (a copy holds about 0.6 MB), the model arrays Meta-World writes, the env's
plain Python attributes and its random generator's state. A later reset of that state puts them back; tests
compare it with a real reset on every MT50 skill, bit for bit, and along the episode that follows.

Meta-World keeps some attributes as live views of the simulation (`init_left_pad` is the pad's current
position, not its initial one); those are bound again to the restored MjData, so they stay live. A sim with
a view the snapshot cannot bind again (inside a container) gets no snapshot: its resets run.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

# attributes the backend keeps on its sims about the sim (its model fields while another sim runs), not env state
BACKEND_ATTRS = frozenset({"_model_fields"})
_SCALARS = (bool, int, float, complex, str, bytes, type(None), np.generic)


def _plain(value: Any) -> bool:
    """Data the env computes (numbers, strings, numeric arrays and containers of them), not objects it holds
    (its model, data, spaces, renderer, bound methods)."""
    if isinstance(value, _SCALARS):
        return True
    if isinstance(value, np.ndarray):
        return value.dtype != object
    if isinstance(value, (list, tuple)):
        return all(_plain(v) for v in value)
    if isinstance(value, dict):
        return all(_plain(k) and _plain(v) for k, v in value.items())
    return False


def _foreign(value: Any) -> bool:
    """An array over memory numpy does not own (MuJoCo's model or data), or a container holding one."""
    if isinstance(value, np.ndarray):
        base = value
        while isinstance(base, np.ndarray):
            base = base.base
        return base is not None
    if isinstance(value, (list, tuple)):
        return any(_foreign(v) for v in value)
    if isinstance(value, dict):
        return any(_foreign(v) for v in value.values())
    return False


def _env_state(sim) -> dict[str, Any]:
    """The env's own plain attributes: computed values, not views of the simulation."""
    return {k: v for k, v in vars(sim).items() if k not in BACKEND_ATTRS and _plain(v) and not _foreign(v)}


_ARRAY_FIELDS: dict[type, list[str]] = {}  # MjData / MjModel type -> the names of its array fields


def _arrays(obj) -> dict[str, np.ndarray]:
    names = _ARRAY_FIELDS.get(type(obj))
    if names is None:
        names = _ARRAY_FIELDS[type(obj)] = [n for n in dir(obj) if not n.startswith("_")
                                            and isinstance(getattr(obj, n, None), np.ndarray)]
    return {n: getattr(obj, n) for n in names}


def _span(a: np.ndarray) -> tuple[int, int]:
    start = a.__array_interface__["data"][0]
    return start, start + a.nbytes


@dataclass(frozen=True)
class DataView:
    """An attribute viewing one MjData array: rebuilt over the same bytes of another MjData."""

    field: str
    offset: int  # bytes from the field's start
    shape: tuple[int, ...]
    strides: tuple[int, ...]
    dtype: np.dtype

    def over(self, data) -> np.ndarray:
        return np.ndarray(self.shape, self.dtype, buffer=getattr(data, self.field), offset=self.offset,
                          strides=self.strides)


@dataclass(frozen=True)
class ResetSnapshot:
    data: Any  # mujoco.MjData
    fields: dict[str, np.ndarray]
    attrs: dict[str, Any]
    views: dict[str, DataView]
    rng: dict | None
    obs: np.ndarray


def _views(sim) -> dict[str, DataView] | None:
    """sim's attributes that view its MjData; None if one views MuJoCo memory in a way this cannot bind again."""
    spans, views = None, {}
    for k, v in vars(sim).items():
        if k in BACKEND_ATTRS or not _plain(v) or not _foreign(v):
            continue
        if not isinstance(v, np.ndarray) or not v.flags.c_contiguous:
            return None
        spans = spans or {n: _span(a) for n, a in _arrays(sim.data).items()}
        lo, hi = _span(v)
        field = next((n for n, (start, end) in spans.items() if start <= lo and hi <= end), None)
        if field is not None:
            views[k] = DataView(field, lo - spans[field][0], v.shape, v.strides, v.dtype)
        elif not any(np.shares_memory(v, a) for a in _arrays(sim.model).values()):
            return None
        # else a view of the model: every sim of the skill shares it, and the snapshot puts its written fields back
    return views


def capture(sim, obs: np.ndarray, fields: Sequence[str]) -> ResetSnapshot | None:
    """What `sim.reset()` (which returned `obs`) left in `sim` and in the model fields it writes (None: see above)."""
    views = _views(sim)
    if views is None:
        return None
    rng = getattr(sim, "_np_random", None)
    return ResetSnapshot(copy.copy(sim.data), {f: getattr(sim.model, f).copy() for f in fields},
                         copy.deepcopy(_env_state(sim)), views, None if rng is None else rng.bit_generator.state,
                         np.array(obs, copy=True))


def restore(sim, snapshot: ResetSnapshot) -> np.ndarray:
    """Put `sim` (of the snapshot's skill, owning its model) in the state the snapshot's reset left; its obs."""
    sim.data = copy.copy(snapshot.data)
    for f, value in snapshot.fields.items():
        np.copyto(getattr(sim.model, f), value)
    for k in _env_state(sim).keys() - snapshot.attrs.keys():  # set since the reset (by steps): a fresh reset has none
        delattr(sim, k)
    vars(sim).update(copy.deepcopy(snapshot.attrs))
    for k, view in snapshot.views.items():
        setattr(sim, k, view.over(sim.data))
    if snapshot.rng is not None:
        sim._np_random.bit_generator.state = snapshot.rng
    return snapshot.obs.copy()
