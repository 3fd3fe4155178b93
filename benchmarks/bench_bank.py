"""Closed-loop throughput of theta_goal vs the scripted experts on the same batched lockstep envs.

Both policies run one episode on every (skill, init index) of the suite in ONE lockstep batch
(one batched policy call per step), on the same fixed init states, at the suite's step limit.
Throughput = env steps per second of wall time, policy inference included. Prints the ratio
goal / expert (target >= 0.7) and the bank's recorded build time.

    python benchmarks/bench_bank.py --head l1 [--indices 0-19] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch

from tvaudit.bank import load_bank
from tvaudit.rollout.lockstep import run_lockstep
from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.training.demos import ScriptedExpertPolicy


def throughput(backend, suite, policy, pairs) -> tuple[float, int, float, float]:
    envs = [backend.make_env(suite.name, skill, k) for skill, k in pairs]
    for env in envs:  # build the simulators outside the timed region (both policies get warm envs)
        env.reset()
    t0 = time.perf_counter()
    out = run_lockstep(envs, policy, [suite.skill(s).instruction for s, _ in pairs], suite.max_steps)
    wall = time.perf_counter() - t0
    for env in envs:
        env.close()
    steps = sum(o.steps for o in out)
    return steps / wall, steps, wall, sum(o.success for o in out) / len(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--suite", default="mt10")
    ap.add_argument("--head", default="l1")
    ap.add_argument("--indices", default="0-19")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    lo, hi = (int(x) for x in args.indices.split("-"))
    bank = load_bank(suite=args.suite, head=args.head)
    backend = MetaWorldBackend()
    suite = backend.suite(args.suite)
    pairs = [(s, k) for s in bank.skills for k in range(lo, hi + 1)]
    goal = bank.policy("goal")
    goal.predict({"state": torch.zeros(1, 39).numpy()}, [suite.skill(bank.skills[0]).instruction])  # load embeddings
    expert = ScriptedExpertPolicy(suite)
    res = {}
    for name, policy in (("expert", expert), ("goal", goal), ("expert_again", expert)):
        sps, steps, wall, sr = throughput(backend, suite, policy, pairs)
        res[name] = {"steps_per_s": round(sps, 1), "steps": steps, "wall_s": round(wall, 2), "success": round(sr, 3)}
        print(f"{name:13s} {sps:8.1f} env steps/s  ({steps} steps in {wall:.1f}s, success {sr:.3f})", flush=True)
    expert_sps = (res["expert"]["steps_per_s"] + res["expert_again"]["steps_per_s"]) / 2
    ratio = res["goal"]["steps_per_s"] / expert_sps
    print(f"throughput ratio goal / scripted expert: {ratio:.2f} (target >= 0.7); "
          f"{len(pairs)} envs in lockstep, torch threads {torch.get_num_threads()}, load avg {os.getloadavg()[0]:.1f}")
    print(f"bank build time (manifest): {bank.manifest['timing_s']['total']:.0f}s")
    print(json.dumps({"ratio": round(ratio, 3), **res}))


if __name__ == "__main__":
    main()
