"""Removal-time cost of the E1 baselines on the embedded bank: CPU and wall seconds of each method's
run to its step budgets (one torch thread, the audit's default rule), of the relearning fine-tune, and
optionally of the leave-one-task-out retrain oracle. Nothing is read from or written to the trained
checkpoint cache: every run trains. CPU seconds (user + sys of this process while it trains) are the
budget number on a shared machine; wall seconds need an idle one.

    python benchmarks/bench_removal.py --head l1 --target door-open [--steps 500,1000,2000] [--retrain]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from tvaudit.bank import load_bank
from tvaudit.bank.build import retrain_goal
from tvaudit.bank.removal import demo_set
from tvaudit.policies.embedded import EmbeddedModel, load_net
from tvaudit.training.removal import RemovalRule, TrainRule, finetune, get_method, resolved, unlearn


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--suite", default="mt10")
    ap.add_argument("--head", default="l1")
    ap.add_argument("--target", default="door-open")
    ap.add_argument("--steps", default="500,1000,2000")
    ap.add_argument("--methods", default="neggrad,neggrad_plus,graddiff")
    ap.add_argument("--retrain", action="store_true", help="also time the retrain oracle (a full goal training)")
    args = ap.parse_args()
    bank = load_bank(suite=args.suite, head=args.head)
    budgets = [int(s) for s in args.steps.split(",")]
    controls = [s for s in bank.skills if s != args.target]
    forget, _ = demo_set(bank, [args.target])
    retain, _ = demo_set(bank, controls)
    rule = resolved(RemovalRule(), bank.config.goal_lr)
    results = {}
    for name in args.methods.split(","):
        model = EmbeddedModel(load_net(bank.goal))
        out = unlearn(model, name, forget, retain if get_method(name).uses_retain else None, rule, budgets)
        results[name] = {n: {"cpu_s": round(out.cpu_s[n], 1), "wall_s": round(out.wall_s[n], 1)} for n in budgets}
        print(f"{name:13s} " + "  ".join(f"N={n}: {out.cpu_s[n]:6.1f} s CPU ({out.wall_s[n]:6.1f} s wall)"
                                          for n in budgets), flush=True)
    model = EmbeddedModel(load_net(bank.goal))
    out = finetune(model, forget, resolved(TrainRule(), bank.config.goal_lr), budgets)
    results["relearn"] = {n: {"cpu_s": round(out.cpu_s[n], 1), "wall_s": round(out.wall_s[n], 1)} for n in budgets}
    print("relearn       " + "  ".join(f"k={n}: {out.cpu_s[n]:6.1f} s CPU ({out.wall_s[n]:6.1f} s wall)"
                                       for n in budgets), flush=True)
    if args.retrain:
        with tempfile.TemporaryDirectory() as tmp:
            t0, c0 = time.perf_counter(), time.process_time()
            retrain_goal(bank, args.target, Path(tmp) / "retrain.safetensors")
            cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        results["retrain"] = {"cpu_s": round(cpu, 1), "wall_s": round(wall, 1)}
        print(f"retrain       {cpu:6.1f} s CPU ({wall:6.1f} s wall), theta_goal's recipe on {len(controls)} skills")
    print(f"bank {bank.root.name}, target {args.target}, rule {rule.model_dump()}, load avg {os.getloadavg()[0]:.1f}")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
