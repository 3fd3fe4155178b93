"""Validation helpers and the one-resident-.pt rule."""

import pytest
import torch

from tvaudit.errors import TvauditError
from tvaudit.weights import DictSource, PtFile, open_checkpoint
from tvaudit.weights.validate import check_finite, check_same_keys, check_shapes, check_subset


def test_check_same_keys_ok_and_counts():
    a = DictSource({"x": torch.zeros(1), "y": torch.zeros(1)}, "A")
    check_same_keys(a, DictSource({"x": torch.zeros(2), "y": torch.zeros(1)}), "goal", "base")
    with pytest.raises(TvauditError, match=r"goal \(A\) and base .*1 keys only in goal \(first: y\)"):
        check_same_keys(a, ["x"], "goal", "base")


def test_check_subset_accepts_key_lists():
    check_subset(["a"], ["a", "b"], "tau", "goal")
    with pytest.raises(TvauditError, match=r"2 keys of tau are missing from goal \(first: c, d\)"):
        check_subset(["a", "c", "d"], ["a", "b"], "tau", "goal")


def test_check_shapes_given_keys():
    a = DictSource({"x": torch.zeros(2), "y": torch.zeros(3)})
    b = DictSource({"x": torch.zeros(2), "y": torch.zeros(4)})
    check_shapes(a, b, "a", "b", keys=["x"])
    with pytest.raises(TvauditError, match=r"shape mismatch for 'y': a .* has \(3,\), b .* has \(4,\)$"):
        check_shapes(a, b, "a", "b")


def test_check_finite():
    check_finite(torch.ones(3), "k", "goal")
    check_finite(torch.tensor([1, 2]), "k", "goal")  # integers are always finite
    with pytest.raises(TvauditError, match=r"goal: tensor 'k' has 1 non-finite values.*of 3"):
        check_finite(torch.tensor([1.0, float("-inf"), 0.0], dtype=torch.bfloat16), "k", "goal")


def test_only_one_pt_file_resident(mergevla_base):
    src = open_checkpoint(mergevla_base)
    head, proprio = (part for _, part in src.parts if isinstance(part, PtFile))
    assert head._state is None and proprio._state is None  # nothing deserialized until a get
    src.get("action_head.model.fc1.weight")
    assert head._state is not None and proprio._state is None
    src.get("proprio_projector.fc1.weight")
    assert head._state is None and proprio._state is not None
    src.get("language_model.model.norm.weight")
    assert proprio._state is not None  # safetensors reads do not evict the resident .pt
