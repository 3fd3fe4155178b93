#!/usr/bin/env python
"""Run tvaudit's LeRobot adapter for real: lerobot 0.4.2's pi0.5 and SmolVLA, served, driving LIBERO.

Not part of CI (it installs a 5 GB venv and builds a 3.6 B-parameter pi0.5). Offline: no model hub
(HF_HUB_OFFLINE=1); what the hub would give is built locally (stand-ins, below). Stages, each run by the
interpreter it needs (`all` runs the three in order and starts each in the right one):

  setup  any Python >= 3.10: the isolated policy venv (lerobot 0.4.2 beside PyPI's torch 2.12.0 and
         torchvision 0.27.0, tvaudit --no-deps), so lerobot's pins never meet tvaudit's own venv.
  build  the policy venv: the stand-ins, then pi0.5 and SmolVLA policies from LeRobot's own classes with
         random-init configs (SmolVLA tiny; pi0.5 at its only runnable size), two seeds each, saved with
         their own save_pretrained (config.json, model.safetensors, the pre/post-processor files); tau =
         theta(seed 1) - theta(seed 0) by `tvaudit vector`; then the adapter in process: weights equal to
         the file, every key in the lerobot component map, per-slot noise, an edit reverted bitwise.
  drive  tvaudit's main venv (with LIBERO): each policy behind `tvaudit serve --policy lerobot` (policy
         venv); LIBERO libero_goal task 0 steps through RemotePolicy; the negation of tau applied over
         HTTP (actions change) and cleared (the episode replays bit for bit); the component map on the
         saved keys.

Stand-ins (none of lerobot is stubbed):
  - pi0.5's tokenizer: lerobot's pi05 preprocessor loads `google/paligemma-3b-pt-224` by hub id; a
    byte-level BPE tokenizer trained here with `tokenizers` is put in a private HF_HOME under that id.
  - SmolVLA's VLM: SmolVLA reads `vlm_model_name` with AutoConfig / AutoProcessor; a local dir holds a
    tiny SmolVLM config (2-layer vision tower, 4-layer text model) and a SmolVLM processor around a
    tokenizer trained here.
  - dataset statistics (normalizer state): made-up LIBERO-like ranges for the 8-d state, 7-d action.
  - pi0.5 needs transformers 4.53.2 patched with openpi's `transformers_replace` files (lerobot 0.4.2
    on PyPI cannot declare its git-pinned transformers); pass that folder with --transformers-replace
    (in an openpi checkout: src/openpi/models_pytorch/transformers_replace). Without it pi0.5 is skipped.

Usage (from tvaudit's main venv, with LIBERO installed):
  python scripts/lerobot_real.py all [--work DIR] [--venv DIR] [--transformers-replace DIR] [--steps N]
Results: WORK/build-report.json and WORK/drive-report.json (server logs in WORK/logs).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("TVAUDIT_CACHE", Path.home() / ".cache" / "tvaudit"))
POLICIES = ("pi05", "smolvla")
SEEDS = (0, 1)  # theta_0 (served as theta_goal, and theta_base), theta_1 (the "expert")
SUITE = "libero_goal"
IMAGE = 224  # LIBERO backend image side = the policies' declared input size

# The policy venv. torch/torchvision: PyPI's CUDA builds (they run on a CPU); the CPU torch wheel
# cannot load PyPI's torchvision. Then lerobot's own pins, and what `tvaudit serve` imports.
TORCH = ["torch==2.12.0", "torchvision==0.27.0"]
LEROBOT_DEPS = [
    "transformers==4.53.2",  # what openpi's transformers_replace patches (pi0.5); lerobot wants >=4.53,<5
    "huggingface-hub>=0.34.2,<0.36", "draccus==0.10.0", "einops>=0.8,<0.9", "datasets>=4.0,<4.2",
    "diffusers>=0.27.2,<0.36", "accelerate>=1.10,<2", "gymnasium>=1.1.1,<2", "jsonlines>=4,<5",
    "deepdiff>=7.0.1,<9", "termcolor>=2.4,<4", "imageio>=2.34,<3", "num2words>=0.5.14,<0.6",
    "safetensors>=0.4.3,<1", "packaging>=24.2,<26", "setuptools>=71,<81", "pyserial>=3.5,<4", "av>=15,<16",
]
TVAUDIT_SERVE_DEPS = ["pydantic>=2.6", "typer>=0.12", "rich>=13", "pyyaml>=6", "msgpack>=1.0", "scipy>=1.15",
                      "statsmodels>=0.14", "matplotlib>=3.8", "pillow"]
LEROBOT = "lerobot==0.4.2"

STATE_DIM, ACTION_DIM = 8, 7  # LIBERO's proprio and OSC_POSE action


# pi0.5 (3.6 B parameters, 7 GiB in bfloat16): built (construct) and loaded (the adapter) without a float32
# random init, each peaks at about 10 GiB; serving it with the edit below holds about 10 GiB.
PI05_PEAK_GIB = 11


def wait_for_memory(gib: float, what: str, timeout_s: float = 1800) -> None:
    """Wait (the machine may be shared) until `gib` GiB are available, else stop with a clear message."""
    t0 = time.time()
    while True:
        meminfo = Path("/proc/meminfo").read_text()
        avail = int(re.search(r"MemAvailable:\s+(\d+) kB", meminfo).group(1)) / 2**20
        if avail >= gib:
            return
        if time.time() - t0 > timeout_s:
            sys.exit(f"{what} needs about {gib} GiB of free memory; {avail:.1f} GiB available for {timeout_s:.0f} s")
        log(f"{what}: waiting for {gib} GiB of free memory ({avail:.1f} GiB available)")
        time.sleep(60)


def log(msg: str) -> None:
    print(f"[lerobot_real {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def offline_env(work: Path) -> dict:
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", HF_HOME=str(work / "hf-home"))
    env.pop("PYTHONPATH", None)  # the policy venv has tvaudit installed (editable) itself
    return env


# ---------------------------------------------------------------------------------------------- setup


def setup(args: argparse.Namespace) -> None:
    venv = args.venv
    py = venv / "bin" / "python"
    if not py.exists():
        log(f"creating the policy venv {venv}")
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(py), "-m", "pip", "install", "-q"]
    t0 = time.time()
    for step in (TORCH, LEROBOT_DEPS + TVAUDIT_SERVE_DEPS, ["--no-deps", LEROBOT], ["--no-deps", "-e", str(REPO)]):
        log("pip install " + " ".join(step))
        subprocess.run(pip + step, check=True)
    if args.transformers_replace:
        src = args.transformers_replace
        if not (src / "models" / "siglip" / "check.py").is_file():
            sys.exit(f"--transformers-replace {src}: not openpi's transformers_replace folder (no models/siglip/check.py)")
        site = subprocess.run([str(py), "-c", "import transformers, os; print(os.path.dirname(transformers.__file__))"],
                              check=True, capture_output=True, text=True).stdout.strip()
        log(f"patching {site} with {src} (openpi's documented step for pi0.5)")
        shutil.copytree(src, site, dirs_exist_ok=True)
    log(f"setup done in {time.time() - t0:.0f} s")


# ---------------------------------------------------------------------------------------------- build
# Runs in the policy venv (lerobot importable).

INSTRUCTIONS_CORPUS = [
    "open the middle drawer of the cabinet", "put the bowl on the stove", "put the wine bottle on top of the cabinet",
    "open the top drawer and put the bowl inside", "put the bowl on top of the cabinet",
    "push the plate to the front of the stove", "put the cream cheese in the bowl", "turn on the stove",
    "put the bowl on the plate", "put the wine bottle on the rack",
]


def train_tokenizer(specials: list[str], vocab_size: int):
    """A byte-level BPE tokenizer (any text encodes, no unknown tokens) trained on instruction-like text."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    corpus = [f"Task: {t}, State: {' '.join(str((i * 37 + j) % 256) for j in range(STATE_DIM))};\nAction: "
              for i, t in enumerate(INSTRUCTIONS_CORPUS * 8)]
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=specials,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(corpus, trainer)
    return tok


