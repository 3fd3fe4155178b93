"""Benchmark: streaming negation theta_goal - alpha * tau on a multi-GB fp32 checkpoint.

In one run, on synthetic Qwen2.5-0.5B-shaped checkpoints (embedding 151936 x 896,
24 layers of 896 x 896 / 128 x 896 attention and 4864 x 896 MLP matrices) at two
model sizes, it measures

  * tvaudit `edit_to_file` (negate) vs a plain chunked numpy read-compute-write of
    the same bytes, and vs mergekit's task_arithmetic (`mergekit-yaml`, run from a
    separate venv) computing the same edit;
  * peak RSS of each (a child process per measurement), against the largest tensor;
  * that the N-vector cosine matrix reads each tensor of each vector exactly once.

Every method runs in a fresh child process after the inputs were read once (warm
page cache), --repeat times interleaved; the minimum time is reported (the machine
is shared and noisy) and every run's time is listed. Peak RSS is ru_maxrss of the
child. Outputs are checked
against each other. Temp files are deleted at the end unless --keep.

    python benchmarks/bench_edit.py --mergekit-bin /tmp/mkvenv/bin
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

VOCAB, HIDDEN, INTER, KV = 151936, 896, 4864, 128


def qwen_shapes(n_layers: int, tied: bool) -> dict[str, tuple[int, ...]]:
    s = {"model.embed_tokens.weight": (VOCAB, HIDDEN), "model.norm.weight": (HIDDEN,)}
    for i in range(n_layers):
        p = f"model.layers.{i}."
        s.update({
            p + "self_attn.q_proj.weight": (HIDDEN, HIDDEN), p + "self_attn.q_proj.bias": (HIDDEN,),
            p + "self_attn.k_proj.weight": (KV, HIDDEN), p + "self_attn.k_proj.bias": (KV,),
            p + "self_attn.v_proj.weight": (KV, HIDDEN), p + "self_attn.v_proj.bias": (KV,),
            p + "self_attn.o_proj.weight": (HIDDEN, HIDDEN),
            p + "mlp.gate_proj.weight": (INTER, HIDDEN), p + "mlp.up_proj.weight": (INTER, HIDDEN),
            p + "mlp.down_proj.weight": (HIDDEN, INTER),
            p + "input_layernorm.weight": (HIDDEN,), p + "post_attention_layernorm.weight": (HIDDEN,),
        })
    if not tied:
        s["lm_head.weight"] = (VOCAB, HIDDEN)
    return dict(sorted(s.items()))


def qwen_config(n_layers: int, tied: bool) -> dict:
    return {
        "architectures": ["Qwen2ForCausalLM"], "model_type": "qwen2", "hidden_size": HIDDEN,
        "intermediate_size": INTER, "num_attention_heads": 14, "num_key_value_heads": 2,
        "num_hidden_layers": n_layers, "vocab_size": VOCAB, "max_position_embeddings": 32768,
        "rms_norm_eps": 1e-6, "rope_theta": 1000000.0, "tie_word_embeddings": tied, "torch_dtype": "float32",
        "hidden_act": "silu",
    }


def build_model(root: Path, n_layers: int, tied: bool, seed: int) -> dict[str, Path]:
    """goal/ and expert/ (= goal + tau) model dirs and tau.safetensors, streamed tensor by tensor."""
    import torch

    from tvaudit.vectors.writer import StreamingSafetensorsWriter

    shapes = qwen_shapes(n_layers, tied)
    entries = [(k, s, torch.float32) for k, s in shapes.items()]
    paths = {"goal": root / "goal" / "model.safetensors", "expert": root / "expert" / "model.safetensors",
             "tau": root / "tau.safetensors"}
    for p in paths.values():
        p.parent.mkdir(parents=True, exist_ok=True)
    for d in ("goal", "expert"):
        (root / d / "config.json").write_text(json.dumps(qwen_config(n_layers, tied)))
    g = torch.Generator().manual_seed(seed)
    with StreamingSafetensorsWriter(paths["goal"], entries) as wg, \
            StreamingSafetensorsWriter(paths["tau"], entries) as wt, \
            StreamingSafetensorsWriter(paths["expert"], entries) as we:
        for k, s in shapes.items():
            goal = torch.randn(s, generator=g) * 0.02
            tau = torch.randn(s, generator=g) * 0.002
            wg.write(k, goal)
            wt.write(k, tau)
            we.write(k, goal.add_(tau))
    return paths


# -- the measured children ------------------------------------------------------

def child_tvaudit(goal: str, tau: str, out: str, alpha: float) -> dict:
    from tvaudit.vectors import NegateSpec, edit_to_file

    t0 = time.perf_counter()
    edit_to_file(NegateSpec(goal=Path(goal), vectors=[Path(tau)], alpha=alpha), Path(out))
    return {"work_s": time.perf_counter() - t0}


def child_numpy(goal: str, tau: str, out: str, alpha: float, chunk_elems: int = 1 << 22) -> dict:
    """Plain numpy: read both files chunk by chunk into reused buffers, compute, write, fsync, rename."""
    import numpy as np

    t0 = time.perf_counter()

    def header(fh):
        n = int.from_bytes(fh.read(8), "little")
        raw = fh.read(n)
        h = json.loads(raw)
        h.pop("__metadata__", None)
        return 8 + n, h, raw

    a = np.float32(alpha)
    g_buf, t_buf = np.empty(chunk_elems, np.float32), np.empty(chunk_elems, np.float32)
    tmp = out + ".tmp"
    with open(goal, "rb") as fg, open(tau, "rb") as ft, open(tmp, "wb") as fo:
        g_start, hg, raw = header(fg)
        t_start, ht, _ = header(ft)
        fo.write(len(raw).to_bytes(8, "little") + raw)  # same keys, shapes, dtypes as the goal
        for key, info in sorted(hg.items(), key=lambda kv: kv[1]["data_offsets"][0]):
            assert info["dtype"] == "F32" and ht[key]["dtype"] == "F32" and ht[key]["shape"] == info["shape"]
            lo, hi = info["data_offsets"]
            fg.seek(g_start + lo)
            ft.seek(t_start + ht[key]["data_offsets"][0])
            left = (hi - lo) // 4
            while left:
                n = min(left, chunk_elems)
                g, t = g_buf[:n], t_buf[:n]
                fg.readinto(memoryview(g))
                ft.readinto(memoryview(t))
                np.multiply(t, -a, out=t)
                np.add(g, t, out=g)
                fo.write(memoryview(g))
                left -= n
        fo.flush()
        os.fsync(fo.fileno())
    os.replace(tmp, out)
    return {"work_s": time.perf_counter() - t0}


def child_geometry(vectors: list[str]) -> dict:
    from tvaudit.vectors import cosine_matrix
    from tvaudit.weights.source import SafetensorsFile

    reads: list[tuple[str, str]] = []
    orig = SafetensorsFile.get

    def counted(self, key):
        reads.append((str(self.path), key))
        return orig(self, key)

    SafetensorsFile.get = counted
    srcs = [SafetensorsFile(v) for v in vectors]
    t0 = time.perf_counter()
    geo = cosine_matrix(srcs)
    work = time.perf_counter() - t0
    expected = sum(len(s.keys()) for s in srcs)
    return {"work_s": work, "reads": len(reads), "distinct_reads": len(set(reads)), "expected_reads": expected,
            "off_diagonal_mean_cos": geo.off_diagonal_mean(), "bytes": sum(Path(v).stat().st_size for v in vectors)}


CHILDREN = {"tvaudit": child_tvaudit, "numpy": child_numpy, "geometry": child_geometry}


def measure(cmd: list[str], env: dict | None = None) -> dict:
    """Run cmd in a fresh process: wall time, CPU time (user + sys, less sensitive to other jobs
    on a shared machine) and peak RSS of the process tree's largest member."""
    wrapper = (
        "import json, resource, subprocess, sys, time\n"
        "t = time.perf_counter(); p = subprocess.run(sys.argv[1:], capture_output=True, text=True)\n"
        "wall = time.perf_counter() - t\n"
        "u = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
        "print(json.dumps({'rc': p.returncode, 'wall_s': wall, 'stdout': p.stdout[-4000:], 'stderr': p.stderr[-4000:],"
        " 'cpu_s': u.ru_utime + u.ru_stime, 'maxrss_mb': u.ru_maxrss / 1024}))\n"
    )
    res = subprocess.run([sys.executable, "-c", wrapper, *cmd], capture_output=True, text=True, env=env)
    out = json.loads(res.stdout)
    if out["rc"] != 0:
        raise RuntimeError(f"{cmd[:3]} failed:\n{out['stderr']}")
    last = out["stdout"].strip().splitlines()
    if last and last[-1].startswith("{"):
        out.update(json.loads(last[-1]))
    return out


