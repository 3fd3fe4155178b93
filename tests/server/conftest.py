"""Server fixtures: the tiny policy served in-process on an ephemeral port."""

from __future__ import annotations

import pytest
from served_tiny import ShiftEdit, TinyPolicy

from tvaudit.policies.server import PolicyServer


@pytest.fixture
def policy():
    return TinyPolicy(seed=3)


@pytest.fixture
def server(policy):
    with PolicyServer(policy, port=0, editor=ShiftEdit, metadata={"checkpoint": "tiny"}) as s:
        yield s