def paligemma_tokenizer_standin(hf_home: Path) -> Path:
    """The tokenizer pi05's preprocessor loads by hub id, as a cached snapshot in a private HF_HOME."""
    from tokenizers import processors
    from transformers import PreTrainedTokenizerFast

    snapshot = hf_home / "hub" / "models--google--paligemma-3b-pt-224" / "snapshots" / ("0" * 40)
    if (snapshot / "tokenizer.json").is_file():
        return snapshot
    tok = train_tokenizer(["<pad>", "<eos>", "<bos>", "<unk>"], vocab_size=1024)
    bos = tok.token_to_id("<bos>")
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", bos)])  # PaliGemma adds <bos>
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>",
                                   unk_token="<unk>")
    fast.save_pretrained(snapshot)
    refs = snapshot.parents[1] / "refs"
    refs.mkdir(parents=True, exist_ok=True)
    (refs / "main").write_text("0" * 40)
    return snapshot


def smolvlm_standin(directory: Path) -> Path:
    """A tiny SmolVLM (config + processor + tokenizer) that AutoConfig / AutoProcessor read from a dir."""
    from transformers import PreTrainedTokenizerFast, SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    if (directory / "config.json").is_file():
        return directory
    image_tokens = {"fake_image_token": "<fake_token_around_image>", "image_token": "<image>",
                    "global_image_token": "<global-img>", "end_of_utterance_token": "<end_of_utterance>"}
    tok = train_tokenizer(["<pad>", "<|im_start|>", "<|im_end|>", *image_tokens.values()], vocab_size=1024)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", bos_token="<|im_start|>",
                                   eos_token="<|im_end|>", extra_special_tokens=image_tokens)
    side = 128  # vision image size = SmolVLA's resize_imgs_with_padding below
    config = SmolVLMConfig(
        image_token_id=fast.convert_tokens_to_ids("<image>"), scale_factor=2,
        vision_config={"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 2,
                       "image_size": side, "patch_size": 16},
        text_config={"model_type": "llama", "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 4,
                     "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 16, "vocab_size": len(fast),
                     "max_position_embeddings": 512, "pad_token_id": fast.pad_token_id},
    )
    processor = SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(size={"longest_edge": side}, max_image_size={"longest_edge": side}),
        tokenizer=fast, video_processor=SmolVLMVideoProcessor(), image_seq_len=(side // 16 // 2) ** 2)
    config.save_pretrained(directory)
    processor.save_pretrained(directory)
    return directory


def features(image_side: int):
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {  # LeRobot's LIBERO naming: image = agentview, image2 = wrist
        "observation.images.image": PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_side, image_side)),
        "observation.images.image2": PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_side, image_side)),
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
    }
    return inputs, {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}


