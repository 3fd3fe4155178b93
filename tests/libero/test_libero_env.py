"""The LIBERO backend on the real suites (slow: each simulator takes seconds to build)."""

from __future__ import annotations

import numpy as np
import pytest
from libero_tiny import IMAGE, RENDER, TinyLiberoPolicy
from test_documented_plan import GOAL_SKILLS

from tvaudit.envs.libero import AGENTVIEW, MAX_STEPS, NOOP, PROPRIO, WAIT_STEPS, WRIST, LiberoBackend
from tvaudit.rollout.lockstep import run_lockstep
from tvaudit.errors import TvauditError
from tvaudit.policies.client import RemotePolicy
from tvaudit.policies.server import PolicyServer

pytestmark = pytest.mark.slow
GOAL_T0 = "open_the_middle_drawer_of_the_cabinet"


@pytest.mark.parametrize("suite", sorted(MAX_STEPS))
def test_each_suite_builds_an_env_from_its_init_states(backend, suite):
    s = backend.suite(suite)
    assert len(s.skills) == 10 and s.max_steps == (12 if suite == "libero_goal" else MAX_STEPS[suite])
    assert all(sk.instruction and sk.name for sk in s.skills)
    states = backend.init_states(suite, s.names[0])
    assert states.shape[0] == 50 and states.ndim == 2
    env = backend.make_env(suite, s.names[-1], 49)
    env.reset()
    obs = env.observe()
    assert {k: (v.shape, v.dtype) for k, v in obs.items()} == {
        AGENTVIEW: ((IMAGE, IMAGE, 3), np.uint8), WRIST: ((IMAGE, IMAGE, 3), np.uint8), PROPRIO: ((8,), np.float32)}
    assert obs[AGENTVIEW].std() > 5  # a rendered scene, not a blank frame
    assert env.step(np.zeros(7)) is False
    env.close()


def test_render_shows_what_the_policy_sees(backend):
    from PIL import Image

    env = backend.make_env("libero_goal", GOAL_T0, 2)
    env.reset()
    frame = env.render(RENDER)
    assert frame.shape == (RENDER, RENDER, 3) and frame.dtype == np.uint8
    seen = env.observe()[AGENTVIEW]  # rendered at RENDER, flipped, resized to IMAGE: the same frame, resized
    np.testing.assert_array_equal(np.asarray(Image.fromarray(frame).resize((IMAGE, IMAGE), Image.LANCZOS)), seen)
    np.testing.assert_array_equal(env.render(RENDER), frame)  # rendering reads the state, never changes it
    env.close()
    assert env.render(RENDER) is None  # the episode's simulator is back in the pool


def test_goal_suite_task_order_and_bad_indices(backend):
    s = backend.suite("libero_goal")
    assert s.names == GOAL_SKILLS and s.skills[0].instruction == "open the middle drawer of the cabinet"
    with pytest.raises(TvauditError, match=r"init index must be an integer in 0..49"):
        backend.make_env("libero_goal", GOAL_T0, 50)
    with pytest.raises(TvauditError, match="unknown skill 'fly'"):
        backend.make_env("libero_goal", "fly", 0)


class Spy:
    """Wraps a simulator and records what the env does to it."""

    def __init__(self, sim):
        self.sim_, self.calls = sim, []

    def __getattr__(self, name):
        return getattr(self.sim_, name)

    def reset(self):
        self.calls.append(("reset",))
        return self.sim_.reset()

    def set_init_state(self, state):
        self.calls.append(("set_init_state", np.array(state)))
        return self.sim_.set_init_state(state)

    def step(self, action):
        self.calls.append(("step", np.array(action)))
        return self.sim_.step(action)


def test_reset_loads_init_state_k_then_waits_ten_noops(backend):
    env = backend.make_env("libero_goal", GOAL_T0, 3)
    env.reset()
    env._sim = spy = Spy(env._sim)
    env.reset()
    kinds = [c[0] for c in spy.calls]
    assert kinds == ["reset", "set_init_state"] + ["step"] * WAIT_STEPS
    np.testing.assert_array_equal(spy.calls[1][1], backend.init_states("libero_goal", GOAL_T0)[3])
    for c in spy.calls[2:]:
        np.testing.assert_array_equal(c[1], NOOP)
    # the wait steps moved the sim on from the init state (objects settle), like in the reference loop
    after = spy.sim_.get_sim_state()
    assert after.shape[0] == backend.init_states("libero_goal", GOAL_T0).shape[1]
    env._sim = spy.sim_
    env.close()


def test_fixture_layout_does_not_depend_on_what_ran_before(backend):
    """LIBERO re-samples fixture placement (model.body_pos) on reset; the backend seeds it per episode."""
    env = backend.make_env("libero_goal", GOAL_T0, 1)
    layouts = []
    for k, action in ((1, [0.3, -0.2, 0.1, 0, 0, 0, 1.0]), (7, [-0.5, 0.5, -0.3, 0.1, 0.2, 0, -1.0]), (1, None)):
        env.init_index = k
        env.reset()
        layouts.append(np.array(env._sim.sim.model.body_pos))
        for _ in range(5 if action else 0):
            env.step(np.array(action))
    np.testing.assert_array_equal(layouts[0], layouts[1])
    np.testing.assert_array_equal(layouts[0], layouts[2])
    state = np.random.get_state()
    env.reset()  # and the global numpy RNG is left as it was
    assert all(np.array_equal(x, y) for x, y in zip(state[1:3], np.random.get_state()[1:3], strict=True))
    env.close()


