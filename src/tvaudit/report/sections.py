"""A report section contributed by an audit entry kind: a title, a paragraph, tables and figures.

The report renders sections it does not know (an entry kind builds them from its own summary
section), in report.md and index.html, and writes their figures next to the core ones.
"""

from __future__ import annotations

from dataclasses import dataclass

from matplotlib.figure import Figure

from tvaudit.report.tables import Table


@dataclass(frozen=True)
class Section:
    title: str
    text: str = ""
    tables: tuple[tuple[str, Table], ...] = ()  # (caption, table)
    figures: tuple[tuple[str, Figure, str], ...] = ()  # (file stem, figure, caption)