def dataset_stats():
    """Made-up normalizer statistics (no dataset here), LIBERO-like ranges."""
    import torch

    def stats(dim: int, lo: float, hi: float) -> dict:
        q01, q99 = torch.full((dim,), lo), torch.full((dim,), hi)
        return {"min": q01, "max": q99, "q01": q01, "q99": q99, "mean": torch.zeros(dim), "std": torch.full((dim,), (hi - lo) / 4)}

    return {"observation.state": stats(STATE_DIM, -1.5, 1.5), "action": stats(ACTION_DIM, -1.0, 1.0)}


def policy_config(name: str, work: Path):
    inputs, outputs = features(IMAGE)
    if name == "pi05":
        from lerobot.policies.pi05.configuration_pi05 import PI05Config

        # get_gemma_config knows gemma_300m and gemma_2b only, and the VLM must be gemma_2b: the image
        # projection is fixed at 2048 wide (a gemma_300m VLM builds but fails in predict). So this is pi0.5's
        # real size (3.6 B parameters); small here: the action chunk and the denoising steps.
        return PI05Config(paligemma_variant="gemma_2b", action_expert_variant="gemma_300m", dtype="bfloat16",
                          chunk_size=16, n_action_steps=8, num_inference_steps=4, device="cpu",
                          input_features=inputs, output_features=outputs)
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    return SmolVLAConfig(vlm_model_name=str(smolvlm_standin(work / "standins" / "smolvlm")), load_vlm_weights=False,
                         resize_imgs_with_padding=(128, 128), chunk_size=16, n_action_steps=8, num_steps=4,
                         num_vlm_layers=4, device="cpu", input_features=inputs, output_features=outputs)


