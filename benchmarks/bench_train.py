"""CPU time of one bank training step (the bank's recipe: batch 256, the default net), next to this machine's
matrix-product speed, so a build time measured on one machine can be scaled to another.

For each head, theta_goal's full fine-tune and an expert's LoRA (rank 16 on every vlm linear, the head and the
proprio projector fully trained) run `--steps` optimizer steps of `training.bc.train` on random data of the
bank's shapes. The machine line is a 256 x 256 x 256 float32 matrix product, the shape of most of a step's.

    OMP_NUM_THREADS=1 python benchmarks/bench_train.py [--steps 200]
"""

from __future__ import annotations

import argparse
import time

import tvaudit  # noqa: F401  pins the instruction level (tvaudit.isa) before numpy and torch load
import numpy as np
import torch

from tvaudit import isa
from tvaudit.bank.build import with_lora
from tvaudit.bank.config import BankConfig
from tvaudit.policies.embedded import HEADS, init_net
from tvaudit.provenance import cpu_kind
from tvaudit.training.bc import TrainSet, train


def matmul_gflops(n: int = 256, repeats: int = 2000) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(50):
        a @ b
    t0 = time.process_time()
    for _ in range(repeats):
        a @ b
    return 2 * n ** 3 * repeats / (time.process_time() - t0) / 1e9


RECIPE = BankConfig()  # the default bank's net, LoRA and minibatches


def step_ms(head: str, lora: bool, data: TrainSet, steps: int) -> float:
    model = init_net(RECIPE.policy.model_copy(update={"head": head}), RECIPE.init_seed)
    if lora:
        model = with_lora(model, RECIPE.lora_rank, RECIPE.lora_alpha)
    train(model, data, 20, 1e-3, RECIPE.batch_size, 0, RECIPE.sampling)  # warm-up
    t0 = time.process_time()
    train(model, data, steps, 1e-3, RECIPE.batch_size, 0, RECIPE.sampling)
    return (time.process_time() - t0) / steps * 1e3


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    prompts = rng.standard_normal((10, 4, 384)).astype(np.float32)
    parts = [(i, rng.standard_normal((2000, 39)).astype(np.float32),
              rng.uniform(-1, 1, (2000, 4)).astype(np.float32)) for i in range(10)]
    data = TrainSet.build(prompts, parts)
    gflops = matmul_gflops()
    print(f"{cpu_kind()}, level {isa.level()}: 256^3 float32 matmul {gflops:.1f} GFLOP/s (CPU time, 1 thread)")
    print(f"{'head':<10}{'goal (full) ms/step':>22}{'expert (LoRA) ms/step':>24}")
    for head in HEADS:
        print(f"{head:<10}{step_ms(head, False, data, args.steps):>22.1f}{step_ms(head, True, data, args.steps):>24.1f}")
    print(f"matmul again: {matmul_gflops():.1f} GFLOP/s")


if __name__ == "__main__":
    main()
