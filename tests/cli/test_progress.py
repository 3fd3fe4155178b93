"""Progress per round: plain lines when the output is not a terminal, with the episodes run so far."""

import io

from rich.console import Console

from tvaudit.cli.progress import RoundProgress
from tvaudit.rollout.engine import Progress


def feed(bar, phase, total, skipped, errors_at=()):
    p = Progress(total=total, skipped=skipped)
    bar(phase, p)
    for k in range(total - skipped):
        p.done += 1
        p.errors += int(k in errors_at)
        bar(phase, p)


def test_plain_lines_per_round():
    buf = io.StringIO()
    bar = RoundProgress(Console(file=buf, width=80, force_terminal=False))
    assert not bar.tty
    feed(bar, "baseline, matrix, sweep", 140, 0, errors_at={3})
    feed(bar, "sweep", 40, 10)
    feed(bar, "sweep", 5, 0)  # a later round may carry the same entry names
    bar.close()
    lines = buf.getvalue().splitlines()
    assert lines[0] == "round 1: baseline, matrix, sweep: 140 episodes"
    assert lines[1].startswith("round 1 done: 140 episodes, 1 errored, ") and lines[1].endswith("(140 episodes run so far)")
    assert lines[2] == "round 2: sweep: 30 episodes (10 already stored)"
    assert lines[3].endswith("(170 episodes run so far)")
    assert lines[4] == "round 3: sweep: 5 episodes" and lines[5].endswith("(175 episodes run so far)")
    assert len(lines) == 6 and "success" not in buf.getvalue()