def build_one(name: str, seed: int, out: Path, work: Path) -> dict:
    """One random-init policy saved by LeRobot itself (policy + its pre/post processors)."""
    import torch
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    t0 = time.time()
    torch.manual_seed(seed)
    config = policy_config(name, work)
    policy = construct(get_policy_class(name), config) if name == "pi05" else get_policy_class(name)(config)
    pre, post = make_pre_post_processors(config, dataset_stats=dataset_stats())
    out.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    n = sum(p.numel() for p in policy.parameters())
    return {"dir": str(out), "params": n, "files": sorted(p.name for p in out.iterdir()), "build_s": round(time.time() - t0, 1)}


def construct(cls, config):
    """pi0.5 with its random init drawn at its final dtypes. lerobot builds it in float32 and casts to
    bfloat16 after, a 14 GiB peak at 3.6 B parameters; here it is built uninitialized (transformers'
    no_init_weights: lerobot's modules and dtypes, nothing drawn), then each transformers model draws its
    own init and ties its weights (initialize_weights, tie_weights: what its post_init does) and the plain
    torch layers outside them theirs (reset_parameters)."""
    from transformers import PreTrainedModel
    from transformers.modeling_utils import no_init_weights

    with no_init_weights():
        policy = cls(config)
    hf = [n for n, m in policy.named_modules() if isinstance(m, PreTrainedModel)]
    tops = [n for n in hf if not any(n.startswith(o + ".") for o in hf)]
    for n, m in policy.named_modules():
        if n in tops:
            m.initialize_weights()
            if m.get_input_embeddings() is not None:  # pi0.5 drops its expert's token embedding
                m.tie_weights()  # what post_init does after the init (skipped under no_init_weights)
        elif not any(n == o or n.startswith(o + ".") for o in tops) and hasattr(m, "reset_parameters"):
            m.reset_parameters()
    return policy


def build(args: argparse.Namespace) -> None:
    work = args.work
    paligemma_tokenizer_standin(work / "hf-home")
    names = [n for n in args.policies if n != "pi05" or pi05_available()]
    if "pi05" in args.policies and "pi05" not in names:
        log("pi05 skipped: transformers is not patched with openpi's transformers_replace (setup --transformers-replace)")
    path = work / "build-report.json"
    results = json.loads(path.read_text()) if path.is_file() else {}
    for name in names:
        for seed in SEEDS:
            out = work / "policies" / f"{name}-s{seed}"
            if not (out / "model.safetensors").is_file():
                log(f"building {name} seed {seed} -> {out}")
                if name == "pi05":
                    wait_for_memory(PI05_PEAK_GIB, f"building pi05 seed {seed}")
                # one child per checkpoint (pi0.5 peaks at about 10 GiB while it initializes)
                subprocess.run([sys.executable, __file__, "build-one", name, str(seed), str(out), "--work", str(work)],
                               check=True)
            results[f"{name}-s{seed}"] = json.loads((out / "build.json").read_text())
        tau = task_vector(work, name)
        results[name] = check_adapter(work / "policies" / f"{name}-s0", tau)
    write_json(path, results)


def pi05_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("transformers.models.siglip.check") is not None


