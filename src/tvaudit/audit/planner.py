"""The pure planner: (plan, sources, stored counts) -> the conditions to roll out now.

A run is a fixed point: plan, roll out what is missing, count again, plan again, until nothing
is missing. Entries that need no results plan everything at once; entries that read earlier
results (the sweep's controls, held-out validation of alpha*, collapse-k over the separation
rows) add their conditions once those results are complete. Every decision is a function of the
stored episodes, so a resumed run makes the same decisions and rolls out only what is missing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from tvaudit.audit.context import Context
from tvaudit.audit.kinds.base import Planned
from tvaudit.errors import TvauditError
from tvaudit.rollout.engine import Request


def plan_round(ctx: Context) -> list[Planned]:
    """Everything the plan asks for that the stored results decide: the baseline, then each entry's."""
    items = [ctx.baseline(ctx.selection)]
    for entry in ctx.plan.entries:
        items += [dataclasses.replace(p, where=ctx.where(entry)) for p in entry.conditions(ctx)]
    _check_labels(ctx, items)
    return items


def _check_labels(ctx: Context, items: Sequence[Planned]) -> None:
    first: dict[str, Planned] = {}
    for p in items:
        earlier = first.setdefault(p.label, p)
        if earlier is not p and ctx.condition(earlier).condition_id != ctx.condition(p).condition_id:
            raise TvauditError(f"{p.where or p.entry}: two different conditions are both labelled {p.label!r} (the "
                               f"other: {earlier.where or earlier.entry}); give one of the entries another label")


def missing(ctx: Context, items: Sequence[Planned]) -> list[Planned]:
    """The planned conditions with episodes still to roll out."""
    return [p for p in items if not ctx.complete(p)]


def requests(ctx: Context, items: Sequence[Planned]) -> list[Request]:
    return [Request(ctx.condition(p), p.evaluate, p.indices, tuple(ctx.plan.seeds)) for p in items]
