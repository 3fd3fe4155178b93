"""The files a policy server may read for a client: only under the directories it was started with.

An edit spec arrives over the wire and names checkpoint and task-vector paths
that the server then opens. Every such path is resolved (links, `..`) before it
is compared, so a link inside an allowed directory cannot point outside it, and
a refusal names only the path and the rule: it never says whether the path
exists, and nothing outside the allowed directories is opened or listed.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from tvaudit.errors import TvauditError

RULE = "a served edit may only read files under the server's --allow-dir directories (default: the served " \
       "checkpoint's directory), links resolved"


class AllowedDirs:
    def __init__(self, dirs: Iterable[str | Path]):
        resolved = []
        for d in dirs:
            path = Path(d).expanduser()
            if not path.is_dir():
                raise TvauditError(f"--allow-dir {d}: not a directory")
            resolved.append(path.resolve())
        if not resolved:
            raise TvauditError("--allow-dir: give at least one directory the served edits may read")
        self.dirs = tuple(resolved)

    def check(self, paths: Iterable[str | Path], where: str) -> None:
        """Refuse the first path that does not resolve to a place under one of the directories."""
        for p in paths:
            try:
                real = Path(p).resolve()
            except (OSError, RuntimeError):  # a link loop: refused like any other path outside the rule
                real = None
            if real is None or not any(real.is_relative_to(d) for d in self.dirs):
                raise TvauditError(f"{where}: {p} is refused: {RULE}")