def task_vector(work: Path, name: str) -> Path:
    """tau = theta(seed 1) - theta(seed 0), written by `tvaudit vector` (float32, streamed)."""
    tau = work / "taus" / f"{name}.safetensors"
    if not tau.is_file():
        tau.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.time()
        subprocess.run([str(Path(sys.executable).parent / "tvaudit"), "vector", str(work / "policies" / f"{name}-s1"),
                        str(work / "policies" / f"{name}-s0"), "-o", str(tau)], check=True)
        log(f"tvaudit vector {name}: {tau.stat().st_size / 2**30:.2f} GiB in {time.time() - t0:.0f} s")
    return tau


def edit_scope(name: str) -> dict:
    """pi0.5's full negation would hold 3.6 B float32 deltas (13.5 GiB) and the originals (6.7 GiB) beside
    the 7 GiB policy, more than a 24 GB machine has: negate its action expert's 18 layers (0.43 B)."""
    return {"components": ["action_expert"], "layers": "0-17"} if name == "pi05" else {}


def read_type(policy_dir: Path) -> str:
    return json.loads((policy_dir / "config.json").read_text())["type"]


def write_json(path: Path, data) -> None:
    path.write_text(json.dumps(data, indent=2, default=str) + "\n")


def check_adapter(goal_dir: Path, tau: Path) -> dict:
    """The adapter in process: load, keys like the file, component map, per-slot noise, edit + revert."""
    import hashlib

    import numpy as np
    import torch
    from safetensors import safe_open

    from tvaudit.policies.adapters.lerobot import LeRobotVLAPolicy
    from tvaudit.vectors import NegateSpec, apply_inplace
    from tvaudit.weights import builtin_component_map

    report: dict = {}
    log(f"checking the adapter in process on {goal_dir}")
    if read_type(goal_dir) == "pi05":
        wait_for_memory(PI05_PEAK_GIB, "loading pi05")
    t0 = time.time()
    policy = LeRobotVLAPolicy.load(goal_dir)
    report["load_s"] = round(time.time() - t0, 1)
    weights = policy.weights()
    with safe_open(str(goal_dir / "model.safetensors"), "pt") as f:
        file_keys = set(f.keys())
    assert set(weights) == file_keys, f"weights() keys differ from the file: {sorted(set(weights) ^ file_keys)[:5]}"
    cmap = builtin_component_map("lerobot")
    counts: dict[str, dict] = {}
    for k, t in weights.items():
        c = cmap.component(k) or "UNMAPPED"
        e = counts.setdefault(c, {"keys": 0, "params": 0, "layers": set(), "dtypes": set()})
        e["keys"] += 1
        e["params"] += t.numel()
        e["dtypes"].add(str(t.dtype).replace("torch.", ""))
        if cmap.layer(k) is not None:
            e["layers"].add(cmap.layer(k))
    report["components"] = {c: {**e, "layers": f"{min(e['layers'])}-{max(e['layers'])}" if e["layers"] else None,
                                "dtypes": sorted(e["dtypes"])} for c, e in sorted(counts.items())}
    report["unmapped"] = sorted(k for k in weights if cmap.component(k) is None)

    rng = np.random.default_rng(0)
    spec = policy.obs_spec

    def obs(batch: int) -> dict:
        return {k: (rng.integers(0, 256, (batch, *shape), dtype=np.uint8) if dt == "uint8"
                    else rng.standard_normal((batch, *shape)).astype(dt)) for k, (shape, dt) in spec.items()}

    o = obs(2)
    o = {k: np.concatenate([v[:1], v[:1]]) for k, v in o.items()}  # two identical rows
    task = ["put the bowl on the stove"] * 2
    t0 = time.time()
    policy.reset(seeds=[7, 8])
    pair = policy.predict(o, task)
    report["predict_b2_s"] = round(time.time() - t0, 2)
    policy.reset(seeds=[8])
    alone = policy.predict({k: v[1:] for k, v in o.items()}, task[1:], slots=[0])
    policy.reset(seeds=[8, 7])
    swapped = policy.predict(o, task, slots=[1, 0])  # row 0 is slot 1 (seed 7)
    report["slots"] = {
        "rows_differ_with_different_seeds": bool(not np.array_equal(pair[0], pair[1])),
        "row_alone_max_abs_diff": float(np.abs(alone[0] - pair[1]).max()),
        "row_swapped_max_abs_diff": float(np.abs(swapped[0] - pair[0]).max()),
        "actions_shape": list(pair.shape), "finite": bool(np.isfinite(pair).all()),
    }

    def digest() -> str:
        h = hashlib.sha256()
        for k in sorted(weights):
            h.update(k.encode())
            h.update(weights[k].detach().contiguous().view(torch.uint8).numpy().tobytes())
        return h.hexdigest()

    before = digest()
    scope = edit_scope(policy.config["type"])
    policy.reset(seeds=[7])
    ref = policy.predict({k: v[:1] for k, v in o.items()}, task[:1])
    edit = apply_inplace(weights, NegateSpec(vectors=[str(tau)], alpha=1.0, **scope))
    policy.reset(seeds=[7])
    edited = policy.predict({k: v[:1] for k, v in o.items()}, task[:1])
    edit.revert()
    policy.reset(seeds=[7])
    again = policy.predict({k: v[:1] for k, v in o.items()}, task[:1])
    report["edit"] = {**scope, "actions_changed": bool(not np.array_equal(ref, edited)),
                      "max_abs_change": float(np.abs(ref - edited).max()), "state_dict_sha256_before": before,
                      "state_dict_sha256_after_revert": digest(), "actions_bitwise_after_revert": bool(np.array_equal(ref, again))}
    report["edit"]["weights_bitwise_after_revert"] = report["edit"]["state_dict_sha256_after_revert"] == before
    return report


