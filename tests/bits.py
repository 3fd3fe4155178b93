"""The committed reference bits (tests/golden/bits.json): sha256 of a bank's weight files and of counts tables, per
instruction level and MKL code path (tvaudit.isa). A path with no committed reference is skipped with its name,
so a new kind of machine says what it lacks; TVAUDIT_WRITE_GOLDEN=1 records this machine's digests instead."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pytest

GOLDEN = Path(__file__).parent / "golden" / "bits.json"


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def weight_digests(bank_root: Path) -> dict[str, str]:
    """Every safetensors file of a bank (weights, adapters, task vectors), keyed by its path in the bank."""
    return {p.relative_to(bank_root).as_posix(): sha256(p) for p in sorted(bank_root.rglob("*.safetensors"))}


def reference_key(packages: dict) -> str:
    """A record's level and MKL path, e.g. "avx2 / AuthenticAMD" (the level "compatible" has one path)."""
    level = packages["isa"]
    return level if level == "compatible" else f"{level} / {packages['mkl']}"


def check(name: str, digests: dict[str, str], packages: dict) -> None:
    key = reference_key(packages)
    golden = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}
    if os.environ.get("TVAUDIT_WRITE_GOLDEN") == "1":
        golden.setdefault(key, {})[name] = digests
        GOLDEN.write_text(json.dumps(golden, indent=1, sort_keys=True) + "\n")
        return
    if name not in golden.get(key, {}):
        pytest.skip(f"no reference bits of {name!r} for {key!r} ({packages['cpu']}): tests/golden/bits.json has "
                    f"{', '.join(golden) or 'none'}")
    expected = golden[key][name]
    differ = [f for f in sorted(set(expected) | set(digests)) if expected.get(f) != digests.get(f)]
    assert not differ, f"{name} at {key} on {packages['cpu']}: other bits in {', '.join(differ)}"
