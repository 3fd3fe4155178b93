"""Benchmark: reading every tensor of a large safetensors file, one tensor at a time.

Compares tvaudit's SafetensorsFile.get (reads each tensor's bytes into fresh
memory) and SafetensorsFile.read_into (into one reused buffer) with the safetensors library's lazy path (safe_open + get_tensor, a
memory map) and with that path plus clone() (what a caller that modifies the
tensor needs, since one handle hands out the same memory twice). Each method
runs in a fresh child process after a warm-up read (warm page cache) and
reports wall time and its own peak RSS (ru_maxrss); every tensor is touched
(summed) so lazy mapping cannot skip work. Methods run interleaved, --repeat
times each; the median run is reported.

    python benchmarks/bench_read.py --gib 1 --repeat 3
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

METHODS = ("tvaudit", "tvaudit_read_into", "safe_open", "safe_open_clone")


def child(method: str, file: str) -> None:
    import torch

    start = time.perf_counter()
    largest = 0
    if method.startswith("tvaudit"):
        from tvaudit.weights import SafetensorsFile

        src = SafetensorsFile(file)
        buffers: dict = {}  # read_into: one reused buffer per (shape, dtype)
        for k in src.keys():
            if method == "tvaudit":
                t = src.get(k)
            else:
                info = src.info(k)
                spec = (info.shape, info.dtype)
                t = src.read_into(k, buffers.setdefault(spec, torch.empty(info.shape, dtype=info.dtype)))
            largest = max(largest, t.numel() * t.element_size())
            t.sum()
            del t
    else:
        from safetensors import safe_open

        with safe_open(file, framework="pt") as h:
            for k in h.keys():
                t = h.get_tensor(k)
                if method == "safe_open_clone":
                    t = t.clone()
                largest = max(largest, t.numel() * t.element_size())
                t.sum()
                del t
    wall = time.perf_counter() - start
    peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({"method": method, "wall_s": wall, "peak_rss": peak_rss, "largest": largest}))


def make(file: str, gib: float) -> None:
    import torch
    from safetensors.torch import save_file

    g = torch.Generator().manual_seed(0)
    n = max(2, int(gib * 16))  # 64 MiB tensors
    save_file({f"layers.{i}.weight": torch.randn(4096, 4096, generator=g) for i in range(n)}, file)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--gib", type=float, default=1.0, help="file size in GiB (fp32)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per method; the median is reported")
    ap.add_argument("--child", nargs=2, metavar=("METHOD", "FILE"))
    args = ap.parse_args()
    if args.child:
        if args.child[0] == "make":
            make(args.child[1], args.gib)
        else:
            child(*args.child)
        return
    # The parent never holds tensors: ru_maxrss is inherited across fork + exec.
    with tempfile.TemporaryDirectory() as tmp:
        file = Path(tmp) / "big.safetensors"
        subprocess.run([sys.executable, __file__, "--gib", str(args.gib), "--child", "make", str(file)], check=True)
        size = file.stat().st_size
        base = _run("tvaudit", file)  # warm-up: page cache
        runs = {m: [] for m in METHODS}
        for _ in range(args.repeat):  # interleaved, so load from other jobs hits every method alike
            for m in METHODS:
                runs[m].append(_run(m, file))
        results = {m: sorted(r, key=lambda x: x["wall_s"])[len(r) // 2] for m, r in runs.items()}  # median
    print(f"file {size / 2**30:.2f} GiB, tensors of {base['largest'] / 2**20:.0f} MiB, median of {args.repeat} runs")
    ref = results["tvaudit"]
    for m, r in results.items():
        print(
            f"{m:18s} wall {r['wall_s']:6.2f} s ({r['wall_s'] / ref['wall_s']:.2f}x tvaudit)  "
            f"peak RSS {r['peak_rss'] / 2**20:7.0f} MiB ({r['peak_rss'] / ref['peak_rss']:.2f}x tvaudit)"
        )


def _run(method: str, file: Path) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", method, str(file)], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


if __name__ == "__main__":
    main()
