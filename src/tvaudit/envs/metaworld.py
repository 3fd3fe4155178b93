"""Meta-World (v3, goal-observable, state observations) as the embedded env backend.

Suites:
- `mt10`: the ten MT10 skills, the analogue of LIBERO-Goal (distinct skills in one scene family);
- `button`: four button-press variants that share one motor primitive, the analogue of the
  paper's entangled Object / Long suites;
- `pretrain`: every other MT50 task, the data of theta_base (never evaluated).

Init index k of a skill is Meta-World's fixed initial state for seed k (the state a freshly
built `env(seed=k)` resets to). Indices 0-19 are the selection split, 20-39 the held-out split;
demonstrations use indices from 1000 up, so they never overlap.

Building a Meta-World env costs about 0.13 s (compiling its XML) and a reset about 8 ms. The backend
compiles each XML once per process and runs all its sims of a skill on one copy of that model
(SharedModel: each sim's own values of the few arrays Meta-World writes are swapped in before it
runs), so a sim costs its MjData, not a 21 MB model copy; it keeps closed simulators per skill and
re-targets one to another init index by redrawing its frozen random vector exactly as the
constructor does, or by setting the vector it drew for that index before, which saves a reset
(tests check both against fresh construction, bitwise). A later reset to an initial state puts back
what its first reset left (envs.metaworld_reset): 0.7 ms instead of 7-8 ms, the same state bit for bit.

The audit is simulator-bound, and Meta-World spends most of a step in Python; the shortcuts in
`build_sim`, and the step without the shaped reward (`metaworld_success`), give the same trajectories
and success flags, bit for bit, as stock Meta-World envs (tests compare them on every mt10 and button
skill).
"""

from __future__ import annotations

import contextlib
import copy
import math
import threading
import types
import warnings
from collections import OrderedDict, defaultdict

import numpy as np

from tvaudit.envs.base import ClosedLoopEnv, EnvBackend, Skill, Suite
from tvaudit.envs.metaworld_reset import ResetSnapshot, capture, restore
from tvaudit.envs.metaworld_success import step_success
from tvaudit.envs.render import check_gl
from tvaudit.errors import TvauditError

DEFAULT_CAMERA = "corner"  # the table, the arm and the object from the front corner
META_WORLD_STEP_CAP = 500  # Meta-World's max_path_length; step 501 raises inside Meta-World
OBS_DIM = 39
ACTION_DIM = 4

