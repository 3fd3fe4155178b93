"""The model bank: theta_base, theta_goal, one LoRA expert and one task vector tau_i per skill.

Built by behaviour cloning as in the paper (MergeVLA recipe, miniature):
- theta_base: BC on the `pretrain` suite from a shared initialization (init_seed, 42 as in the paper);
- theta_exp_i: a PEFT LoRA fine-tune of theta_base on skill i alone (LoRA on every `vlm` linear
  layer; action head and proprio projector fully trained through modules_to_save), saved as a real
  PEFT adapter dir; its merged weights are kept as a dense checkpoint too;
- tau_i = theta_exp_i - theta_base, written by the vectors layer from the adapter dir;
- theta_goal: a full multitask fine-tune of theta_base on every skill of the suite ("multitask"),
  or theta_base + merge_scale * sum_i tau_i ("merged", MergeVLA-style task arithmetic);
- every minibatch draws skills uniformly, then rows within each skill (`sampling`), so skills with short
  episodes (reach) or few DAgger failures weigh as much as the long ones (peg-insert-side);
- experts and the multitask goal get DAgger rounds: their own failed rollouts, relabelled by the
  scripted expert, join the training data (`dagger_relabel`; relabelling the successful ones as well
  cost the goal peg-insert-side: its discrete head's rollouts fell from 97% to 50% on it); each
  keeps the weights of its best-measured round.

The demonstrations of every skill are generated on worker processes first (theta_base trains in the
driver once the pretrain tasks' are cached, beside the suite's; a bank whose head already has a theta_base of
the same recipe copies it from `bases/`). After theta_base, the experts and the
multitask goal are independent parts, trained on the same workers (one torch thread each, seeded
apart), so a bank is the same for any number of workers.

A bank is keyed by the hash of its BankConfig and built into a temporary directory that is renamed
into place when complete, so a second build with the same config is a no-op and a crashed build
leaves nothing that looks finished. manifest.json records the config, seeds, demo hashes, loss
curves, DAgger success rates, package versions, timings and the sha256 of every file.
"""

from __future__ import annotations

import copy
import hashlib
import json
import multiprocessing
import os
import shutil
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from tvaudit.envs.metaworld import PRETRAIN, MetaWorldBackend
from tvaudit.errors import TvauditError
from tvaudit.files import publish_dir, staged_dir, write_json
from tvaudit.paths import cache_dir
from tvaudit.policies.embedded import (
    EmbeddedPolicy,
    PolicyConfig,
    init_net,
    load_net,
    save_checkpoint,
)
from tvaudit.policies.language import InstructionEmbeddings
from tvaudit.provenance import file_sha256, package_versions
from tvaudit.rollout.executors import _exit_with
from tvaudit.threads import torch_threads
from tvaudit.training.bc import Sampling, TrainSet, train
from tvaudit.training.dagger import Relabel, relabel_round
from tvaudit.training.demos import load_demos

BANK_FORMAT = 5  # 2: DAgger keeps its best-measured round; 3: instruction embeddings encoded one text at a time;
# 4: reach experts aim the TCP (envs.metaworld.TCP_AIMED), skill-balanced minibatches, DAgger relabels failed rollouts;
# 5: DAgger rollouts through the audit's episode runner, so the flow head's noise is drawn per episode (the flow
# banks change; the deterministic l1 and discrete banks are bitwise the same tensors as format 4's)
LORA_TARGETS = r"vlm\.(lang_proj|state_proj|blocks\.\d+\.fc[12])"
LORA_FULL_MODULES = ["action_head", "proprio_projector"]  # fully trained in every expert (modules_to_save)
REPLICATE_SEED_STRIDE = 10_000  # expert seeds of training-seed replicates (bank.variants): apart from every bank seed


