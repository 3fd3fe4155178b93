"""The summary as a terminal reads it: one line per row, sized to the console, nothing cut.

The full matrix, every interval and the tests are in report.md / index.html; here each row gets
its target's x/n with the Wilson interval, theta_base's SR on the target (where measured), the raw
mean and worst control, CR, Sel and the regime.
When the skill names do not fit, they are abbreviated (distinct, never truncated with an
ellipsis) and a legend maps each abbreviation to the full name. Piped output (logs, SLURM) is
rendered at the console's width, 80 columns by default, so it reads the same.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from rich import box
from rich.console import Console
from rich.table import Table

from tvaudit.stats.schema import RowSummary, Summary
from tvaudit.stats.taxonomy import BASE_PERFORMS, REGIME, REGIMES

COLUMNS = ("x/n", "SR % [95% CI]", "ctrl", "CR", "worst", "Sel", "regime")


def regime_short(name: str | None) -> str:
    """A regime's label as the terminal prints it: its last word (`collapse` for global collapse)."""
    return "-" if name not in REGIME else REGIME[name].label.split()[-1]


BASE_LEGEND = (f"base: theta_base's SR % on the target (*: >= {BASE_PERFORMS:g}, the base already performs it, so "
               "subtracting tau_i may not remove it)")
LEGEND = ("x/n, SR: the target skill under its own edit; ctrl: raw mean control SR %; CR: normalized control "
          "retention % (mean SR_ij / b_j); worst: lowest control SR %; Sel: selectivity, pp; "
          + "; ".join(f"{regime_short(r.name)} = {r.label}" for r in REGIMES if regime_short(r.name) != r.label))


STOP_WORDS = {"a", "an", "and", "at", "from", "in", "into", "of", "on", "onto", "the", "to"}


def _parts(name: str) -> list[str]:
    """The words of a skill name, without articles and prepositions (LIBERO's names are sentences)."""
    words = [p for p in re.split(r"[-_ .]+", name) if p]
    return [w for w in words if w.lower() not in STOP_WORDS] or words


def short_labels(names: Sequence[str], width: int) -> dict[str, str]:
    """name -> a label of at most `width` characters, distinct for distinct names: the name itself when
    it fits, else the first k letters of each of its words (the largest k that fits), else #i for all."""
    names = list(dict.fromkeys(names))

    def shorten(name: str) -> str | None:
        if len(name) <= width:
            return name
        parts = _parts(name)
        for k in range(max(map(len, parts), default=0), 0, -1):
            if len(label := "-".join(p[:k] for p in parts)) <= width:
                return label
        return None

    labels = {n: shorten(n) for n in names}
    if None in labels.values() or len(set(labels.values())) < len(names):
        return {n: f"#{i + 1}" for i, n in enumerate(names)}
    return labels


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{x:.0f}"


def row_cells(r: RowSummary, with_base: bool = False) -> list[str]:
    xn = "-" if r.target_successes is None else f"{r.target_successes}/{r.target_trials}"
    sr = "-" if r.target_sr is None else f"{r.target_sr:.0f} [{r.target_ci[0]:.0f}, {r.target_ci[1]:.0f}]"
    sel = "-" if r.sel is None else f"{r.sel:+.0f}"
    base = [_pct(r.base_sr) + ("*" if r.base_performs else "")] if with_base else []
    return [xn, sr, *base, _pct(r.raw_mean_control), _pct(r.normalized_retention), _pct(r.worst_control), sel,
            regime_short(r.regime)]


def row_name(r: RowSummary, rows: Sequence[RowSummary]) -> str:
    """A row is named by its target when every row of its table has a distinct one, else by its edit."""
    targets = [x.target for x in rows]
    return r.target if all(targets) and len(set(targets)) == len(targets) else r.edit


def _body(rows: Sequence[RowSummary], extra: dict[str, list[str]]) -> tuple[list[str], list[list[str]], list[int]]:
    with_base = any(r.base_sr is not None for r in rows)
    header = [*extra, *COLUMNS[:2], *(["base"] if with_base else []), *COLUMNS[2:]]
    body = [[*(extra[k][i] for k in extra), *row_cells(r, with_base)] for i, r in enumerate(rows)]
    widths = [max([len(h)] + [len(line[j]) for line in body]) for j, h in enumerate(header)]
    return header, body, widths


def label_room(rows: Sequence[RowSummary], width: int, extra: dict[str, list[str]] | None = None) -> int:
    """Characters left for the row label when `rows` are rendered `width` columns wide."""
    table = rows_table(rows, "", {row_name(r, rows): "" for r in rows}, extra)  # its label column: "row", 3 wide
    return width - Console(width=10**4).measure(table).maximum + len("row")


