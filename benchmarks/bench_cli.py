"""Wall time of the CLI's start-up: `tvaudit -h`, `--version` and a few commands' help, each a fresh process,
next to the import of the libraries the start-up avoids (torch, scipy, statsmodels, matplotlib).

With `--baseline-src DIR` (the `src` of another checkout, e.g. a clone of an older commit) the same commands also
run with that tree first on PYTHONPATH, alternating with this one, and the ratio of the medians is printed.

    python benchmarks/bench_cli.py [--repeats 5] [--baseline-src CLONE/src]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

COMMANDS = (["-h"], ["--version"], ["audit", "-h"], ["study", "-h"], ["summarize", "-h"])
TVAUDIT = [sys.executable, "-c", "from tvaudit.cli import main; main()"]
HEAVY = [sys.executable, "-c", "import torch, scipy.stats, statsmodels.stats.proportion, matplotlib.figure"]


def wall(argv: list[str], src: str | None) -> float:
    env = dict(os.environ)
    if src:
        env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    t0 = time.perf_counter()
    subprocess.run(argv, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--baseline-src", help="src directory of the tree to compare with")
    args = ap.parse_args()
    trees = [None] + ([args.baseline_src] if args.baseline_src else [])
    heavy = statistics.median(wall(HEAVY, None) for _ in range(args.repeats))
    print(f"import torch, scipy.stats, statsmodels, matplotlib: {heavy:.2f} s (median of {args.repeats})")
    print(f"{'command':<24}{'this tree, s':>14}" + (f"{'baseline, s':>14}{'this / baseline':>18}" if args.baseline_src else ""))
    for cmd in COMMANDS:
        times: dict[str | None, list[float]] = {t: [] for t in trees}
        for _ in range(args.repeats):
            for t in trees:  # alternating, so a noisy minute hits both
                times[t].append(wall([*TVAUDIT, *cmd], t))
        ours = statistics.median(times[None])
        line = f"{'tvaudit ' + ' '.join(cmd):<24}{ours:>14.2f}"
        if args.baseline_src:
            base = statistics.median(times[args.baseline_src])
            line += f"{base:>14.2f}{ours / base:>17.2f}x"
        print(line)


if __name__ == "__main__":
    main()
