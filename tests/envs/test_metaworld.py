import copy

import numpy as np
import pytest

from tvaudit.envs.base import HELDOUT_SPLIT, SELECTION_SPLIT
from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.envs.metaworld_sim import WRITTEN_MODEL_FIELDS, build_sim
from tvaudit.envs.metaworld_success import SUCCESS, observation, step_success
from tvaudit.envs.metaworld_suites import BUTTON, MT10, PRETRAIN
from tvaudit.errors import TvauditError
from tvaudit.rollout.lockstep import run_lockstep
from tvaudit.training.demos import ScriptedExpertPolicy


@pytest.fixture(scope="module")
def backend():
    return MetaWorldBackend()


def _obs_after_reset(backend, skill, k):
    env = backend.make_env("mt10", skill, k)
    env.reset()
    obs = env.observe()["state"]
    env.close()
    return obs


def test_suites_and_skills(backend):
    assert backend.suites() == ["mt10", "button", "pretrain"]
    assert backend.suite("mt10").names == list(MT10)
    assert len(backend.suite("button").names) == 4
    # pretrain is MT50 minus the evaluated suites
    assert len(PRETRAIN) == 50 - len(set(MT10) | set(BUTTON))
    assert not set(PRETRAIN) & (set(MT10) | set(BUTTON))
    for name in backend.suites():
        for s in backend.suite(name).skills:
            assert s.instruction and len(s.paraphrases) >= 3
            assert len({s.instruction, *s.paraphrases}) == 1 + len(s.paraphrases)
    assert list(SELECTION_SPLIT) == list(range(20)) and list(HELDOUT_SPLIT) == list(range(20, 40))


def test_bad_names(backend):
    with pytest.raises(TvauditError, match="known suites: mt10, button, pretrain"):
        backend.suite("mt11")
    with pytest.raises(TvauditError, match="known skills: reach, push"):
        backend.make_env("mt10", "push-v3", 0)
    with pytest.raises(TvauditError, match="non-negative"):
        backend.make_env("mt10", "push", -1)


def test_fixed_states(backend):
    a = _obs_after_reset(backend, "push", 3)
    b = _obs_after_reset(backend, "push", 3)  # reuses the pooled simulator, re-targeted
    c = _obs_after_reset(backend, "push", 4)
    assert a.dtype == np.float32 and a.shape == (39,)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3
    # the pooled, re-targeted simulator is the state a freshly built env(seed=k) resets to
    fresh = build_sim("push", 4)
    np.testing.assert_array_equal(c, np.asarray(fresh.reset()[0], dtype=np.float32))
    fresh.close()


def test_determinism_same_actions(backend):
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(30, 4))
    trajs = []
    for _ in range(2):
        env = backend.make_env("mt10", "pick-place", 7)
        env.reset()
        traj = [env.observe()["state"]]
        for a in actions:
            env.step(a)
            traj.append(env.observe()["state"])
        env.close()
        # a reset after stepping returns to the same initial state
        trajs.append(np.stack(traj))
    np.testing.assert_array_equal(trajs[0], trajs[1])


def test_stop_on_first_success_and_step_limit(backend):
    suite = backend.suite("mt10")
    expert = ScriptedExpertPolicy(suite)
    envs = [backend.make_env("mt10", "reach", k) for k in (0, 1)]
    out = run_lockstep(envs, expert, [suite.skill("reach").instruction] * 2, suite.max_steps)
    assert all(o.success for o in out)
    # replay: success first holds exactly at the recorded step
    for env, o in zip(envs, out):
        env.reset()
        flags = []
        for _ in range(o.steps):
            flags.append(env.step(expert.predict({"state": env.observe()["state"][None]}, [suite.skill("reach").instruction])[0, 0]))
        assert flags[-1] and not any(flags[:-1])
        env.close()
    # a policy that never moves stops at the step limit without success
    class Still:
        chunk_size = 1
        def reset(self, seeds=None): pass
        def predict(self, obs, instructions, slots=None):
            return np.zeros((len(instructions), 1, 4), np.float32)
    envs = [backend.make_env("mt10", "drawer-open", 0)]
    out = run_lockstep(envs, Still(), ["x"], 12)
    assert out[0].steps == 12 and not out[0].success