def _table(title: str) -> Table:
    return Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False, show_edge=False)


def rows_table(rows: Sequence[RowSummary], title: str, labels: dict[str, str],
               extra: dict[str, list[str]] | None = None) -> Table:
    header, body, widths = _body(rows, extra or {})
    table = _table(title)
    table.add_column("row", no_wrap=True)
    for h, w in zip(header, widths, strict=True):
        table.add_column(h, justify="left" if h == "regime" else "right", no_wrap=True, min_width=w)
    for r, line in zip(rows, body, strict=True):
        style = REGIME[r.regime].color if r.regime in REGIME else None
        line[-1] = f"[{style}]{line[-1]}[/]" if style else line[-1]
        table.add_row(labels[row_name(r, rows)], *line)
    return table


def plain_table(table: tuple[list[str], list[list[str]]], title: str) -> Table:
    """A (header, body) table of the report's tables module, in the summary's style: first column left."""
    header, body = table
    out = _table(title)
    for j, h in enumerate(header):
        out.add_column(h, justify="left" if j == 0 else "right", no_wrap=True)
    for line in body:
        out.add_row(*line)
    return out


def print_legend(labels: dict[str, str], console: Console) -> None:
    pairs = [f"{v} = {k}" for k, v in labels.items() if k != v]
    if pairs:
        console.print("labels: " + "; ".join(pairs), highlight=False, markup=False)


def print_summary(summary: Summary, console: Console, title: str = "Rows: each edit on its target and controls") -> None:
    """Rows, held-out rows (with alpha*) and the aggregates, fitted to the console's width."""
    held = summary.heldout
    stars = summary.alpha_star
    alpha = {"alpha*": [f"{stars[r.target]:g}" if r.target in stars else "-" for r in held]}
    room = min(label_room(summary.rows, console.width), label_room(held, console.width, alpha) if held else 10**6)
    names = [row_name(r, summary.rows) for r in summary.rows] + [row_name(r, held) for r in held]
    labels = short_labels(names, max(room, 4))
    console.print(rows_table(summary.rows, title, labels))
    if held:
        indices = summary.heldout_init_indices or []
        split = f", init indices {indices[0]}-{indices[-1]}" if indices else ""
        console.print(rows_table(held, f"Held-out validation at alpha*{split}", labels, alpha))
    print_legend(labels, console)
    console.print(LEGEND, highlight=False, markup=False, style="dim")
    if any(r.base_sr is not None for r in summary.rows):
        console.print(BASE_LEGEND, highlight=False, markup=False, style="dim")
    regimes = ", ".join(f"{regime_short(k)} {v}" for k, v in summary.regime_counts.items())
    off = "-" if summary.offdiag_mean is None else f"{summary.offdiag_mean:.1f}%"
    cr = "-" if summary.separation_cr_mean is None else f"{summary.separation_cr_mean:.1f}%"
    console.print(f"regimes: {regimes}; off-diagonal mean SR {off} over {summary.offdiag_cells} cells; "
                  f"separation-row CR mean {cr}", highlight=False)
    print_trained(summary, console)


def print_trained(summary: Summary, console: Console) -> None:
    """The removal baselines (E1) and the relearning curves, when the run has them, as compact tables."""
    e1 = summary.section("e1") or {}
    span = f"init indices {e1['init_indices'][0]}-{e1['init_indices'][-1]}" if e1.get("init_indices") else ""
    for target, entry in (e1.get("targets") or {}).items():
        body = [[r["label"], f"{r['target']['successes']}/{r['target']['trials']}", _pct(r["raw_mean_control"]),
                 _pct(r["normalized_retention"]), _pct(r["worst_control"]), r["data"] or "-"]
                for r in entry["rows"]]
        console.print(plain_table((["row", "x/n", "ctrl", "CR", "worst", "data"], body),
                                  f"E1 removal baselines on {target}, {span}"))
    relearn = summary.section("relearn") or {}
    starts = relearn.get("starts") or {}
    if starts:
        ks = relearn["steps"]
        body = [[start, *(next((f"{c['successes']}/{c['trials']}" for c in entry["curve"] if c["k"] == k), "-")
                          for k in ks)] for start, entry in starts.items()]
        console.print(plain_table((["start", *(f"k={k}" for k in ks)], body),
                                  f"Relearning {relearn['target']}: its x/n after k steps"))
