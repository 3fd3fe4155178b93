"""Audit engine overhead: episodes/s of the engine vs the bare batched rollout loop, same policy, one run.

  bare    run_lockstep directly over fresh Meta-World envs (one batched policy call per step)
  engine  the same episodes through the audit engine: condition hashing, store lookups, one
          SQLite commit per episode, env cache, in-process executor (the no-edit baseline)
  engine, edited   the same again for a -tau_i condition (apply in place + exact revert)

Both loops build their envs from a fresh backend, use theta_goal of the embedded bank and the
same torch thread count; the engine writes each run into a fresh store. Runs alternate
(bare, engine, edited, bare, ...) and the median of --repeat runs is reported.

Usage: python benchmarks/bench_engine.py [--tiny] [--skills 10] [--inits 10] [--repeat 3] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from tvaudit.audit.runtimes import checkpoint_runtime
from tvaudit.audit.sources import open_bank
from tvaudit.rollout.lockstep import run_lockstep
from tvaudit.rollout.conditions import FileHasher, make_condition
from tvaudit.rollout.engine import Engine, Request
from tvaudit.rollout.executors import LocalExecutor
from tvaudit.rollout.runtime import RuntimeSpec
from tvaudit.rollout.store import ResultsStore
from tvaudit.vectors.spec import parse_spec


def bare(goal: Path, suite: str, skills: list[str], inits: int) -> tuple[int, float, int]:
    runtime = checkpoint_runtime("metaworld", suite, str(goal))
    t = time.perf_counter()
    envs = [runtime.backend.make_env(suite, s, i) for s in skills for i in range(inits)]
    instr = [runtime.suite.skill(e.skill).instruction for e in envs]
    out = run_lockstep(envs, runtime.policy, instr, runtime.suite.max_steps)
    dt = time.perf_counter() - t
    for e in envs:
        e.close()
    return len(out), dt, sum(o.steps for o in out)


def engine(goal: Path, suite: str, skills: list[str], inits: int, vector: Path | None) -> tuple[int, float, int]:
    spec = RuntimeSpec("tvaudit.audit.runtimes:checkpoint_runtime", {"backend": "metaworld", "suite": suite,
                                                                      "goal": str(goal)})
    runtime = spec.build()
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        store = ResultsStore(Path(tmp) / "store.sqlite")
        edit = None if vector is None else parse_spec({"op": "negate", "vectors": [str(vector)], "alpha": 1.0})
        cond = make_condition("bench", edit, runtime.identity, FileHasher(store))
        Engine(store, LocalExecutor(spec, store.path, runtime), batch_episodes=len(skills) * inits).run(
            [Request(cond, tuple(skills), tuple(range(inits)))])
        dt = time.perf_counter() - t
        eps = store.episodes()
        store.close()
    return len(eps), dt, sum(e.steps for e in eps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="use the tiny bank (builds in seconds)")
    ap.add_argument("--suite", default="mt10")
    ap.add_argument("--skills", type=int, default=10)
    ap.add_argument("--inits", type=int, default=10)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)  # this script's own process: both loops run under the same setting
    bank = open_bank(a.suite, "tiny" if a.tiny else "default")
    skills = bank.skills[: a.skills]
    vector = bank.vectors[skills[0]]
    runs: dict[str, list[tuple[int, float, int]]] = {"bare": [], "engine": [], "engine, edited": []}
    bare(bank.goal, a.suite, skills, 1)  # warm imports, embeddings and simulator caches for both
    for _ in range(a.repeat):
        runs["bare"].append(bare(bank.goal, a.suite, skills, a.inits))
        runs["engine"].append(engine(bank.goal, a.suite, skills, a.inits, None))
        runs["engine, edited"].append(engine(bank.goal, a.suite, skills, a.inits, vector))
    print(f"bank {bank.root.name}, {len(skills)} skills x {a.inits} init indices = {len(skills) * a.inits} "
          f"episodes per run, {a.repeat} runs, torch threads {a.threads}")
    base = statistics.median(n / dt for n, dt, _ in runs["bare"])
    print(f"{'loop':<16} {'episodes/s':>10} {'steps/s':>9} {'vs bare':>8}")
    for name, rs in runs.items():
        eps = statistics.median(n / dt for n, dt, _ in rs)
        steps = statistics.median(s / dt for _, dt, s in rs)
        print(f"{name:<16} {eps:>10.2f} {steps:>9.0f} {eps / base:>7.2f}x")


if __name__ == "__main__":
    main()
