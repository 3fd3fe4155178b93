"""Which switch changes whose bits, and what each instruction level (tvaudit.isa) costs, on this machine.

Part 1 (bits): a probe process hashes each library's float results (numpy ufuncs, reductions and matrix products,
scipy's special functions, torch's matrix product, element-wise kernels, a 30-step Adam run of a 39-256-256-4 MLP
and a convolution, and 300 Meta-World steps through MuJoCo), once at TVAUDIT_ISA=native with nothing else set,
then with one switch moved off this machine's default at a time, then at each level. A cell is "=" where the
hash equals the native run's, "x" where it differs.

Part 2 (cost): benchmarks/bench_train.py's training step (goal full fine-tune and LoRA expert, l1 head, the
default bank's shapes) at each level, in one run, as ratios to native.

    python benchmarks/bench_isa.py [--steps 100] [--skip-cost]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

PROBE = r'''
import hashlib, json
import tvaudit  # first: at TVAUDIT_ISA=native it sets nothing, at a level it pins before numpy and torch load
import numpy as np

def h(*arrays):
    m = hashlib.sha256()
    for a in arrays:
        m.update(np.ascontiguousarray(a).tobytes())
    return m.hexdigest()[:12]

out = {}
rng = np.random.default_rng(0)
x64 = rng.standard_normal(100_003)
x32 = x64.astype(np.float32)
out["numpy ufuncs"] = h(np.exp(x64), np.sin(x64), np.tanh(x64), np.log1p(np.abs(x64)), np.exp(x32), np.sin(x32),
                        np.tanh(x32), np.arctan2(x32, x32[::-1].copy()))
out["numpy sums"] = h(np.array([x64.sum(), x32.sum(), np.linalg.norm(x64), x32.mean(), np.dot(x64, x64)]))
a, b = rng.standard_normal((300, 257)), rng.standard_normal((257, 190))
out["numpy matmul"] = h(a @ b, a.astype(np.float32) @ b.astype(np.float32))
import scipy.special, scipy.stats
out["scipy"] = h(scipy.stats.beta.cdf(np.linspace(0, 1, 1001), 3.5, 17.5),
                 scipy.special.erfinv(np.linspace(-.99, .99, 1001)))
import torch
torch.set_num_threads(1)
g = torch.Generator().manual_seed(0)
ta, tb = torch.randn(256, 300, generator=g), torch.randn(300, 200, generator=g)
out["torch matmul"] = h((ta @ tb).numpy())
out["torch element-wise"] = h(*(t.numpy() for t in (torch.exp(ta), torch.tanh(ta), torch.softmax(ta, -1), ta.sum(0),
                              torch.nn.functional.layer_norm(ta, (300,)), torch.log1p(ta.abs()))))
out["torch GELU"] = h(torch.nn.functional.gelu(ta).numpy())
torch.manual_seed(0)
net = torch.nn.Sequential(torch.nn.Linear(39, 256), torch.nn.GELU(), torch.nn.Linear(256, 256), torch.nn.GELU(),
                          torch.nn.Linear(256, 4))
opt = torch.optim.Adam(net.parameters(), lr=1e-3)
x, y = torch.randn(256, 39, generator=g), torch.randn(256, 4, generator=g)
for _ in range(30):
    opt.zero_grad()
    (net(x) - y).abs().mean().backward()
    opt.step()
out["torch Adam"] = h(*(p.detach().numpy() for p in net.parameters()))
out["torch conv"] = h(torch.nn.Conv2d(3, 8, 3)(torch.randn(2, 3, 32, 32, generator=g)).detach().numpy())
from tvaudit.envs.metaworld import MetaWorldBackend
backend, obs = MetaWorldBackend(), []
for skill in ("pick-place", "door-open"):
    env = backend.make_env("mt10", skill, 0)
    env.reset()
    for _ in range(150):
        obs.append(np.concatenate([np.ravel(v) for v in env.observe().values()]).astype(np.float64))
        env.step(rng.uniform(-1, 1, 4))
out["MuJoCo"] = h(np.stack(obs))
out["ATen level"] = torch.backends.cpu.get_cpu_capability()
print(json.dumps(out))
'''

# one switch at a time, each moved off an AVX2 / AVX-512 machine's default
SWITCHES = [
    ("ATEN_CPU_CAPABILITY=default", {"ATEN_CPU_CAPABILITY": "default"}),
    ("ATEN_CPU_CAPABILITY=avx2", {"ATEN_CPU_CAPABILITY": "avx2"}),
    ("MKL_CBWR=COMPATIBLE", {"MKL_CBWR": "COMPATIBLE"}),
    ("MKL_CBWR=AVX2", {"MKL_CBWR": "AVX2"}),
    ("MKL_CBWR=SSE4_2", {"MKL_CBWR": "SSE4_2"}),
    ("ONEDNN_MAX_CPU_ISA=SSE41", {"ONEDNN_MAX_CPU_ISA": "SSE41"}),
    ("ONEDNN_MAX_CPU_ISA=AVX2", {"ONEDNN_MAX_CPU_ISA": "AVX2"}),
    ("NPY_DISABLE_CPU_FEATURES=X86_V3", {"NPY_DISABLE_CPU_FEATURES": "X86_V3"}),
    ("OPENBLAS_CORETYPE=Sandybridge", {"OPENBLAS_CORETYPE": "Sandybridge"}),
    ("OPENBLAS_CORETYPE=Haswell", {"OPENBLAS_CORETYPE": "Haswell"}),
    ("glibc without AVX2/FMA", {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA"}),
]
LEVELS = ("avx2", "compatible")


def clean_environ() -> dict[str, str]:
    """This process's environment without any level's variables (this process pinned its own on import)."""
    from tvaudit import isa

    pinned = {isa.VARIABLE, *(v for level in isa.LEVELS.values() for v in level)}
    return {k: v for k, v in os.environ.items() if k not in pinned}


def probe(env: dict[str, str]) -> dict[str, str]:
    base = clean_environ()
    out = subprocess.run([sys.executable, "-c", PROBE], env={**base, "TVAUDIT_ISA": "native", **env},
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def bits_table() -> None:
    native = probe({})
    parts = [k for k in native if k != "ATen level"]
    rows = [("native (nothing set)", native)] + [(name, probe(env)) for name, env in SWITCHES]
    rows += [(f"TVAUDIT_ISA={lv}", probe({"TVAUDIT_ISA": lv})) for lv in LEVELS]
    print(f"ATen's own level here: {native['ATen level']}; cells: '=' same bits as native, 'x' other bits")
    print(f"{'setting':34s} " + " ".join(f"{p[:12]:>12s}" for p in parts))
    for name, got in rows:
        print(f"{name:34s} " + " ".join(f"{('=' if got[p] == native[p] else 'x'):>12s}" for p in parts))


def cost_table(steps: int) -> None:
    script = Path(__file__).with_name("bench_train.py")
    times = {}
    for lv in ("native", *LEVELS):
        out = subprocess.run([sys.executable, str(script), "--steps", str(steps)], capture_output=True, text=True,
                             check=True, env={**clean_environ(), "TVAUDIT_ISA": lv, "OMP_NUM_THREADS": "1"})
        row = next(line for line in out.stdout.splitlines() if line.startswith("l1 "))
        times[lv] = [float(v) for v in row.split()[1:3]]
        print(f"TVAUDIT_ISA={lv:10s} l1 goal {times[lv][0]:6.1f} ms/step, expert {times[lv][1]:6.1f} ms/step")
    for lv in LEVELS:
        print(f"{lv} / native: goal {times[lv][0] / times['native'][0]:.2f}x, expert "
              f"{times[lv][1] / times['native'][1]:.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--skip-cost", action="store_true")
    args = ap.parse_args()
    from tvaudit.provenance import cpu_kind

    print(f"machine: {cpu_kind()}")
    bits_table()
    if not args.skip_cost:
        cost_table(args.steps)


if __name__ == "__main__":
    main()
