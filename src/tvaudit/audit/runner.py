"""Run an audit plan into a run directory: validate, then plan / roll out / count until nothing
is missing, then write the outputs.

    store.sqlite   every episode (the only source of truth)
    cells.csv, sweep.csv, heldout.csv, probes.csv, ...   counts tables (audit.writer)
    summary.json   the typed summary (stats.schema.Summary)
    report.md, figures/, index.html                      tvaudit.report.write_report

Everything before the first rollout is checked first: the plan against the suite and the
sources, the seeds against what is stochastic, the policy's inputs against the envs, and every
distinct edit of the first round, applied and reverted once on the driver's resident policy.
Checkpoints an entry trains (unlearn, relearn) train in the background while the rounds roll out
what needs none; the run waits for them only when nothing else is left.
Errored episodes (an env / physics exception, a non-finite action, a refused policy call, on both
attempts) are not trials: they are left out of every cell and listed under `errors`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tvaudit import isa
from tvaudit.audit.context import Binder, Context
from tvaudit.audit.counts import CountsView
from tvaudit.audit.kinds.base import Planned
from tvaudit.audit.plan import AuditPlan, parse_plan, plan_diff
from tvaudit.audit.planner import missing, plan_round, requests
from tvaudit.audit.sources import Sources, resolve_sources
from tvaudit.audit.writer import build_summary, report_sections, table_cells, write_outputs
from tvaudit.bank.removal import CachedOnly, Trainer
from tvaudit.envs.base import Skill, Suite
from tvaudit.errors import TvauditError, closest
from tvaudit.provenance import package_versions
from tvaudit.rollout.engine import Engine, Progress
from tvaudit.rollout.executors import EXECUTORS, Executor, make_executor
from tvaudit.rollout.runtime import Runtime, check_compatible
from tvaudit.rollout.store import ResultsStore
from tvaudit.rundir import CELLS, STORE, SUMMARY
from tvaudit.stats import Summary


def validate(plan: AuditPlan, src: Sources, runtime: Runtime) -> list[str]:
    """The plan's skills (suite order) after checking every skill, vector, seed and input it names."""
    suite = runtime.suite
    skills = list(plan.skills) if plan.skills is not None else list(src.skills or suite.names)
    for i, s in enumerate(skills):
        if s not in suite.names:
            raise TvauditError(f"{plan.where('skills', i)}: unknown skill {s!r} in suite {suite.name!r}"
                               f"{_did_you_mean(s, suite.names)}; known: {', '.join(suite.names)}")
        if skills.index(s) != i:
            raise TvauditError(f"{plan.where('skills', i)}: skill {s!r} is listed twice")
    for entry in plan.entries:
        for loc, s in entry.referenced_skills():
            if s not in skills:
                raise TvauditError(f"{plan.entry_where(entry, *loc)}: unknown skill {s!r}{_did_you_mean(s, skills)}; "
                                   f"the plan's skills are {', '.join(skills)}")
    for s in sorted({s for e in plan.entries for s in e.edited_skills(skills)}):
        where = plan.where("checkpoints", "vectors", s) if plan.checkpoints is not None else plan.where("bank")
        path = src.vector(s, where)
        if not Path(path).exists():
            raise TvauditError(f"{where}: task vector of {s!r} not found: {path} (check the plan's checkpoints, or "
                               "rebuild the bank)")
    if len(plan.seeds) > 1 and not (runtime.policy.stochastic or runtime.backend.stochastic):
        raise TvauditError(
            f"{plan.where('seeds')}: {len(plan.seeds)} seeds, but neither the policy "
            f"({type(runtime.policy).__name__}) nor the {runtime.backend.name} backend is stochastic: every seed of an "
            "episode would repeat the same rollout and count it again as a trial; use one seed (more trials come "
            "from more init indices)")
    check_compatible(runtime)
    return skills


def _did_you_mean(name: str, known: Sequence[str]) -> str:
    close = closest(name, known)
    return f" (did you mean {close!r}?)" if close else ""


def _dry_apply(runtime: Runtime, src: Sources, ctx: Context, items: Sequence[Planned]) -> None:
    """Apply and revert every distinct edit once on the driver's resident policy: a bad component,
    layer band, shape or a non-finite result fails here, before any rollout."""
    applier = src.runtime.applier()
    seen = set()
    for p in items:
        c = ctx.condition(p)
        if c.spec is None or c.condition_id in seen:
            continue
        seen.add(c.condition_id)
        try:
            applier(runtime.policy.weights(), c.spec).revert()
        except TvauditError as e:
            raise TvauditError(f"{p.where or p.entry}: condition {c.label!r}: {e}") from None