def build_one_main(args: argparse.Namespace) -> None:
    info = build_one(args.name, args.seed, args.out, args.work)
    write_json(args.out / "build.json", info)
    log(f"{args.name} seed {args.seed}: {info['params'] / 1e6:.1f} M parameters in {info['build_s']} s; files {info['files']}")


# ---------------------------------------------------------------------------------------------- drive
# Runs in tvaudit's main venv (LIBERO importable); the policies run in the policy venv behind `tvaudit serve`.


def component_check(goal: Path) -> dict:
    """The lerobot component map on the saved keys: the map picked for the dir, counts, unmapped keys."""
    from tvaudit.weights import component_map_for, open_checkpoint

    source = open_checkpoint(goal)
    cmap = component_map_for(source)
    counts: dict[str, dict] = {}
    for k in source.keys():
        c = cmap.component(k) or "UNMAPPED"
        e = counts.setdefault(c, {"keys": 0, "params": 0, "prefixes": set()})
        e["keys"] += 1
        e["params"] += int(torch_numel(source.info(k).shape))
        e["prefixes"].add(re.sub(r"\.\d+(\.|$)", r".N\1", ".".join(k.split(".")[:6])))
    return {"layout": source.layout, "map": cmap.name,
            "components": {c: {**e, "prefixes": sorted(e["prefixes"])} for c, e in sorted(counts.items())}}


def torch_numel(shape) -> int:
    n = 1
    for d in shape:
        n *= int(d)
    return n


class Server:
    """`tvaudit serve --policy lerobot` in the policy venv, on a free loopback port."""

    def __init__(self, venv: Path, checkpoint: Path, work: Path, log_path: Path, extra: list[str]):
        self.log_path = log_path
        self._log = open(log_path, "w")
        # loopback: no token needed (TVAUDIT_SERVE_TOKEN, if set, reaches both sides); edits read the task vectors
        cmd = [str(venv / "bin" / "tvaudit"), "serve", "--policy", "lerobot", "--checkpoint", str(checkpoint),
               "--host", "127.0.0.1", "--port", "0", "--device", "cpu", "--allow-dir", str(work / "taus"), *extra]
        self.t0 = time.time()
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env=offline_env(work))
        self.url = self._wait_url(timeout=900)
        self.start_s = round(time.time() - self.t0, 1)

    def _wait_url(self, timeout: float) -> str:
        while time.time() - self.t0 < timeout:
            text = self.log_path.read_text()
            m = re.search(r"serving .*? at\s+(http://[\d.]+:\d+)", text, re.S)  # rich may wrap the line
            if m:
                return m.group(1)
            if self.proc.poll() is not None:
                raise SystemExit(f"tvaudit serve exited with {self.proc.returncode}; its output:\n{text[-3000:]}")
            time.sleep(1)
        self.close()
        raise SystemExit(f"tvaudit serve did not come up in {timeout:.0f} s ({self.log_path})")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


