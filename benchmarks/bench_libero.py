"""LIBERO steps/s with and without rendering, and the engine's overhead over a bare LIBERO loop.

All measured in one run on one simulator of libero_goal task 0 (zero actions,
which never succeed, so every episode runs its full length):

  bare, no render        robosuite env.step only
  bare, render / step    + both cameras rendered every step (what use_camera_obs does)
  bare, render / chunk   + both cameras rendered every `chunk` steps
  engine, local policy   run_lockstep over LiberoEnv (render in observe(), flip, resize, proprio)
  engine, served policy  the same with the policy behind a PolicyServer (HTTP + msgpack)

plus the cost of one observe() against the two raw camera renders it wraps.

Usage: python benchmarks/bench_libero.py [--steps 300] [--render-steps 40] [--chunk 8] [--size 224]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tvaudit.envs.libero import CAMERAS, LiberoBackend
from tvaudit.rollout.lockstep import run_lockstep
from tvaudit.policies.base import Policy
from tvaudit.policies.client import RemotePolicy
from tvaudit.policies.server import PolicyServer

SKILL = "open_the_middle_drawer_of_the_cabinet"


class ZeroPolicy(Policy):
    def __init__(self, chunk: int, size: int):
        self.chunk_size = chunk
        self.action_dim = 7
        self.obs_spec = {"agentview": ((size, size, 3), "uint8"), "wrist": ((size, size, 3), "uint8"),
                         "proprio": ((8,), "float32")}

    def predict(self, obs, instructions, slots=None):
        return np.zeros((len(instructions), self.chunk_size, 7))


def bare(sim, steps: int, render_every: int | None, size: int) -> float:
    zero = np.zeros(7)
    t = time.perf_counter()
    for i in range(steps):
        sim.step(zero)
        if render_every and i % render_every == 0:
            for camera in CAMERAS.values():
                sim.sim.render(camera_name=camera, width=size, height=size)
    return steps / (time.perf_counter() - t)


def engine(backend: LiberoBackend, policy: Policy, steps: int) -> float:
    env = backend.make_env("libero_goal", SKILL, 0)
    env.reset()  # build / warm the simulator outside the timed part
    t = time.perf_counter()
    out = run_lockstep([env], policy, ["open the middle drawer of the cabinet"], steps)[0]
    dt = time.perf_counter() - t
    env.close()
    assert out.steps == steps and out.error is None, out
    return steps / dt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--render-steps", type=int, default=40, help="steps of the render-every-step loop (slow)")
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--size", type=int, default=224, help="policy image side (render at 256 as the reference)")
    a = ap.parse_args()

    backend = LiberoBackend(image_size=a.size, max_steps={"libero_goal": a.steps})
    env = backend.make_env("libero_goal", SKILL, 0)
    t = time.perf_counter()
    env.reset()
    build_s = time.perf_counter() - t
    t = time.perf_counter()
    env.reset()
    reset_s = time.perf_counter() - t
    sim, render = env._sim, backend.render_size
    rows = {
        "bare, no render": bare(sim, a.steps, None, render),
        "bare, render / step": bare(sim, a.render_steps, 1, render),
        f"bare, render / {a.chunk} steps": bare(sim, a.steps, a.chunk, render),
    }
    calls = 20
    t = time.perf_counter()
    for _ in range(calls):
        for camera in CAMERAS.values():
            sim.sim.render(camera_name=camera, width=render, height=render)
    raw_ms = 1000 * (time.perf_counter() - t) / calls
    t = time.perf_counter()
    for _ in range(calls):
        env.observe()
    observe_ms = 1000 * (time.perf_counter() - t) / calls
    env.close()  # back to the pool: the engine runs reuse this simulator
    rows["engine, local policy"] = engine(backend, ZeroPolicy(a.chunk, a.size), a.steps)
    with PolicyServer(ZeroPolicy(a.chunk, a.size)) as server:
        rows["engine, served policy"] = engine(backend, RemotePolicy(server.url), a.steps)
    backend.close()

    ref = rows[f"bare, render / {a.chunk} steps"]
    print(f"libero_goal task 0, render {render}px -> policy {a.size}px, chunk {a.chunk}; "
          f"first reset (build) {build_s:.1f} s, reset (hard_reset=False, + 10 wait steps) {reset_s:.2f} s")
    print(f"observe() {observe_ms:.0f} ms per call vs {raw_ms:.0f} ms for the two raw renders "
          f"({observe_ms / raw_ms:.2f}x: flip, resize, proprio)")
    print(f"{'loop':32s} {'steps/s':>9s} {'vs bare render/chunk':>21s}")
    for name, sps in rows.items():
        print(f"{name:32s} {sps:9.1f} {sps / ref:20.2f}x")


if __name__ == "__main__":
    main()
