"""Trained checkpoints of the embedded bank for the removal baselines (E1) and the relearning probe,
cached by content.

A job is one training run: a removal method on a target, from theta_goal; the retrain oracle for a
target (theta_goal's recipe without it, bank.build.retrain_goal); or the relearning fine-tune of a
start (theta_goal, theta_base, negated theta_goal, a removal checkpoint). Its cache key hashes what
determines the result: FORMAT, the job, the method, its resolved rule, the target, the sha256 of
the weights it starts from (and of theta_base and the bank's recipe for a retrain) and the content
hash of its demonstrations. cache_dir()/trained/<name>-<key>/ holds one checkpoint per step budget
(safetensors with the policy config, written atomically) and manifest.json (those inputs, each
file's sha256, wall and CPU seconds to reach each budget, the loss curves, package versions). A
budget whose file matches its recorded hash is never trained again; the missing jobs run in
spawned processes on one torch thread each (in an audit, in the background: Trainer), so no result
depends on how many run at once, or when.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from concurrent import futures
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

from tvaudit.bank.bank import Bank
from tvaudit.bank.build import retrain_goal, skill_prompts
from tvaudit.bank.config import BankConfig
from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.errors import TvauditError
from tvaudit.files import write_json
from tvaudit.paths import cache_dir
from tvaudit.policies.embedded import EmbeddedModel, load_net, save_checkpoint
from tvaudit.policies.language import InstructionEmbeddings
from tvaudit.provenance import (
    cached_file_sha256,
    canonical_json,
    json_sha256,
    package_versions,
)
from tvaudit.rollout.pool import close_pool, spawn_pool
from tvaudit.training.demos import load_demos
from tvaudit.training.removal import (
    DemoSet,
    RemovalRule,
    TrainRule,
    finetune,
    get_method,
    unlearn,
)

FORMAT = 1
MANIFEST = "manifest.json"
JobKind = Literal["unlearn", "retrain", "relearn"]


@dataclass(frozen=True)
class Job:
    """One training run. `name` is the method (unlearn), "retrain", or the start's name (relearn);
    `rule` the resolved rule as JSON; a relearn job's start is a checkpoint, optionally with an
    in-place edit (JSON edit spec) applied to it, and `start_id` that start's content identity."""

    kind: JobKind
    bank: str
    name: str
    target: str
    budgets: tuple[int, ...]
    rule: str = "{}"
    controls: tuple[str, ...] = ()
    start: str | None = None
    start_edit: str | None = None
    start_id: str = ""


def bank_at(root: str | Path) -> Bank:
    """The bank in `root`, from its manifest (its files were checked when the audit opened it)."""
    root = Path(root)
    manifest = json.loads((root / MANIFEST).read_text())
    return Bank(root, BankConfig(**manifest["config"]), manifest)


def demo_set(bank: Bank, skills: Sequence[str]) -> tuple[DemoSet, str]:
    """The bank's demonstrations of `skills` (the rows its experts and theta_goal were trained on),
    each shown with the phrasings the bank trained it with, and their content hash."""
    return _demo_set(bank.config.model_dump_json(), tuple(skills), str(cache_dir()))


@lru_cache(maxsize=16)
def _demo_set(cfg_json: str, skills: tuple[str, ...], cache: str) -> tuple[DemoSet, str]:
    # memoized: a run looks its jobs up on every planning round
    # demos: no reset repeats
    backend, cfg = MetaWorldBackend(reset_snapshots=0), BankConfig.model_validate_json(cfg_json)
    suite = backend.suite(cfg.suite)
    parts = []
    for skill in skills:
        d = load_demos(backend, cfg.suite, skill, cfg.suite_demos, cfg.demo_sigma, cfg.seed)
        parts.append((skill, skill_prompts(suite, skill), {"state": d.state}, d.action))
    data = DemoSet.build(parts)
    return data, data.sha256()


def recipe_steps(cfg: BankConfig) -> int:
    """Gradient steps of theta_goal's recipe (multitask fine-tune plus its DAgger rounds)."""
    return cfg.goal_steps + cfg.dagger_rounds * cfg.goal_dagger_steps


def _data(job: Job, bank: Bank) -> dict[str, tuple[DemoSet, str]]:
    """The job's demonstration sets: the target's (forget) and, for a retain-aware method, the controls'."""
    if job.kind == "retrain":
        return {}
    sets = {"forget": demo_set(bank, [job.target])}
    if job.kind == "unlearn" and get_method(job.name).uses_retain:
        sets["retain"] = demo_set(bank, job.controls)
    return sets


