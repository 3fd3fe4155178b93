"""Energy concentration of every tau_i (paper Fig. `fig:geometry`, Supp. H): per component and per
depth band, the norm ratio ||tau_c|| / ||tau|| and the squared-energy share ||tau_c||^2 / ||tau||^2
(shares add up to 1), with the cosine matrices per component. One streaming pass of
vectors.geometry over the vectors for components and one for depth bands.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar, Literal

from tvaudit.audit.kinds import register
from tvaudit.diagnostics.base import Diagnostic, Tick
from tvaudit.errors import TvauditError
from tvaudit.vectors.geometry import cosine_matrix
from tvaudit.weights.components import ComponentMap, component_map_for, parse_layers
from tvaudit.weights.layouts import open_checkpoint

NO_DEPTH = "no depth"


class BandMap:
    """A component map read at depth-band resolution: key -> '<component> [<band>]'. Keys of a
    component that have no depth index (projections, final norms) form '<component> [no depth]'."""

    def __init__(self, cmap: ComponentMap, bands: Mapping[str, Mapping[str, list[int]]]):
        self.cmap, self.bands = cmap, bands
        self.name = f"{cmap.name} by depth band"

    def component(self, key: str) -> str | None:
        comp = self.cmap.component(key)
        if comp is None:
            return None
        depth = self.cmap.layer(key)
        for band, layers in self.bands.get(comp, {}).items():
            if depth in layers:
                return f"{comp} [{band}]"
        return f"{comp} [{NO_DEPTH}]"


def thirds(depths: list[int]) -> dict[str, list[int]]:
    """Early / mid / late thirds of a component's depth indices, named by their ranges."""
    n = len(depths)
    cuts = [0, math.ceil(n / 3), math.ceil(2 * n / 3), n]
    out = {}
    for lo, hi in itertools.pairwise(cuts):
        part = depths[lo:hi]
        if part:
            out[f"{part[0]}-{part[-1]}" if len(part) > 1 else str(part[0])] = part
    return out


def default_bands(source, cmap: ComponentMap) -> dict[str, dict[str, list[int]]]:
    depths: dict[str, set[int]] = {}
    for key in source.keys():
        comp, depth = cmap.component(key), cmap.layer(key)
        if comp is not None and depth is not None:
            depths.setdefault(comp, set()).add(depth)
    return {c: thirds(sorted(d)) for c, d in depths.items()}


def _shares(geometry) -> dict[str, Any]:
    return {c: {"norm": v["norms"], "norm_ratio": [None if s is None else math.sqrt(s) for s in v["energy_share"]],
                "energy_share": v["energy_share"], "n_params": v["n_params"]}
            for c, v in (geometry.per_component or {}).items()}


def energy(vectors: Mapping[str, str | Path], bands: Mapping[str, Mapping[str, list[int]]] | None = None,
           component_map: ComponentMap | None = None) -> dict[str, Any]:
    names = list(vectors)
    sources = [open_checkpoint(Path(p)) for p in vectors.values()]
    cmap = component_map or component_map_for(sources[0])
    bands = dict(bands) if bands is not None else default_bands(sources[0], cmap)
    by_component = cosine_matrix(sources, names, cmap, per_component=True)
    by_band = cosine_matrix(sources, names, BandMap(cmap, bands), per_component=True)
    return {"skills": names, "norms": by_component.norms, "component_map": cmap.name,
            "components": _shares(by_component), "bands": {c: {b: list(v) for b, v in d.items()} for c, d in bands.items()},
            "depth_bands": _shares(by_band),
            "cosine": by_component.cosines()}


@register
class EnergyEntry(Diagnostic):
    """Norm ratio and squared-energy share of every tau_i per component and depth band."""

    kind: Literal["energy"] = "energy"
    bands: dict[str, dict[str, str]] | None = None  # component -> band name -> layers ("0-1"); default: thirds
    section: ClassVar[str] = "energy"
    reads: ClassVar[frozenset[str]] = frozenset({"vectors"})

    def check(self, inputs, where: str) -> None:
        inputs.check_components(list(self.bands or {}), where)
        for comp, bands in (self.bands or {}).items():
            for name, layers in bands.items():
                try:
                    parse_layers(layers)
                except TvauditError as e:
                    raise TvauditError(f"{where}: band {comp}/{name}: {e}") from None

    def compute(self, run, tick: Tick) -> dict[str, Any]:
        inp = run.inputs
        bands = None if self.bands is None else {c: {n: parse_layers(v) for n, v in b.items()}
                                                 for c, b in self.bands.items()}
        out = energy({s: inp.vectors[s] for s in inp.skills}, bands)
        tick()
        return out

    @classmethod
    def sections(cls, result, diagnostics):
        from tvaudit.diagnostics.figures import energy_section

        return [energy_section(result)]