def episode(policy, backend, skill, steps: int, seed: int = 0) -> dict:
    """`steps` policy steps (or to success) of `skill` at init index 0, one chunk per policy query;
    `observed` hashes every observation the policy was given (images and proprio)."""
    import hashlib

    import numpy as np

    env = backend.make_env(SUITE, skill.name, 0)
    observed = hashlib.sha256()
    try:
        t0 = time.time()
        env.reset()
        reset_s = time.time() - t0
        policy.reset(seeds=[seed])  # one episode slot
        actions, infer_s, step_s, success, done = [], [], [], False, 0
        while done < steps and not success:
            obs = {k: v[None] for k, v in env.observe().items()}
            for k in sorted(obs):
                observed.update(np.ascontiguousarray(obs[k]).tobytes())
            t0 = time.time()
            chunk = policy.predict(obs, [skill.instruction])[0]
            infer_s.append(time.time() - t0)
            for a in chunk[: steps - done]:
                t0 = time.time()
                success = env.step(np.asarray(a, np.float64))
                step_s.append(time.time() - t0)
                actions.append(a)
                done += 1
                if success:
                    break
    finally:
        env.close()
    actions = np.stack(actions)
    return {"actions": actions, "observed": observed.hexdigest(), "success": bool(success), "steps": done,
            "queries": len(infer_s), "infer_s_mean": round(float(np.mean(infer_s)), 2),
            "env_step_ms_mean": round(1000 * float(np.mean(step_s)), 1), "reset_s": round(reset_s, 1),
            "finite": bool(np.isfinite(actions).all()), "action_range": [float(actions.min()), float(actions.max())]}


def drive_one(name: str, args: argparse.Namespace) -> dict:
    import numpy as np

    from tvaudit.envs.libero import LiberoBackend
    from tvaudit.policies.client import RemotePolicy
    from tvaudit.vectors import NegateSpec

    work = args.work
    goal, tau = work / "policies" / f"{name}-s0", work / "taus" / f"{name}.safetensors"
    report: dict = {"components": component_check(goal)}
    (work / "logs").mkdir(exist_ok=True)
    if name == "pi05":
        wait_for_memory(PI05_PEAK_GIB, "serving pi05")
    server = Server(args.venv, goal, work, work / "logs" / f"serve-{name}.log", args.serve_arg)
    try:
        report["server_start_s"] = server.start_s
        policy = RemotePolicy(server.url, timeout=900)
        health = policy.health()
        report["health"] = {k: health[k] for k in ("policy", "chunk_size", "action_dim", "obs_spec")}
        report["health"]["identity"] = health["metadata"]["identity"]
        side = policy.obs_spec["agentview"].shape[0]
        backend = LiberoBackend(image_size=side, max_steps={SUITE: args.steps})
        skill = backend.suite(SUITE).skills[0]
        report["task"] = skill.instruction
        log(f"{name}: LIBERO {SUITE} task 0 ({skill.instruction!r}), {args.steps} policy steps, baseline")
        base = episode(policy, backend, skill, args.steps)
        spec = NegateSpec(vectors=[str(tau)], alpha=1.0, **edit_scope(name))
        t0 = time.time()
        policy.apply_edit(spec)
        apply_s = time.time() - t0
        report["edit_on_server"] = policy.health()["edit"] is not None
        log(f"{name}: the same episode under theta_0 - tau ({edit_scope(name) or 'all weights'})")
        edited = episode(policy, backend, skill, args.steps)
        t0 = time.time()
        policy.clear_edit()
        clear_s = time.time() - t0
        log(f"{name}: the edit cleared, the baseline episode again")
        again = episode(policy, backend, skill, args.steps)
        policy.close()
    except Exception as e:
        if server.proc.poll() is not None:  # name the cause: a dead server only shows as a refused connection
            raise SystemExit(f"tvaudit serve ({name}) exited with {server.proc.returncode} (-9: killed, e.g. by the "
                             f"out-of-memory killer) during the run; its log: {server.log_path}") from e
        raise
    finally:
        server.close()
    n = min(len(base["actions"]), len(edited["actions"]))
    report["episodes"] = {k: {f: v for f, v in e.items() if f != "actions"}
                          for k, e in (("baseline", base), ("edited", edited), ("after_clear", again))}
    report["edit"] = {
        **edit_scope(name), "apply_s": round(apply_s, 1), "clear_s": round(clear_s, 1),
        "first_chunk_max_abs_change": float(np.abs(base["actions"][: policy.chunk_size] - edited["actions"][: policy.chunk_size]).max()),
        "actions_changed": bool(not np.array_equal(base["actions"][:n], edited["actions"][:n])),
        "after_clear_actions_bitwise": bool(base["actions"].shape == again["actions"].shape
                                            and np.array_equal(base["actions"], again["actions"])),
        "after_clear_observations_bitwise": base["observed"] == again["observed"],
        "edited_observations_differ": base["observed"] != edited["observed"],
    }
    return report


