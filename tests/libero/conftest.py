"""LIBERO fixtures: one backend per test module (pooled simulators are reused across tests)."""

from __future__ import annotations

import pytest
from libero_tiny import IMAGE, RENDER

from tvaudit.envs.libero import LiberoBackend


@pytest.fixture(scope="module")
def backend():
    b = LiberoBackend(image_size=IMAGE, render_size=RENDER, max_steps={"libero_goal": 12})
    yield b
    b.close()
