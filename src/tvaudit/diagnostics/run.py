"""`tvaudit diagnose RUN_DIR`: compute a run's diagnostics from its plan, its store and its
sources, into diagnostics.json (one section per probe) and a `diagnostics` section of
summary.json (which the report reads).

The probes are the plan's diagnostic entries (and the teacher-forced loss of its `path` entry),
or, for a plan that names none, every probe with its defaults. Before anything is computed the
run must be complete (summary.json written from the whole store), the resident policy must be
the one the run audited (same identity) and every probe's names (layers, components) must exist.
Each probe's result is committed to the store (meta `diagnostic/<section>`) with a key over its
settings, its inputs' hashes and the stored outcomes it reads: a rerun, or a run resumed after
a kill, recomputes only what is missing or changed.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tvaudit.audit.kinds import KINDS
from tvaudit.audit.runner import AuditRun, checked_summary
from tvaudit.audit.sources import open_bank
from tvaudit.diagnostics.base import DERIVED, DIAGNOSTICS_SECTION, Diagnostic, Probe
from tvaudit.diagnostics.inputs import Inputs, demo_source, policy_model
from tvaudit.diagnostics.view import DiagnoseRun
from tvaudit.errors import TvauditError
from tvaudit.files import write_json
from tvaudit.provenance import cached_file_sha256, json_sha256, package_versions
from tvaudit.rollout.store import ResultsStore
from tvaudit.rundir import DIAGNOSTICS, STORE, SUMMARY
from tvaudit.stats import Summary

SCHEMA = "tvaudit.diagnostics/1"
FORMAT = 1  # part of every cache key: bump when a probe computes other numbers from the same inputs
Progress = Callable[[str, int, int], None]  # (probe, done, total)


def default_probes(plan) -> list[Diagnostic]:
    """Every registered probe that runs by default, in registry order, where the plan allows it: a probe of the
    matrix needs one, and a probe that requires another's results needs that probe among the defaults."""
    chosen = [cls for cls in KINDS.values() if issubclass(cls, Diagnostic) and cls.default
              and ("matrix" not in cls.reads or plan.first("matrix") is not None)]
    sections = {cls.section for cls in chosen}
    return [cls() for cls in chosen if set(cls.requires) <= sections]


def plan_probes(plan, defaults: bool = False) -> list[Probe]:
    """The plan's probes, each after the probes whose results it reads (`after`), otherwise in plan order; with
    `defaults`, every default probe if the plan names none."""
    found: list[Probe] = [e for e in plan.entries if isinstance(e, Diagnostic)]
    if not found and defaults:
        found = default_probes(plan)
    found += [DERIVED[e.kind](e) for e in plan.entries if e.kind in DERIVED]
    ordered: list[Probe] = []
    pending = list(found)
    while pending:
        ready = next((p for p in pending if not any(q.section in p.after for q in pending if q is not p)), None)
        if ready is None:
            raise TvauditError("the plan's diagnostics read each other's results in a cycle: "
                               + ", ".join(f"{p.kind} after {'/'.join(p.after)}" for p in pending))
        ordered.append(ready)
        pending.remove(ready)
    return ordered


def runnable(probes: Sequence[Probe], policy: Any) -> list[Probe]:
    """The probes this policy allows: without a model() a derived probe (the paths' loss) is left out (its entry's
    rollouts need none, so a served policy's paths are still audited); a probe the plan names needs it (and says so)."""
    if callable(getattr(policy, "model", None)):
        return list(probes)
    return [p for p in probes if isinstance(p, Diagnostic)]


def open_inputs(plan, sources, runtime, skills: Sequence[str]) -> Inputs:
    bank = open_bank(plan.suite, plan.bank.config, plan.bank.head, build=False).config if plan.bank else None
    policy = runtime.policy
    return Inputs(policy, policy_model(policy), policy.weights(), runtime.suite.name, tuple(skills),
                  {s: Path(sources.vector(s, "diagnostics")) for s in skills}, sources.base,
                  demo_source(runtime.backend, bank))


def check_probes(probes: Sequence, inputs: Inputs, where: Callable[[Any], str]) -> None:
    for p in probes:
        p.check(inputs, where(p))