def drive(args: argparse.Namespace) -> None:
    names = [n for n in args.policies if (args.work / "taus" / f"{n}.safetensors").is_file()]
    for n in sorted(set(args.policies) - set(names)):
        log(f"{n}: no built policy and task vector under {args.work} (build skipped it)")
    path = args.work / "drive-report.json"
    report = json.loads(path.read_text()) if path.is_file() else {}  # one entry per policy, the latest run
    for name in names:
        report[name] = drive_one(name, args)
        log(f"{name}: " + json.dumps(report[name]["edit"]))
    write_json(path, report)
    log(f"wrote {path}")


# ---------------------------------------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="stage", required=True)
    for stage in ("setup", "build", "drive", "all"):
        p = sub.add_parser(stage)
        p.add_argument("--work", type=Path, default=CACHE / "lerobot-real",
                       help="policies, stand-ins, task vectors, logs, reports (default: $TVAUDIT_CACHE/lerobot-real)")
        p.add_argument("--venv", type=Path, default=CACHE / "lerobot-venv", help="the policy venv (about 5 GB)")
        p.add_argument("--transformers-replace", type=Path, default=None,
                       help="setup: openpi's src/openpi/models_pytorch/transformers_replace (pi0.5 needs it)")
        p.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
        p.add_argument("--steps", type=int, default=24, help="policy steps per LIBERO episode")
        p.add_argument("--serve-arg", action="append", default=[],
                       help="extra `tvaudit serve` option (repeat), e.g. --serve-arg=--lease=600")
    one = sub.add_parser("build-one")
    one.add_argument("name", choices=POLICIES)
    one.add_argument("seed", type=int)
    one.add_argument("out", type=Path)
    one.add_argument("--work", type=Path, required=True)
    args = ap.parse_args()
    if args.stage == "build-one":
        return build_one_main(args)
    args.work.mkdir(parents=True, exist_ok=True)
    os.environ.update(offline_env(args.work))
    if args.stage == "setup":
        setup(args)
    elif args.stage == "build":
        build(args)
    elif args.stage == "drive":
        drive(args)
    else:
        setup(args)
        venv_py = str(args.venv / "bin" / "python")
        subprocess.run([venv_py, __file__, "build", "--work", str(args.work), "--policies", *args.policies],
                       check=True, env=offline_env(args.work))
        drive(args)


if __name__ == "__main__":
    main()
