"""What a probe computes from (`DiagnoseRun`): a finished run's plan and counts, the probes' inputs
and the results of the probes computed before it. The contract (diagnostics.base) is typed against
this view, not against the runner (diagnostics.run) that builds it."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from tvaudit.audit.context import Context
from tvaudit.audit.kinds.base import Planned
from tvaudit.diagnostics.data import Samples
from tvaudit.diagnostics.inputs import Inputs
from tvaudit.errors import TvauditError
from tvaudit.stats import success_rate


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
                "suppressed": {t: thr.suppresses(row.get(t)) for t, row in matrix.items()},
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
        thr = self.ctx.thresholds
        return {t: min((p.dose for p in pts if thr.suppresses(p.target_sr)), default=None)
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
