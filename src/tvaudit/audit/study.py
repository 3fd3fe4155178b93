"""`tvaudit study`: one audit plan run for every (head, suite) pair of a study plan, side by side.

The paper's claims are cross-architecture (continuous L1, discrete-token and flow-matching heads)
and cross-suite (a clean suite and an entangled one); a study puts them in one directory:

    STUDY_DIR/study.json        the study plan, the cross-architecture tally (one row per pair),
                                each pair's run directory and the time it took
    STUDY_DIR/<head>-<suite>/   an ordinary, resumable audit run directory per pair (store.sqlite,
                                cells.csv, summary.json, report ...) of the embedded bank of that head
                                and suite (built on first use, then cached)
    STUDY_DIR/report.md, index.html, figures/   the combined report (report.study)

Everything is validated before any bank is trained: the heads and suites, every pair's audit plan
(the study's entries are every pair's), the skills the entries name against each pair's skills,
and that no run directory holds another plan. Rerunning the same study resumes it.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from tvaudit.audit.kinds.base import Seed, Trials
from tvaudit.audit.plan import AuditPlan, RunName, _yaml_line, parse_plan, read_yaml
from tvaudit.audit.runner import Audit, report_run
from tvaudit.audit.sources import resolve_sources
from tvaudit.audit.writer import study_sections
from tvaudit.bank import BankConfig
from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.errors import TvauditError
from tvaudit.files import write_json
from tvaudit.policies.embedded import PolicyConfig
from tvaudit.provenance import package_versions
from tvaudit.report.study import STUDY_JSON, STUDY_SCHEMA, read_study_json, write_study_report
from tvaudit.rollout.pool import close_pool, spawn_pool
from tvaudit.rollout.store import ResultsStore
from tvaudit.rundir import STORE
from tvaudit.stats.tally import tally_row
from tvaudit.stats.taxonomy import Thresholds

HEADS = tuple(get_args(PolicyConfig.model_fields["head"].annotation))
DEFAULT_ENTRIES = ({"kind": "matrix"}, {"kind": "sweep"}, {"kind": "heldout"}, {"kind": "seeds"}, {"kind": "rank"})


def study_suites() -> list[str]:
    return [s for s in MetaWorldBackend().suites() if s != "pretrain"]


def _distinct(v: list[str]) -> list[str]:
    repeated = [x for x in v if v.count(x) > 1]
    if repeated:
        raise ValueError(f"{repeated[0]!r} is listed twice")
    return v


class StudyPlan(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    name: RunName = "study"
    heads: list[str] = Field(default_factory=lambda: ["l1", "discrete", "flow"], min_length=1)
    suites: list[str] = Field(default_factory=lambda: ["mt10", "button"], min_length=1)
    bank: Literal["default", "tiny"] = "default"
    trials: Trials = 20
    heldout_trials: Trials = 20
    seeds: list[Seed] = Field(default_factory=lambda: [0], min_length=1)
    thresholds: Thresholds = Thresholds()
    batch_episodes: Trials = 100
    entries: list[dict[str, Any]] = Field(default_factory=lambda: [dict(e) for e in DEFAULT_ENTRIES], min_length=1)

    @field_validator("heads")
    @classmethod
    def _known_heads(cls, v: list[str]) -> list[str]:
        for h in v:
            if h not in HEADS:
                raise ValueError(f"unknown head {h!r}; choose from {', '.join(HEADS)}")
        return _distinct(v)

    @field_validator("suites")
    @classmethod
    def _known_suites(cls, v: list[str]) -> list[str]:
        known = study_suites()
        for s in v:
            if s not in known:
                raise ValueError(f"unknown suite {s!r}; choose from {', '.join(known)}")
        return _distinct(v)


@dataclass(frozen=True)
class Pair:
    head: str
    suite: str
    plan: AuditPlan
    skills: tuple[str, ...]  # the skills of the pair's bank, in suite order

    @property
    def name(self) -> str:
        return f"{self.head}-{self.suite}"


class Study:
    """A validated study plan and its pairs (suite-major, heads in plan order)."""

    def __init__(self, plan: StudyPlan, where: str = "<study>", node: yaml.Node | None = None):
        self.plan, self.where = plan, where
        self.pairs = [self._pair(h, s, node) for s in plan.suites for h in plan.heads]

    def _pair(self, head: str, suite: str, node: yaml.Node | None) -> Pair:
        p = self.plan
        plan = parse_plan({"name": f"{p.name}-{head}-{suite}", "suite": suite, "bank": {"config": p.bank, "head": head},
                           "trials": p.trials, "heldout_trials": p.heldout_trials, "seeds": list(p.seeds),
                           "thresholds": p.thresholds.model_dump(), "batch_episodes": p.batch_episodes,
                           "entries": p.entries}, self.where, node=node)
        cfg = BankConfig.tiny(suite, head) if p.bank == "tiny" else BankConfig(suite=suite)
        skills = tuple(cfg.skills or MetaWorldBackend().suite(suite).names)
        for entry in plan.entries:
            for loc, s in entry.referenced_skills():
                if s not in skills:
                    raise TvauditError(f"{plan.entry_where(entry, *loc)}: unknown skill {s!r} for the {head}/{suite} "
                                       f"pair (the entries are every pair's); its skills are {', '.join(skills)}")
        return Pair(head, suite, plan, skills)

    def check_dir(self, study_dir: Path) -> None:
        """Refuse a study directory that holds another study, or a pair directory that holds another plan."""
        recorded = read_study_json(study_dir / STUDY_JSON) if (study_dir / STUDY_JSON).exists() else None
        if recorded is not None and recorded.get("plan") != self.plan.model_dump(mode="json"):
            raise TvauditError(f"{study_dir} holds another study ({recorded.get('plan', {}).get('name')!r}); choose a "
                               "fresh --study-dir")
        for pair in self.pairs:
            store = study_dir / pair.name / STORE
            if store.exists():
                with ResultsStore(store, create=False, read_only=True) as s:
                    if s.get_meta("plan") not in (None, pair.plan.model_dump(mode="json")):
                        raise TvauditError(f"{store.parent} holds a run of another plan; choose a fresh --study-dir")

    def run(self, study_dir: str | Path, executor: str = "process", workers: int | None = None,
            threads: int | None = None, log: Callable[[str], None] | None = None,
            on_progress: Callable[[str, Any], None] | None = None) -> dict[str, Any]:
        """Audit every pair (resuming what is stored), then write study.json and the combined report."""
        study_dir = Path(study_dir)
        self.check_dir(study_dir)
        log = log or (lambda _m: None)
        audits = [Audit(pair.plan, study_dir / pair.name, executor, workers, log=log, torch_threads=threads,
                        on_progress=None if on_progress is None else
                        (lambda phase, pr, name=pair.name: on_progress(f"{name}: {phase}", pr)))
                  for pair in self.pairs]  # checks the executor and workers before anything is written
        started, rows, timing = time.time(), [], {}
        study = {"schema": STUDY_SCHEMA, "name": self.plan.name, "plan": self.plan.model_dump(mode="json"),
                 "pairs": [{"head": p.head, "suite": p.suite, "run_dir": p.name, "skills": list(p.skills)}
                           for p in self.pairs], "complete": False, "tally": None}
        write_json(study_dir / STUDY_JSON, study)  # claims the directory for this plan (a rerun resumes it)
        t0, c0 = time.perf_counter(), _cpu_s()
        with _Preparation(self.plan, len(self.pairs), log) as prep:
            for k, (pair, audit) in enumerate(zip(self.pairs, audits, strict=True), 1):
                prep.wait(k - 1)
                ready = time.perf_counter()
                log(f"pair {k}/{len(self.pairs)}: {pair.head} head on {pair.suite} -> {study_dir / pair.name}")
                summary = audit.run()
                timing[pair.name] = {"ready_s": round(ready - t0, 1), "audit_wall_s": round(time.perf_counter() - ready, 1)}
                rows.append({"head": pair.head, "suite": pair.suite, "run_dir": pair.name, **tally_row(summary)})
        study.update(complete=True, tally=rows, run={
            "executor": executor, "workers": workers, "torch_threads": threads, "timing": timing,
            "wall_s": round(time.perf_counter() - t0, 1), "cpu_s": round(_cpu_s() - c0, 1), "started": started,
            "finished": time.time(), "packages": package_versions(),
            "timing_note": "ready_s: seconds from the start until the pair's bank and variants were built (or found); "
                           "audit_wall_s: its audit's wall time after that (the audits run beside the builds of later "
                           "pairs); cpu_s: user + sys of the whole study, every process included"})
        write_json(study_dir / STUDY_JSON, study)
        write_study_report(study_dir, study_sections)
        return study


def _prepare(plan: dict[str, Any], k: int) -> list[str]:
    """Pair k's bank and expert variants, built into the cache (in the preparation process); its log lines."""
    lines: list[str] = []
    resolve_sources(parse_study(plan).pairs[k].plan, lines.append)
    return lines


