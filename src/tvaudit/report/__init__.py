"""Reports of a run directory: the minimum reporting unit (markdown), figures, index.html.

Reads cells and summaries only (never weights or envs)."""

from tvaudit.report.writer import load_summary, write_report

__all__ = ["load_summary", "write_report"]
