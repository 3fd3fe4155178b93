"""The report's rollout clips, chosen by a fixed rule from the stored episodes and rendered by replay.

The rule (a pure function of the summary and the store, so a rerun picks the same clips):
- the row: the separation row with the highest Sel (ties: table order); without one, the
  classified row with the highest Sel; without one, no clips;
- its target skill t at init index k, the first selection index where the no-edit baseline
  succeeded on t and the edit failed (else the first where the baseline succeeded, else the first);
  clip 1: the baseline on (t, k), clip 2: the edit on (t, k);
- clip 3: the edit on its worst control j, at the first index where the baseline succeeded on j
  and the edit failed (else as for t).
Clips go to clips/ with clips/clips.json, which the report embeds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from tvaudit.audit.replay import Replay, ReplayRun, describe
from tvaudit.errors import TvauditError
from tvaudit.files import write_json
from tvaudit.stats.schema import RowSummary, Summary
from tvaudit.stats.taxonomy import SEPARATION

CLIP_DIR = "clips"
CLIP_SIZE, CLIP_EVERY, CLIP_FPS = 192, 2, 40  # every other step at 40 fps: real time for Meta-World


@dataclass(frozen=True)
class ClipChoice:
    condition_id: str
    label: str
    skill: str
    init_index: int
    role: str  # what the clip shows, for its caption


def chosen_row(summary: Summary) -> RowSummary | None:
    rows = [r for r in summary.rows if r.target and r.sel is not None]
    for wanted in (lambda r: r.regime == SEPARATION, lambda r: r.regime is not None):
        candidates = [r for r in rows if wanted(r)]
        if candidates:
            return max(candidates, key=lambda r: (r.sel, -rows.index(r)))
    return None


def _first_index(outcomes: dict[tuple[str, str, int], bool], base: str, edit: str, skill: str,
                 indices: list[int]) -> int:
    """The first index where the baseline succeeded and the edit failed, else where the baseline succeeded."""
    for wanted in (lambda k: outcomes.get((base, skill, k)) and outcomes.get((edit, skill, k)) is False,
                   lambda k: outcomes.get((base, skill, k))):
        for k in indices:
            if wanted(k):
                return k
    return indices[0]


def choose_clips(summary: Summary, run: ReplayRun) -> list[ClipChoice]:
    row = chosen_row(summary)
    record = summary.run or {}
    ids = record.get("conditions") or {}
    indices = list(record.get("selection_init_indices") or [])
    if row is None or "baseline" not in ids or row.edit not in ids or not indices:
        return []
    base, edit, seed = ids["baseline"], ids[row.edit], run.seeds[0]
    outcomes = {(e.condition_id, e.skill, e.init_index): e.success for e in run.store.episodes([base, edit])
                if e.seed == seed and e.error is None}
    k = _first_index(outcomes, base, edit, row.target, indices)
    clips = [ClipChoice(base, "baseline", row.target, k, f"no-edit baseline on the target {row.target}"),
             ClipChoice(edit, row.edit, row.target, k, f"{row.edit} on its target {row.target}")]
    if row.worst_control_task:
        j = row.worst_control_task
        clips.append(ClipChoice(edit, row.edit, j, _first_index(outcomes, base, edit, j, indices),
                                f"{row.edit} on its worst control {j}"))
    return clips


def caption(choice: ClipChoice, replay: Replay) -> str:
    status = "replay matches the stored episode" if replay.matches else \
        f"REPLAY DIFFERS: stored {describe(replay.stored)}"
    return (f"{choice.role}, init index {choice.init_index}: {describe(replay.outcome)} ({status}; "
            f"condition {choice.condition_id})")


def render_clips(run_dir: str | Path, summary: Summary, log: Callable[[str], None] | None = None) -> list[Replay]:
    """Render the rule's clips into run_dir/clips and index them in clips.json; returns the replays."""
    run_dir = Path(run_dir)
    out_dir = run_dir / CLIP_DIR
    with ReplayRun.open(run_dir) as run:
        choices = choose_clips(summary, run)
        if not choices:
            raise TvauditError(f"{run_dir}: no row to show (clips need a classified row with a target and the "
                               "no-edit baseline)")
        out_dir.mkdir(exist_ok=True)
        entries, replays = [], []
        for n, c in enumerate(choices, 1):
            name = f"{n}-{c.label}-{c.skill}-{c.init_index}.mp4"
            r = run.replay(c.condition_id, c.skill, c.init_index, out=out_dir / name, size=CLIP_SIZE,
                           every=CLIP_EVERY, fps=CLIP_FPS)
            if log:
                log(f"clip {name}: {describe(r.outcome)}" + ("" if r.matches else f" (stored: {describe(r.stored)})"))
            entries.append({"file": name, "caption": caption(c, r), **r.to_json(), "path": name})
            replays.append(r)
    write_json(out_dir / "clips.json", entries)
    return replays
