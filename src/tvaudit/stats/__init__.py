"""Statistics over cells (x successes out of n trials): intervals, retention,
selectivity, the regime taxonomy and paired row tests. Pure functions; the only
I/O is the counts-table reader/writer in `cells`."""

from tvaudit.stats.cells import BASELINE, Cell, read_cells, validate_cells, write_cells
from tvaudit.stats.intervals import success_rate, wilson_interval
from tvaudit.stats.schema import Summary
from tvaudit.stats.summary import summarize
from tvaudit.stats.taxonomy import REGIME, REGIMES, Regime, Thresholds

__all__ = [
    "BASELINE",
    "Cell",
    "REGIME",
    "REGIMES",
    "Regime",
    "Summary",
    "Thresholds",
    "read_cells",
    "success_rate",
    "summarize",
    "validate_cells",
    "wilson_interval",
    "write_cells",
]
