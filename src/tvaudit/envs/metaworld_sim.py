"""Meta-World simulators built fast and stepped bitwise like stock Meta-World envs.

Building a Meta-World env costs about 0.13 s (compiling its XML) and a reset about 8 ms. `build_sim`
compiles each XML once per process and, for a backend, runs all its sims of a skill on one copy of that
model (SharedModel: each sim's own values of the few arrays Meta-World writes are swapped in before it
runs), so a sim costs its MjData, not a 21 MB model copy. `retarget_sim` moves a closed sim to another init
index by redrawing its frozen random vector exactly as the constructor does, or by setting the vector it
drew for that index before, which saves a reset (tests check both against fresh construction, bitwise).

The audit is simulator-bound, and Meta-World spends most of a step in Python; the shortcuts bound here
(`touching_object`, `quat_from_xmat`), and the step without the shaped reward (`metaworld_success`), give
the same trajectories and success flags, bit for bit, as stock Meta-World envs (tests compare them on
every mt10 and button skill).
"""

from __future__ import annotations

import contextlib
import copy
import math
import threading
import types
import warnings

import numpy as np


def _env_classes():
    # metaworld warns on import about gymnasium internals; that is not ours to fix.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    return ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE


def build_sim(skill: str, init_index: int, shared: SharedModel | None = None):
    """A Meta-World env of `skill` frozen at the initial state of init index `init_index`.

    Methods are bound to the instance before its constructor runs (no Meta-World class is
    changed): `_initialize_simulation`, so the constructor copies the skill's compiled MuJoCo model
    instead of compiling the XML again (0.13 s -> 0.02 s), or runs on `shared`'s model (then every
    use of the sim goes through `shared.use`), `touching_object` and, for the skills in
    QUAT_FRAMES, `_get_quat_objects` (below). Tests check that such sims step bitwise like stock
    Meta-World envs.
    """
    cls = _env_classes()[f"{skill}-v3-goal-observable"]
    sim = cls.__new__(cls)
    sim._initialize_simulation = types.MethodType(_initialize_from_compiled, sim)
    sim.touching_object = types.MethodType(touching_object, sim)
    if skill in QUAT_FRAMES:
        kind, name = QUAT_FRAMES[skill]
        sim._get_quat_objects = lambda: quat_from_xmat(getattr(sim.data, kind)(name).xmat)
    if shared is None:
        cls.__init__(sim, seed=init_index)
        return sim
    with shared.lock:  # the constructor's resets write to the shared model: sim owns it from the start
        sim._shared = shared
        cls.__init__(sim, seed=init_index)
    return sim


# The frame whose orientation each skill's `_get_quat_objects` reports, as
# Rotation.from_matrix(data.<kind>(name).xmat).as_quat(); the other evaluated skills read an xquat or zeros.
QUAT_FRAMES = {"reach": ("geom", "objGeom"), "push": ("geom", "objGeom"), "pick-place": ("geom", "objGeom"),
               "door-open": ("geom", "handle"), "peg-insert-side": ("site", "pegGrasp")}


def quat_from_xmat(xmat: np.ndarray) -> np.ndarray:
    """scipy's Rotation.from_matrix(m).as_quat() (x, y, z, w) for a rotation matrix, on Python floats.

    Meta-World calls scipy every step for the object's quaternion, about 40 us of wrapper and
    validation around a few flops, a tenth of an audit's step time; this is the same branch
    (Shepperd's method: the largest of the diagonal and the trace) and the same operations in the
    same order, so the quaternion is bitwise scipy's (tested on random and simulated matrices).
    """
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = xmat.ravel().tolist()
    trace = m00 + m11 + m22
    decision = (m00, m11, m22, trace)
    choice = decision.index(max(decision))  # the first maximum, as numpy's argmax
    if choice == 0:
        q = (1 - trace + 2 * m00, m10 + m01, m20 + m02, m21 - m12)
    elif choice == 1:
        q = (m01 + m10, 1 - trace + 2 * m11, m21 + m12, m02 - m20)
    elif choice == 2:
        q = (m02 + m20, m12 + m21, 1 - trace + 2 * m22, m10 - m01)
    else:
        q = (m21 - m12, m02 - m20, m10 - m01, 1 + trace)
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return np.array([x / norm for x in q])


_COMPILED: dict[tuple, object] = {}  # (XML path, offscreen size) -> a compiled model no sim ever touches

