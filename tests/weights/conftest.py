"""Fixtures for the weights tests: tiny checkpoints built with tvaudit.weights.synthetic."""

import warnings

import pytest

from tvaudit.errors import TvauditWarning
from tvaudit.weights import synthetic


@pytest.fixture
def mergevla_base(tmp_path):
    return synthetic.write_mergevla_base(tmp_path / "base", seed=0)


@pytest.fixture
def mergevla_expert(tmp_path, mergevla_base):
    return synthetic.write_mergevla_expert(tmp_path / "expert", mergevla_base, seed=1)


@pytest.fixture(autouse=True)
def _tvaudit_warnings_are_errors():
    """A valid input must not warn here; tests of the warnings use pytest.warns."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", TvauditWarning)
        yield
