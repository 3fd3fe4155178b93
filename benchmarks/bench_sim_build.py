"""Building a lockstep batch of Meta-World simulators: each with its own model copy vs the backend's shared model.

A theta_goal DAgger round holds 40 sims of every mt10 skill at once (400). Each mode builds and resets such a
batch in a fresh spawned process (so no mode inherits the other's memory); the modes alternate over the
repeats. Reported per mode: the best repeat's wall seconds, and that process's system seconds, minor page faults
and peak RSS (`resource.getrusage`).

    python benchmarks/bench_sim_build.py [--per-skill 40] [--repeat 2]
"""

from __future__ import annotations

import argparse
import multiprocessing
import resource
import time
import warnings


def build(mode: str, per_skill: int) -> dict:
    warnings.simplefilter("ignore")
    from tvaudit.envs.metaworld import MetaWorldBackend
    from tvaudit.envs.metaworld_sim import build_sim
    from tvaudit.envs.metaworld_suites import MT10

    backend = MetaWorldBackend()
    for skill in MT10:  # compile every XML first: the batch below copies or shares the compiled models
        backend.make_env("mt10", skill, 0).reset()
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    held = []
    for skill in MT10:
        for k in range(per_skill):
            sim = build_sim(skill, k) if mode == "own copy" else backend.make_env("mt10", skill, k)
            sim.reset()
            held.append(sim)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    return {"wall": time.perf_counter() - t0, "sys": r1.ru_stime - r0.ru_stime, "faults": r1.ru_minflt - r0.ru_minflt,
            "rss_gb": r1.ru_maxrss / 1e6, "sims": len(held)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--per-skill", type=int, default=40)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    ctx = multiprocessing.get_context("spawn")
    best: dict[str, dict] = {}
    with ctx.Pool(1, maxtasksperchild=1) as pool:  # a fresh process for every build
        for _ in range(args.repeat):
            for mode in ("own copy", "shared model"):
                r = pool.apply(build, (mode, args.per_skill))
                if mode not in best or r["wall"] < best[mode]["wall"]:
                    best[mode] = r
    print(f"{'mode':14s} {'sims':>5s} {'wall s':>8s} {'sys s':>7s} {'minor faults':>13s} {'peak RSS GB':>12s}")
    for mode, r in best.items():
        print(f"{mode:14s} {r['sims']:5d} {r['wall']:8.2f} {r['sys']:7.2f} {r['faults']:13d} {r['rss_gb']:12.2f}")
    own, shared = best["own copy"], best["shared model"]
    print(f"shared / own: wall {shared['wall'] / own['wall']:.2f}x, faults {shared['faults'] / own['faults']:.3f}x, "
          f"peak RSS {shared['rss_gb'] / own['rss_gb']:.2f}x")


if __name__ == "__main__":
    main()
