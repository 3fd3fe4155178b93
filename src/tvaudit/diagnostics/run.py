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

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tvaudit.audit.context import Context
from tvaudit.audit.kinds.base import Planned
from tvaudit.audit.runner import STORE, AuditRun
from tvaudit.audit.sources import open_bank
from tvaudit.diagnostics.base import DIAGNOSTICS_SECTION, Diagnostic
from tvaudit.diagnostics.data import Samples
from tvaudit.diagnostics.inputs import Inputs, demo_source, policy_model
from tvaudit.diagnostics.paths import PathLoss
from tvaudit.errors import TvauditError
from tvaudit.files import write_json
from tvaudit.provenance import cached_file_sha256, json_sha256, package_versions
from tvaudit.rollout.store import ResultsStore
from tvaudit.stats import Summary, success_rate

DIAGNOSTICS = "diagnostics.json"
SCHEMA = "tvaudit.diagnostics/1"
FORMAT = 1  # part of every cache key: bump when a probe computes other numbers from the same inputs
ORDER = ("energy", "alignment", "cka", "sharpness", "action_agreement", "path", "interference", "calibration")
Progress = Callable[[str, int, int], None]  # (probe, done, total)


def default_probes(plan) -> list[Diagnostic]:
    from tvaudit.diagnostics import (
        action_agreement,
        alignment,
        calibration,
        cka,
        energy,
        interference,
        sharpness,
    )

    probes: list[Diagnostic] = [energy.EnergyEntry(), alignment.AlignmentEntry(), cka.CkaEntry(),
                                sharpness.SharpnessEntry(), action_agreement.ActionAgreementEntry()]
    if plan.first("matrix") is not None:
        probes += [interference.InterferenceEntry(), calibration.CalibrationEntry()]
    return probes


def plan_probes(plan, defaults: bool = False) -> list:
    """The plan's probes in dependency order; with `defaults`, every default probe if it names none."""
    found: list = [e for e in plan.entries if isinstance(e, Diagnostic)]
    if not found and defaults:
        found = default_probes(plan)
    path = plan.first("path")
    if path is not None:
        found.append(PathLoss(path))
    return sorted(found, key=lambda p: ORDER.index(p.kind) if p.kind in ORDER else len(ORDER))  # a new kind: last


def runnable(probes: Sequence, policy: Any) -> list:
    """The probes this policy allows: without a model() the paths' loss is left out (their rollouts need
    none, so a served policy's paths are still audited); every other probe needs it (and says so)."""
    if callable(getattr(policy, "model", None)):
        return list(probes)
    return [p for p in probes if not isinstance(p, PathLoss)]


def open_inputs(plan, sources, runtime, skills: Sequence[str]) -> Inputs:
    bank = open_bank(plan.suite, plan.bank.config, plan.bank.head, build=False).config if plan.bank else None
    policy = runtime.policy
    return Inputs(policy, policy_model(policy), policy.weights(), runtime.suite.name, tuple(skills),
                  {s: Path(sources.vector(s, "diagnostics")) for s in skills}, sources.base,
                  demo_source(runtime.backend, bank))


def check_probes(probes: Sequence, inputs: Inputs, where: Callable[[Any], str]) -> None:
    for p in probes:
        p.check(inputs, where(p))


