"""Where tvaudit caches banks, demonstrations and demo runs."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from tvaudit.errors import TvauditError

CACHE_ENV = "TVAUDIT_CACHE"


def cache_dir() -> Path:
    """$TVAUDIT_CACHE, else ~/.cache/tvaudit; created, and checked to be writable."""
    root = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "tvaudit").expanduser()
    try:
        root.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=root, prefix=".write-test-"):  # a unique name: processes check at once
            pass
    except OSError as e:
        raise TvauditError(f"cache dir {root} is not writable ({e}); set {CACHE_ENV} to a writable directory") from e
    return root