def run_child(name: str, *args) -> dict:
    return measure([sys.executable, __file__, "--child", name, *map(str, args)])


def warm(paths: list[Path]) -> None:
    for p in paths:
        with open(p, "rb") as fh:
            while fh.read(1 << 24):
                pass


def check_same(a: Path, b: Path, rtol: float = 1e-6) -> float:
    """Max relative difference between two checkpoints (tensor by tensor, all keys)."""
    from safetensors import safe_open

    worst = 0.0
    with safe_open(str(a), framework="pt") as fa, safe_open(str(b), framework="pt") as fb:
        assert sorted(fa.keys()) == sorted(fb.keys()), (a, b)
        for k in fa.keys():
            x, y = fa.get_tensor(k), fb.get_tensor(k)
            d = float(((x - y).abs() / y.abs().clamp(min=1e-6)).max())
            worst = max(worst, d)
    if worst > rtol:
        raise AssertionError(f"{a} and {b} differ (max rel diff {worst})")
    return worst


def mergekit_negate(mk_bin: Path, goal_dir: Path, expert_dir: Path, out_dir: Path, alpha: float) -> dict:
    """goal - alpha * (expert - goal) as task_arithmetic with base_model = goal, weight -alpha."""
    cfg = out_dir.parent / f"{out_dir.name}.yaml"
    cfg.write_text(
        f"merge_method: task_arithmetic\nbase_model: {goal_dir}\ndtype: float32\n"
        f"parameters:\n  normalize: false\n  lambda: 1.0\n"
        f"models:\n  - model: {expert_dir}\n    parameters:\n      weight: {-alpha}\n"
    )
    # one output shard, no tokenizer (none exists), lazy reads: mergekit's lowest-memory settings
    return measure([str(mk_bin / "mergekit-yaml"), str(cfg), str(out_dir), "--quiet", "--lazy-unpickle",
                    "--no-copy-tokenizer", "--out-shard-size", "100B"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--child", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    ap.add_argument("--workdir", type=Path, default=None, help="temp files go here (default: $TVAUDIT_CACHE/bench)")
    ap.add_argument("--layers", type=int, nargs=2, default=(2, 24), help="layer counts of the small and large model")
    ap.add_argument("--mergekit-bin", type=Path, default=None, help="bin/ of a venv with mergekit installed")
    ap.add_argument("--geometry-vectors", type=int, default=10)
    ap.add_argument("--geometry-layers", type=int, default=4)
    ap.add_argument("--alpha", type=float, default=1.0)
    ap.add_argument("--repeat", type=int, default=5, help="runs per method; the minimum time is reported")
    ap.add_argument("--keep", action="store_true")
    args = ap.parse_args()
    if args.child:
        name, *rest = args.child
        if name == "geometry":
            print(json.dumps(CHILDREN[name](rest)))
        else:
            print(json.dumps(CHILDREN[name](*rest[:3], float(rest[3]))))
        return

    from tvaudit.paths import cache_dir

    base = args.workdir or cache_dir() / "bench"
    base.mkdir(parents=True, exist_ok=True)
    root = Path(tempfile.mkdtemp(prefix="bench_edit_", dir=base))
    free = shutil.disk_usage(root).free / 2**30
    print(f"workdir {root}  (free disk {free:.0f} GiB)")
    need = 6 * 4 * sum(sum(_numel(s) for s in qwen_shapes(n, n > 2).values()) for n in args.layers) / 2**30
    if free < need + 2:
        sys.exit(f"need about {need:.0f} GiB free in {root.parent}, have {free:.0f}")
    results: dict = {"alpha": args.alpha, "sizes": {}}
    try:
        for n_layers in args.layers:
            tied = n_layers <= 2
            d = root / f"L{n_layers}"
            t0 = time.perf_counter()
            paths = build_model(d, n_layers, tied, seed=n_layers)
            size_gb = paths["goal"].stat().st_size / 1e9
            largest_mb = max(_numel(s) for s in qwen_shapes(n_layers, tied).values()) * 4 / 2**20
            print(f"\n== {n_layers} layers: {size_gb:.2f} GB per fp32 checkpoint, largest tensor {largest_mb:.0f} MiB "
                  f"(built in {time.perf_counter() - t0:.0f} s)")
            warm([paths["goal"], paths["tau"], paths["expert"]])
            row: dict = {"checkpoint_gb": size_gb, "largest_tensor_mib": largest_mb}
            outs = {}
            # the first tvaudit run also hashes its inputs for the manifest; later runs on the same
            # inputs find the hashes remembered (the common case: many edits of one goal)
            outs = {name: d / f"out_{name}.safetensors" for name in ("numpy", "tvaudit")}
            r = run_child("tvaudit", paths["goal"], paths["tau"], outs["tvaudit"], args.alpha)
            row["tvaudit_cold_hash"] = {k: r[k] for k in ("wall_s", "work_s", "cpu_s", "maxrss_mb")}
            runs: dict[str, list[dict]] = {"numpy": [], "tvaudit": [], "mergekit": []}
            for _ in range(args.repeat):  # interleaved, so load changes hit every method alike
                for name in ("numpy", "tvaudit"):
                    for f in (outs[name], outs[name].with_name(outs[name].stem + ".manifest.json")):
                        f.unlink(missing_ok=True)
                    runs[name].append(run_child(name, paths["goal"], paths["tau"], outs[name], args.alpha))
                if args.mergekit_bin:
                    mk_out = d / "out_mergekit"
                    shutil.rmtree(mk_out, ignore_errors=True)
                    runs["mergekit"].append(
                        mergekit_negate(args.mergekit_bin, paths["goal"].parent, paths["expert"].parent, mk_out, args.alpha))
            for name, rs in runs.items():
                if rs:
                    row[name] = {"wall_s": min(x["wall_s"] for x in rs), "cpu_s": min(x["cpu_s"] for x in rs),
                                 "maxrss_mb": max(x["maxrss_mb"] for x in rs),
                                 "wall_s_all": [round(x["wall_s"], 2) for x in rs],
                                 "cpu_s_all": [round(x["cpu_s"], 2) for x in rs]}
                    if "work_s" in rs[0]:
                        row[name]["work_s"] = min(x["work_s"] for x in rs)
                        row[name]["work_s_all"] = [round(x["work_s"], 2) for x in rs]
            row["tvaudit_vs_numpy_rel_diff"] = check_same(outs["tvaudit"], outs["numpy"])
            outs["numpy"].unlink()
            if args.mergekit_bin:
                mk_file = next((d / "out_mergekit").glob("*.safetensors"))
                # mergekit recomputes tau = expert - goal, so agreement is to float32 rounding of that difference
                row["tvaudit_vs_mergekit_rel_diff"] = check_same(outs["tvaudit"], mk_file, rtol=1e-3)
                shutil.rmtree(d / "out_mergekit")
            for k, v in row.items():
                print(f"  {k}: {v}")
            nw, tw = row["numpy"], row["tvaudit"]
            cw = row["tvaudit_cold_hash"]
            print(f"  tvaudit / numpy time: {tw['work_s'] / nw['work_s']:.2f}x (in-process work), "
                  f"{tw['wall_s'] / nw['wall_s']:.2f}x (process wall incl. imports), "
                  f"{tw['cpu_s'] / nw['cpu_s']:.2f}x (process CPU); first edit of new inputs (hashing them): "
                  f"{cw['work_s'] / nw['work_s']:.2f}x work, {cw['wall_s'] / nw['wall_s']:.2f}x wall")
            if "mergekit" in row:
                print(f"  mergekit / tvaudit: {row['mergekit']['wall_s'] / tw['wall_s']:.2f}x wall, "
                      f"{row['mergekit']['cpu_s'] / tw['cpu_s']:.2f}x CPU")
            print(f"  peak RSS / largest tensor: tvaudit {tw['maxrss_mb'] / largest_mb:.2f}, numpy "
                  f"{nw['maxrss_mb'] / largest_mb:.2f}"
                  + (f", mergekit {row['mergekit']['maxrss_mb'] / largest_mb:.2f}" if "mergekit" in row else ""))
            results["sizes"][n_layers] = row
            shutil.rmtree(d)
        # geometry: N vectors of a layer stack, each tensor must be read exactly once
        import torch

        from tvaudit.vectors.writer import StreamingSafetensorsWriter

        gshapes = {k: s for k, s in qwen_shapes(args.geometry_layers, True).items() if ".layers." in k}
        gdir = root / "geometry"
        gdir.mkdir()
        vecs = []
        for i in range(args.geometry_vectors):
            g = torch.Generator().manual_seed(100 + i)
            p = gdir / f"tau{i}.safetensors"
            with StreamingSafetensorsWriter(p, [(k, s, torch.float32) for k, s in gshapes.items()]) as w:
                for k, s in gshapes.items():
                    w.write(k, torch.randn(s, generator=g))
            vecs.append(p)
        warm(vecs)
        r = measure([sys.executable, __file__, "--child", "geometry", *map(str, vecs)])
        results["geometry"] = {k: r[k] for k in ("wall_s", "work_s", "maxrss_mb", "reads", "distinct_reads",
                                                 "expected_reads", "off_diagonal_mean_cos", "bytes")}
        gg = results["geometry"]
        print(f"\n== cosine matrix of {args.geometry_vectors} vectors ({gg['bytes'] / 1e9:.2f} GB): "
              f"{gg['reads']} get() calls, {gg['distinct_reads']} distinct, {gg['expected_reads']} tensors; "
              f"{gg['bytes'] / 1e9 / gg['work_s']:.2f} GB/s; mean off-diagonal cos {gg['off_diagonal_mean_cos']:.4f}")
        print("\n" + json.dumps(results, indent=1))
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)


def _numel(shape) -> int:
    n = 1
    for s in shape:
        n *= s
    return n


if __name__ == "__main__":
    main()
