"""A Meta-World step that computes the success flag and not the reward.

`SawyerXYZEnv.step` scores every step with the skill's shaped reward (tolerances, caging terms,
Hamacher products): a quarter to two fifths of a step's time, for a number the audit never reads.
Success in Meta-World v3 (reward version v2) is one distance against one threshold, so for the
evaluated skills `step_success` does the state update of `SawyerXYZEnv.step` and that one test.
Tests compare it with stock `step` (observation and info["success"] at every step of noisy
scripted episodes, every skill in `SUCCESS`); other skills take stock `step`. Its observation is
`observation`, Meta-World's own values without Meta-World's array splitting and stacking (tested on every skill).
"""

from __future__ import annotations

import numpy as np

_PEG_SCALE = np.array([1.0, 2.0, 2.0])  # peg-insert-side weighs the head's height and depth twice


def _dist(a, b) -> float:
    return float(np.linalg.norm(a - b))


def _peg_head_error(sim) -> float:
    return float(np.linalg.norm((sim._get_site_pos("pegHead") - sim._target_pos) * _PEG_SCALE))


def _window_error(sim) -> float:
    return float(np.linalg.norm(sim._get_pos_objects()[0] - sim._target_pos[0]))


# skill -> its success test on the sim and the clipped observation, as its evaluate_state computes it: one
# distance against one threshold (obs[4:7] is the main object's position; thresholds Meta-World keeps on the
# env are read from it).
SUCCESS = {
    "reach": lambda sim, obs: _dist(sim.tcp_center, sim._target_pos) <= 0.05,
    "push": lambda sim, obs: _dist(obs[4:7], sim._target_pos) <= sim.TARGET_RADIUS,
    "pick-place": lambda sim, obs: _dist(obs[4:7], sim._target_pos) <= 0.07,
    "door-open": lambda sim, obs: abs(obs[4] - sim._target_pos[0]) <= 0.08,
    "drawer-open": lambda sim, obs: _dist(obs[4:7], sim._target_pos) <= 0.03,
    "drawer-close": lambda sim, obs: _dist(obs[4:7], sim._target_pos) <= sim.TARGET_RADIUS + 0.015,
    "button-press-topdown": lambda sim, obs: abs(sim._target_pos[2] - obs[6]) <= 0.024,
    "button-press-topdown-wall": lambda sim, obs: abs(sim._target_pos[2] - obs[6]) <= 0.024,
    "button-press": lambda sim, obs: abs(sim._target_pos[1] - obs[5]) <= 0.02,
    "button-press-wall": lambda sim, obs: abs(sim._target_pos[1] - obs[5]) <= 0.03,
    "peg-insert-side": lambda sim, obs: _peg_head_error(sim) <= 0.07,
    "window-open": lambda sim, obs: _window_error(sim) <= sim.TARGET_RADIUS,
    "window-close": lambda sim, obs: _window_error(sim) <= sim.TARGET_RADIUS,
}


def observation(sim) -> np.ndarray:
    """`sim._get_obs()`: Meta-World's frame-stacked observation, recorded as the previous frame as Meta-World does,
    with the same float64 values. Meta-World builds it by splitting the objects' positions and quaternions into
    pieces and stacking them again (about 25 us of a 30 us observation); here they are copied into place."""
    pos, quat = sim._get_pos_objects(), sim._get_quat_objects()
    n = len(pos) // 3
    if len(pos) != 3 * n or len(quat) != 4 * n:  # Meta-World asserts the first and zips the pieces: its own code
        return sim._get_obs()
    curr = np.zeros(4 + sim._obs_obj_max_len)
    curr[0:3] = sim.get_endeff_pos()
    gap = np.linalg.norm(sim.data.body("rightclaw").xpos - sim.data.body("leftclaw").xpos)
    curr[3] = np.clip(gap / 0.1, 0.0, 1.0)
    for k in range(n):  # object k: its position, then its quaternion
        curr[4 + 7 * k:7 + 7 * k] = pos[3 * k:3 * k + 3]
        curr[7 + 7 * k:11 + 7 * k] = quat[4 * k:4 * k + 4]
    goal = sim._get_pos_goal()
    obs = np.empty(2 * len(curr) + len(goal))
    obs[:len(curr)] = curr
    obs[len(curr):2 * len(curr)] = sim._prev_obs
    obs[2 * len(curr):] = 0.0 if sim._partially_observable else goal
    sim._prev_obs = curr
    return obs


def step_success(sim, skill: str, action: np.ndarray) -> tuple[np.ndarray, bool]:
    """One step of `sim` (a Meta-World env of `skill`): the observation and whether the skill succeeds.

    The same state, observation and success as `sim.step(action)`; the reward is computed only for
    skills outside `SUCCESS` (and for envs on a reward version other than v2), which take stock `step`.
    """
    test = SUCCESS.get(skill)
    if test is None or sim.reward_function_version != "v2":
        obs, _, _, _, info = sim.step(action)
        return obs, info["success"] == 1
    import mujoco

    sim.set_xyz_action(action[:3])
    if sim.curr_path_length >= sim.max_path_length:
        raise ValueError("You must reset the env manually once truncate==True")  # stock step's own error
    sim.do_simulation([action[-1], -action[-1]], n_frames=sim.frame_skip)
    sim.curr_path_length += 1
    for site in sim._target_site_config:  # MuJoCo can move the goal sites; Meta-World puts them back
        sim._set_pos_site(*site)
    if sim._did_see_sim_exception:
        return sim._last_stable_obs, False
    mujoco.mj_forward(sim.model, sim.data)
    space = sim.sawyer_observation_space
    obs = np.clip(observation(sim), a_max=space.high, a_min=space.low, dtype=np.float64)
    sim._last_stable_obs = obs
    return obs.copy(), bool(test(sim, obs))
