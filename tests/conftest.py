"""Suite-wide test setup."""

import os

# The test policies are tiny: one intra-op thread avoids torch's threads spinning
# against the simulators and the other test processes for the same two cores.
# Set before any test module imports torch; subprocesses inherit it.
os.environ.setdefault("OMP_NUM_THREADS", "1")


import pytest  # noqa: E402

import tvaudit  # noqa: E402,F401  pins the instruction level (tvaudit.isa) before a test module loads torch or numpy


@pytest.fixture(scope="session")
def tiny_bank_cache(tmp_path_factory):
    """(cache dir, bank): the tiny embedded bank (BankConfig.tiny()), built once per session into its own
    cache dir; a test that uses it sets TVAUDIT_CACHE to that dir."""
    from tvaudit.bank import BankConfig, build_bank

    cache = tmp_path_factory.mktemp("tiny-bank-cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("TVAUDIT_CACHE", str(cache))
    try:
        bank = build_bank(config=BankConfig.tiny(), workers=1)
    finally:
        mp.undo()
    return cache, bank