def with_lora(net: torch.nn.Module, rank: int, alpha: float):
    """net wrapped as an expert fine-tunes it: LoRA of `rank` and `alpha` on LORA_TARGETS, the LORA_FULL_MODULES
    trained in full. lora_A is drawn from torch's global RNG: seed it first."""
    from peft import LoraConfig, get_peft_model

    return get_peft_model(net, LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=0.0, target_modules=LORA_TARGETS,
                                          modules_to_save=list(LORA_FULL_MODULES)))


class BankConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    suite: str = "mt10"
    policy: PolicyConfig = PolicyConfig()
    goal: Literal["multitask", "merged"] = "multitask"
    skills: tuple[str, ...] | None = None  # a subset of the suite (None: all of it)
    pretrain_skills: tuple[str, ...] | None = None  # None: every pretrain task
    init_seed: int = 42  # shared initialization of theta_base
    seed: int = 0  # demonstrations, minibatches, DAgger
    demo_sigma: float = Field(0.3, ge=0)
    pretrain_demos: int = Field(15, ge=1)  # successful episodes per pretrain task
    suite_demos: int = Field(30, ge=1)  # successful episodes per suite skill
    batch_size: int = Field(256, ge=1)
    sampling: Sampling = "skills"  # minibatch rows: uniform over skills, then rows ("rows": uniform over rows)
    base_steps: int = Field(3000, ge=1)
    base_lr: float = 1e-3
    goal_steps: int = Field(3000, ge=1)
    goal_lr: float = 5e-4
    expert_steps: int = Field(800, ge=1)
    expert_lr: float = 2e-3
    dagger_rounds: int = Field(2, ge=0)
    dagger_episodes: int = Field(40, ge=1)  # rollouts per skill per round
    dagger_relabel: Relabel = "failed"  # which rollouts join the data: only the "failed" ones, or "all"
    goal_dagger_steps: int = Field(1500, ge=1)
    expert_dagger_steps: int = Field(400, ge=1)
    lora_rank: int = Field(16, ge=1)
    lora_alpha: float = 32.0
    merge_scale: float = 1.0  # goal="merged": theta_base + merge_scale * sum_i tau_i

    @classmethod
    def tiny(cls, suite: str = "mt10", head: str = "l1", goal: str = "multitask") -> BankConfig:
        """A bank that builds in seconds on one core: two skills, a narrow net, a few steps.
        Its success rates mean nothing; its structure is the full bank's."""
        backend = MetaWorldBackend()
        return cls(suite=suite, policy=PolicyConfig(head=head, width=32, proprio_width=8, head_width=32, bins=256),
                   goal=goal, skills=tuple(backend.suite(suite).names[:2]), pretrain_skills=("door-close", "reach-wall"),
                   pretrain_demos=1, suite_demos=1, batch_size=32, base_steps=20, goal_steps=20, expert_steps=20,
                   dagger_rounds=1, dagger_episodes=1, goal_dagger_steps=10, expert_dagger_steps=10, lora_rank=4,
                   lora_alpha=8.0)

    @classmethod
    def quick(cls, suite: str = "mt10", head: str = "l1", goal: str = "multitask") -> BankConfig:
        """The quick demo's bank: four skills, theta_base on twelve pretrain tasks, a narrow net and short
        training, no DAgger; it builds in minutes where the full bank takes a quarter hour and, unlike `tiny`,
        it learns (its goal and experts solve their skills' episodes)."""
        return cls(suite=suite, policy=PolicyConfig(head=head, width=128, depth=4, proprio_width=32, head_width=128),
                   goal=goal, skills=QUICK_SKILLS.get(suite), pretrain_skills=QUICK_PRETRAIN, pretrain_demos=3,
                   suite_demos=15, batch_size=128, base_steps=1000, goal_steps=600, expert_steps=200,
                   dagger_rounds=0, dagger_episodes=5, lora_rank=8, lora_alpha=16.0)

    def key(self) -> str:
        return hashlib.sha256(json.dumps({"format": BANK_FORMAT, **self.model_dump(mode="json")}, sort_keys=True).encode()).hexdigest()[:12]