# The model arrays Meta-World writes (at reset: object and goal positions, the mocap weld); a test checks that no
# other model array of any MT50 skill ever changes.
WRITTEN_MODEL_FIELDS = ("body_pos", "site_pos", "eq_data")


class SharedModel:
    """One compiled model for all of a backend's sims of one skill, each sim's own WRITTEN_MODEL_FIELDS swapped in
    before it runs: so every sim steps on exactly the model its own copy would be.

    A copy of a Meta-World model is 21 MB (meshes, their BVH, textures), so a lockstep batch of 400 sims copied
    8 GB and faulted it in page by page; a sim on a shared model costs its MjData, under 1 MB touched. Sims of one
    skill are used one at a time (`use` holds the lock).
    """

    def __init__(self):
        self.model = None  # the first sim's constructor compiles (or copies) it
        self.owner = None  # the sim whose fields the model holds
        self.lock = threading.RLock()

    def adopt(self, sim):
        """(model, data) for a sim under construction: it owns the model, with the pristine fields."""
        import mujoco

        pristine = _compiled(sim)
        if self.model is None:
            self.model = copy.copy(pristine)
        self._switch(sim, {f: getattr(pristine, f) for f in WRITTEN_MODEL_FIELDS})
        return self.model, mujoco.MjData(self.model)

    @contextlib.contextmanager
    def use(self, sim):
        """Run `sim`: the model holds its fields until another sim's turn."""
        with self.lock:
            if self.owner is not sim:
                self._switch(sim, sim._model_fields)
            yield

    def _switch(self, sim, fields):
        if self.owner is not None:
            self.owner._model_fields = {f: getattr(self.model, f).copy() for f in WRITTEN_MODEL_FIELDS}
        for f, value in fields.items():
            np.copyto(getattr(self.model, f), value)
        self.owner = sim


def _compiled(sim):
    """The pristine compiled model of sim's XML (compiled on first use in this process, as the constructor would)."""
    key = (sim.fullpath, sim.width, sim.height)
    if key not in _COMPILED:
        _COMPILED[key], _data = type(sim)._initialize_simulation(sim)
    return _COMPILED[key]


def _initialize_from_compiled(sim):
    """gymnasium's MujocoEnv._initialize_simulation, with the XML compiled once per process: a sim of a
    SharedModel runs on its model; any other gets its own copy (mj_copyModel) of the pristine one."""
    import mujoco

    if hasattr(sim, "_shared"):
        return sim._shared.adopt(sim)
    model = copy.copy(_compiled(sim))
    return model, mujoco.MjData(model)


def touching_object(sim, object_geom_id: int) -> bool:
    """Meta-World's `SawyerXYZEnv.touching_object`, computed on the contact arrays.

    Meta-World loops in Python over `data.contact` structs, about 200 us per call: a third of a
    push or pick-place step, whose rewards call it every step. Here the same contacts are selected
    with array masks and their forces summed in the same order, so the result is the same (a test
    compares the two along scripted episodes); it is bound to the backend's own sims only.
    """
    contact = sim.data.contact
    g1, g2 = contact.geom1, contact.geom2
    on_object = (g1 == object_geom_id) | (g2 == object_geom_id)
    force = sim.data.efc_force

    def pad_force(pad_name: str) -> float:
        pad = sim.data.geom(pad_name).id
        return sum(force[a] for a in contact.efc_address[on_object & ((g1 == pad) | (g2 == pad))])

    return 0 < pad_force("leftpad_geom") and 0 < pad_force("rightpad_geom")


def retarget_sim(sim, init_index: int, rand_vec: np.ndarray | None = None) -> None:
    """Freeze `sim` at the initial state of `init_index`, as `env(seed=init_index)` would: its next reset
    starts the episode there.

    The constructor draws the frozen random vector from numpy's global RNG seeded with the seed during
    its first reset; we redraw it the same way (a full reset) and restore the global RNG, or set the
    vector that this draw gave before (`rand_vec`). A reset with a frozen vector depends on nothing but
    the vector: its first pass moves the scene to the vector's positions, the second starts from there.
    (A reset that draws is not yet the initial state: its first pass had an older vector. Tests compare
    both routes with fresh construction, bitwise.)
    """
    if rand_vec is None:
        state = np.random.get_state()
        try:
            np.random.seed(init_index)
            sim._freeze_rand_vec = False
            sim.reset()
        finally:
            sim._freeze_rand_vec = True
            np.random.set_state(state)
    else:
        sim._last_rand_vec = rand_vec.copy()  # Meta-World hands the vector out by reference
    sim.seed(init_index)
