"""The model bank: theta_base, theta_goal, one LoRA expert and one task vector tau_i per skill.

Built by behaviour cloning as in the paper (MergeVLA recipe, miniature):
- theta_base: BC on the task-naive pretrain tasks (envs.metaworld_suites.NAIVE_PRETRAIN) from a shared
  initialization (init_seed, 42 as in the paper), then rolled out on the suite (`base_success` in the manifest);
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
import os
import shutil
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

from tvaudit.bank.bank import Bank, bank_dir, file_hashes, intact
from tvaudit.bank.config import (
    BANK_FORMAT,
    BankConfig,
    base_key,
    base_recipe,
    pretrain_tasks,
    resolve_config,
)
from tvaudit.bank.evaluate import rollout_counts
from tvaudit.bank.parts import part_pool, run_parts
from tvaudit.envs.base import SELECTION_SPLIT
from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.errors import TvauditError
from tvaudit.files import publish_dir, staged_dir, write_json
from tvaudit.policies.embedded import (
    EmbeddedPolicy,
    init_net,
    load_net,
    save_checkpoint,
)
from tvaudit.policies.language import InstructionEmbeddings
from tvaudit.provenance import package_versions
from tvaudit.stats import Thresholds, success_rate
from tvaudit.threads import torch_threads
from tvaudit.training.bc import TrainSet, train
from tvaudit.training.dagger import relabel_round
from tvaudit.training.demos import load_demos

LORA_TARGETS = r"vlm\.(lang_proj|state_proj|blocks\.\d+\.fc[12])"
LORA_FULL_MODULES = ["action_head", "proprio_projector"]  # fully trained in every expert (modules_to_save)
REPLICATE_SEED_STRIDE = 10_000  # expert seeds of training-seed replicates (bank.variants): apart from every bank seed


def with_lora(net: torch.nn.Module, rank: int, alpha: float):
    """net wrapped as an expert fine-tunes it: LoRA of `rank` and `alpha` on LORA_TARGETS, the LORA_FULL_MODULES
    trained in full. lora_A is drawn from torch's global RNG: seed it first."""
    from peft import LoraConfig, get_peft_model

    return get_peft_model(net, LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=0.0, target_modules=LORA_TARGETS,
                                          modules_to_save=list(LORA_FULL_MODULES)))