def identity(job: Job, bank: Bank | None = None) -> dict[str, Any]:
    """Everything the job's checkpoints are a function of (hashed into its cache key)."""
    bank = bank or bank_at(job.bank)
    out: dict[str, Any] = {"format": FORMAT, "kind": job.kind, "name": job.name, "target": job.target}
    if job.kind == "retrain":
        out.update(recipe=bank.config.model_dump(mode="json"), theta_base=cached_file_sha256(bank.base),
                   skills=[s for s in bank.skills if s != job.target])
        return out
    out["rule"] = json.loads(job.rule)
    out["start"] = job.start_id if job.kind == "relearn" else f"sha256:{cached_file_sha256(bank.goal)}"
    out["data"] = {k: {"skills": list(v.skills), "sha256": sha} for k, (v, sha) in _data(job, bank).items()}
    return out


def job_dir(job: Job, bank: Bank | None = None) -> Path:
    key = json_sha256(identity(job, bank))[:16]
    return cache_dir() / "trained" / f"{job.kind}-{job.name.replace('@', '-')}-{job.target}-{key}"


def _read_manifest(path: Path) -> dict:
    try:
        return json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError):
        return {}


def lookup(job: Job, bank: Bank | None = None) -> tuple[dict[int, Path], dict] | None:
    """The job's checkpoints per budget and its manifest, if every budget is cached intact."""
    d = job_dir(job, bank)
    manifest = _read_manifest(d)
    saved = manifest.get("budgets", {})
    out = {}
    for n in job.budgets:
        entry = saved.get(str(n))
        path = d / f"step-{n}.safetensors"
        if entry is None or not path.is_file() or cached_file_sha256(path) != entry["sha256"]:
            return None
        out[n] = path
    return out, manifest


def _start_net(job: Job, bank: Bank):
    """The weights a job trains from: theta_goal, or a relearning start (a checkpoint, maybe edited in place
    exactly as a rollout worker edits its resident policy)."""
    if job.kind != "relearn":
        return load_net(bank.goal)
    net = load_net(job.start)
    if job.start_edit is not None:
        from tvaudit.vectors import apply_inplace, parse_spec

        apply_inplace(net.state_dict(), parse_spec(json.loads(job.start_edit)))  # not reverted: it is the start
    return net


def _write(net, path: Path, state: dict | None = None) -> str:
    """The checkpoint with its policy config as the only metadata: safetensors writes a metadata map in
    no fixed order, so a second entry would give the same weights different bytes (and conditions)."""
    if state is not None:
        net.load_state_dict({**net.state_dict(), **state})
    return cached_file_sha256(save_checkpoint(net, path))


def train_job(job: Job, log: Callable[[str], None] | None = None) -> dict:
    """Run one job and cache its checkpoints (inline or in a worker process); returns its manifest."""
    log = log or (lambda _m: None)
    bank = bank_at(job.bank)
    d = job_dir(job, bank)
    d.mkdir(parents=True, exist_ok=True)
    manifest = {"identity": identity(job, bank), "job": asdict(job), "versions": package_versions(),
                "budgets": dict(_read_manifest(d).get("budgets", {}))}
    label = f"{job.kind}/{job.name}/{job.target}"
    t0, c0 = time.perf_counter(), time.process_time()
    if job.kind == "retrain":
        (n,) = job.budgets
        log(f"retrain oracle for {job.target}: theta_goal's recipe on {len(bank.skills) - 1} skills")
        path = d / f"step-{n}.safetensors"
        manifest["recipe"] = retrain_goal(bank, job.target, path, log)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        manifest["budgets"][str(n)] = {"sha256": _write(load_net(path), path), "wall_s": wall, "cpu_s": cpu}
    else:
        data = {k: v for k, (v, _sha) in _data(job, bank).items()}
        net = _start_net(job, bank)
        model = EmbeddedModel(net, InstructionEmbeddings())
        if job.kind == "unlearn":
            log(f"{job.name} on {job.target}: {max(job.budgets)} steps")
            out = unlearn(model, job.name, data["forget"], data.get("retain"),
                          RemovalRule.model_validate_json(job.rule), job.budgets)
        else:
            log(f"relearning {job.target} from {job.name}: {max(job.budgets)} steps")
            out = finetune(model, data["forget"], TrainRule.model_validate_json(job.rule), job.budgets, label)
        manifest["curves"] = out.curves
        for n in job.budgets:
            sha = _write(load_net(bank.goal), d / f"step-{n}.safetensors", out.states[n])
            manifest["budgets"][str(n)] = {"sha256": sha, "wall_s": out.wall_s[n], "cpu_s": out.cpu_s[n]}
    write_json(d / MANIFEST, manifest)
    return manifest


