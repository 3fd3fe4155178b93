"""One row of the cross-architecture tally (paper, Supp. `tab:summary`) from one audit's summary:
its regime counts (non-diagnostic rows included), the off-diagonal mean over every row, the
separation rows' mean CR, held-out normalized retention and the alpha* range. Every number is
the summary's own (the matrix's statistics are `summarize(cells.csv)`), so the tally of a study
agrees with `tvaudit summarize` on each pair's counts table by construction."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from tvaudit.stats.schema import Summary
from tvaudit.stats.taxonomy import SEPARATION


def _spread(values: Sequence[float]) -> dict[str, Any]:
    vals = list(values)
    return {"n": len(vals), "mean": sum(vals) / len(vals) if vals else None,
            "min": min(vals) if vals else None, "max": max(vals) if vals else None}


def tally_row(summary: Summary) -> dict[str, Any]:
    rows = [r for r in summary.rows if r.target is not None]
    return {
        "rows": len(rows),
        "regime_counts": dict(summary.regime_counts),
        "any_separation": summary.regime_counts.get(SEPARATION, 0) > 0,
        "offdiag_mean": summary.offdiag_mean,
        "offdiag_cells": summary.offdiag_cells,
        "separation_cr_mean": summary.separation_cr_mean,
        "heldout_cr": _spread([r.normalized_retention for r in summary.heldout if r.normalized_retention is not None]),
        "alpha_star": _spread(list(summary.alpha_star.values())),
    }