class Diagnose:
    """One run directory: `run()` computes what is missing and writes diagnostics.json."""

    def __init__(self, run_dir: str | Path, defaults: bool = True, force: bool = False,
                 on_progress: Progress | None = None, log: Callable[[str], None] | None = None):
        self.run_dir = Path(run_dir)
        self.defaults, self.force = defaults, force
        self.on_progress, self.log = on_progress, log

    def run(self) -> dict[str, Any]:
        if not (self.run_dir / STORE).is_file():
            raise TvauditError(f"{self.run_dir} is not a run directory (no {STORE}); run `tvaudit audit` first")
        ctx = AuditRun.open(self.run_dir).context
        summary = checked_summary(self.run_dir, ctx).to_json()  # the summary it rewrites is the store's
        probes = plan_probes(ctx.plan, self.defaults)
        if not probes:
            raise TvauditError(f"the plan of {self.run_dir} has no diagnostic entry")
        runtime = ctx.sources.runtime.build()
        probes = runnable(probes, runtime.policy)
        if not probes:
            raise TvauditError(f"nothing to diagnose in {self.run_dir}: the policy {type(runtime.policy).__name__} "
                               "has no model(), which the loss along its edit paths needs")
        if runtime.identity != ctx.bind.identity:
            raise TvauditError(f"{self.run_dir} audited the policy {ctx.bind.identity}, but the plan's sources now give "
                               f"{runtime.identity}: diagnostics would describe another model")
        inputs = open_inputs(ctx.plan, ctx.sources, runtime, ctx.skills)
        run = DiagnoseRun(ctx, inputs)
        check_probes(probes, inputs, run.where)
        if any("matrix" in p.reads for p in probes):
            run.matrix_outcomes()  # an incomplete matrix is an error before anything is computed
        computed: dict[str, str] = {}
        seconds: dict[str, float] = {}
        with ResultsStore(self.run_dir / STORE, create=False) as store:
            for p in probes:
                t0 = time.perf_counter()
                key = self._key(p, run)
                cached = store.get_meta(f"diagnostic/{p.section}")
                total = p.units(run)
                done = [0]

                def tick(name=p.section, total=total, done=done) -> None:
                    done[0] += 1
                    if self.on_progress:
                        self.on_progress(name, done[0], total)

                if not self.force and cached is not None and cached.get("key") == key:
                    run.results[p.section] = cached["result"]
                    computed[p.section] = "stored"
                    if self.on_progress:
                        self.on_progress(p.section, total, total)
                else:
                    run.results[p.section] = p.compute(run, tick)
                    store.set_meta(f"diagnostic/{p.section}", {"key": key, "result": run.results[p.section]})
                    computed[p.section] = "computed"
                seconds[p.section] = round(time.perf_counter() - t0, 3)
            episodes = store.count()
        doc = {"schema": SCHEMA, "run": self._provenance(ctx, inputs, episodes, computed, seconds), **run.results}
        write_json(self.run_dir / DIAGNOSTICS, doc)
        summary[DIAGNOSTICS_SECTION] = doc
        write_json(self.run_dir / SUMMARY, Summary.model_validate(summary).to_json())
        return doc

    def _key(self, probe, run: DiagnoseRun) -> str:
        settings = probe.data_settings()
        data = None if settings is None else run.inputs.samples(*settings).record
        return json_sha256({"format": FORMAT, "kind": probe.kind, "config": probe.config(),
                            "identity": run.ctx.bind.identity, "vectors": self._hashes(run.inputs), "data": data,
                            "depends": probe.depends(run)})

    @staticmethod
    def _hashes(inp: Inputs) -> dict[str, str]:
        files = {s: cached_file_sha256(p) for s, p in inp.vectors.items()}
        if inp.base is not None:
            files["<theta_base>"] = cached_file_sha256(inp.base)
        return files

    def _provenance(self, ctx, inputs: Inputs, episodes: int, computed, seconds) -> dict[str, Any]:
        return {"plan": ctx.plan.name, "policy_identity": ctx.bind.identity, "skills": list(ctx.skills),
                "vectors": self._hashes(inputs), "data": {f"{size} rows, seed {seed}": v.record for (size, seed), v in inputs.drawn().items()},
                "episodes_stored": episodes, "format": FORMAT, "packages": package_versions(), "probes": computed,
                "seconds": seconds}


def diagnose(run_dir: str | Path, **kw: Any) -> dict[str, Any]:
    """Compute (or read back) a run directory's diagnostics; see Diagnose."""
    return Diagnose(run_dir, **kw).run()


def check_before_audit(plan, log: Callable[[str], None] | None = None) -> bool:
    """What the plan's diagnostics need, checked before any rollout: the policy's model, the layers
    and components the entries name, and every skill's demonstrations. Whether any will run."""
    from tvaudit.audit.runner import validate
    from tvaudit.audit.sources import resolve_sources

    if not plan_probes(plan):
        return False
    src = resolve_sources(plan, log)
    runtime = src.runtime.build()
    try:
        probes = runnable(plan_probes(plan), runtime.policy)
        if not probes:
            return False
        inputs = open_inputs(plan, src, runtime, validate(plan, src, runtime))
        check_probes(probes, inputs, lambda p: plan.entry_where(getattr(p, "entry", p)))
        for settings in {p.data_settings() for p in probes} - {None}:
            inputs.samples(*settings)
        return True
    finally:
        runtime.policy.close()
