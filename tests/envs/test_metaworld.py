import numpy as np
import pytest

from tvaudit.envs.base import HELDOUT_SPLIT, SELECTION_SPLIT
from tvaudit.envs.lockstep import run_lockstep
from tvaudit.envs.metaworld import MT10, PRETRAIN, BUTTON, MetaWorldBackend, build_sim
from tvaudit.errors import TvauditError
from tvaudit.policies.scripted import ScriptedExpertPolicy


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
        def reset(self): pass
        def predict(self, obs, instructions):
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


@pytest.mark.parametrize("skill", ["push", "pick-place"])
def test_touching_object_matches_meta_world(skill):
    """The array version bound to the backend's sims agrees with Meta-World's loop at every step of a
    scripted episode that grasps the object, and the whole trajectory (obs, reward, info) is unchanged."""
    from metaworld.policies import ENV_POLICY_MAP
    from metaworld.sawyer_xyz_env import SawyerXYZEnv

    from tvaudit.envs.metaworld import _env_classes

    fast = build_sim(skill, 3)
    stock = _env_classes()[f"{skill}-v3-goal-observable"](seed=3)
    assert "touching_object" in vars(fast) and "touching_object" not in vars(stock)
    expert = ENV_POLICY_MAP[f"{skill}-v3"]()
    obs_f, _ = fast.reset()
    obs_s, _ = stock.reset()
    obj = fast.data.geom("objGeom").id
    touching = 0
    for _ in range(120):
        a = expert.get_action(obs_f)
        obs_f, r_f, _, _, info_f = fast.step(a)
        obs_s, r_s, _, _, info_s = stock.step(a)
        np.testing.assert_array_equal(obs_f, obs_s)
        assert r_f == r_s and info_f == info_s
        ours = fast.touching_object(obj)
        assert ours == SawyerXYZEnv.touching_object(fast, obj)
        touching += ours
    assert 20 < touching < 120  # the episode grasps the object, and not from the first step
    fast.close()
    stock.close()