def test_same_init_and_actions_replay_bitwise_whatever_ran_before(backend):
    """Paired comparisons need it: the gripper's integrated command and the fixture layout are reset."""
    env = backend.make_env("libero_goal", GOAL_T0, 1)

    def episode(k, action, steps):
        env.init_index = k
        env.reset()
        for _ in range(steps):
            env.step(np.array(action))
        return env.observe()

    probe = ([0.3, -0.2, 0.1, 0, 0, 0.05, 1.0], 6)  # ends with the gripper closing
    first = episode(1, *probe)
    episode(7, [-0.5, 0.5, -0.3, 0.1, 0.2, 0, 1.0], 9)
    again = episode(1, *probe)
    for k in first:
        np.testing.assert_array_equal(first[k], again[k])
    env.close()


def test_opening_the_middle_drawer_is_a_success(backend):
    env = backend.make_env("libero_goal", GOAL_T0, 0)
    env.reset()
    assert env.step(NOOP) is False
    sim = env._sim.sim
    adr = sim.model.get_joint_qpos_addr("wooden_cabinet_1_middle_level")
    sim.data.qpos[adr] = sim.model.jnt_range[sim.model.joint_name2id("wooden_cabinet_1_middle_level")][0]  # fully open
    sim.forward()
    assert env.step(NOOP) is True
    env.close()


def test_step_limit_and_render_once_per_chunk(backend):
    policy = TinyLiberoPolicy(seed=1)
    envs = [backend.make_env("libero_goal", GOAL_T0, k) for k in (0, 1)]
    observed = []
    for env in envs:
        real = env.observe
        env.observe = lambda real=real: observed.append(1) or real()
    limit = backend.suite("libero_goal").max_steps
    outcomes = run_lockstep(envs, policy, ["open the middle drawer of the cabinet"] * 2, limit)
    assert [(o.success, o.steps, o.error) for o in outcomes] == [(False, 12, None)] * 2
    assert len(observed) == 2 * (limit // policy.chunk_size)  # one render per env per action chunk
    for env in envs:  # an ended episode gave its simulator back
        with pytest.raises(TvauditError, match="after the episode ended"):
            env.step(np.zeros(7))
        env.close()


def test_idle_simulators_are_bounded():
    b = LiberoBackend(image_size=IMAGE, render_size=RENDER, max_steps={"libero_goal": 1}, max_idle=1)
    envs = [b.make_env("libero_goal", GOAL_T0, k) for k in (0, 1)]
    for env in envs:
        env.reset()
    assert b.idle_simulators == 0  # both episodes hold one
    for env in envs:
        env.step(NOOP)  # the step limit (1) ends each episode
    assert b.idle_simulators == 1  # the older one was closed
    envs[0].reset()  # reuses the idle simulator
    assert b.idle_simulators == 0
    b.close()


def test_a_served_policy_drives_libero_and_edits_revert_exactly(backend):
    """Server + client over short LIBERO episodes; an in-place edit changes the actions, revert restores them."""

    class BiasEdit:
        def __init__(self, policy, spec):
            self.t = policy.weights()["bias"]
            self.saved = self.t.detach().clone()
            self.t.data.add_(float(spec["delta"]))

        def revert(self):
            self.t.data.copy_(self.saved)

    class Recording:
        """The remote policy, with every batch it was asked about kept for replay."""

        def __init__(self, policy):
            self.policy, self.calls = policy, []
            self.chunk_size = policy.chunk_size

        def reset(self, seeds=None):
            self.policy.reset(seeds)

        def predict(self, obs, instructions, slots=None):
            actions = self.policy.predict(obs, instructions, slots)
            self.calls.append((obs, list(instructions), actions))
            return actions

    local = TinyLiberoPolicy(seed=5)
    with PolicyServer(TinyLiberoPolicy(seed=5), editor=BiasEdit) as server:
        remote = RemotePolicy(server.url, timeout=30)
        assert remote.chunk_size == 4 and remote.obs_spec[AGENTVIEW].shape == (IMAGE, IMAGE, 3)
        envs = [backend.make_env("libero_goal", GOAL_T0, k) for k in (0, 2)]
        rec = Recording(remote)
        outcomes = run_lockstep(envs, rec, ["open the middle drawer of the cabinet"] * 2, 8)
        assert [(o.success, o.steps, o.error) for o in outcomes] == [(False, 8, None)] * 2
        assert len(rec.calls) == 2 and rec.calls[0][0][AGENTVIEW].shape == (2, IMAGE, IMAGE, 3)
        for obs, instructions, actions in rec.calls:
            assert actions.tobytes() == local.predict(obs, instructions).tobytes()  # remote == local, bitwise
        handle = remote.apply_edit({"delta": 2.0})
        for obs, instructions, actions in rec.calls:
            assert not np.array_equal(remote.predict(obs, instructions), actions)
        handle.revert()
        for obs, instructions, actions in rec.calls:
            assert remote.predict(obs, instructions).tobytes() == actions.tobytes()
        for e in envs:
            e.close()