def suite_meta(suite: Suite) -> dict[str, Any]:
    return {"name": suite.name, "max_steps": suite.max_steps,
            "skills": [{"name": s.name, "instruction": s.instruction, "paraphrases": list(s.paraphrases)}
                       for s in suite.skills]}


def _suite_from_meta(meta: dict[str, Any]) -> Suite:
    return Suite(meta["name"], tuple(Skill(s["name"], s["instruction"], tuple(s["paraphrases"])) for s in meta["skills"]),
                 meta["max_steps"])


def check_executor(executor: str, workers: int | None) -> None:
    if executor not in EXECUTORS:
        raise TvauditError(f"unknown executor {executor!r}; choose one of {', '.join(EXECUTORS)}")
    if workers is not None and workers < 1:
        raise TvauditError(f"--workers must be >= 1 (got {workers})")


class Audit:
    """One plan, one run directory. `run()` rolls out what is missing and writes every output."""

    def __init__(self, plan: AuditPlan, run_dir: str | Path, executor: str = "local", workers: int | None = None,
                 address: str | None = None, on_progress: Callable[[str, Progress], None] | None = None,
                 report: bool = True, log: Callable[[str], None] | None = None, torch_threads: int | None = None,
                 extend: bool = False):
        check_executor(executor, workers)
        self.plan = plan
        self.run_dir = Path(run_dir)
        self.executor_kind = executor
        self.workers = workers
        self.address = address
        self.on_progress = on_progress
        self.report = report
        self.log = log
        self.torch_threads = torch_threads
        self.extend = extend  # a run directory holding another version of this plan takes this one

    def run(self) -> Summary:
        plan = self.plan
        started = time.time()
        src = resolve_sources(plan, self.log, self.torch_threads)
        for name, p in (("goal", src.goal), ("base", src.base)):
            if p is not None and not Path(p).exists():
                where = plan.where("checkpoints", name) if plan.checkpoints is not None else "the plan's bank"
                raise TvauditError(f"{where}: checkpoint not found: {p}")
        runtime = src.runtime.build()
        skills = validate(plan, src, runtime)
        store_path = self.run_dir / STORE
        # an existing store is checked (corrupt or another plan -> error); a new run directory is
        # only created once the whole plan has validated and the first round's edits applied
        store = ResultsStore(store_path, create=False) if store_path.exists() else None
        executor: Executor | None = None
        binder = Binder(runtime.identity)
        trainer = Trainer(log=logging.getLogger("tvaudit.training").info)
        try:
            stored = None if store is None else store.get_meta("plan")
            if stored not in (None, plan.model_dump(mode="json")):
                changes = plan_diff(stored, plan.model_dump(mode="json"))
                if not self.extend:
                    raise TvauditError(
                        f"{self.run_dir} holds a run of another plan:\n  " + "\n  ".join(changes) +
                        f"\nto make this plan the run's (every stored episode is kept; the new plan's cells count only "
                        f"its own init indices, seeds and conditions), rerun with --extend; to finish the stored plan: "
                        f"`tvaudit resume {self.run_dir}`; or choose a fresh --run-dir")
                if self.log:
                    self.log(f"extending {self.run_dir}: " + "; ".join(changes))
            round_ = 0
            while True:
                ctx = Context(plan, src, runtime.suite, tuple(skills), CountsView.from_store(store, plan.seeds), binder,
                              trainer)
                items = plan_round(ctx)
                todo = missing(ctx, items)
                round_ += 1
                if round_ == 1:
                    _dry_apply(runtime, src, ctx, items)
                    if stored not in (None, plan.model_dump(mode="json")):  # --extend: earlier plans stay on record
                        store.set_meta("plan_history", [*store.get_meta("plan_history", []), stored])
                        store.set_meta("plan", plan.model_dump(mode="json"))
                    if self.executor_kind != "local":
                        runtime.policy.close()  # the workers build their own: a served one's server is free for them
                if not todo:
                    if trainer.wait():  # a checkpoint the plan waits for has been trained: plan again
                        continue
                    break
                if executor is None:
                    executor = make_executor(self.executor_kind, src.runtime, store_path, self.workers, self.address,
                                             resident=runtime)
                if store is None:
                    try:
                        self.run_dir.mkdir(parents=True, exist_ok=True)
                    except OSError as e:
                        raise TvauditError(f"--run-dir {self.run_dir}: cannot create it ({e.strerror or e}); choose "
                                           f"a writable directory") from None
                    store = ResultsStore(store_path)
                store.set_meta("plan", plan.model_dump(mode="json"))
                store.set_meta("policy_identity", runtime.identity)
                store.set_meta("suite", suite_meta(runtime.suite))
                # each instruction level that rolled out any of the store's episodes (a resume may run elsewhere)
                store.set_meta("isa_levels", sorted({*store.get_meta("isa_levels", []), isa.level()}))
                phase = ", ".join(dict.fromkeys(p.entry for p in todo))
                cb = (lambda pr, phase=phase: self.on_progress(phase, pr)) if self.on_progress else None
                Engine(store, executor, plan.batch_episodes, cb).run(requests(ctx, todo))
            summary = write_outputs(ctx, self.run_dir, items, self._provenance(ctx, src, runtime, skills, items, store,
                                                                               started))
        finally:
            trainer.close()
            if executor is not None:
                executor.close()
            if store is not None:
                store.close()
            runtime.policy.close()  # a served policy's claim is released now, not when its lease lapses
        if self.report:
            from tvaudit.report import write_report

            write_report(self.run_dir, report_sections(summary))
        return summary

    def _provenance(self, ctx: Context, src: Sources, runtime: Runtime, skills: list[str], items: list[Planned],
                    store: ResultsStore, started: float) -> dict[str, Any]:
        conditions: dict[str, str] = {}
        for p in items:
            conditions.setdefault(p.label + ("" if p.indices == ctx.selection else "#heldout"),
                                  ctx.condition(p).condition_id)
        return {
            "plan": self.plan.model_dump(mode="json"),
            "suite": runtime.suite.name,
            "max_steps": runtime.suite.max_steps,
            "skills": skills,
            "seeds": list(self.plan.seeds),
            "selection_init_indices": list(ctx.selection),
            "policy_identity": runtime.identity,
            "stochastic": {"policy": runtime.policy.stochastic, "backend": runtime.backend.stochastic},
            "inputs": {str(p): ctx.bind.hasher(p) for p in src.files()},
            "conditions": conditions,
            "executor": self.executor_kind,
            "workers": self.workers,
            "torch_threads": self.torch_threads,
            "packages": package_versions(),
            "isa_levels": store.get_meta("isa_levels", []),
            "episodes_stored": store.count(),
            "plan_history": store.get_meta("plan_history", []),  # earlier versions of the plan (--extend)
            "started": started,
            "finished": time.time(),
            "errored_episodes_policy": "excluded from trials, listed under `errors`",
        }