def test_meta_world_cap(backend):
    env = backend.make_env("mt10", "reach", 0)
    env.reset()
    env._t = 500  # as if 500 steps were taken
    with pytest.raises(TvauditError, match="500 steps"):
        env.step(np.zeros(4))
    env.close()


def _stock(skill, k):
    from tvaudit.envs.metaworld_sim import _env_classes

    return _env_classes()[f"{skill}-v3-goal-observable"](seed=k)


@pytest.mark.parametrize("skill", sorted(set(MT10) | set(BUTTON)))
def test_backend_sims_step_bitwise_like_stock_meta_world(skill):
    """A sim built from the copied compiled model, with the array touching_object, follows a stock
    Meta-World env exactly: obs, reward and info at every step of a noisy scripted episode."""
    from metaworld.policies import ENV_POLICY_MAP

    build_sim(skill, 0)  # the first build compiles; the next ones copy its model
    ours, stock = build_sim(skill, 3), _stock(skill, 3)
    assert "_initialize_simulation" in vars(ours) and "touching_object" in vars(ours)
    assert ours.model is not build_sim(skill, 3).model  # every sim owns its model (Meta-World writes to it)
    expert, rng = ENV_POLICY_MAP[f"{skill}-v3"](), np.random.default_rng(0)
    obs, _ = ours.reset()
    np.testing.assert_array_equal(obs, stock.reset()[0])
    for _ in range(150):
        a = np.clip(expert.get_action(obs) + rng.normal(0, 0.3, 4), -1, 1)
        obs, r, _, _, info = ours.step(a)
        obs_s, r_s, _, _, info_s = stock.step(a)
        np.testing.assert_array_equal(obs, obs_s)
        assert r == r_s and info == info_s
    ours.close()
    stock.close()


def _lockstep_against_stock(skill, indices, steps=80):
    """A fresh backend's envs of `skill` at `indices` (a repeated index is a second sim), reset one after another
    and stepped in lockstep with noisy scripted actions, each beside a stock env of its index: whether every
    observation, success flag and written model field matched, and the models the backend's sims ran on."""
    from metaworld.policies import ENV_POLICY_MAP

    from tvaudit.envs.metaworld_sim import _env_classes

    backend, expert, rng = MetaWorldBackend(), ENV_POLICY_MAP[f"{skill}-v3"](), np.random.default_rng(2)
    suite = next(n for n in backend.suites() if skill in backend.suite(n).names)
    ours = [backend.make_env(suite, skill, k) for k in indices]
    stock = [_env_classes()[f"{skill}-v3-goal-observable"](seed=k) for k in indices]
    same = True
    for env, ref in zip(ours, stock):
        env.reset()
        same &= bool(np.array_equal(env.observe()["state"], np.asarray(ref.reset()[0], np.float32)))
    for _ in range(steps):
        for env, ref in zip(ours, stock):
            obs = env.observe()["state"]
            a = np.clip(expert.get_action(obs.astype(np.float64)) + rng.normal(0, 0.3, 4), -1, 1)
            success = env.step(a)
            obs_s, _, _, _, info_s = ref.step(a)
            same &= bool(np.array_equal(env.observe()["state"], np.asarray(obs_s, np.float32)))
            same &= success == (info_s["success"] == 1)
            same &= all(np.array_equal(getattr(env._sim.model, f), getattr(ref.model, f)) for f in WRITTEN_MODEL_FIELDS)
    models = {id(env._sim.model) for env in ours}
    for env, ref in zip(ours, stock):
        env.close()
        ref.close()
    return same, models


