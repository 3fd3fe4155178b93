"""The output writer: counts tables, summary.json and the report, all derived from the store.

Tables (edit,target,task,successes,trials; `tvaudit summarize` reads each):
    cells.csv      baseline + the negation matrix (selection split)
    sweep.csv, heldout.csv, probes.csv, ...   the other entries' tables, each with the no-edit
                   baseline on its own init indices
summary.json is `stats.summarize(cells.csv)` extended with every entry's section, the errored
episodes (never trials) and the run's provenance. Everything is rewritten on every run.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from tvaudit.audit.context import Context
from tvaudit.audit.kinds import KINDS, load_plugins
from tvaudit.audit.kinds.base import Entry, Planned
from tvaudit.files import write_json
from tvaudit.rundir import CELLS, SUMMARY
from tvaudit.stats import Cell, Summary, summarize, write_cells


def table_cells(ctx: Context) -> dict[str, list[Cell]]:
    """Counts table name -> its cells, baseline first (cells.csv always, the others where entries write them)."""
    groups: dict[str, list[Planned]] = {CELLS: []}
    for entry in ctx.plan.entries:
        for name, p in entry.tables(ctx):
            groups.setdefault(name, []).append(p)
    tables = {}
    for name, items in groups.items():
        if not items and name != CELLS:
            continue
        indices = items[0].indices if items else ctx.selection
        assert all(p.indices == indices for p in items), f"{name} mixes init-index splits"
        cells, seen = [], set()
        for p in (ctx.baseline(indices), *items):
            for c in ctx.cells(p):
                if (c.edit, c.task) not in seen:  # the same condition asked for twice (two identical probes)
                    seen.add((c.edit, c.task))
                    cells.append(c)
        tables[name] = cells
    return tables


def section_json(entry: Entry, sections: dict[str, Any]) -> dict[str, Any]:
    """`entry.summarize`'s sections as JSON; the section under the kind's own name checked against its
    `section_model` first, so a kind that declares one cannot write another shape."""
    model = type(entry).section_model
    out = {}
    for key, value in sections.items():
        if isinstance(value, BaseModel):
            value = value.model_dump(mode="json")
        if model is not None and key == entry.own_section():
            value = model.model_validate(value).model_dump(mode="json")
        out[key] = value
    return out


def _merge(into: dict[str, Any], section: dict[str, Any]) -> None:
    """Lists from several entries are concatenated, mappings updated (later entries win), the rest set."""
    for key, value in section.items():
        old = into.get(key)
        if isinstance(old, list) and isinstance(value, list):
            into[key] = old + value
        elif isinstance(old, dict) and isinstance(value, dict):
            into[key] = {**old, **value}
        else:
            into[key] = value


def errored_episodes(ctx: Context, items: list[Planned]) -> list[dict[str, Any]]:
    """Every stored episode of the run's conditions that ended with an error, labelled."""
    labels: dict[str, str] = {}
    for p in items:
        labels.setdefault(ctx.condition(p).condition_id, p.label)
    out = [{"label": labels[e.condition_id], "condition_id": e.condition_id, "skill": e.skill,
            "init_index": e.init_index, "seed": e.seed, "error": e.error}
           for e in ctx.counts.errored() if e.condition_id in labels]
    return sorted(out, key=lambda e: (e["label"], e["skill"], e["init_index"], e["seed"]))


def build_summary(ctx: Context, tables: dict[str, list[Cell]], items: list[Planned], run: dict[str, Any]) -> Summary:
    errored: dict[tuple[str, str], list[str]] = {}
    for e in errored_episodes(ctx, items):
        errored.setdefault((e["label"], e["skill"]), []).append(f"init {e['init_index']} seed {e['seed']}: {e['error']}")
    data = summarize(tables[CELLS], thresholds=ctx.thresholds, seed=ctx.plan.seeds[0],
                     errored=errored).to_json()
    for entry in ctx.plan.entries:
        _merge(data, section_json(entry, entry.summarize(ctx)))
    data["errors"] = errored_episodes(ctx, items)
    data["run"] = run
    return Summary.model_validate(data)


def write_outputs(ctx: Context, run_dir: Path, items: list[Planned], run: dict[str, Any]) -> Summary:
    """Every counts table and summary.json into run_dir; returns the summary."""
    tables = table_cells(ctx)
    summary = build_summary(ctx, tables, items, run)
    for name, cells in tables.items():
        write_cells(cells, run_dir / name, force=True)
    write_json(run_dir / SUMMARY, summary.to_json())
    return summary


def report_sections(summary: Summary) -> list:
    """The report sections of every registered entry kind (each reads its own summary section)."""
    load_plugins()
    return [s for kind in KINDS.values() for s in kind.report_sections(summary)]


def study_sections(pairs: Sequence[tuple[str, Summary]]) -> list:
    """The sections every registered entry kind adds to a study's combined report, from every pair's summary."""
    load_plugins()
    return [s for kind in KINDS.values() if (s := kind.study_section(pairs)) is not None]
