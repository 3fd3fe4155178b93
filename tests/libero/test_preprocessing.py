"""Observation preprocessing against hand-computed values (no simulator needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tvaudit.envs.libero import LiberoBackend, policy_image, proprio_state, quat2axisangle
from tvaudit.errors import TvauditError


@pytest.mark.parametrize(
    "quat, expected",
    [
        ((0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),  # identity
        ((0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)), (0.0, 0.0, math.pi / 2)),  # 90 deg about z
        ((1.0, 0.0, 0.0, 0.0), (math.pi, 0.0, 0.0)),  # 180 deg about x
        # w < 0: angle 2 acos(w) > pi, kept as robosuite does (not wrapped to the short rotation)
        ((0.0, math.sin(3 * math.pi / 4), 0.0, math.cos(3 * math.pi / 4)), (0.0, 3 * math.pi / 2, 0.0)),
    ],
)
def test_quat2axisangle(quat, expected):
    np.testing.assert_allclose(quat2axisangle(np.array(quat)), expected, atol=1e-12)


def test_proprio_is_pos_axis_angle_gripper():
    obs = {
        "robot0_eef_pos": np.array([0.1, -0.2, 1.0]),
        "robot0_eef_quat": np.array([1.0, 0.0, 0.0, 0.0]),
        "robot0_gripper_qpos": np.array([0.04, -0.04]),
    }
    got = proprio_state(obs)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, np.float32([0.1, -0.2, 1.0, math.pi, 0, 0, 0.04, -0.04]))


def test_policy_image_flips_both_axes_and_resizes():
    img = np.arange(4 * 4 * 3, dtype=np.uint8).reshape(4, 4, 3)
    same = policy_image(img, 4)
    np.testing.assert_array_equal(same, img[::-1, ::-1])
    assert same[0, 0].tolist() == img[3, 3].tolist()
    flat = np.full((8, 8, 3), 77, np.uint8)
    flat[:, :4] = 10  # left half dark -> after the flip the right half is dark
    small = policy_image(flat, 4)
    assert small.shape == (4, 4, 3) and small.dtype == np.uint8
    assert (small[:, :2] > 60).all() and (small[:, 2:] < 30).all()


def test_bad_configuration_is_refused_before_anything_loads():
    with pytest.raises(TvauditError, match=r"unknown LIBERO suites \['libero_90'\]"):
        LiberoBackend(max_steps={"libero_90": 400})
    with pytest.raises(TvauditError, match="unknown LIBERO suite 'metaworld'"):
        LiberoBackend().suite("metaworld")
