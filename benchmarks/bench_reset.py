"""Meta-World resets: run (stock) vs put back from the snapshot of the first reset (envs.metaworld_reset).

Two backends, one without snapshots (`reset_snapshots=0`) and one with them, in alternating repeats:
- resets alone: every mt10 skill at init indices 0-19, each reset once more after its first;
- an audit's shape: lockstep rounds of the scripted experts (one batch of the 200 mt10 episodes per round,
  as an audit rolls out one condition after another); round 1 builds the sims and takes each first reset,
  later rounds reset the same initial states again. Their outcomes (success, steps) must be equal.

    python benchmarks/bench_reset.py [--rounds 3] [--repeat 2]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.envs.metaworld_suites import MT10
from tvaudit.rollout.lockstep import run_lockstep
from tvaudit.training.demos import ScriptedExpertPolicy

INITS = range(20)


def resets(backend: MetaWorldBackend) -> tuple[float, list[np.ndarray]]:
    """Seconds for one more reset of every (skill, init) after its first; the observations they give."""
    envs = [backend.make_env("mt10", skill, k) for skill in MT10 for k in INITS]
    for env in envs:
        env.reset()
    t0 = time.perf_counter()
    for env in envs:
        env.reset()
    seconds = time.perf_counter() - t0
    obs = [env.observe()["state"] for env in envs]
    for env in envs:
        env.close()
    return seconds, obs


def rounds(backend: MetaWorldBackend, n: int) -> tuple[list[float], list[list[tuple[bool, int]]]]:
    suite = backend.suite("mt10")
    policy = ScriptedExpertPolicy(suite)
    pairs = [(skill, k) for skill in MT10 for k in INITS]
    walls, outcomes = [], []
    for _ in range(n):
        envs = [backend.make_env("mt10", skill, k) for skill, k in pairs]
        t0 = time.perf_counter()
        out = run_lockstep(envs, policy, [suite.skill(s).instruction for s, _ in pairs], suite.max_steps)
        walls.append(time.perf_counter() - t0)
        outcomes.append([(o.success, o.steps) for o in out])
        for env in envs:
            env.close()
    return walls, outcomes


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    modes = {"run": 0, "snapshot": 512}
    best_reset = {m: float("inf") for m in modes}
    best_rounds: dict[str, list[float]] = {}
    reference_obs, reference_out = None, None
    for _ in range(args.repeat):
        for mode, snapshots in modes.items():  # a fresh backend per repeat: its first round builds every sim
            seconds, obs = resets(MetaWorldBackend(reset_snapshots=snapshots))
            reference_obs = reference_obs or obs
            assert all(np.array_equal(a, b) for a, b in zip(obs, reference_obs)), f"{mode}: other observations"
            best_reset[mode] = min(best_reset[mode], seconds)
            walls, outcomes = rounds(MetaWorldBackend(reset_snapshots=snapshots), args.rounds)
            reference_out = reference_out or outcomes[0]
            assert all(o == reference_out for o in outcomes), f"{mode}: other outcomes"
            best_rounds[mode] = [min(a, b) for a, b in zip(best_rounds.get(mode, walls), walls)]
    n = len(MT10) * len(INITS)
    steps = sum(s for _, s in reference_out)
    print(f"resets of {n} initial states (best of {args.repeat}):")
    for mode in modes:
        print(f"  {mode:9s} {1e3 * best_reset[mode] / n:7.3f} ms per reset")
    print(f"  snapshot / run: {best_reset['snapshot'] / best_reset['run']:.3f}x")
    print(f"lockstep rounds of {n} scripted-expert episodes ({steps} steps each round; best of {args.repeat}):")
    for mode in modes:
        print(f"  {mode:9s} " + "  ".join(f"round {i + 1}: {w:6.2f} s" for i, w in enumerate(best_rounds[mode])))
    later = {m: sum(best_rounds[m][1:]) for m in modes}
    print(f"  rounds 2-{args.rounds}, snapshot / run: {later['snapshot'] / later['run']:.3f}x; "
          f"round 1: {best_rounds['snapshot'][0] / best_rounds['run'][0]:.3f}x")


if __name__ == "__main__":
    main()