@dataclass
class DiagnoseRun:
    """What a probe computes from: the run's counts and plan (ctx), the inputs, earlier results."""

    ctx: Context
    inputs: Inputs
    results: dict[str, Any] = field(default_factory=dict)
    _matrix: dict[str, Any] | None = None

    def where(self, probe) -> str:
        entry = getattr(probe, "entry", probe)
        if any(e is entry for e in self.ctx.plan.entries):
            return self.ctx.where(entry)
        return f"default {probe.kind} probe"

    def data_record(self, samples: Samples) -> dict[str, Any]:
        first = next(iter(samples.record.values()))
        return {"seed": first["sample_seed"], "rows": {s: r["rows_sampled"] for s, r in samples.record.items()}}

    def matrix_alpha(self) -> float:
        m = self.ctx.entry("matrix")
        return m.alpha if m is not None else 1.0

    def matrix_outcomes(self) -> dict[str, Any]:
        """Baseline and matrix SRs (percent; cells without a trial left out), which targets are
        suppressed and which skills are diagnostic (baseline >= floor)."""
        if self._matrix is None:
            ctx, m = self.ctx, self.ctx.entry("matrix")
            rows, base = m.rows(ctx), ctx.baseline(ctx.selection)
            if not all(ctx.complete(p) for p in (base, *rows)):
                raise TvauditError("the negation matrix of this run is not complete; run `tvaudit resume` first")
            baseline = {s: v for s in ctx.skills if (v := ctx.sr(base, s)) is not None}
            matrix = {p.target: {s: v for s in ctx.skills if (v := ctx.sr(p, s)) is not None} for p in rows}
            thr = ctx.thresholds
            self._matrix = {
                "alpha": m.alpha, "skills": list(ctx.skills), "targets": [p.target for p in rows],
                "baseline": baseline, "matrix": matrix, "suppressed_threshold": thr.suppressed, "floor": thr.floor,
                "suppressed": {t: t in row and row[t] <= thr.suppressed for t, row in matrix.items()},
                "diagnostic": {s: baseline.get(s, 0.0) >= thr.floor for s in ctx.skills}}
        return self._matrix

    def sweep_alphas(self) -> list[float]:
        sweep = self.ctx.entry("sweep")
        return [] if sweep is None else list(sweep.alphas)

    def alpha_sup(self) -> dict[str, float | None]:
        """Per swept target: the smallest swept alpha whose target SR is <= the suppressed threshold."""
        sweep = self.ctx.entry("sweep")
        if sweep is None:
            return {}
        thr = self.ctx.thresholds.suppressed
        return {t: min((p.alpha for p in pts if p.target_sr <= thr), default=None)
                for t, pts in sweep.points(self.ctx).items()}

    def target_sr_along(self, alphas: Sequence[float], components=None) -> dict[str, list[float | None]]:
        """The stored closed-loop target SR of theta_goal - alpha * tau_t at each alpha (0: the baseline;
        None where the audit did not roll it out), selection split."""
        ctx, out = self.ctx, {}
        restrict = {} if components is None else {"components": components}
        for t in self.inputs.skills:
            out[t] = []
            for a in alphas:
                p = ctx.baseline(ctx.selection) if a == 0 else Planned(
                    "diagnostic", t, ctx.negate([t], "diagnostics", a, **restrict), (t,), ctx.selection, "diagnostic")
                c = ctx.count(p, t)
                out[t].append(success_rate(c.successes, c.trials) if c.trials else None)
        return out


class Diagnose:
    """One run directory: `run()` computes what is missing and writes diagnostics.json."""

    def __init__(self, run_dir: str | Path, defaults: bool = True, force: bool = False,
                 on_progress: Progress | None = None, log: Callable[[str], None] | None = None):
        self.run_dir = Path(run_dir)
        self.defaults, self.force = defaults, force
        self.on_progress, self.log = on_progress, log

    def _summary(self) -> dict[str, Any]:
        path = self.run_dir / "summary.json"
        if not path.is_file():
            raise TvauditError(f"{self.run_dir} has no summary.json (the run is unfinished); run `tvaudit resume "
                               f"{self.run_dir}` first")
        data = json.loads(path.read_bytes())
        with ResultsStore(self.run_dir / STORE, create=False, read_only=True) as store:
            stored = store.count()
        recorded = (data.get("run") or {}).get("episodes_stored")
        if recorded is not None and recorded != stored:
            raise TvauditError(f"{path} was written from {recorded} episodes but the store holds {stored}; run "
                               f"`tvaudit resume {self.run_dir}` first")
        return data

    def run(self) -> dict[str, Any]:
        if not (self.run_dir / STORE).is_file():
            raise TvauditError(f"{self.run_dir} is not a run directory (no {STORE}); run `tvaudit audit` first")
        summary = self._summary()
        ctx = AuditRun.open(self.run_dir).context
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
        if any(getattr(p, "needs_matrix", False) for p in probes):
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
        write_json(self.run_dir / "summary.json", Summary.model_validate(summary).to_json())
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