# (name, instruction, paraphrases) for all 50 MT50 tasks.
_TEXT: dict[str, tuple[str, tuple[str, ...]]] = {
    "reach": ("reach the red goal position", (
        "move the gripper to the goal", "put the hand at the target point", "go to the marked target location")),
    "push": ("push the puck to the goal", (
        "slide the puck over to the target", "shove the disc to the marked spot", "move the puck along the table to the goal")),
    "pick-place": ("pick up the puck and place it at the goal", (
        "grasp the puck and put it on the target", "lift the disc and set it down at the goal", "pick the puck and move it to the marked spot")),
    "door-open": ("open the door", (
        "pull the door open", "swing the door open by its handle", "open up the door")),
    "drawer-open": ("open the drawer", (
        "pull the drawer out", "slide the drawer open", "pull out the drawer by its handle")),
    "drawer-close": ("close the drawer", (
        "push the drawer shut", "slide the drawer closed", "push the drawer back in")),
    "button-press-topdown": ("press the button from the top", (
        "push the button down from above", "press down on the button", "press the button top down")),
    "peg-insert-side": ("insert the peg into the hole from the side", (
        "push the peg sideways into the hole", "put the peg in the side hole", "grasp the peg and insert it into the hole")),
    "window-open": ("slide the window open", (
        "open the window", "push the window to the open position", "slide the window pane open")),
    "window-close": ("slide the window closed", (
        "close the window", "push the window shut", "slide the window pane closed")),
    "button-press": ("press the button from the front", (
        "push the button in from the front", "press the button horizontally", "push the front button")),
    "button-press-wall": ("press the button behind the wall from the front", (
        "reach past the wall and push the button in", "press the front button beside the wall", "push the button that is behind the wall")),
    "button-press-topdown-wall": ("press the button behind the wall from the top", (
        "push down the button that is behind the wall", "press the walled button from above", "press the button top down past the wall")),
    "assembly": ("put the ring onto the peg", (
        "assemble the ring on the peg", "place the nut over the peg", "slide the ring down onto the peg")),
    "basketball": ("dunk the ball into the basket", (
        "put the ball in the hoop", "pick up the ball and drop it through the basket", "score the ball in the basket")),
    "bin-picking": ("move the puck from one bin to the other", (
        "pick the puck out of the bin and put it in the other bin", "transfer the puck between the bins", "grasp the puck and place it in the second bin")),
    "box-close": ("put the lid on the box", (
        "close the box with its lid", "grasp the lid and cover the box", "place the lid onto the box")),
    "coffee-button": ("press the button on the coffee machine", (
        "push the coffee machine button", "start the coffee machine", "press the coffee button")),
    "coffee-pull": ("pull the mug away from the coffee machine", (
        "take the mug out from under the coffee machine", "pull the cup back from the machine", "move the mug away from the coffee maker")),
    "coffee-push": ("push the mug under the coffee machine", (
        "slide the cup beneath the coffee maker", "move the mug into the coffee machine", "push the cup under the spout")),
    "dial-turn": ("turn the dial", (
        "rotate the dial", "spin the knob around", "twist the dial")),
    "disassemble": ("take the ring off the peg", (
        "pull the nut off the peg", "lift the ring off the peg", "disassemble the ring from the peg")),
    "door-close": ("close the door", (
        "push the door shut", "swing the door closed", "shut the door")),
    "door-lock": ("lock the door by turning the lock", (
        "turn the door lock", "rotate the lock to lock the door", "lock the door")),
    "door-unlock": ("unlock the door by turning the lock", (
        "turn the door lock back", "rotate the lock to unlock the door", "unlock the door")),
    "faucet-close": ("turn the faucet off", (
        "close the faucet", "rotate the faucet handle to close it", "shut off the tap")),
    "faucet-open": ("turn the faucet on", (
        "open the faucet", "rotate the faucet handle to open it", "turn on the tap")),
    "hammer": ("hammer the nail into the wall", (
        "use the hammer to drive the nail in", "pick up the hammer and hit the nail", "knock the nail in with the hammer")),
    "hand-insert": ("put the hand into the hole", (
        "insert the gripper into the hole", "reach down into the hole", "move the hand into the opening")),
    "handle-press-side": ("press the handle down from the side", (
        "push the side handle down", "press down the handle sideways", "lower the handle from the side")),
    "handle-press": ("press the handle down", (
        "push the handle down", "press down on the handle", "lower the handle")),
    "handle-pull-side": ("pull the handle up from the side", (
        "lift the side handle", "pull up the handle sideways", "raise the handle from the side")),
    "handle-pull": ("pull the handle up", (
        "lift the handle", "pull up on the handle", "raise the handle")),
    "lever-pull": ("pull the lever up", (
        "lift the lever", "raise the lever", "pull up on the lever")),
    "peg-unplug-side": ("unplug the peg from the side", (
        "pull the peg out sideways", "remove the peg from the hole", "unplug the peg")),
    "pick-out-of-hole": ("pick the peg out of the hole", (
        "lift the peg out of the hole", "take the peg out of the hole", "pull the peg up out of the hole")),
    "pick-place-wall": ("pick up the puck and place it at the goal behind the wall", (
        "lift the puck over the wall and put it on the target", "carry the puck past the wall to the goal", "pick the puck and set it down beyond the wall")),
    "plate-slide-back-side": ("slide the plate back into the cabinet from the side", (
        "push the plate sideways back into the cabinet", "return the plate into the cabinet from the side", "slide the plate back in sideways")),
    "plate-slide-back": ("slide the plate back into the cabinet", (
        "push the plate back into the cabinet", "return the plate into the cabinet", "slide the plate back in")),
    "plate-slide-side": ("slide the plate into the cabinet from the side", (
        "push the plate sideways into the cabinet", "slide the plate in sideways", "move the plate into the cabinet from the side")),
    "plate-slide": ("slide the plate into the cabinet", (
        "push the plate into the cabinet", "slide the plate in", "move the plate into the cabinet")),
    "push-back": ("push the puck back to the goal", (
        "pull the puck backwards to the target", "move the puck back to the marked spot", "slide the puck back to the goal")),
    "push-wall": ("push the puck to the goal behind the wall", (
        "slide the puck around the wall to the target", "push the disc past the wall to the goal", "move the puck around the wall to the goal")),
    "reach-wall": ("reach the goal position behind the wall", (
        "move the gripper over the wall to the goal", "put the hand at the target beyond the wall", "reach past the wall to the target")),
    "shelf-place": ("put the puck on the shelf", (
        "place the puck onto the shelf", "pick up the puck and set it on the shelf", "move the puck up to the shelf")),
    "soccer": ("kick the ball into the goal", (
        "push the soccer ball into the net", "score the ball in the goal", "roll the ball into the goal")),
    "stick-pull": ("pull the container with the stick", (
        "grab the stick and use it to pull the container", "use the stick to drag the thermos", "pull the container towards you with the stick")),
    "stick-push": ("push the container with the stick", (
        "grab the stick and use it to push the container", "use the stick to push the thermos", "push the container away with the stick")),
    "sweep-into": ("sweep the puck into the hole", (
        "push the puck into the hole", "sweep the disc into the opening", "slide the puck into the hole")),
    "sweep": ("sweep the puck off the table", (
        "push the puck off the edge of the table", "sweep the disc off the table", "slide the puck off the table")),
}