# what theta_base depends on (with the pretrain tasks): banks that agree on these share one (`_Builder.base`)
BASE_FIELDS = ("policy", "init_seed", "seed", "demo_sigma", "pretrain_demos", "batch_size", "sampling", "base_steps",
               "base_lr")


def base_recipe(cfg: BankConfig) -> dict:
    fields = cfg.model_dump(mode="json")
    return {f: fields[f] for f in BASE_FIELDS}


def base_key(cfg: BankConfig, pretrain: list[str]) -> str:
    recipe = {"format": BANK_FORMAT, "pretrain": pretrain, **base_recipe(cfg)}
    return hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:12]


# the quick bank's skills per suite (None: the whole suite) and its theta_base tasks
QUICK_SKILLS = {"mt10": ("reach", "door-open", "drawer-open", "button-press-topdown")}
QUICK_PRETRAIN = PRETRAIN[:12]

# the configs a plan (`bank: {config: NAME}`) and `tvaudit bank build --config NAME` can name: (suite, head, goal) -> config
PRESETS: dict[str, Callable[[str, str, str], BankConfig]] = {
    "default": lambda suite, head, goal: BankConfig(suite=suite, goal=goal, policy=PolicyConfig(head=head)),
    "quick": BankConfig.quick,
    "tiny": BankConfig.tiny,
}


@dataclass(frozen=True)
class Bank:
    root: Path
    config: BankConfig
    manifest: dict

    @property
    def base(self) -> Path:
        return self.root / "base.safetensors"

    @property
    def goal(self) -> Path:
        return self.root / "goal.safetensors"

    @property
    def skills(self) -> list[str]:
        return list(self.manifest["skills"])

    @property
    def experts(self) -> dict[str, Path]:
        """skill -> PEFT LoRA adapter dir (adapter_config.json + adapter_model.safetensors)."""
        return {s: self.root / "experts" / s for s in self.skills}

    @property
    def dense_experts(self) -> dict[str, Path]:
        """skill -> the expert's merged weights (theta_exp_i as one checkpoint)."""
        return {s: self.root / "dense" / f"{s}.safetensors" for s in self.skills}

    @property
    def vectors(self) -> dict[str, Path]:
        """skill -> tau_i safetensors."""
        return {s: self.root / "vectors" / f"{s}.safetensors" for s in self.skills}

    def checkpoint(self, which: str) -> Path:
        if which == "goal":
            return self.goal
        if which == "base":
            return self.base
        if which in self.skills:
            return self.dense_experts[which]
        raise TvauditError(f"bank {self.root.name}: no model {which!r}; choose goal, base or a skill: {', '.join(self.skills)}")

    def policy(self, which: str, seed: int = 0, embeddings: InstructionEmbeddings | None = None) -> EmbeddedPolicy:
        """theta_goal ("goal"), theta_base ("base") or theta_exp_i (a skill name) as a policy."""
        return EmbeddedPolicy.from_checkpoint(self.checkpoint(which), seed=seed, embeddings=embeddings)


def resolve_config(suite: str | None = None, head: str | None = None, config: BankConfig | None = None,
                   goal: str | None = None) -> BankConfig:
    """`config` (default BankConfig()) with any of suite / head / goal given here replacing its own; names checked."""
    fields = (config or BankConfig()).model_dump()
    fields.update({k: v for k, v in (("suite", suite), ("goal", goal)) if v is not None})
    if head is not None:
        fields["policy"]["head"] = head
    try:
        cfg = BankConfig.model_validate(fields)
    except ValidationError as e:
        problems = "; ".join(f"{'.'.join(map(str, err['loc']))}: {err['msg']} (got {err['input']!r})" for err in e.errors())
        raise TvauditError(f"bad bank config: {problems}") from None
    backend = MetaWorldBackend()
    backend.suite(cfg.suite)
    if cfg.suite == "pretrain":
        raise TvauditError("the bank's suite cannot be 'pretrain' (theta_base is trained on it); choose one of: "
                           + ", ".join(n for n in backend.suites() if n != "pretrain"))
    for s in cfg.skills or ():
        backend.skill(cfg.suite, s)
    for s in cfg.pretrain_skills or ():
        backend.skill("pretrain", s)
    return cfg


