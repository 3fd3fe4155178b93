"""`replace`: a trained copy of theta_goal as an in-place edit, exact, and reverted bitwise."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file, save_file

from tvaudit.errors import TvauditError, TvauditWarning
from tvaudit.vectors import apply_inplace, edit_to_file, parse_spec

from .conftest import INT_KEY, make_tensors, save
from .test_inplace import assert_bitwise, resident, snapshot


def _fine_tuned(ckpt, tmp_path):
    """Other weights with theta_goal's keys and dtypes, some of opposite sign: there goal + (ckpt - goal)
    rounds in float32 (as it did for a trained copy of the embedded policy)."""
    goal = load_file(str(ckpt["goal"]))
    out = {**make_tensors(7), INT_KEY: goal[INT_KEY]}
    return save(tmp_path / "trained.safetensors", out), out


def test_replace_makes_the_resident_weights_the_checkpoint_exactly_and_reverts_bitwise(ckpt, tmp_path):
    path, trained = _fine_tuned(ckpt, tmp_path)
    goal = {k: v.float() for k, v in load_file(str(ckpt["goal"])).items() if v.is_floating_point()}
    # the reason for the operator: the difference route is not exact in float32 for these weights
    assert any(not torch.equal(goal[k] + (trained[k].float() - goal[k]), trained[k].float()) for k in goal)
    _, weights = resident(ckpt)
    snap = snapshot(weights)
    edit = apply_inplace(weights, parse_spec({"op": "replace", "checkpoint": str(path)}))
    assert_bitwise(weights, {k: v.clone() for k, v in trained.items()})
    assert edit.changed_keys == {k for k in goal if not torch.equal(trained[k], snap[k])} and edit.changed_keys
    want = sum(float(((trained[k].double() - snap[k].double()) ** 2).sum()) for k in edit.changed_keys)
    assert edit.delta_sq_norm == pytest.approx(want, rel=1e-12)
    edit.revert()
    assert_bitwise(weights, snap)


def test_replace_by_theta_goal_itself_changes_nothing_and_says_so(ckpt):
    _, weights = resident(ckpt)
    with pytest.warns(TvauditWarning, match="changes no weight"):
        apply_inplace(weights, parse_spec({"op": "replace", "checkpoint": str(ckpt["goal"])})).revert()


def test_replace_refuses_other_keys_shapes_and_restrictions_before_touching_weights(ckpt, tmp_path):
    goal = load_file(str(ckpt["goal"]))
    _, weights = resident(ckpt)
    snap = snapshot(weights)
    missing = tmp_path / "missing.safetensors"
    save_file({k: v for k, v in goal.items() if k != INT_KEY}, str(missing))
    with pytest.raises(TvauditError, match="missing"):
        apply_inplace(weights, parse_spec({"op": "replace", "checkpoint": str(missing)}))
    other = tmp_path / "other.safetensors"
    save_file({**goal, "projector.fc1.weight": torch.zeros(6, 8)}, str(other))
    with pytest.raises(TvauditError, match="shape"):
        apply_inplace(weights, parse_spec({"op": "replace", "checkpoint": str(other)}))
    assert_bitwise(weights, snap)
    with pytest.raises(TvauditError, match="components.*do not apply"):
        parse_spec({"op": "replace", "checkpoint": str(other), "components": ["vlm"]})
    with pytest.raises(TvauditError, match="in place only"):
        edit_to_file(parse_spec({"op": "replace", "checkpoint": str(other)}), tmp_path / "out.safetensors")
    assert not (tmp_path / "out.safetensors").exists()