MT10 = ("reach", "push", "pick-place", "door-open", "drawer-open", "drawer-close",
        "button-press-topdown", "peg-insert-side", "window-open", "window-close")
BUTTON = ("button-press", "button-press-topdown", "button-press-wall", "button-press-topdown-wall")
PRETRAIN = tuple(sorted(set(_TEXT) - set(MT10) - set(BUTTON)))

# Step limits, from the scripted experts' episode lengths (no action noise, stop at first success,
# init indices 0-39, measured once with a loop over scripted_expert):
# mt10 successful episodes took 29-118 steps except peg-insert-side (p95 204, max 284), so 300
# (above the longest seen, about 1.5x the slowest skill's p95); the button family took at most
# 70 steps, so 150 (about 2x). pretrain is never evaluated: Meta-World's own cap.
_SUITE_SKILLS = {"mt10": (MT10, 300), "button": (BUTTON, 150), "pretrain": (PRETRAIN, META_WORLD_STEP_CAP)}


def _skill(name: str) -> Skill:
    instruction, paraphrases = _TEXT[name]
    return Skill(name, instruction, paraphrases)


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


# Meta-World's reach experts steer the hand body to the goal, but the env measures success at the TCP
# (the fingers' midpoint), TCP_BELOW_HAND lower: the stock expert ends 4.5 cm off a 5 cm success ball,
# and policies cloned from it hover just outside. These skills' experts aim the TCP at the goal instead.
TCP_BELOW_HAND = 0.045  # m, measured in every reach env (tested)
TCP_AIMED = ("reach", "reach-wall")


class _TcpAimedExpert:
    def __init__(self, stock):
        self.stock = stock

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        obs = np.array(obs, dtype=np.float64)
        obs[-3:] += (0.0, 0.0, TCP_BELOW_HAND)  # the goal slot: the hand's target is above the goal
        return self.stock.get_action(obs)


def scripted_expert(skill: str):
    """Meta-World's scripted policy for `skill` (get_action(obs) -> 4-d action); reach skills aim the TCP."""
    from metaworld.policies import ENV_POLICY_MAP

    stock = ENV_POLICY_MAP[f"{skill}-v3"]()
    return _TcpAimedExpert(stock) if skill in TCP_AIMED else stock


class MetaWorldEnv(ClosedLoopEnv):
    """One skill at one fixed initial state; success is Meta-World's success flag at the current step."""

    def __init__(self, backend: MetaWorldBackend, skill: str, init_index: int):
        self.skill = skill
        self.init_index = init_index
        self._backend = backend
        self._sim = None
        self._obs: np.ndarray | None = None
        self._t = 0
        self._renderer = None  # a mujoco.Renderer, made on the first render()
        self._renderer_size = 0

    def reset(self) -> None:
        if self._sim is None:
            self._sim = self._backend._acquire(self.skill, self.init_index)
        with self._sim._shared.use(self._sim):
            obs = self._backend._reset(self._sim, self.skill, self.init_index)
        self._obs = np.asarray(obs, dtype=np.float32)
        self._t = 0

    def observe(self) -> dict[str, np.ndarray]:
        if self._obs is None:
            raise TvauditError(f"{self.skill}[{self.init_index}]: observe() before reset()")
        return {"state": self._obs.copy()}

    def step(self, action: np.ndarray) -> bool:
        if self._obs is None:
            raise TvauditError(f"{self.skill}[{self.init_index}]: step() before reset()")
        if self._t >= META_WORLD_STEP_CAP:
            raise TvauditError(
                f"{self.skill}[{self.init_index}]: Meta-World episodes end at {META_WORLD_STEP_CAP} steps; reset() first")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(ACTION_DIM), -1.0, 1.0)
        with self._sim._shared.use(self._sim):
            obs, success = step_success(self._sim, self.skill, a)
        self._t += 1
        self._obs = np.asarray(obs, dtype=np.float32)
        return success

    def render(self, size: int, camera: str | None = None) -> np.ndarray | None:
        """A frame from one of Meta-World's cameras (default `corner`); the corner cameras are mounted upside
        down, so their frames are turned. Shadows, reflections and multisampling are off: 5-10x faster."""
        import mujoco

        if self._sim is None:
            return None
        camera = camera or DEFAULT_CAMERA
        names = [self._sim.model.camera(i).name for i in range(self._sim.model.ncam)]
        if camera not in names:
            raise TvauditError(f"no camera {camera!r} in Meta-World's {self.skill}; cameras: {', '.join(names)}")
        if self._renderer is None or self._renderer_size != size:
            check_gl()
            if self._renderer is not None:
                self._renderer.close()
            self._sim.model.vis.quality.offsamples = 0  # visual only: the physics never reads it
            self._renderer = mujoco.Renderer(self._sim.model, size, size)
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
                self._renderer.scene.flags[flag] = False
            self._renderer_size = size
        with self._sim._shared.use(self._sim):
            self._renderer.update_scene(self._sim.data, camera=camera)
        frame = self._renderer.render()
        return np.ascontiguousarray(frame[::-1, ::-1]) if camera.startswith("corner") else frame.copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._sim is not None:
            self._backend._release(self.skill, self._sim)
            self._sim = None
        self._obs = None