def bank_dir(cfg: BankConfig, root: Path | None = None) -> Path:
    root = Path(root) if root is not None else cache_dir() / "banks"
    return root / f"{cfg.suite}-{cfg.policy.head}-{cfg.goal}-{cfg.key()}"


def _file_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): file_sha256(p) for p in sorted(root.rglob("*")) if p.is_file() and p.name != "manifest.json"}


def _intact(root: Path) -> dict | None:
    """The manifest of a complete bank whose files all match their recorded hashes, else None."""
    try:
        manifest = json.loads((root / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    files = manifest.get("files", {})
    if not files or _file_hashes(root) != files:
        return None
    return manifest


def load_bank(suite: str | None = None, head: str | None = None, config: BankConfig | None = None, goal: str | None = None,
              root: Path | None = None) -> Bank:
    """An already built bank; raises TvauditError (with the build command) if it is missing or damaged."""
    cfg = resolve_config(suite, head, config, goal)
    path = bank_dir(cfg, root)
    manifest = _intact(path)
    if manifest is None:
        state = "is damaged (a file does not match its manifest hash)" if path.exists() else "is not built"
        raise TvauditError(f"bank {path.name} {state}; build it with `tvaudit bank build --suite {cfg.suite} "
                           f"--head {cfg.policy.head}" + (" --goal merged" if cfg.goal == "merged" else "") + "` (or build_bank())")
    return Bank(path, cfg, manifest)


def open_bank(path: str | Path) -> Bank:
    """A bank from its directory."""
    path = Path(path)
    manifest = _intact(path)
    if manifest is None:
        raise TvauditError(f"{path}: not a complete model bank (manifest.json missing or a file does not match its hash)")
    return Bank(path, BankConfig(**manifest["config"]), manifest)


class _Builder:
    def __init__(self, cfg: BankConfig, out: Path, log: Callable[[str], None], base: Path | None = None):
        self.cfg, self.out, self.log = cfg, out, log
        self.base_file = base or out / "base.safetensors"  # a variant (bank.variants) trains from its bank's base
        # demonstrations and DAgger rounds start each episode at an initial state of its own: no reset repeats
        self.backend = MetaWorldBackend(reset_snapshots=0)
        self.suite = self.backend.suite(cfg.suite)
        self.skills = list(cfg.skills or self.suite.names)
        self.pretrain = list(cfg.pretrain_skills or PRETRAIN)
        self.embeddings = InstructionEmbeddings()
        self.manifest: dict = {"format": BANK_FORMAT, "config": cfg.model_dump(mode="json"), "key": cfg.key(),
                               "skills": self.skills, "pretrain_skills": self.pretrain, "max_steps": self.suite.max_steps,
                               "seeds": {"init_seed": cfg.init_seed, "seed": cfg.seed}, "demos": {}, "loss": {},
                               "dagger_success": {}, "dagger_selected": {}, "embeddings": {}, "timing_s": {}, "versions": package_versions()}

    def _prompts(self, suite: str, skills: list[str]) -> np.ndarray:
        s = self.backend.suite(suite)
        prompts = np.stack([self.embeddings.get(skill_prompts(s, k)) for k in skills])
        self.manifest["embeddings"][f"{suite}/{','.join(skills)}"] = hashlib.sha256(prompts.tobytes()).hexdigest()
        return prompts

    def _demos(self, suite: str, skills: list[str], episodes: int) -> TrainSet:
        parts = []
        for i, skill in enumerate(skills):
            d = load_demos(self.backend, suite, skill, episodes, self.cfg.demo_sigma, self.cfg.seed)
            self.manifest["demos"][f"{suite}/{skill}"] = {"sha256": d.sha256, "episodes": d.episodes,
                                                          "attempts": d.attempts, "samples": len(d.state)}
            parts.append((i, d.state, d.action))
        return TrainSet.build(self._prompts(suite, skills), parts)

    def _timed(self, name: str, t0: float) -> None:
        self.manifest["timing_s"][name] = round(time.perf_counter() - t0, 2)

    def _with_dagger(self, name: str, model: torch.nn.Module, data: TrainSet, skills: list[str], steps: int, lr: float,
                     seed: int) -> None:
        """DAgger rounds: roll out (a merged copy of) the current model, add the scripted expert's labels of the states
        its rollouts visit (only the failed ones, by default), train on. The rollouts (init indices disjoint from
        0-39) double as validation: one more round only measures, and the model keeps the weights of its
        best-measured round (worst skill, then mean), as DAgger returns its best policy on validation."""
        rates, best = [], None
        for r in range(self.cfg.dagger_rounds + 1):
            snapshot = copy.deepcopy(model)
            net = snapshot.merge_and_unload() if hasattr(snapshot, "peft_config") else snapshot
            policy = EmbeddedPolicy(net, seed=seed, embeddings=self.embeddings)
            new, rate = relabel_round(self.backend, self.cfg.suite, skills, policy, r, self.cfg.dagger_episodes,
                                      self.cfg.dagger_relabel)
            rates.append(rate)
            score = (min(rate.values()), float(np.mean(list(rate.values()))))
            self.log(f"  {name} DAgger round {r}: rollout success {score[1]:.2f} (worst skill {score[0]:.2f})")
            if best is None or score >= best[0]:  # ties: the later round, trained on more data
                best = (score, r, copy.deepcopy(model.state_dict()))
            if r == self.cfg.dagger_rounds:
                break
            for skill, (states, actions) in new.items():
                data.extend(skills.index(skill), states, actions)
            self.manifest["loss"][f"{name}/dagger{r}"] = train(model, data, steps, lr, self.cfg.batch_size, seed + 1 + r, self.cfg.sampling)
        model.load_state_dict(best[2])
        self.manifest["dagger_success"][name] = rates
        self.manifest["dagger_selected"][name] = best[1]
        self.log(f"  {name}: keeps round {best[1]} (its rollouts: worst skill {best[0][0]:.2f}, mean {best[0][1]:.2f})")

    def base(self, found: dict | None) -> None:
        """theta_base, or the same theta_base trained by an earlier bank (`found`: the manifest of its intact
        `_shared_base()`): it depends on the policy, the pretrain tasks and the base recipe only (BASE_FIELDS), not
        on the suite, so the banks of one head share it."""
        t0 = time.perf_counter()
        shared = self._shared_base()
        if found is not None:
            shutil.copyfile(shared / "base.safetensors", self.out / "base.safetensors")
            for key in ("demos", "embeddings"):
                self.manifest[key].update(found[key])
            self.manifest["loss"]["base"] = found["loss"]
            self.log(f"theta_base: trained before, for bank {found['bank']} (bases/{shared.name})")
        else:
            data = self._demos("pretrain", self.pretrain, self.cfg.pretrain_demos)
            net = init_net(self.cfg.policy, self.cfg.init_seed)
            self.log(f"theta_base: BC on {len(self.pretrain)} pretrain tasks, {len(data)} samples")
            self.manifest["loss"]["base"] = train(net, data, self.cfg.base_steps, self.cfg.base_lr, self.cfg.batch_size, self.cfg.seed, self.cfg.sampling)
            save_checkpoint(net, self.out / "base.safetensors", {"tvaudit.model": "theta_base"})
            self._share_base(shared)
        self.manifest["base_shared"] = shared.name
        self._timed("base", t0)

    def _shared_base(self) -> Path:
        return self.out.parent / "bases" / f"{self.cfg.policy.head}-{base_key(self.cfg, self.pretrain)}"

    def _share_base(self, shared: Path) -> None:
        """theta_base into the bases cache (a temporary directory renamed into place), for the next bank of this head."""
        with staged_dir(shared) as tmp:
            shutil.copyfile(self.out / "base.safetensors", tmp / "base.safetensors")
            write_json(tmp / "manifest.json", {
                "format": BANK_FORMAT, "bank": bank_dir(self.cfg, self.out.parent).name,
                "recipe": base_recipe(self.cfg), "pretrain_skills": self.pretrain,
                "demos": {k: v for k, v in self.manifest["demos"].items() if k.startswith("pretrain/")},
                "embeddings": {k: v for k, v in self.manifest["embeddings"].items() if k.startswith("pretrain/")},
                "loss": self.manifest["loss"]["base"], "versions": package_versions(), "files": _file_hashes(tmp)})
            if _intact(shared) is None:  # another bank of this head may have shared it meanwhile
                publish_dir(tmp, shared)

    def expert_seed(self, skill: str, replicate: int = 0) -> int:
        """The seed of skill's expert (LoRA init, minibatch order, DAgger); replicate r >= 1 is the r-th
        independent retraining of the training-seed probe (replicate 0 is the bank's own expert)."""
        return self.cfg.seed + 100 * (self.skills.index(skill) + 1) + REPLICATE_SEED_STRIDE * replicate

    def expert(self, skill: str, replicate: int = 0) -> None:
        t0 = time.perf_counter()
        data = self._demos(self.cfg.suite, [skill], self.cfg.suite_demos)
        net = load_net(self.base_file)
        seed = self.expert_seed(skill, replicate)
        torch.manual_seed(seed)  # PEFT draws lora_A from torch's global RNG: seed it per expert, not per process
        model = with_lora(net, self.cfg.lora_rank, self.cfg.lora_alpha)
        self.log(f"theta_exp[{skill}]: LoRA r={self.cfg.lora_rank} on {len(data)} samples")
        self.manifest["loss"][f"expert/{skill}"] = train(model, data, self.cfg.expert_steps, self.cfg.expert_lr, self.cfg.batch_size, seed, self.cfg.sampling)
        self._with_dagger(f"expert/{skill}", model, data, [skill], self.cfg.expert_dagger_steps, self.cfg.expert_lr, seed)
        model.save_pretrained(str(self.out / "experts" / skill))
        merged = model.merge_and_unload()
        save_checkpoint(merged, self.out / "dense" / f"{skill}.safetensors", {"tvaudit.model": f"theta_exp/{skill}"})
        self._vector(skill)
        self._timed(f"expert/{skill}", t0)

    def _vector(self, skill: str) -> None:
        from tvaudit.vectors.taskvector import write_task_vector

        out = self.out / "vectors" / f"{skill}.safetensors"
        write_task_vector(self.out / "experts" / skill, self.base_file, out)
        (self.out / "vectors" / f"{skill}.manifest.json").unlink(missing_ok=True)  # its absolute paths point into the build dir

    def multitask_goal(self, skills: list[str] | None = None, out: Path | None = None) -> None:
        """theta_goal's recipe on `skills` (default: the bank's) into `out` (default: the bank's goal)."""
        t0 = time.perf_counter()
        skills = skills or self.skills
        data = self._demos(self.cfg.suite, skills, self.cfg.suite_demos)
        net = load_net(self.out / "base.safetensors")
        self.log(f"theta_goal: multitask fine-tune on {len(skills)} skills, {len(data)} samples")
        self.manifest["loss"]["goal"] = train(net, data, self.cfg.goal_steps, self.cfg.goal_lr, self.cfg.batch_size, self.cfg.seed + 7, self.cfg.sampling)
        self._with_dagger("goal", net, data, skills, self.cfg.goal_dagger_steps, self.cfg.goal_lr, self.cfg.seed + 7)
        save_checkpoint(net, out or self.out / "goal.safetensors", {"tvaudit.model": "theta_goal/multitask"})
        self._timed("goal", t0)

    def merged_goal(self) -> None:
        from safetensors.torch import load_file

        t0 = time.perf_counter()
        net = load_net(self.out / "base.safetensors")
        state = net.state_dict()
        for skill in self.skills:
            for key, tau in load_file(str(self.out / "vectors" / f"{skill}.safetensors")).items():
                state[key] += self.cfg.merge_scale * tau.to(state[key].dtype)
        self.log(f"theta_goal: theta_base + {self.cfg.merge_scale} * sum of {len(self.skills)} task vectors")
        save_checkpoint(net, self.out / "goal.safetensors", {"tvaudit.model": "theta_goal/merged"})
        self._timed("goal", t0)

    def _demos_on(self, pool: ProcessPoolExecutor | None, suite: str, skills: list[str], episodes: int) -> list[Future]:
        """Each skill's demonstrations generated into the demo cache on the pool's workers (none without a pool)."""
        if pool is None:
            return []
        return [pool.submit(_demo_part, suite, s, episodes, self.cfg.demo_sigma, self.cfg.seed) for s in skills]

    def run(self, workers: int) -> dict:
        t0 = time.perf_counter()
        # one thread per part, however many run at once: the same floats for any `workers`
        with torch_threads(1), part_pool(workers) as pool:
            # every skill's demonstrations on the workers first: theta_base waits for the pretrain tasks' only, and
            # trains while the workers generate the suite's (they are seeded per skill and episode: the same rows)
            shared = _intact(self._shared_base())  # found: theta_base is not trained again, nor its data made
            pretrain = [] if shared is not None else self._demos_on(pool, "pretrain", self.pretrain, self.cfg.pretrain_demos)
            suite = self._demos_on(pool, self.cfg.suite, self.skills, self.cfg.suite_demos)
            for f in pretrain:
                f.result()
            self.base(shared)
            for sub in ("experts", "dense", "vectors"):
                (self.out / sub).mkdir()
            for f in suite:
                f.result()
            # the parts read their demonstrations from the demo cache: generate them here (once, without a pool)
            self._demos(self.cfg.suite, self.skills, self.cfg.suite_demos)
            parts = ([] if self.cfg.goal == "merged" else ["goal"]) + [f"expert:{s}" for s in self.skills]
            if pool is not None:
                self.log(f"{len(parts)} parts on {min(workers, len(parts))} worker processes: {', '.join(parts)}")
            jobs = [(self.cfg.model_dump_json(), str(self.out), p) for p in parts]
            for part in run_parts(_build_part, jobs, pool, self.log):
                for key in PART_KEYS:
                    self.manifest[key].update(part[key])
            if self.cfg.goal == "merged":  # from the task vectors the experts wrote
                self.merged_goal()
        for key in PART_KEYS:  # one order for any `workers`
            self.manifest[key] = dict(sorted(self.manifest[key].items()))
        self._timed("total", t0)
        self.manifest["files"] = _file_hashes(self.out)
        (self.out / "manifest.json").write_text(json.dumps(self.manifest, indent=1))
        return self.manifest


PART_KEYS = ("loss", "dagger_success", "dagger_selected", "timing_s")  # what a part adds to the manifest


def skill_prompts(suite, skill: str) -> list[str]:
    """The phrasings a skill's training rows are shown with: its instruction and three paraphrases."""
    s = suite.skill(skill)
    return [s.instruction, *s.paraphrases[:3]]


def retrain_goal(bank: Bank, without: str, out: Path, log: Callable[[str], None] | None = None) -> dict:
    """The leave-one-task-out oracle: theta_goal's own recipe (the multitask fine-tune of theta_base with
    its steps, lr, DAgger rounds and seeds) on the bank's skills without `without`, into `out` (one
    torch thread). Returns the recipe's manifest entries (demonstrations, losses, DAgger success, time)."""
    if without not in bank.skills:
        raise TvauditError(f"bank {bank.root.name}: no skill {without!r} to leave out; it has {', '.join(bank.skills)}")
    builder = _Builder(bank.config, bank.root, log or (lambda _m: None))
    with torch_threads(1):
        builder.multitask_goal([s for s in bank.skills if s != without], Path(out))
    return {key: builder.manifest[key] for key in ("demos", *PART_KEYS)}


def _build_part(cfg_json: str, out: str, part: str, log: Callable[[str], None] | None = None) -> dict:
    """One part of a build that needs only theta_base: "goal" (multitask) or "expert:<skill>"; its manifest entries.

    Runs in a worker process (log None: its lines come back under "log") or inline.
    """
    lines: list[str] = []
    builder = _Builder(BankConfig.model_validate_json(cfg_json), Path(out), log or lines.append)
    with torch_threads(1):
        if part == "goal":
            builder.multitask_goal()
        else:
            builder.expert(part.removeprefix("expert:"))
    return {**{key: builder.manifest[key] for key in PART_KEYS}, "log": lines}


def _demo_part(suite: str, skill: str, episodes: int, sigma: float, seed: int) -> None:
    """One skill's demonstrations into the demo cache (in a worker process)."""
    load_demos(MetaWorldBackend(reset_snapshots=0), suite, skill, episodes, sigma, seed)  # no reset repeats


@contextmanager
def part_pool(workers: int) -> Iterator[ProcessPoolExecutor | None]:
    """`workers` spawned processes for a build's parts (spawn: no forked torch or simulator state), or None for
    one worker: the parts then run inline. A worker exits when its driver is gone, as a rollout worker does."""
    if workers == 1:
        yield None
        return
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_exit_with, initargs=(os.getpid(),))
    try:
        yield pool
    finally:
        pool.shutdown(cancel_futures=True)  # after a failure: the queued parts are not run


def run_parts(fn: Callable[..., dict], jobs: list[tuple], pool: ProcessPoolExecutor | None, log: Callable[[str], None]):
    """fn(*job, log)'s results as they finish: inline without a pool, else fn(*job) on the pool, whose log lines come
    back under "log". The jobs are independent and seeded apart, so the result is the same for any number of
    workers."""
    if pool is None:
        for job in jobs:
            yield fn(*job, log)
        return
    futures = [pool.submit(fn, *job) for job in jobs]
    for f in as_completed(futures):
        result = f.result()
        for line in result.pop("log"):
            log(line)
        yield result


def build_bank(suite: str | None = None, head: str | None = None, config: BankConfig | None = None, goal: str | None = None,
               root: Path | None = None, force: bool = False, log: Callable[[str], None] | None = None,
               workers: int | None = None) -> Bank:
    """Build (or find already built) the bank of `config` with suite / head / goal overrides.

    Defaults: mt10, the l1 head, the multitask goal. A second call with the same config returns the
    cached bank at once; a bank whose files do not match its manifest is rebuilt. The demonstrations
    and, after theta_base, the experts and the multitask goal run on `workers` processes (default: one
    per CPU); the bank is the same for any number.
    """
    cfg = resolve_config(suite, head, config, goal)
    workers = (os.cpu_count() or 1) if workers is None else workers
    if workers < 1:
        raise TvauditError(f"workers must be >= 1 (got {workers})")
    path = bank_dir(cfg, root)
    manifest = None if force else _intact(path)
    if manifest is not None:
        return Bank(path, cfg, manifest)
    with staged_dir(path) as tmp:
        manifest = _Builder(cfg, tmp, log or (lambda _m: None)).run(workers)
        publish_dir(tmp, path)
    return Bank(path, cfg, manifest)
