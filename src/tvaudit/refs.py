"""Importable references 'package.module:attribute', as plans name runtime factories, edit appliers and
model classes."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from tvaudit.errors import TvauditError


def resolve(ref: str) -> Callable[..., Any]:
    """'package.module:attribute' -> the attribute."""
    module, sep, attr = ref.partition(":")
    if not sep:
        raise TvauditError(f"{ref!r} is not an importable reference; write it as 'package.module:function'")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise TvauditError(f"cannot import {ref!r} ({e})") from e
