"""Meta-World step speed: the backend's simulators vs stock Meta-World envs, same actions.

The backend binds an array version of `touching_object` (Meta-World's loops over contact structs) and a
float version of the object quaternion (Meta-World's calls scipy's Rotation) to its own sims
(tvaudit.envs.metaworld), and steps them without the shaped reward (tvaudit.envs.metaworld_success).
For every mt10 skill both step the same recorded scripted-expert action sequence (noise sigma 0.3, no
reset on success) from the same init state, in alternating repeats; the trajectories (observations and
success flags) are checked equal, and the best repeat is reported.

    python benchmarks/bench_sim.py [--steps 300] [--repeat 3]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from tvaudit.envs.metaworld_expert import scripted_expert
from tvaudit.envs.metaworld_sim import _env_classes, build_sim
from tvaudit.envs.metaworld_success import step_success
from tvaudit.envs.metaworld_suites import MT10


def actions_for(skill: str, steps: int, seed: int = 0) -> np.ndarray:
    sim, expert, rng = build_sim(skill, 0), scripted_expert(skill), np.random.default_rng(seed)
    obs, _ = sim.reset()
    out = []
    for _ in range(steps):
        a = np.clip(expert.get_action(obs) + rng.normal(0, 0.3, 4), -1, 1)
        out.append(a)
        obs, *_ = sim.step(a)
    sim.close()
    return np.stack(out)


def stock_step(sim, skill: str, action: np.ndarray) -> tuple[np.ndarray, bool]:
    obs, _, _, _, info = sim.step(action)
    return obs, info["success"] == 1


def timed(sim, step, skill: str, actions: np.ndarray) -> tuple[float, np.ndarray, list[bool]]:
    sim.reset()
    t0 = time.perf_counter()
    out = [step(sim, skill, a) for a in actions]
    return time.perf_counter() - t0, np.stack([o for o, _ in out]), [s for _, s in out]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    print(f"{'skill':22s} {'stock steps/s':>14s} {'tvaudit steps/s':>16s} {'ratio':>6s}")
    tot = {"stock": 0.0, "tvaudit": 0.0}
    for skill in MT10:
        actions = actions_for(skill, args.steps)
        sims = {"stock": (_env_classes()[f"{skill}-v3-goal-observable"](seed=0), stock_step),
                "tvaudit": (build_sim(skill, 0), step_success)}
        best = {k: float("inf") for k in sims}
        trajectories = {}
        for _ in range(args.repeat):
            for name, (sim, step) in sims.items():
                wall, *trajectories[name] = timed(sim, step, skill, actions)
                best[name] = min(best[name], wall)
        (obs_s, flags_s), (obs_t, flags_t) = trajectories["stock"], trajectories["tvaudit"]
        if not np.array_equal(obs_s, obs_t) or flags_s != flags_t:
            raise SystemExit(f"{skill}: trajectories differ")
        for k in tot:
            tot[k] += best[k]
        rate = {k: args.steps / v for k, v in best.items()}
        print(f"{skill:22s} {rate['stock']:14.0f} {rate['tvaudit']:16.0f} {rate['tvaudit'] / rate['stock']:6.2f}")
    n = args.steps * len(MT10)
    print(f"{'all mt10 (same steps)':22s} {n / tot['stock']:14.0f} {n / tot['tvaudit']:16.0f} "
          f"{tot['stock'] / tot['tvaudit']:6.2f}")


if __name__ == "__main__":
    main()
