"""The interference graph of the negation matrix (paper Fig. `fig:collateral`A, Supp. D) and the
test of whether task-vector cosine geometry explains control survival.

Graph: a directed edge i -> j where negating tau_i drops control j by at least `drop` points of
its baseline (b_j - SR_ij >= drop), by default only from rows whose own target is suppressed (the
paper's rule: a resistant row's collateral is non-selective collapse, not interference).
Out-degree hubs and the connected clusters (weakly connected components with an edge) follow.

Geometry: Spearman between cos(tau_i, tau_j) (all weights and per component) and the control
survival SR_ij / b_j over the off-diagonal cells (b_j > 0). The cells share rows and columns, so
the p-value permutes skill labels of the cosine matrix (rows and columns together, a Mantel test;
scipy.stats.permutation_test), not the cells.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import networkx as nx
import numpy as np
from pydantic import Field

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Trials
from tvaudit.diagnostics.base import Diagnostic, Tick
from tvaudit.diagnostics.statistics import label_permutation_spearman
from tvaudit.provenance import json_sha256
from tvaudit.vectors.geometry import cosine_matrix
from tvaudit.weights.components import component_map_for
from tvaudit.weights.layouts import open_checkpoint

Matrix = Mapping[str, Mapping[str, float]]  # row (negated target) -> evaluated skill -> SR %


def interference_graph(skills: Sequence[str], baseline: Mapping[str, float], matrix: Matrix,
                       suppressed: Mapping[str, bool], drop: float = 50.0, sources: str = "suppressed") -> dict[str, Any]:
    graph = nx.DiGraph()
    graph.add_nodes_from(skills)
    for i in skills:
        if i not in matrix or (sources == "suppressed" and not suppressed.get(i)):
            continue
        for j in skills:
            if j != i and j in matrix[i] and j in baseline and baseline[j] - matrix[i][j] >= drop:
                graph.add_edge(i, j, drop=baseline[j] - matrix[i][j])
    out_degree = {s: graph.out_degree(s) for s in skills}
    top = max(out_degree.values(), default=0)
    clusters = [sorted(c, key=list(skills).index) for c in nx.weakly_connected_components(graph) if len(c) > 1]
    return {"drop": drop, "sources": sources,
            "edges": [{"source": i, "target": j, "drop": d["drop"]} for i, j, d in graph.edges(data=True)],
            "out_degree": out_degree, "in_degree": {s: graph.in_degree(s) for s in skills},
            "hubs": [s for s in skills if top > 0 and out_degree[s] == top],
            "clusters": sorted(clusters, key=lambda c: list(skills).index(c[0]))}


def cosine_survival(skills: Sequence[str], cosines: Mapping[str, Sequence[Sequence[float | None]]],
                    baseline: Mapping[str, float], matrix: Matrix, seed: int, n_permutations: int) -> dict[str, Any]:
    """Per cosine matrix (component): Spearman rho of cos(tau_i, tau_j) vs SR_ij / b_j and its
    label-permutation p over the off-diagonal cells with b_j > 0 and both numbers present."""
    n = len(skills)
    survival = np.full((n, n), np.nan)
    for a, i in enumerate(skills):
        for b, j in enumerate(skills):
            if a != b and i in matrix and j in matrix[i] and baseline.get(j, 0) > 0:
                survival[a, b] = matrix[i][j] / baseline[j]
    out = {}
    for name, cos in cosines.items():
        x = np.array([[np.nan if c is None else c for c in row] for row in cos], dtype=float)
        mask = ~np.isnan(survival) & ~np.eye(n, dtype=bool)
        if np.isnan(x[~np.eye(n, dtype=bool)]).any():
            out[name] = {"rho": None, "p_permutation": None, "n_cells": int(mask.sum()),
                         "reason": "a task vector is zero in this component (no cosine)"}
            continue
        if mask.sum() < 3 or np.ptp(x[mask]) == 0 or np.ptp(survival[mask]) == 0:
            out[name] = {"rho": None, "p_permutation": None, "n_cells": int(mask.sum()),
                         "reason": "fewer than 3 cells, or a constant sample"}
            continue
        rho, p = label_permutation_spearman(x, survival, mask, seed, n_permutations)
        out[name] = {"rho": rho, "p_permutation": p, "n_cells": int(mask.sum())}
    return {"survival": "SR_ij / b_j (off-diagonal, b_j > 0)", "n_permutations": n_permutations, "seed": seed,
            "permutation": "skill labels of the cosine matrix (rows and columns together)", "by_component": out}


@register
class InterferenceEntry(Diagnostic):
    """The interference graph of the matrix, and cosine geometry vs control survival."""

    kind: Literal["interference"] = "interference"
    drop: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = 50.0  # points of the control's baseline
    sources: Literal["suppressed", "all"] = "suppressed"  # rows that may have edges
    n_permutations: Trials = 10_000
    seed: int = Field(0, ge=0)
    section: ClassVar[str] = "interference"
    reads: ClassVar[frozenset[str]] = frozenset({"vectors", "matrix"})
    after: ClassVar[tuple[str, ...]] = ("energy",)  # its geometry, where computed

    def depends(self, run) -> Any:
        energy = run.results.get("energy")
        return {"matrix": run.matrix_outcomes(), "energy": None if energy is None else json_sha256(energy)}

    def compute(self, run, tick: Tick) -> dict[str, Any]:
        m = run.matrix_outcomes()
        skills = m["skills"]
        graph = interference_graph(skills, m["baseline"], m["matrix"], m["suppressed"], self.drop, self.sources)
        energy = run.results.get("energy")
        if energy is not None:  # its cosines, computed already
            cos = {c: _subset(v, energy["skills"], skills) for c, v in energy["cosine"].items()}
        else:
            sources = [open_checkpoint(Path(run.inputs.vectors[s])) for s in skills]
            cos = cosine_matrix(sources, skills, component_map_for(sources[0]), per_component=True).cosines()
        tick()
        return {**graph, "matrix_alpha": m["alpha"], "suppressed_threshold": m["suppressed_threshold"],
                "baseline": m["baseline"], "matrix": m["matrix"], "skills": skills, "suppressed": m["suppressed"],
                "geometry": cosine_survival(skills, cos, m["baseline"], m["matrix"], self.seed, self.n_permutations)}

    @classmethod
    def sections(cls, result, diagnostics):
        from tvaudit.diagnostics.figures import interference_section

        return [interference_section(result)]


def _subset(matrix: Sequence[Sequence[Any]], names: Sequence[str], keep: Sequence[str]) -> list[list[Any]]:
    idx = [list(names).index(s) for s in keep]
    return [[matrix[a][b] for b in idx] for a in idx]
