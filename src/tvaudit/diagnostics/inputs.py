"""What the probes read from a run: the resident policy and its model (hidden states, loss),
its live weights (edits are applied in place and reverted bitwise), the task vectors, theta_base
and the skills' demonstrations."""

from __future__ import annotations

from collections.abc import MutableMapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from tvaudit.diagnostics.data import DemoSource, MetaWorldDemos, Samples, draw_samples
from tvaudit.errors import TvauditError, closest
from tvaudit.policies.models import HiddenStateModel, LossModel
from tvaudit.vectors.apply import VectorCache
from tvaudit.weights.source import DictSource


@dataclass
class Inputs:
    policy: Any  # an EditablePolicy whose model() is a HiddenStateModel and a LossModel
    model: Any
    weights: MutableMapping[str, torch.Tensor]
    suite: str
    skills: tuple[str, ...]
    vectors: dict[str, Path]
    base: Path | None
    demos: DemoSource
    cache: VectorCache = field(default_factory=VectorCache)
    _samples: dict[tuple[int, int], Samples] = field(default_factory=dict)

    def samples(self, size: int, seed: int) -> Samples:
        """The fixed, seeded demonstration sample of every skill (drawn once per size and seed)."""
        if (size, seed) not in self._samples:
            self._samples[(size, seed)] = draw_samples(self.demos, self.suite, self.skills, size, seed)
        return self._samples[(size, seed)]

    def drawn(self) -> dict[tuple[int, int], Samples]:
        return dict(self._samples)

    def hidden_layers(self) -> list[str]:
        return list(self.model.hidden_layers())

    def component_names(self) -> list[str]:
        from tvaudit.weights.components import component_map_for

        return component_map_for(DictSource(self.weights, name="<resident weights>")).names

    def check_layer(self, layer: str, where: str) -> None:
        known = self.hidden_layers()
        if layer not in known:
            raise TvauditError(f"{where}: the policy has no hidden layer {layer!r}{_did_you_mean(layer, known)}; it "
                               f"exposes {', '.join(known)}")

    def check_components(self, components, where: str) -> None:
        known = self.component_names()
        for c in components or ():
            if c not in known:
                raise TvauditError(f"{where}: the policy's weights have no component {c!r}{_did_you_mean(c, known)}; "
                                   f"they have {', '.join(known)}")


def _did_you_mean(name: str, known) -> str:
    close = closest(name, known)
    return f" (did you mean {close!r}?)" if close else ""


def policy_model(policy: Any) -> Any:
    """The policy's model for the probes: `policy.model()`, a HiddenStateModel and a LossModel."""
    name = type(policy).__name__
    if not callable(getattr(policy, "model", None)):
        raise TvauditError(f"diagnostics need the policy's hidden states and teacher-forced loss, but {name} has no "
                           "model(); implement tvaudit.policies.models.HiddenStateModel and LossModel on its network "
                           "and return it from model() (docs/diagnostics.md)")
    model = policy.model()
    missing = [p.__name__ for p in (HiddenStateModel, LossModel) if not isinstance(model, p)]
    if missing:
        raise TvauditError(f"{name}.model() returned a {type(model).__name__}, which does not implement "
                           f"{' or '.join(missing)} (tvaudit.policies.models)")
    return model


def demo_source(backend: Any, bank_config: Any = None) -> DemoSource:
    """The backend's own demonstrations, or Meta-World's scripted experts (with the bank's settings)."""
    if isinstance(backend, DemoSource):
        return backend
    if getattr(backend, "name", None) == "metaworld":
        if bank_config is None:
            return MetaWorldDemos(backend)
        return MetaWorldDemos(backend, bank_config.suite_demos, bank_config.demo_sigma, bank_config.seed)
    raise TvauditError(f"diagnostics need demonstrations of every skill; the {getattr(backend, 'name', backend)!r} "
                       "backend gives none (implement demonstrations(suite, skill) -> (DemoBatch, provenance) on it)")