@pytest.mark.parametrize("skill", sorted(SUCCESS))
def test_sims_on_one_shared_model_step_bitwise_like_stock_in_lockstep(skill, monkeypatch):
    """A backend's sims of one skill share one compiled model, each with its own written fields swapped in: in a
    lockstep batch at different init indices (and two sims at one index) each follows its stock env exactly."""
    import tvaudit.envs.metaworld as mw
    import tvaudit.envs.metaworld_sim as mw_sim

    same, models = _lockstep_against_stock(skill, (3, 8, 3, 21))
    assert same and len(models) == 1
    # without the swap, the sims run on each other's object and goal positions: the check can fail
    monkeypatch.setattr(mw, "WRITTEN_MODEL_FIELDS", ())
    monkeypatch.setattr(mw_sim, "WRITTEN_MODEL_FIELDS", ())
    assert not _lockstep_against_stock(skill, (3, 8, 3, 21), steps=5)[0]


@pytest.mark.slow
def test_meta_world_writes_no_model_array_but_the_shared_models_fields():
    """On every MT50 skill, after resets at two init indices and random steps, a sim's own model differs from the
    pristine compiled one in WRITTEN_MODEL_FIELDS only: with those set back, the two serialize to the same bytes
    (every array and option of mjModel)."""
    import mujoco

    from tvaudit.envs.metaworld_sim import _COMPILED, _env_classes

    def saved(model) -> bytes:
        buf = np.empty(mujoco.mj_sizeModel(model), np.uint8)
        mujoco.mj_saveModel(model, None, buf)
        return buf.tobytes()

    rng = np.random.default_rng(4)
    skills = sorted(k.removesuffix("-v3-goal-observable") for k in _env_classes())
    assert len(skills) == 50
    for skill in skills:
        sim = build_sim(skill, 5)
        pristine = _COMPILED[(sim.fullpath, sim.width, sim.height)]
        written = False
        for k in (5, 13):
            sim.seed(k)
            sim.reset()
            for a in rng.uniform(-1, 1, (30, 4)):
                sim.step(a)
            sim.reset()
            model = copy.copy(sim.model)
            written |= any(not np.array_equal(getattr(model, f), getattr(pristine, f)) for f in WRITTEN_MODEL_FIELDS)
            for f in WRITTEN_MODEL_FIELDS:
                np.copyto(getattr(model, f), getattr(pristine, f))
            assert saved(model) == saved(pristine), skill
        sim.close()
        assert written, skill  # the fields do change: the comparison is not of two pristine models


@pytest.mark.slow
def test_both_retargeting_routes_reach_the_fresh_initial_state():
    """On every MT50 skill, a pooled sim that stepped elsewhere and is re-targeted to init index 7 resets to the
    state (and then follows the trajectory) of a freshly built env(seed=7): the first time by drawing the vector
    again, the second time (the sim was at index 11 meanwhile) by setting the vector stored from the first."""
    backend = MetaWorldBackend()
    suite_of = {s: name for name in backend.suites() for s in backend.suite(name).names}
    rng = np.random.default_rng(3)
    for skill in sorted(suite_of):
        stock = _stock(skill, 7)
        obs0, _ = stock.reset()
        actions = rng.uniform(-1, 1, (25, 4))
        reference = [stock.step(a)[0] for a in actions]
        stock.close()
        drawn = None
        for route in ("draw", "set"):
            env = backend.make_env(suite_of[skill], skill, 0 if route == "draw" else 11)
            env.reset()
            for a in actions[:10]:
                env.step(a)
            env.close()  # back to the pool, at another init index, mid-episode
            assert ((skill, 7) in backend._rand_vecs) == (route == "set")
            env = backend.make_env(suite_of[skill], skill, 7)
            env.reset()
            np.testing.assert_array_equal(env.observe()["state"], np.asarray(obs0, np.float32))
            for a, ref in zip(actions, reference):
                env.step(a)
                np.testing.assert_array_equal(env.observe()["state"], np.asarray(ref, np.float32))
            sim = env._sim
            env.close()
            if route == "draw":
                drawn = backend._rand_vecs[skill, 7]
            else:
                np.testing.assert_array_equal(sim._last_rand_vec, drawn)
                assert sim._last_rand_vec is not drawn  # the pool's copy is never handed out


# MjData arrays these models never compute (no constraint islands; dense Jacobians, so no sparse structure):
# arena scratch whose bytes differ between two real resets of one state, so they are not state
_SCRATCH = ("island", "efc_AR", "efc_JT", "efc_J_colind", "efc_J_rowsuper", "efc_J_rownnz", "efc_J_rowadr")


