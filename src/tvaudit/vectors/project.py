"""Projected multi-negation: retain-orthogonal and mutual-orthogonal.

Both are linear in the vectors once their global Gram matrix G (float64, over all
selected tensors) is known: P(tau_t) = tau_t - sum_j c_j v_j with c solving the
normal equations, so the executor needs one Gram pass and one streaming pass.
"""

from __future__ import annotations

import numpy as np

from tvaudit.vectors.linear import linear_delta
from tvaudit.vectors.registry import Context, Delta, register


def _project_out(gram: np.ndarray, target: int, span: list[int]) -> np.ndarray:
    """Coefficients (over all vectors) of tau_target minus its projection on span(v_span)."""
    row = np.zeros(gram.shape[0])
    row[target] = 1.0
    if span:
        # pinv: a degenerate span (dependent vectors) still gives the orthogonal projection
        c = np.linalg.pinv(gram[np.ix_(span, span)]) @ gram[span, target]
        row[span] -= c
    return row


def retain_orthogonal_weights(gram: np.ndarray, n_targets: int) -> np.ndarray:
    """Rows: P_retain_perp(tau_t) for each target t; vectors n_targets.. are the retain set."""
    retain = list(range(n_targets, gram.shape[0]))
    return np.stack([_project_out(gram, t, retain) for t in range(n_targets)])


def mutual_orthogonal_weights(gram: np.ndarray) -> np.ndarray:
    """Rows: each tau_t projected orthogonal to the span of the other targets."""
    n = gram.shape[0]
    return np.stack([_project_out(gram, t, [j for j in range(n) if j != t]) for t in range(n)])


@register("project", needs_gram=True)
def _project(spec, ctx: Context) -> Delta:
    n_t = len(spec.vectors)
    if spec.mode == "retain_orthogonal":
        rows = retain_orthogonal_weights(ctx.gram, n_t)
    else:
        rows = mutual_orthogonal_weights(ctx.gram)
    sign = 1.0 if spec.direction == "add" else -1.0
    return linear_delta(sign * spec.alpha * rows.sum(axis=0))