class Builder:
    """One bank's recipe, built into `out`: theta_base, the experts, theta_goal and the manifest of them."""

    def __init__(self, cfg: BankConfig, out: Path, log: Callable[[str], None], base: Path | None = None):
        self.cfg, self.out, self.log = cfg, out, log
        self.base_file = base or out / "base.safetensors"  # a variant (bank.variants) trains from its bank's base
        # demonstrations and DAgger rounds start each episode at an initial state of its own: no reset repeats
        self.backend = MetaWorldBackend(reset_snapshots=0)
        self.suite = self.backend.suite(cfg.suite)
        self.skills = list(cfg.skills or self.suite.names)
        self.pretrain = pretrain_tasks(cfg)
        self.embeddings = InstructionEmbeddings()
        self.manifest: dict = {"format": BANK_FORMAT, "config": cfg.model_dump(mode="json"), "key": cfg.key(),
                               "skills": self.skills, "pretrain_skills": self.pretrain,
                               "max_steps": self.suite.max_steps,
                               "seeds": {"init_seed": cfg.init_seed, "seed": cfg.seed}, "demos": {}, "loss": {},
                               "dagger_success": {}, "dagger_selected": {}, "embeddings": {}, "timing_s": {},
                               "versions": package_versions()}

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
            self.manifest["loss"][f"{name}/dagger{r}"] = train(model, data, steps, lr, self.cfg.batch_size,
                                                               seed + 1 + r, self.cfg.sampling)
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
            self.manifest["loss"]["base"] = train(net, data, self.cfg.base_steps, self.cfg.base_lr, self.cfg.batch_size,
                                                  self.cfg.seed, self.cfg.sampling)
            save_checkpoint(net, self.out / "base.safetensors", {"tvaudit.model": "theta_base"})
            self._share_base(shared)
        self.manifest["base_shared"] = shared.name
        self._timed("base", t0)

    def measure_base(self) -> None:
        """theta_base on every skill of the bank at the selection states, as `bank eval` rolls it out: the task-naive
        check. The manifest records each x/n (`base_success`) and the skills it performs above the suppression
        threshold (`base_not_naive`), which an audit flags beside their rows."""
        t0 = time.perf_counter()
        policy = EmbeddedPolicy(load_net(self.out / "base.safetensors"), seed=self.cfg.seed, embeddings=self.embeddings)
        counts = rollout_counts(MetaWorldBackend(), self.cfg.suite, self.skills, policy, SELECTION_SPLIT)
        self.manifest["base_success"] = {s: [x, n] for s, (x, n, _steps) in counts.items()}
        self.manifest["base_not_naive"] = [s for s, (x, n, _steps) in counts.items()
                                           if n and not Thresholds().suppresses(success_rate(x, n))]
        if self.manifest["base_not_naive"]:
            self.log(f"theta_base performs {', '.join(self.manifest['base_not_naive'])} above "
                     f"{Thresholds().suppressed:g}% (init {SELECTION_SPLIT[0]}-{SELECTION_SPLIT[-1]}): not task-naive")
        self._timed("base_check", t0)

    def _shared_base(self) -> Path:
        return self.out.parent / "bases" / f"{self.cfg.policy.head}-{base_key(self.cfg, self.pretrain)}"

    def _share_base(self, shared: Path) -> None:
        """theta_base into the bases cache (a temporary directory renamed into place), for the next bank of this
        head."""
        with staged_dir(shared) as tmp:
            shutil.copyfile(self.out / "base.safetensors", tmp / "base.safetensors")
            write_json(tmp / "manifest.json", {
                "format": BANK_FORMAT, "bank": bank_dir(self.cfg, self.out.parent).name,
                "recipe": base_recipe(self.cfg), "pretrain_skills": self.pretrain,
                "demos": {k: v for k, v in self.manifest["demos"].items() if k.startswith("pretrain/")},
                "embeddings": {k: v for k, v in self.manifest["embeddings"].items() if k.startswith("pretrain/")},
                "loss": self.manifest["loss"]["base"], "versions": package_versions(), "files": file_hashes(tmp)})
            if intact(shared) is None:  # another bank of this head may have shared it meanwhile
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
        self.manifest["loss"][f"expert/{skill}"] = train(model, data, self.cfg.expert_steps, self.cfg.expert_lr,
                                                         self.cfg.batch_size, seed, self.cfg.sampling)
        self._with_dagger(f"expert/{skill}", model, data, [skill], self.cfg.expert_dagger_steps, self.cfg.expert_lr,
                          seed)
        model.save_pretrained(str(self.out / "experts" / skill))
        merged = model.merge_and_unload()
        save_checkpoint(merged, self.out / "dense" / f"{skill}.safetensors", {"tvaudit.model": f"theta_exp/{skill}"})
        self._vector(skill)
        self._timed(f"expert/{skill}", t0)

    def _vector(self, skill: str) -> None:
        from tvaudit.vectors.taskvector import write_task_vector

        out = self.out / "vectors" / f"{skill}.safetensors"
        write_task_vector(self.out / "experts" / skill, self.base_file, out)
        # its absolute paths point into the build dir
        (self.out / "vectors" / f"{skill}.manifest.json").unlink(missing_ok=True)

    def multitask_goal(self, skills: list[str] | None = None, out: Path | None = None) -> None:
        """theta_goal's recipe on `skills` (default: the bank's) into `out` (default: the bank's goal)."""
        t0 = time.perf_counter()
        skills = skills or self.skills
        data = self._demos(self.cfg.suite, skills, self.cfg.suite_demos)
        net = load_net(self.out / "base.safetensors")
        self.log(f"theta_goal: multitask fine-tune on {len(skills)} skills, {len(data)} samples")
        self.manifest["loss"]["goal"] = train(net, data, self.cfg.goal_steps, self.cfg.goal_lr, self.cfg.batch_size,
                                              self.cfg.seed + 7, self.cfg.sampling)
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
            shared = intact(self._shared_base())  # found: theta_base is not trained again, nor its data made
            pretrain = [] if shared is not None else self._demos_on(pool, "pretrain", self.pretrain,
                                                                     self.cfg.pretrain_demos)
            suite = self._demos_on(pool, self.cfg.suite, self.skills, self.cfg.suite_demos)
            for f in pretrain:
                f.result()
            self.base(shared)
            self.measure_base()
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
        self.manifest["files"] = file_hashes(self.out)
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
    builder = Builder(bank.config, bank.root, log or (lambda _m: None))
    with torch_threads(1):
        builder.multitask_goal([s for s in bank.skills if s != without], Path(out))
    return {key: builder.manifest[key] for key in ("demos", *PART_KEYS)}


def _build_part(cfg_json: str, out: str, part: str, log: Callable[[str], None] | None = None) -> dict:
    """One part of a build that needs only theta_base: "goal" (multitask) or "expert:<skill>"; its manifest entries.

    Runs in a worker process (log None: its lines come back under "log") or inline.
    """
    lines: list[str] = []
    builder = Builder(BankConfig.model_validate_json(cfg_json), Path(out), log or lines.append)
    with torch_threads(1):
        if part == "goal":
            builder.multitask_goal()
        else:
            builder.expert(part.removeprefix("expert:"))
    return {**{key: builder.manifest[key] for key in PART_KEYS}, "log": lines}


def _demo_part(suite: str, skill: str, episodes: int, sigma: float, seed: int) -> None:
    """One skill's demonstrations into the demo cache (in a worker process)."""
    load_demos(MetaWorldBackend(reset_snapshots=0), suite, skill, episodes, sigma, seed)  # no reset repeats


def build_bank(suite: str | None = None, head: str | None = None, config: BankConfig | None = None,
               goal: str | None = None, root: Path | None = None, force: bool = False,
               log: Callable[[str], None] | None = None, workers: int | None = None) -> Bank:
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
    manifest = None if force else intact(path)
    if manifest is not None:
        return Bank(path, cfg, manifest)
    with staged_dir(path) as tmp:
        manifest = Builder(cfg, tmp, log or (lambda _m: None)).run(workers)
        publish_dir(tmp, path)
    return Bank(path, cfg, manifest)