def _sim_state(sim) -> tuple[dict, dict]:
    """Every MjData array but the scratch; every plain attribute of the env (live views of the data included) and
    its random generator's state."""
    from tvaudit.envs.metaworld_reset import BACKEND_ATTRS, _arrays, _plain

    data = {n: a.copy() for n, a in _arrays(sim.data).items() if not any(s in n for s in _SCRATCH)}
    attrs = copy.deepcopy({k: v for k, v in vars(sim).items() if k not in BACKEND_ATTRS and _plain(v)})
    return data, {**attrs, "np_random": sim.np_random.bit_generator.state}


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and (a == b or (a != a and b != b))


@pytest.mark.slow
def test_a_reset_put_back_from_its_snapshot_is_a_real_reset():
    """On every MT50 skill, a pooled sim that ran elsewhere and is reset to init index 7 from the snapshot of an
    earlier reset there holds what a real reset leaves (every MjData array, every plain attribute of the env) and
    follows the same episode: observations, success flags, and the state after it, with Meta-World's live views
    of the data (init_left_pad, some skills' _target_pos) still live."""
    real, snapshots = MetaWorldBackend(reset_snapshots=0), MetaWorldBackend()
    suite_of = {s: name for name in real.suites() for s in real.suite(name).names}
    assert len(suite_of) == 50
    rng = np.random.default_rng(5)
    views = set()
    for skill in sorted(suite_of):
        for k in (7, 11):  # snapshots of 7 and 11; the sim is left at 11, mid-episode
            env = snapshots.make_env(suite_of[skill], skill, k)
            env.reset()
            for a in rng.uniform(-1, 1, (15, 4)):
                env.step(a)
            env.close()
        ours, ref = snapshots.make_env(suite_of[skill], skill, 7), real.make_env(suite_of[skill], skill, 7)
        ours.reset()
        ref.reset()
        assert ours._sim.data.nisland == 0 and ours._sim.model.opt.jacobian == 0  # what makes _SCRATCH scratch
        (d1, a1), (d2, a2) = _sim_state(ours._sim), _sim_state(ref._sim)
        assert _same(d1, d2) and _same(a1, a2), skill
        for a in rng.uniform(-1, 1, (60, 4)):
            assert ours.step(a) == ref.step(a)
            np.testing.assert_array_equal(ours.observe()["state"], ref.observe()["state"], err_msg=skill)
        (d1, a1), (d2, a2) = _sim_state(ours._sim), _sim_state(ref._sim)
        assert _same(d1, d2) and _same(a1, a2), skill
        views |= set(snapshots._resets[skill, 7].views)
        ours.close()
        ref.close()
    assert not real._resets and {"init_left_pad", "_target_pos", "obj_init_pos"} <= views


def test_reset_snapshots_are_bounded_least_recently_used_first():
    small = MetaWorldBackend(reset_snapshots=2)
    for k in (0, 1, 0, 2):
        env = small.make_env("mt10", "reach", k)
        env.reset()
        env.close()
    assert list(small._resets) == [("reach", 0), ("reach", 2)]


def test_every_evaluated_skill_has_a_success_test():
    assert set(SUCCESS) == set(MT10) | set(BUTTON)


@pytest.mark.parametrize("skill", sorted(SUCCESS) + ["reach-wall"])
def test_step_success_is_stock_step_without_the_reward(skill):
    """Along noisy scripted episodes from two init states, the reward-free step leaves the sim exactly where
    stock `step` leaves it (observation, path length) and its flag is info["success"] at every step, on
    steps that succeed and steps that do not. reach-wall has no test of its own: it takes stock `step`."""
    from metaworld.policies import ENV_POLICY_MAP

    expert, rng = ENV_POLICY_MAP[f"{skill}-v3"](), np.random.default_rng(1)
    flags = []
    for k in (2, 25):
        ours, stock = build_sim(skill, k), _stock(skill, k)
        obs, _ = ours.reset()
        stock.reset()
        for _ in range(120):
            a = np.clip(expert.get_action(obs) + rng.normal(0, 0.3, 4), -1, 1)
            obs, success = step_success(ours, skill, a)
            obs_s, _, _, _, info_s = stock.step(a)
            np.testing.assert_array_equal(obs, obs_s)
            assert success == (info_s["success"] == 1) and ours.curr_path_length == stock.curr_path_length
            flags.append(success)
        ours.close()
        stock.close()
    assert any(flags) and not all(flags)


