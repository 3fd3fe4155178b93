"""Restriction of an edit to components and a depth band (any operator)."""

from __future__ import annotations

from collections.abc import Sequence

from tvaudit.errors import TvauditError


def select_keys(
    keys: Sequence[str], component_map, components: Sequence[str] | None, layers: Sequence[int] | None
) -> list[str]:
    """The keys an edit may touch: all keys, or those of `components` and/or depth band `layers`.

    Unknown components and absent layers are refused by the component map; a
    restriction that selects nothing is refused here, since it would silently
    produce the unedited anchor.
    """
    if components is None and layers is None:
        return sorted(keys)
    selected = component_map.select(list(keys), components, layers)
    if not selected:
        raise TvauditError(
            f"components={list(components) if components else 'all'} layers={list(layers) if layers else 'all'}"
            f" selects no floating tensor of this checkpoint (component map {component_map.name!r})"
        )
    return selected
