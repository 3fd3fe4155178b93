"""The plan's entry kinds: one module each, registered by kind name.

To add an experiment, write one module with an `Entry` subclass decorated with `@register`
(see kinds/base.py for what it provides) and import it below; a package above this layer (the
diagnostics) or outside tvaudit names its module in the `tvaudit.kinds` entry point group instead
(load_plugins), or a caller registers a kind of its own before parsing the plan.
"""

from __future__ import annotations

from tvaudit.audit.kinds.base import Entry

KINDS: dict[str, type[Entry]] = {}
_version = 0


def register(cls: type[Entry]) -> type[Entry]:
    """Class decorator: make `cls` (an Entry with `kind: Literal["name"] = "name"`) a plan entry kind."""
    global _version
    kind = cls.model_fields["kind"].default
    if not isinstance(kind, str) or not kind:
        raise TypeError(f"{cls.__name__} needs `kind: Literal[...] = '<name>'`")
    if kind in KINDS and KINDS[kind] is not cls:
        raise TypeError(f"entry kind {kind!r} is registered twice ({KINDS[kind].__name__}, {cls.__name__})")
    KINDS[kind] = cls
    _version += 1
    return cls


def unregister(kind: str) -> None:
    """Remove a kind (a test's toy kind)."""
    global _version
    KINDS.pop(kind, None)
    _version += 1


def registry_version() -> int:
    """Changes whenever the registry does (the plan model is rebuilt then)."""
    return _version


_plugins_loaded = False


def load_plugins() -> None:
    """Import, once, every package that registers kinds from outside this one: the entry point group
    `tvaudit.kinds` (tvaudit's diagnostics, and any installed package's). Every plan parse and every report does
    this first, so a command or a Python caller sees the same kinds whatever it imported before."""
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    from importlib import metadata

    for ep in metadata.entry_points(group="tvaudit.kinds"):
        ep.load()


# the built-in kinds, in the order plans usually list them
from tvaudit.audit.kinds import (  # noqa: E402,F401
    matrix,
    sweep,
    heldout,
    collapse_k,
    sequential,
    sign_probe,
    random,
    compose,
    project,
    restrict,
    paraphrase,
    edit,
    path,
    unlearn,
    relearn,
    seeds,
    rank,
)