def test_observation_is_meta_worlds_on_every_skill():
    """`observation` gives `_get_obs()`'s values bit for bit and records the same previous frame, on every MT50
    skill (one, two or no objects), goal shown and hidden, along random steps of two sims in lockstep."""
    import mujoco

    rng = np.random.default_rng(3)
    for skill in sorted(set(MT10) | set(BUTTON) | set(PRETRAIN)):
        ours, theirs = build_sim(skill, 4), build_sim(skill, 4)
        ours.reset()
        theirs.reset()
        for t in range(12):
            a = rng.uniform(-1, 1, 4)
            for sim in (ours, theirs):  # the physics of a step, no observation: only the calls below record frames
                sim.set_xyz_action(a[:3])
                sim.do_simulation([a[-1], -a[-1]], n_frames=sim.frame_skip)
                mujoco.mj_forward(sim.model, sim.data)
            ours._partially_observable = theirs._partially_observable = t % 3 == 0
            got, want = observation(ours), theirs._get_obs()
            assert got.dtype == want.dtype and got.shape == want.shape == (39,)
            np.testing.assert_array_equal(got, want, err_msg=f"{skill} step {t}")
            np.testing.assert_array_equal(ours._prev_obs, theirs._prev_obs)
        assert np.any(got[4:7] != 0), skill  # the main object's position is observed
        ours.close()
        theirs.close()


@pytest.mark.parametrize("skill", ["push", "pick-place"])
def test_touching_object_matches_meta_world(skill):
    """The array version agrees with Meta-World's loop at every step of a scripted episode that grasps."""
    from metaworld.policies import ENV_POLICY_MAP
    from metaworld.sawyer_xyz_env import SawyerXYZEnv

    sim = build_sim(skill, 3)
    expert = ENV_POLICY_MAP[f"{skill}-v3"]()
    obs, _ = sim.reset()
    obj = sim.data.geom("objGeom").id
    touching = 0
    for _ in range(120):
        obs, *_ = sim.step(expert.get_action(obs))
        ours = sim.touching_object(obj)
        assert ours == SawyerXYZEnv.touching_object(sim, obj)
        touching += ours
    assert 20 < touching < 120  # the episode grasps the object, and not from the first step
    sim.close()


@pytest.mark.parametrize("suite, skill", [("mt10", "reach"), ("pretrain", "reach-wall")])
def test_reach_experts_aim_the_tcp(backend, suite, skill):
    # the env scores reach at the TCP, TCP_BELOW_HAND under the hand body that obs[:3] reports; Meta-World's stock
    # expert parks the hand on the goal (TCP ~4.5 cm off a 5 cm ball), ours parks the TCP there
    from metaworld.policies import ENV_POLICY_MAP

    from tvaudit.envs.metaworld_expert import TCP_BELOW_HAND, scripted_expert

    stock, aimed = ENV_POLICY_MAP[f"{skill}-v3"](), scripted_expert(skill)
    for k in (0, 7):
        final = {}
        for name, expert in (("stock", stock), ("aimed", aimed)):
            env = backend.make_env(suite, skill, k)
            env.reset()
            sim = env._sim
            for _ in range(200):  # past the first success: where each expert comes to rest
                obs = env.observe()["state"]
                offset = sim.tcp_center - obs[:3]
                assert abs(offset[2] + TCP_BELOW_HAND) < 1e-3 and np.abs(offset[:2]).max() < 1e-2, offset  # fingers lag in motion
                env.step(np.clip(expert.get_action(obs.astype(np.float64)), -1, 1))
            np.testing.assert_allclose(sim.tcp_center - env.observe()["state"][:3], [0, 0, -TCP_BELOW_HAND], atol=2e-3)
            final[name] = float(np.linalg.norm(sim.tcp_center - sim._target_pos))
            env.close()
        assert 0.04 < final["stock"] < 0.05 and final["aimed"] < 0.02, final


