"""Fixtures for the weights tests: tiny checkpoints built with tvaudit.weights.synthetic."""

import pytest

from tvaudit.weights import synthetic


@pytest.fixture
def mergevla_base(tmp_path):
    return synthetic.write_mergevla_base(tmp_path / "base", seed=0)


@pytest.fixture
def mergevla_expert(tmp_path, mergevla_base):
    return synthetic.write_mergevla_expert(tmp_path / "expert", mergevla_base, seed=1)
