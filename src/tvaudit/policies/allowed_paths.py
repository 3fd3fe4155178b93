"""The files a policy server may read for a client: only under the directories it was started with.

An edit spec arrives over the wire and names checkpoint and task-vector paths
that the server then opens. Every such path is resolved (links, `..`) before it
is compared, so a link inside an allowed directory cannot point outside it, and
a refusal names only the path and the rule: it never says whether the path
exists, and nothing outside the allowed directories is opened or listed.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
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
        """Refuse the first path that does not resolve to a place under one of the directories, or, for a
        checkpoint directory or a sharded index under them, the first file it holds or names that does not
        (a model file linked outside, a weight map pointing at `../..`)."""
        for p in paths:
            for f in self._reads(Path(p), where):
                if not self._inside(f):
                    raise TvauditError(f"{where}: {p} is refused: {RULE}")

    def _inside(self, path: Path) -> bool:
        try:
            real = path.resolve()
        except (OSError, RuntimeError):  # a link loop: refused like any other path outside the rule
            return False
        return any(real.is_relative_to(d) for d in self.dirs)

    def _reads(self, path: Path, where: str) -> Iterator[Path]:
        """`path`, then (once it is known to be inside) every file a checkpoint reader may open through it."""
        yield path
        files = sorted(path.rglob("*")) if path.is_dir() else [path]
        for f in files:
            yield f
            if f.name.endswith(".index.json") and self._inside(f):
                try:
                    shards = set(json.loads(f.read_text()).get("weight_map", {}).values())
                except (OSError, ValueError, AttributeError):
                    continue  # the reader refuses it on its own; nothing outside was named
                yield from (f.parent / str(s) for s in sorted(shards, key=str))
