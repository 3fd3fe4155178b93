"""Geometry of task vectors: per-component norms / energy shares and the N x N cosine
matrix, in ONE streaming pass (each tensor of each vector is read exactly once, the
Gram matrix is accumulated in float64).

Memory: the N tensors of one key at a time (float32), plus chunked float64 blocks.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from tvaudit.errors import TvauditError
from tvaudit.files import write_json
from tvaudit.vectors.gram import accumulate_gram
from tvaudit.weights.source import TensorSource

OTHER = "other"  # keys that no component rule claims


@dataclass
class Geometry:
    names: list[str]
    norms: list[float]
    cosine: list[list[float | None]]  # None where a vector is zero
    gram: list[list[float]]
    n_params: int
    # component -> {"norms", "energy_share", "cosine", "n_params"}
    per_component: dict[str, dict] | None = None

    def to_dict(self) -> dict:
        return asdict(self)

    def write_json(self, path: str | Path) -> Path:
        path = Path(path)
        write_json(path, self.to_dict(), indent=2)
        return path

    def cosines(self) -> dict[str, list[list[float | None]]]:
        """"all" -> the cosine matrix of the whole vectors, then component -> that component's (where computed)."""
        return {"all": self.cosine, **{c: v["cosine"] for c, v in (self.per_component or {}).items()}}

    def off_diagonal_mean(self) -> float | None:
        vals = [c for i, row in enumerate(self.cosine) for j, c in enumerate(row) if i != j and c is not None]
        return float(np.mean(vals)) if vals else None

    def plot(self, path: str | Path) -> Path:
        """A cosine heatmap (PNG), one panel for all weights plus one per component."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        panels = list(self.cosines().items())
        n = len(self.names)
        fig, axes = plt.subplots(1, len(panels), figsize=(1.2 + 0.55 * n * len(panels) + 1.5 * len(panels), 0.55 * n + 1.8),
                                 squeeze=False)
        for ax, (title, cos) in zip(axes[0], panels):
            m = np.array([[np.nan if c is None else c for c in row] for row in cos], dtype=float)
            im = ax.imshow(m, vmin=-1, vmax=1, cmap="RdBu_r")
            ax.set_title(title)
            ax.set_xticks(range(n), self.names, rotation=90)
            ax.set_yticks(range(n), self.names)
            if n <= 12:
                for i in range(n):
                    for j in range(n):
                        if not np.isnan(m[i, j]):
                            ax.text(j, i, f"{m[i, j]:.2f}", ha="center", va="center", fontsize=7)
        fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="cosine")
        path = Path(path)
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
        return path


def _cosine(gram: np.ndarray) -> list[list[float | None]]:
    d = np.sqrt(np.diag(gram))
    return [[float(gram[i, j] / (d[i] * d[j])) if d[i] > 0 and d[j] > 0 else None for j in range(len(d))]
            for i in range(len(d))]


def cosine_matrix(
    vectors: list[TensorSource],
    names: list[str] | None = None,
    component_map=None,
    per_component: bool = False,
) -> Geometry:
    """The Gram / cosine matrix of N task vectors (and per component) in one pass."""
    if not vectors:
        raise TvauditError("geometry needs at least one task vector")
    names = names or [v.path.stem for v in vectors]
    if per_component and component_map is None:
        from tvaudit.weights.components import component_map_for

        component_map = component_map_for(vectors[0])
    n = len(vectors)
    keys = sorted(set().union(*(v.keys() for v in vectors)))
    gram = np.zeros((n, n))
    comp_gram: dict[str, np.ndarray] = {}
    comp_params: dict[str, int] = {}
    n_params = 0
    for key in keys:
        shapes = {tuple(v.info(key).shape) for v in vectors if key in v}
        if len(shapes) > 1:
            raise TvauditError(f"tensor {key!r} has different shapes across the vectors: {sorted(shapes)}")
        tensors = [v.get(key).float() if key in v else None for v in vectors]
        numel = next(t for t in tensors if t is not None).numel()
        n_params += numel
        if per_component:
            comp = component_map.component(key) or OTHER
            g = comp_gram.setdefault(comp, np.zeros((n, n)))
            accumulate_gram(g, tensors)
            comp_params[comp] = comp_params.get(comp, 0) + numel
        else:
            accumulate_gram(gram, tensors)
    if per_component:
        gram = sum(comp_gram.values(), np.zeros((n, n)))
    total = np.diag(gram)
    per = None
    if per_component:
        per = {
            c: {
                "norms": [math.sqrt(x) for x in np.diag(g)],
                "energy_share": [float(g[i, i] / total[i]) if total[i] > 0 else None for i in range(n)],
                "cosine": _cosine(g),
                "n_params": comp_params[c],
            }
            for c, g in sorted(comp_gram.items())
        }
    return Geometry(list(names), [math.sqrt(x) for x in total], _cosine(gram), gram.tolist(), n_params, per)


def component_norms(tau: TensorSource, component_map=None) -> dict[str, dict[str, float]]:
    """Per-component ||tau^c|| and energy share ||tau^c||^2 / ||tau||^2 of one task vector."""
    g = cosine_matrix([tau], component_map=component_map, per_component=True)
    return {c: {"norm": v["norms"][0], "energy_share": v["energy_share"][0]} for c, v in g.per_component.items()}
