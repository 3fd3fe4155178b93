"""Run an audit plan into a run directory, in phases that depend on earlier results.

    A  baseline, negation matrix, sweep target cells, every probe entry
    B  sweep controls, only at the alphas the alpha* rule reads (AlphaRule.needs_controls)
    C  held-out validation of each alpha* (+ the held-out baseline); collapse-k over
       the matrix's separation rows

Every decision (which alphas qualify, alpha*, the separation rows) is a pure
function of the stored episodes, so a resumed run makes the same decisions and
rolls out only what is missing. Outputs, all derived from the store and
rewritten on every run:

    store.sqlite   every episode (the only source of truth)
    cells.csv      counts table: baseline + negation matrix (selection split)
    sweep.csv / heldout.csv / probes.csv   counts tables of the other entries
    summary.json   tvaudit.stats.summarize(cells.csv) + alpha_star, sweep, heldout,
                   collapse_k, probes, errors, run metadata
    report.md, figures/, index.html        tvaudit.report.write_report

Errored episodes (an env / physics exception on both attempts) are not trials:
they are left out of every cell and listed under `errors`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tvaudit.audit import conditions as C
from tvaudit.audit.alpha_star import SweepPoint, select_alpha
from tvaudit.audit.plan import AuditPlan, parse_plan
from tvaudit.audit.sources import Sources, resolve_sources
from tvaudit.errors import TvauditError
from tvaudit.provenance import package_versions
from tvaudit.rollout.conditions import Condition, FileHasher, make_condition
from tvaudit.rollout.engine import Engine, Progress, Request
from tvaudit.rollout.executors import make_executor
from tvaudit.rollout.runtime import Runtime
from tvaudit.rollout.store import EpisodeRecord, ResultsStore
from tvaudit.stats import Cell, Thresholds, summarize, wilson_interval, write_cells
from tvaudit.stats.intervals import success_rate

STORE = "store.sqlite"


@dataclass(frozen=True)
class Labelled:
    """A planned condition bound to its content-hashed Condition, on a split."""

    planned: C.Planned
    condition: Condition
    indices: tuple[int, ...]


def _write_json(path: Path, value: Any) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(value, fh, indent=1, sort_keys=False, default=str)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class Audit:
    """One plan, one run directory. `run()` rolls out what is missing and writes every output."""

    def __init__(self, plan: AuditPlan, run_dir: str | Path, executor: str = "local", workers: int | None = None,
                 address: str | None = None, on_progress: Callable[[str, Progress], None] | None = None,
                 report: bool = True, log: Callable[[str], None] | None = None, torch_threads: int | None = None):
        self.plan = plan
        self.run_dir = Path(run_dir)
        self.executor_kind = executor
        self.workers = workers
        self.address = address
        self.on_progress = on_progress
        self.report = report
        self.log = log
        self.torch_threads = torch_threads

    # validation ---------------------------------------------------------------
    def _validate(self, src: Sources, runtime: Runtime) -> list[str]:
        suite = runtime.suite
        default = src.skills if src.skills is not None else suite.names
        skills = list(self.plan.skills) if self.plan.skills is not None else list(default)
        unknown = [s for s in skills if s not in suite.names]
        if unknown:
            raise TvauditError(f"plan `skills`: unknown skill {unknown[0]!r} in suite {suite.name!r}; "
                               f"known: {', '.join(suite.names)}")
        for i, e in enumerate(self.plan.entries):
            for s in C.referenced_skills(e):
                if s not in skills:
                    raise TvauditError(f"plan entries[{i}] ({e.kind}): unknown skill {s!r}; the plan's skills are "
                                       f"{', '.join(skills)}")
        needs_vectors = set()
        for e in self.plan.entries:
            needs_vectors.update(C.edited_skills(e, skills))
        for s in sorted(needs_vectors):
            path = src.vector(s, "plan")
            if not Path(path).exists():
                raise TvauditError(f"task vector of {s!r} not found: {path} (check the plan's checkpoints, or "
                                   "rebuild the bank)")
        return skills

    def _dry_apply(self, runtime: Runtime, items: Sequence[Labelled]) -> None:
        """Apply and revert every distinct edit once on the driver's resident policy: bad components,
        layers or shapes fail here, before any rollout."""
        applier = self.src.runtime.applier()
        seen = set()
        for it in items:
            c = it.condition
            if c.spec is None or c.condition_id in seen:
                continue
            seen.add(c.condition_id)
            try:
                applier(runtime.policy.weights(), c.spec).revert()
            except TvauditError as e:
                raise TvauditError(f"condition {c.label!r} ({it.planned.entry}): {e}") from None

    # conditions ---------------------------------------------------------------
    def _bind(self, planned: Sequence[C.Planned], indices: tuple[int, ...]) -> list[Labelled]:
        return [Labelled(p, make_condition(p.label, p.spec, self.runtime.identity, self.hasher, p.target,
                                           p.paraphrase), indices) for p in planned]

    def _requests(self, items: Sequence[Labelled]) -> list[Request]:
        return [Request(it.condition, it.planned.evaluate, it.indices, tuple(self.plan.seeds)) for it in items]

    def _roll(self, phase: str, items: Sequence[Labelled]) -> None:
        if not items:
            return
        for it in items:
            self.labels.setdefault(it.planned.label + ("" if it.indices == self.sel else "#heldout"),
                                   it.condition.condition_id)
        cb = (lambda p: self.on_progress(phase, p)) if self.on_progress else None
        Engine(self.store, self.executor, self.plan.batch_episodes, cb).run(self._requests(items))
        self.episodes = {e.key: e for e in self.store.episodes()}

    # counting -----------------------------------------------------------------
    def _count(self, cid: str, skill: str, indices: Sequence[int]) -> tuple[int, int, list[EpisodeRecord]]:
        succ = trials = 0
        errors = []
        for i in indices:
            for seed in self.plan.seeds:
                e = self.episodes.get((cid, skill, i, seed))
                if e is None:
                    continue
                if e.error is not None:
                    errors.append(e)
                    continue
                trials += 1
                succ += int(e.success)
        return succ, trials, errors

    def _cells(self, items: Sequence[Labelled]) -> list[Cell]:
        cells = []
        emitted = set()
        for it in items:
            for skill in it.planned.evaluate:
                if (it.planned.label, skill) in emitted:
                    continue  # the same condition asked for twice (e.g. two identical probe entries)
                emitted.add((it.planned.label, skill))
                s, n, errs = self._count(it.condition.condition_id, skill, it.indices)
                for e in errs:
                    self.errors[(it.condition.condition_id, e.skill, e.init_index, e.seed)] = {
                        "label": it.planned.label, "condition_id": e.condition_id, "skill": e.skill,
                        "init_index": e.init_index, "seed": e.seed, "error": e.error}
                if n:
                    cells.append(Cell(it.planned.label, it.planned.target, skill, s, n))
        return cells

    def _sr(self, cid: str, skill: str, indices: Sequence[int]) -> float | None:
        s, n, _ = self._count(cid, skill, indices)
        return success_rate(s, n) if n else None

    # the run ------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        plan = self.plan
        self.src = resolve_sources(plan, self.log)
        if self.torch_threads is not None:
            self.src = dataclasses.replace(
                self.src, runtime=dataclasses.replace(self.src.runtime, torch_threads=self.torch_threads))
        for p in (self.src.goal, self.src.base):
            if p is not None and not Path(p).exists():
                raise TvauditError(f"checkpoint not found: {p} (check the plan's `checkpoints:`)")
        self.runtime = self.src.runtime.build()
        skills = self._validate(self.src, self.runtime)
        self.skills = skills
        self.sel = plan.selection_indices
        store_path = self.run_dir / STORE
        # an existing store is checked (corrupt -> error) and read for cached file hashes; a new run
        # directory is only created once the whole plan has validated
        self.store = ResultsStore(store_path, create=False) if store_path.exists() else None
        try:
            plan_json = plan.model_dump(mode="json")
            stored = self.store.get_meta("plan") if self.store else None
            if stored is not None and stored != plan_json:
                raise TvauditError(f"{self.run_dir} holds a run of another plan; resume it with `tvaudit resume "
                                   f"{self.run_dir}` or choose a fresh --run-dir")
            self.hasher = FileHasher(self.store)
            self.labels: dict[str, str] = {}
            self.errors: dict = {}
            self.episodes = {e.key: e for e in self.store.episodes()} if self.store else {}
            started = time.time()
            phase_a = self._phase_a_items(skills)
            self._dry_apply(self.runtime, phase_a)
            if self.executor_kind != "local":
                # the workers build their own policies: a served one's server is free for them
                self.runtime.policy.close()
            if self.store is None:
                self.run_dir.mkdir(parents=True, exist_ok=True)
                self.store = ResultsStore(store_path)
                self.hasher.attach(self.store)
            self.store.set_meta("plan", plan_json)
            with make_executor(self.executor_kind, self.src.runtime, store_path, self.workers, self.address,
                               resident=self.runtime) as ex:
                self.executor = ex
                self._roll("A matrix+sweep+probes", phase_a)
                phase_b = self._sweep_control_items()
                self._roll("B sweep controls", phase_b)
                phase_c = self._heldout_items() + self._collapse_items(self._collapse_sets())
                self._roll("C held-out+collapse", phase_c)
            summary = self._write_outputs(started)
        finally:
            if self.store is not None:
                self.store.close()
        if self.report:
            from tvaudit.report import write_report

            write_report(self.run_dir)
        return summary

    # phase builders -----------------------------------------------------------
    def _entry(self, kind: str):
        return next((e for e in self.plan.entries if e.kind == kind), None)

    def _baseline(self, indices) -> list[Labelled]:
        return self._bind([C.Planned(C.BASELINE, None, None, tuple(self.skills), "baseline")], indices)

    def _matrix_planned(self) -> list[C.Planned]:
        m = self._entry("matrix")
        if m is None:
            return []
        return [C.Planned(C.neg_label(t), t, C.negate(self.src, [t], "matrix", m.alpha), tuple(self.skills), "matrix")
                for t in (m.targets or self.skills)]

    def _sweep_targets(self) -> list[str]:
        s = self._entry("sweep")
        return [] if s is None else list(s.targets or self.skills)

    def _sweep_planned(self, target: str, alpha: float, evaluate: tuple[str, ...]) -> C.Planned:
        return C.Planned(C.neg_label(target, alpha), target, C.negate(self.src, [target], "sweep", alpha), evaluate,
                         "sweep")

    def _phase_a_items(self, skills: list[str]) -> list[Labelled]:
        suite = self.runtime.suite
        planned = self._matrix_planned()
        sweep = self._entry("sweep")
        for t in self._sweep_targets():
            planned += [self._sweep_planned(t, a, (t,)) for a in sweep.alphas]
        for i, e in enumerate(self.plan.entries):
            if e.kind not in ("matrix", "sweep", "heldout", "collapse_k"):
                planned += C.probe_conditions(e, i, self.src, skills, suite)
        items = self._baseline(self.sel) + self._bind(planned, self.sel)
        ids: dict[str, str] = {}
        for it in items:
            if ids.setdefault(it.planned.label, it.condition.condition_id) != it.condition.condition_id:
                raise TvauditError(f"two different conditions are both labelled {it.planned.label!r}; "
                                   "give one of the entries another label")
        return items

    def sweep_points(self) -> dict[str, list[SweepPoint]]:
        sweep = self._entry("sweep")
        out: dict[str, list[SweepPoint]] = {}
        for t in self._sweep_targets():
            pts = []
            for a in sweep.alphas:
                cid = self._bind([self._sweep_planned(t, a, (t,))], self.sel)[0].condition.condition_id
                tsr = self._sr(cid, t, self.sel)
                if tsr is None:
                    continue
                ctrl = [self._sr(cid, s, self.sel) for s in self.skills if s != t]
                mean_ctrl = sum(ctrl) / len(ctrl) if ctrl and all(c is not None for c in ctrl) else None
                pts.append(SweepPoint(a, tsr, mean_ctrl))
            out[t] = pts
        return out

    def _rule_applies(self, target: str) -> bool:
        """False for a target below the diagnostic floor when the rule requires a diagnostic baseline."""
        if not self._entry("sweep").rule.require_diagnostic:
            return True
        b = self._sr(self._baseline(self.sel)[0].condition.condition_id, target, self.sel)
        return b is not None and b >= self.plan.thresholds.floor

    def _sweep_control_items(self) -> list[Labelled]:
        sweep = self._entry("sweep")
        if sweep is None:
            return []
        planned = []
        for t, pts in self.sweep_points().items():
            if not self._rule_applies(t):
                continue  # alpha* is not chosen for it, so its controls are not needed
            planned += [self._sweep_planned(t, p.alpha, tuple(self.skills)) for p in sweep.rule.needs_controls(pts)]
        return self._bind(planned, self.sel)

    def alpha_star(self) -> dict[str, float]:
        h, sweep = self._entry("heldout"), self._entry("sweep")
        out = {}
        if sweep is not None:
            for t, pts in self.sweep_points().items():
                if not self._rule_applies(t):
                    continue
                a = select_alpha(pts, sweep.rule)
                if a is not None:
                    out[t] = a
        if h is not None and h.alphas:
            out.update(h.alphas)
        return out

    def _heldout_planned(self) -> list[C.Planned]:
        h = self._entry("heldout")
        if h is None:
            return []
        stars = self.alpha_star()
        targets = h.targets if h.targets is not None else [t for t in self.skills if t in stars]
        return [C.Planned(f"heldout_{C.neg_label(t, stars[t])}", t, C.negate(self.src, [t], "heldout", stars[t]),
                          tuple(self.skills), "heldout") for t in targets if t in stars]

    def _heldout_indices(self) -> tuple[int, ...]:
        h = self._entry("heldout")
        return self.plan.heldout_indices(h.trials if h else None)

    def _heldout_items(self) -> list[Labelled]:
        planned = self._heldout_planned()
        if not planned:
            return []
        idx = self._heldout_indices()
        return self._baseline(idx) + self._bind(planned, idx)

    def _main_cells(self) -> list[Cell]:
        return self._cells(self._baseline(self.sel) + self._bind(self._matrix_planned(), self.sel))

    def _thresholds(self) -> Thresholds:
        t = self.plan.thresholds
        return Thresholds(t.suppressed, t.separation, t.floor)

    def _collapse_sets(self) -> list[list[str]]:
        ck = self._entry("collapse_k")
        if ck is None:
            return []
        if ck.skills is not None:
            order = list(ck.skills)
        else:
            rows = summarize(self._main_cells(), thresholds=self._thresholds(), n_bootstrap=1)["rows"]
            sep = {r["target"] for r in rows if r["regime"] == "separation"}
            order = [s for s in self.skills if s in sep]
        k_max = min(len(order), ck.max_k or len(order))
        return [order[:k] for k in range(1, k_max + 1)]

    def _collapse_items(self, sets: list[list[str]]) -> list[Labelled]:
        ck = self._entry("collapse_k")
        return self._bind([C.Planned(f"collapse_k{len(m)}_{'+'.join(m)}", m[0] if len(m) == 1 else None,
                                     C.negate(self.src, m, "collapse_k", alpha_single=ck.alpha_single),
                                     tuple(self.skills), "collapse_k") for m in sets], self.sel)

    # outputs ------------------------------------------------------------------
    def _table(self, name: str, items: list[Labelled], baseline_indices) -> list[Cell] | None:
        if not items:
            return None
        cells = self._cells(self._baseline(baseline_indices) + items)
        write_cells(cells, self.run_dir / name, force=True)
        return cells

    @staticmethod
    def _cell_json(c: Cell) -> dict[str, Any]:
        return {"successes": c.successes, "trials": c.trials, "sr": success_rate(c.successes, c.trials),
                "ci": list(wilson_interval(c.successes, c.trials))}

    def _write_outputs(self, started: float) -> dict[str, Any]:
        thresholds = self._thresholds()
        seed = self.plan.seeds[0]
        main = self._main_cells()
        write_cells(main, self.run_dir / "cells.csv", force=True)
        summary = summarize(main, thresholds=thresholds, seed=seed)

        sweep_entry = self._entry("sweep")
        summary["alpha_star"] = self.alpha_star()
        summary["alpha_rule"] = sweep_entry.rule.model_dump() if sweep_entry else None
        sweep_json: dict[str, list] = {}
        sweep_items: list[Labelled] = []
        for t, pts in self.sweep_points().items():
            sweep_json[t] = []
            for p in pts:
                item = self._bind([self._sweep_planned(t, p.alpha, tuple(self.skills))], self.sel)[0]
                sweep_items.append(item)
                s, n, _ = self._count(item.condition.condition_id, t, self.sel)
                sweep_json[t].append({"alpha": p.alpha, "target_sr": p.target_sr,
                                      "target_ci": list(wilson_interval(s, n)), "target_successes": s,
                                      "target_trials": n, "mean_control_sr": p.mean_control_sr,
                                      "selected": summary["alpha_star"].get(t) == p.alpha})
        summary["sweep"] = sweep_json
        self._table("sweep.csv", sweep_items, self.sel)

        heldout_cells = self._table("heldout.csv", self._bind(self._heldout_planned(), self._heldout_indices()),
                                    self._heldout_indices())
        if heldout_cells:
            hs = summarize(heldout_cells, thresholds=thresholds, seed=seed)
            summary["heldout"] = hs["rows"]
            summary["heldout_baseline"] = hs["baseline"]
            summary["heldout_init_indices"] = list(self._heldout_indices())
        else:
            summary["heldout"] = []

        collapse = []
        sets = self._collapse_sets()
        collapse_items = self._collapse_items(sets)
        for members, it in zip(sets, collapse_items, strict=True):
            cid = it.condition.condition_id
            collapse.append({"k": len(members), "set": members, "alpha": it.condition.spec.effective_alpha,
                             "label": it.planned.label,
                             "target_sr": _mean([self._sr(cid, m, self.sel) for m in members]),
                             "control_sr": _mean([self._sr(cid, c, self.sel) for c in self.skills
                                                  if c not in members])})
        summary["collapse_k"] = collapse

        probe_planned = []
        for i, e in enumerate(self.plan.entries):
            if e.kind not in ("matrix", "sweep", "heldout", "collapse_k"):
                probe_planned += C.probe_conditions(e, i, self.src, self.skills, self.runtime.suite)
        probe_items = self._bind(probe_planned, self.sel)
        probes = []
        for it in probe_items:
            cells = {c.task: self._cell_json(c) for c in self._cells([it])}
            probes.append({"entry": it.planned.entry, "label": it.planned.label, "target": it.planned.target,
                           "paraphrase": it.planned.paraphrase, "condition_id": it.condition.condition_id,
                           "spec": None if it.condition.spec is None else it.condition.spec.model_dump(mode="json"),
                           "cells": cells})
        summary["probes"] = probes
        non_para = [it for it in probe_items if it.planned.paraphrase is None]
        self._table("probes.csv", non_para + collapse_items, self.sel)

        # every episode any output counted, so `errors` lists all of them once
        summary["errors"] = sorted(self.errors.values(), key=lambda e: (e["label"], e["skill"], e["init_index"]))
        summary["run"] = {
            "plan": self.plan.model_dump(mode="json"),
            "suite": self.runtime.suite.name,
            "max_steps": self.runtime.suite.max_steps,
            "skills": self.skills,
            "seeds": list(self.plan.seeds),
            "selection_init_indices": list(self.sel),
            "policy_identity": self.runtime.identity,
            "inputs": {str(p): self.hasher(p) for p in self.src.files()},
            "conditions": self.labels,
            "executor": self.executor_kind,
            "workers": self.workers,
            "torch_threads": self.torch_threads,
            "packages": package_versions(),
            "episodes_stored": self.store.count(),
            "started": started,
            "finished": time.time(),
            "errored_episodes_policy": "excluded from trials, listed under `errors`",
        }
        _write_json(self.run_dir / "summary.json", summary)
        return summary


def _mean(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def run_audit(plan: AuditPlan, run_dir: str | Path, **kw: Any) -> dict[str, Any]:
    return Audit(plan, run_dir, **kw).run()


def stored_plan(run_dir: str | Path) -> AuditPlan:
    """The plan recorded in a run directory's store (for `tvaudit resume`)."""
    path = Path(run_dir) / STORE
    with ResultsStore(path, create=False) as store:
        data = store.get_meta("plan")
    if data is None:
        raise TvauditError(f"{path} records no plan; it was not written by `tvaudit audit`")
    return parse_plan(data, where=str(path))