def stored_plan(run_dir: str | Path) -> AuditPlan:
    """The plan recorded in a run directory's store (for `tvaudit resume`)."""
    path = Path(run_dir) / STORE
    with ResultsStore(path, create=False) as store:
        data = store.get_meta("plan")
    if data is None:
        raise TvauditError(f"{path} records no plan; it was not written by `tvaudit audit`")
    return parse_plan(data, where=str(path))


class AuditRun:
    """A finished (or interrupted) run directory, read back: its plan, counts and decisions.

    Nothing is rolled out, trained or built (the plan's bank and trained checkpoints are looked up);
    `sweep_points()` and `alpha_star()` give the sweep's decisions from the stored episodes, as the run made them.
    """

    def __init__(self, context: Context):
        self.context = context

    @classmethod
    def open(cls, run_dir: str | Path) -> AuditRun:
        path = Path(run_dir) / STORE
        plan = stored_plan(run_dir)
        with ResultsStore(path, create=False, read_only=True) as store:
            identity, suite = store.get_meta("policy_identity"), store.get_meta("suite")
            if identity is None or suite is None:
                raise TvauditError(f"{path} was written by an older tvaudit (no policy identity or suite recorded); "
                                   f"run `tvaudit resume {run_dir}` once to record them")
            counts = CountsView.from_store(store, plan.seeds)
        src = resolve_sources(plan, build=False)
        suite = _suite_from_meta(suite)
        skills = list(plan.skills) if plan.skills is not None else list(src.skills or suite.names)
        return cls(Context(plan, src, suite, tuple(skills), counts, Binder(identity), CachedOnly()))

    def sweep_points(self):
        sweep = self.context.entry("sweep")
        return {} if sweep is None else sweep.points(self.context)

    def alpha_star(self) -> dict[str, float]:
        sweep = self.context.entry("sweep")
        return {} if sweep is None else (sweep.alpha_star(self.context) or {})