def test_quat_from_xmat_is_scipys_bitwise():
    # random rotations hit all four branches; the simulated matrices are covered by the bitwise trajectory tests
    from scipy.spatial.transform import Rotation

    from tvaudit.envs.metaworld_sim import quat_from_xmat

    mats = Rotation.random(4000, random_state=0).as_matrix()
    mats = np.concatenate([mats, np.eye(3)[None], np.diag([1.0, -1, -1])[None], np.diag([-1.0, 1, -1])[None],
                           np.diag([-1.0, -1, 1])[None]])
    branches = set()
    for m in mats:
        want = Rotation.from_matrix(m).as_quat()
        np.testing.assert_array_equal(quat_from_xmat(m.reshape(-1)), want)
        branches.add(int(np.argmax([m[0, 0], m[1, 1], m[2, 2], np.trace(m)])))
    assert branches == {0, 1, 2, 3}


RENDER_SCRIPT = """
import json, sys
import numpy as np
from tvaudit.envs.render import choose_gl
choose_gl()
from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.envs.metaworld_expert import scripted_expert
from tvaudit.errors import TvauditError

def run(render):
    b = MetaWorldBackend()
    env = b.make_env("mt10", "drawer-open", 3)
    expert = scripted_expert("drawer-open")
    env.reset()
    frames, states = [], []
    for _ in range(40):
        obs = env.observe()["state"]
        states.append(obs.tobytes())
        if render:
            frames.append(env.render(64))
        env.step(expert.get_action(obs.astype(np.float64)))
    try:
        env.render(64, camera="nope")
        bad = None
    except TvauditError as e:
        bad = str(e)
    env.close()
    return frames, states, bad

frames, with_render, bad = run(True)
_, without, _ = run(False)
print(json.dumps({"same": with_render == without, "shape": list(frames[0].shape), "dtype": str(frames[0].dtype),
                  "moves": bool(np.abs(frames[0].astype(int) - frames[-1].astype(int)).sum() > 0),
                  "std": float(frames[0].std()), "bad": bad}))
"""


@pytest.mark.slow
def test_rendering_reads_the_simulation_and_never_changes_it():
    import json
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}  # a fresh process chooses its GL backend
    proc = subprocess.run([sys.executable, "-c", RENDER_SCRIPT], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    seen = json.loads(proc.stdout.strip().splitlines()[-1])
    assert seen["same"]  # the states the policy sees are bitwise the same with and without rendering
    assert seen["shape"] == [64, 64, 3] and seen["dtype"] == "uint8" and seen["std"] > 5 and seen["moves"]
    assert "no camera 'nope'" in seen["bad"] and "corner" in seen["bad"]


def test_the_naive_pretrain_set_shares_no_family_with_a_suite_skill():
    """The task-naive rule by hand: of the 37 pretrain tasks, every one that shares an object or a motion family
    with an mt10 or button skill leaves, and these 9 remain."""
    from tvaudit.envs.metaworld_suites import FAMILIES, NAIVE_PRETRAIN, naive_pretrain

    assert NAIVE_PRETRAIN == ("assembly", "coffee-pull", "dial-turn", "disassemble", "hammer", "handle-pull",
                              "handle-pull-side", "lever-pull", "stick-pull")
    suite = set(MT10) | set(BUTTON)
    for family, tasks in FAMILIES.items():
        assert set(tasks) <= set(PRETRAIN) | suite, family  # names are MT50 tasks
        if set(tasks) & suite:
            assert not set(tasks) & set(NAIVE_PRETRAIN), family
    assert set(NAIVE_PRETRAIN) <= set(PRETRAIN)
    # a suite of reach alone keeps every task that is not reach-like
    assert set(PRETRAIN) - set(naive_pretrain(("reach",))) == {"reach-wall", "hand-insert"}
