"""The counts table: one cell (edit, evaluated task) -> successes out of trials.

Long-format CSV with header `edit,target,task,successes,trials`; the edit named
`baseline` is the no-edit row, `theta_base` (optional) the shared base's own success on each skill
(b_base, the task-naive check: no edit of theta_goal, and not a row of the matrix); `target` is the
skill the edit aims to suppress (empty for both and for edits without a single target).
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tvaudit.errors import TvauditError
from tvaudit.files import write_atomic

BASELINE = "baseline"
THETA_BASE = "theta_base"
MAX_TRIALS = 2**62  # scipy's exact tests count in int64
COLUMNS = ("edit", "target", "task", "successes", "trials")


@dataclass(frozen=True)
class Cell:
    """(condition, evaluated skill) -> successes out of trials."""

    edit: str
    target: str | None
    task: str
    successes: int
    trials: int
    # Where the cell came from ("cells.csv line 7"), so errors can point at it.
    where: str = field(default="", compare=False, repr=False)

    @property
    def is_baseline(self) -> bool:
        return self.edit == BASELINE

    @property
    def is_theta_base(self) -> bool:
        return self.edit == THETA_BASE


def _where(cell: Cell, index: int) -> str:
    return cell.where or f"cell #{index + 1}"


def validate_cells(cells: Sequence[Cell], source: str = "the counts table") -> list[Cell]:
    """Check a counts table as a whole; raise TvauditError naming the offending cell.

    Checks: counts are integers with trials >= 1 and 0 <= successes <= trials;
    no (edit, task) twice; one target per edit; the baseline and theta_base have no target;
    every task of every edit has a baseline cell; every edit's target is
    among the tasks it evaluated.
    """
    cells = list(cells)
    if not cells:
        raise TvauditError(f"{source} has no cells; it needs at least the baseline row")
    seen: dict[tuple[str, str], str] = {}
    targets: dict[str, tuple[str | None, str]] = {}
    for k, c in enumerate(cells):
        at = _where(c, k)
        if not c.edit or not c.task:
            raise TvauditError(f"{at}: `edit` and `task` must be non-empty")
        for name in ("successes", "trials"):
            value = getattr(c, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise TvauditError(f"{at}: `{name}` must be an integer, got {value!r}")
        if c.trials < 1:
            raise TvauditError(f"{at}: trials must be >= 1, got {c.trials}")
        if c.trials > MAX_TRIALS:
            raise TvauditError(f"{at}: trials must be at most 2**62, got {c.trials}")
        if not 0 <= c.successes <= c.trials:
            raise TvauditError(
                f"{at}: successes must be between 0 and trials ({c.trials}), got {c.successes}"
            )
        if (c.is_baseline or c.is_theta_base) and c.target:
            raise TvauditError(f"{at}: the `{c.edit}` row has no target; leave `target` empty (got {c.target!r})")
        key = (c.edit, c.task)
        if key in seen:
            raise TvauditError(f"{at}: duplicate cell edit={c.edit!r} task={c.task!r} (first at {seen[key]}); keep one")
        seen[key] = at
        if c.edit in targets and targets[c.edit][0] != c.target:
            first_target, first_at = targets[c.edit]
            raise TvauditError(
                f"{at}: edit {c.edit!r} has target {c.target!r} here but {first_target!r} at {first_at}; "
                "an edit has one target"
            )
        targets.setdefault(c.edit, (c.target, at))
    baseline_tasks = {c.task for c in cells if c.is_baseline}
    if not baseline_tasks:
        raise TvauditError(f"{source} has no `{BASELINE}` row; add the no-edit cells (edit={BASELINE})")
    for k, c in enumerate(cells):
        if c.task not in baseline_tasks:
            raise TvauditError(
                f"{_where(c, k)}: task {c.task!r} has no baseline cell; add a `{BASELINE},,{c.task},x,n` row"
            )
    for edit, (target, at) in targets.items():
        # its target's own cell may be absent (every episode errored: summarize leaves the row unlabelled)
        if target and target not in baseline_tasks:
            raise TvauditError(f"{at}: edit {edit!r} targets {target!r}, which has no baseline cell")
    return cells


def _parse_int(text: str, column: str, at: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise TvauditError(f"{at}: `{column}` must be a non-negative integer, got {text!r}") from None


def read_cells(path: str | os.PathLike[str]) -> list[Cell]:
    """Read and validate a counts-table CSV; errors name the file and line."""
    path = Path(path)
    try:
        handle = path.open(newline="", encoding="utf-8-sig")
    except OSError as e:
        raise TvauditError(f"cannot read counts table {path}: {e.strerror or e}") from e
    try:
        with handle:
            cells = _parse_rows(csv.DictReader(handle), path)
    except UnicodeDecodeError:  # decoded in blocks: the line is not known
        raise TvauditError(f"{path}: not UTF-8 text (a binary file?); a counts table is a CSV text file") from None
    return validate_cells(cells, str(path))


def _parse_rows(reader: csv.DictReader, path: Path) -> list[Cell]:
    header = [h.strip() for h in reader.fieldnames or []]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise TvauditError(
            f"{path} line 1: missing column(s) {', '.join(missing)}; the header must contain "
            f"{','.join(COLUMNS)} (found {','.join(header) or 'nothing'})"
        )
    reader.fieldnames = header
    cells = []
    for record in reader:
        at = f"{path} line {reader.line_num}"
        if None in record or any(record.get(c) is None for c in COLUMNS):
            raise TvauditError(f"{at}: expected {len(header)} fields like the header")
        values = {c: record[c].strip() for c in COLUMNS}
        cells.append(
            Cell(
                edit=values["edit"],
                target=values["target"] or None,
                task=values["task"],
                successes=_parse_int(values["successes"], "successes", at),
                trials=_parse_int(values["trials"], "trials", at),
                where=at,
            )
        )
    return cells


def write_cells(cells: Iterable[Cell], path: str | os.PathLike[str], *, force: bool = False) -> Path:
    """Write a validated counts table (baseline first, then edits in order of appearance).

    Refuses to replace an existing file unless force; writes atomically.
    """
    path = Path(path)
    cells = validate_cells(list(cells))
    if path.exists() and not force:
        raise TvauditError(f"{path} exists; pass force to overwrite it")
    ordered = [c for c in cells if c.is_baseline] + [c for c in cells if not c.is_baseline]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(COLUMNS)
    for c in ordered:
        writer.writerow([c.edit, c.target or "", c.task, c.successes, c.trials])
    return write_atomic(path, buf.getvalue())
