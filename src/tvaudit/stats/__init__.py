"""Statistics over cells (x successes out of n trials): intervals, retention,
selectivity, the regime taxonomy and paired row tests. Pure functions; the only
I/O is the counts-table reader/writer in `cells`.

The names below load their module on first use (PEP 562): the CLI reads the
thresholds' defaults at start-up and should not pay for scipy and statsmodels
then."""

from __future__ import annotations

import importlib

_HOME = {
    "BASELINE": "cells",
    "Cell": "cells",
    "THETA_BASE": "cells",
    "read_cells": "cells",
    "validate_cells": "cells",
    "write_cells": "cells",
    "cell_counts": "intervals",
    "success_rate": "intervals",
    "wilson_interval": "intervals",
    "Summary": "schema",
    "summarize": "summary",
    "REGIME": "taxonomy",
    "REGIMES": "taxonomy",
    "Regime": "taxonomy",
    "Thresholds": "taxonomy",
}
__all__ = sorted(_HOME)


def __getattr__(name: str):
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOME))