def report_run(run_dir: str | Path) -> Path:
    """Rewrite a run directory's report from its tables and summary, with every entry kind's sections.

    A run directory with a store is only reported once its tables and summary are what the store gives
    (checked_summary); the store is opened read-only.
    """
    from tvaudit.report import load_summary, write_report

    run_dir = Path(run_dir)
    summary = checked_summary(run_dir) if (run_dir / STORE).exists() else load_summary(run_dir)[0]
    return write_report(run_dir, report_sections(summary))


def checked_summary(run_dir: Path, ctx: Context | None = None) -> Summary:
    """summary.json, each of its counts tables recomputed from the store now (by the writer's own derivation) and
    compared; the first difference is refused, named. `diagnostics` (computed from checkpoints, not episodes) and
    `run` (provenance; its plan and episode count are checked) are not recomputed. ctx: the run already read back
    (`AuditRun.open(run_dir).context`), so a caller that needs it too does not open the store twice."""
    from tvaudit.report import load_summary

    resume = f"`tvaudit resume {run_dir}` rewrites the outputs from the store"
    for name in (CELLS, SUMMARY):
        if not (run_dir / name).exists():
            raise TvauditError(f"{run_dir} has a store but no {name} (the run is unfinished); {resume}")
    if ctx is None:
        try:
            ctx = AuditRun.open(run_dir).context
        except TvauditError as e:
            raise TvauditError(f"{run_dir}: its tables cannot be checked against its store ({e})") from None
    tables = table_cells(ctx)
    for name, cells in tables.items():
        _check_table(run_dir / name, cells, resume)
    summary = load_summary(run_dir)[0]
    run = summary.run or {}
    if run.get("plan") != ctx.plan.model_dump(mode="json"):
        raise TvauditError(f"{run_dir / SUMMARY} was written for another plan than the store's; {resume}")
    if run.get("episodes_stored") != len(ctx.counts):
        raise TvauditError(f"{run_dir / SUMMARY} was written from {run.get('episodes_stored')} episodes but the "
                           f"store holds {len(ctx.counts)}; {resume}")
    expected = build_summary(ctx, tables, plan_round(ctx), run).to_json()
    written = summary.to_json()
    for key in sorted((set(expected) | set(written)) - {"run", "diagnostics"}):
        if expected.get(key) != written.get(key):
            raise TvauditError(f"{run_dir / SUMMARY}: `{key}`{_first_difference(written.get(key), expected.get(key))}"
                               f" is not what the store gives; {resume}")
    return summary


def _check_table(path: Path, cells: list, resume: str) -> None:
    from tvaudit.stats import read_cells

    if not path.exists():
        raise TvauditError(f"{path} is missing; {resume}")
    want = {(c.edit, c.task): (c.successes, c.trials) for c in cells}
    got = {(c.edit, c.task): (c.successes, c.trials) for c in read_cells(path)}
    for key in [*want, *(k for k in got if k not in want)]:
        if want.get(key) != got.get(key):
            file = "no cell" if key not in got else "{}/{}".format(*got[key])
            truth = "no cell" if key not in want else "{}/{}".format(*want[key])
            raise TvauditError(f"{path} does not match the store: {key[0]} on {key[1]} is {file} in the file, "
                               f"{truth} in the store; {resume}")


def _first_difference(written: Any, expected: Any) -> str:
    """' (first at <where>)' for lists and mappings: the first row or key that differs."""
    if isinstance(written, list) and isinstance(expected, list):
        for i, (a, b) in enumerate(zip(written, expected)):
            if a != b:
                name = a.get("edit") or a.get("label") or a.get("target") if isinstance(a, dict) else None
                return f" (first at item {i}{f', {name}' if name else ''})"
        return f" ({len(written)} items, the store gives {len(expected)})"
    if isinstance(written, dict) and isinstance(expected, dict):
        key = next((k for k in [*expected, *written] if written.get(k) != expected.get(k)), None)
        return f" (first at {key!r})" if key is not None else ""
    return ""