def _in_worker(job_json: str) -> list[str]:
    lines: list[str] = []
    train_job(Job(**{k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(job_json).items()}), lines.append)
    return lines


Found = tuple[dict[int, Path], dict]  # a job's checkpoints per budget and its manifest


def _found(job: Job) -> Found:
    found = lookup(job)
    if found is None:
        raise TvauditError(f"{job.kind} {job.name} on {job.target}: its checkpoints are not in the cache after "
                           f"training ({job_dir(job)}); check that the cache dir is writable")
    return found


class CachedOnly:
    """The trainer of a run read back: each job's cached checkpoints, or None (pending); nothing is trained."""

    def results(self, jobs: Sequence[Job]) -> list[Found | None]:
        return [lookup(j) for j in jobs]

    def wait(self) -> bool:
        return False


class Trainer:
    """Training jobs in the background, so that an audit rolls out what needs no checkpoint while they train.

    `results` gives each cached job's checkpoints and starts the others (each once) on up to `workers` spawned
    processes, None for a job until it has finished; `wait` blocks until a running job finishes. With one worker
    the jobs train inline, in `results`. A failed job raises from the next `results` or `wait`.
    """

    def __init__(self, workers: int | None = None, log: Callable[[str], None] | None = None):
        self.workers = workers or os.cpu_count() or 1
        self.log = log or (lambda _m: None)
        self._pool: ProcessPoolExecutor | None = None
        # by job directory: jobs that differ only in their budgets are one run, and write the same files
        self._running: dict[Path, Future] = {}

    def results(self, jobs: Sequence[Job]) -> list[Found | None]:
        self._collect()
        dirs = [job_dir(j) for j in jobs]
        todo = {}
        for j, d in zip(jobs, dirs):
            if d not in self._running and d not in todo and lookup(j) is None:
                todo[d] = j
        # the longest first: the others fill the other cores
        order = sorted(todo, key=lambda d: todo[d].kind != "retrain")
        if todo:
            names = ", ".join(f"{todo[d].kind} {todo[d].name} on {todo[d].target}" for d in order)
            where = "inline" if self.workers == 1 else f"in the background on {self.workers} process(es)"
            self.log(f"training {len(todo)} checkpoint run(s) {where}, cached for later runs: {names}")
        for d in order:
            if self.workers == 1:
                train_job(todo[d], self.log)
            else:
                self._running[d] = self._processes().submit(_in_worker, canonical_json(asdict(todo[d])))
        return [None if d in self._running else _found(j) for j, d in zip(jobs, dirs)]

    def wait(self) -> bool:
        """Block until a running job finishes (False at once if none runs)."""
        if not self._running:
            return False
        futures.wait(self._running.values(), return_when=futures.FIRST_COMPLETED)
        self._collect()
        return True

    def _collect(self) -> None:
        for d, f in list(self._running.items()):
            if f.done():
                del self._running[d]
                for line in f.result():  # a failed job raises here
                    self.log(line)

    def _processes(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = spawn_pool(self.workers)
        return self._pool

    def close(self) -> None:
        """Shut the processes down; after a failure or an interrupt, the jobs still training are stopped (a job
        caches its checkpoints only once it has finished: a resumed run trains it again)."""
        if self._pool is None:
            return
        close_pool(self._pool, terminate=bool(self._running))
        self._pool, self._running = None, {}


def ensure(jobs: Sequence[Job], workers: int | None = None, log: Callable[[str], None] | None = None) -> list[Found]:
    """Every job's checkpoints and manifest, training the ones not cached (on up to `workers` processes,
    default one per CPU; one job trains inline)."""
    todo = [j for j in dict.fromkeys(jobs) if lookup(j) is None]
    trainer = Trainer(min(len(todo), workers or os.cpu_count() or 1) or 1, log)
    try:
        while None in (found := trainer.results(jobs)):
            trainer.wait()
    finally:
        trainer.close()
    return found