class MetaWorldBackend(EnvBackend):
    name = "metaworld"
    stochastic = False  # an init index fixes the whole episode: the seed changes nothing

    def __init__(self, pool_size: int = 256, reset_snapshots: int = 512):
        self._suites = {
            name: Suite(name, tuple(_skill(s) for s in skills), max_steps)
            for name, (skills, max_steps) in _SUITE_SKILLS.items()
        }
        self._pool: dict[str, list] = defaultdict(list)  # closed simulators per skill, reused by later envs
        self._models: dict[str, SharedModel] = defaultdict(SharedModel)  # every sim of a skill runs on one model
        self._pool_size = pool_size
        # (skill, init index) -> its frozen random vector: a re-targeted sim sets it instead of drawing it
        # again, which saves a reset (half of the resets an episode costs)
        self._rand_vecs: dict[tuple[str, int], np.ndarray] = {}
        # (skill, init index) -> what its first reset left (envs.metaworld_reset), about 0.65 MB each; past
        # `reset_snapshots` the least recently used is dropped (an audit's worker holds 400 for mt10's 40 indices)
        self._resets: OrderedDict[tuple[str, int], ResetSnapshot] = OrderedDict()
        self._max_resets = reset_snapshots
        self._lock = threading.Lock()

    def suites(self) -> list[str]:
        return list(self._suites)

    def suite(self, name: str) -> Suite:
        if name not in self._suites:
            raise TvauditError(f"unknown Meta-World suite {name!r}; known suites: {', '.join(self._suites)}")
        return self._suites[name]

    def skill(self, suite: str, skill: str) -> Skill:
        s = self.suite(suite)
        if skill not in s.names:
            raise TvauditError(f"unknown skill {skill!r} in suite {suite!r}; known skills: {', '.join(s.names)}")
        return s.skill(skill)

    def obs_spec(self, suite: str) -> dict[str, tuple[tuple[int, ...], str]]:
        self.suite(suite)
        return {"state": ((OBS_DIM,), "float32")}

    def make_env(self, suite: str, skill: str, init_index: int, seed: int = 0) -> MetaWorldEnv:
        self.skill(suite, skill)
        if isinstance(init_index, bool) or not isinstance(init_index, (int, np.integer)) or init_index < 0:
            raise TvauditError(f"init index must be a non-negative integer (got {init_index!r})")
        return MetaWorldEnv(self, skill, int(init_index))

    def _acquire(self, skill: str, init_index: int):
        with self._lock:
            sim = self._pool[skill].pop() if self._pool[skill] else None
            rand_vec = self._rand_vecs.get((skill, init_index))
            shared = self._models[skill]
        if sim is None:
            sim = build_sim(skill, init_index, shared)
        else:
            with sim._shared.use(sim):
                retarget_sim(sim, init_index, rand_vec)
        if rand_vec is None:
            with self._lock:
                self._rand_vecs[skill, init_index] = sim._last_rand_vec.copy()
        return sim

    def _reset(self, sim, skill: str, init_index: int) -> np.ndarray:
        """`sim.reset()` for a sim at `init_index` (the caller holds its model): the first reset of each initial
        state runs, later ones put its snapshot back."""
        key = (skill, init_index)
        with self._lock:
            snapshot = self._resets.get(key)
            if snapshot is not None:
                self._resets.move_to_end(key)
        if snapshot is not None:
            return restore(sim, snapshot)
        obs, _ = sim.reset()
        snapshot = capture(sim, obs, WRITTEN_MODEL_FIELDS) if self._max_resets > 0 else None
        if snapshot is not None:
            with self._lock:
                self._resets[key] = snapshot
                while len(self._resets) > self._max_resets:
                    self._resets.popitem(last=False)
        return obs

    def _release(self, skill: str, sim) -> None:
        with self._lock:
            if len(self._pool[skill]) < self._pool_size:
                self._pool[skill].append(sim)
                return
        sim.close()