class _Preparation:
    """Every pair's bank and expert variants, built pair after pair in one spawned process while the audits of the
    pairs already built roll out. The study is CPU-bound and a bank build leaves a core idle at times (theta_base
    trains on one process; its last parts finish one by one), which the audits' rollouts, at a lower priority
    (rollout.executors.ROLLOUT_NICE), take. What is built is what the audit would build itself: the same banks and
    variants, cached, so the audit finds them."""

    def __init__(self, plan: StudyPlan, n: int, log: Callable[[str], None]):
        self._pool = spawn_pool(1)
        self._futures = [self._pool.submit(_prepare, plan.model_dump(mode="json"), k) for k in range(n)]
        self._log = log
        log(f"building the banks and expert variants of {n} pairs in the background, pair after pair")

    def wait(self, k: int) -> None:
        for line in self._futures[k].result():  # a failed build raises here, before pair k's audit
            self._log(line)

    def __enter__(self) -> _Preparation:
        return self

    def __exit__(self, *exc) -> None:
        # a failure or an interrupt: the build under way is stopped (a bank is cached only once complete)
        close_pool(self._pool, terminate=exc[0] is not None)


def _cpu_s() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _format(e: ValidationError, where: str, node: yaml.Node | None) -> str:
    lines = []
    for err in e.errors():
        loc = tuple(err["loc"])
        line = _yaml_line(node, loc) if node is not None else None
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = f"unknown field `{loc[-1]}`; known: {', '.join(StudyPlan.model_fields)}"
        lines.append(f"{where}:{line}: `{'.'.join(map(str, loc))}`: {msg}" if line else
                     f"{where}: `{'.'.join(map(str, loc))}`: {msg}")
    return "invalid study plan:\n  " + "\n  ".join(lines)


def parse_study(data: Any, where: str = "<study>", node: yaml.Node | None = None) -> Study:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise TvauditError(f"{where}: a study plan is a mapping (heads:, suites:, entries: ...), got "
                           f"{type(data).__name__}")
    try:
        plan = StudyPlan.model_validate(data)
    except ValidationError as e:
        raise TvauditError(f"{where}: " + _format(e, where, node)) from None
    return Study(plan, where, node)


def load_study(path: str | Path) -> Study:
    """Read and validate a study plan (YAML) and every pair's audit plan; nothing is trained or rolled out."""
    data, node = read_yaml(path, "the study plan")
    return parse_study(data, str(path), node)


def report_study(study_dir: str | Path) -> Path:
    """Rewrite every pair's report and the combined report of a finished study (no rollouts)."""
    study_dir = Path(study_dir)
    study = read_study_json(study_dir / STUDY_JSON, finished=True)
    for pair in study["pairs"]:
        report_run(study_dir / pair["run_dir"])
    return write_study_report(study_dir, study_sections)
