"""Restriction of an edit to components and a depth band (any operator)."""

from __future__ import annotations

from collections.abc import Sequence

from tvaudit.errors import TvauditError


def select_keys(
    keys: Sequence[str], component_map, components: Sequence[str] | None, layers: Sequence[int] | None
) -> list[str]:
    """The keys an edit may touch: all keys, or those of `components` and/or depth band `layers`.

    An unknown component name, or a restriction that selects nothing, is an error: it
    would otherwise silently produce the unedited anchor.
    """
    if components is None and layers is None:
        return sorted(keys)
    if components is not None:
        unknown = [c for c in components if c not in component_map.names]
        if unknown:
            raise TvauditError(
                f"unknown component(s) {unknown}; this checkpoint has {list(component_map.names)}"
                " (define others in a component-map YAML)"
            )
    selected = sorted(component_map.select(list(keys), components, layers))
    if not selected:
        raise TvauditError(
            f"components={list(components) if components else 'all'} layers={list(layers) if layers else 'all'}"
            " selects no tensor of this checkpoint; check the depth band against the model's layer count"
        )
    return selected
