"""Each probe against an independent computation: CKA against a numpy HSIC formula and its
invariances, AS by hand on a two-skill toy, sharpness variants by direct computation."""

import math

import numpy as np
import pytest
import torch

from diagnostics.toy import DATA, TAU_A, W0, ToyModel, batch, write_vectors
from tvaudit.diagnostics.action_agreement import action_cosine
from tvaudit.diagnostics.alignment import alignment_scores
from tvaudit.diagnostics.cka import cka_by_layer, linear_cka
from tvaudit.diagnostics.sharpness import noise_seed, perturbation_sensitivity


def hsic_cka(x, y):
    """CKA from its definition: HSIC of the linear Gram matrices with the centering matrix H."""
    n = x.shape[0]
    h = np.eye(n) - np.ones((n, n)) / n
    k, l_ = x @ x.T, y @ y.T

    def hsic(a, b):
        return np.trace(a @ h @ b @ h) / (n - 1) ** 2

    return hsic(k, l_) / math.sqrt(hsic(k, k) * hsic(l_, l_))


def test_cka_is_one_for_the_same_and_rotated_representations_and_matches_the_hsic_formula():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 6))
    q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    assert linear_cka(x, x) == pytest.approx(1.0, abs=1e-12)
    assert linear_cka(x, x @ q) == pytest.approx(1.0, abs=1e-12)  # orthogonal transform
    assert linear_cka(x, 3.0 * x + 2.0) == pytest.approx(1.0, abs=1e-12)  # isotropic scale and shift
    y = rng.normal(size=(40, 9))
    assert linear_cka(x, y) == pytest.approx(hsic_cka(x, y), rel=1e-10)
    partly = x[:, :3] @ rng.normal(size=(3, 9)) + 0.1 * y  # a related representation: CKA well inside (0, 1)
    assert 0.2 < linear_cka(x, partly) < 0.9
    assert linear_cka(x, partly) == pytest.approx(hsic_cka(x, partly), rel=1e-10)
    assert linear_cka(x, np.ones((40, 2))) is None  # a constant representation has no CKA


def test_alignment_score_equals_the_ratio_worked_by_hand(tmp_path):
    # h = x W^T; under W - eps tau the shift of row x is eps * ||tau x||.
    # tau_A: A's rows (1,0), (2,0) move by eps, 2 eps (mean 1.5 eps); B's row (0,1) by 0.5 eps -> AS_A = 3.
    # tau_B: A's rows move by 0.2 eps, 0.4 eps (mean 0.3 eps); B's by eps -> AS_B = 1 / 0.3.
    model = ToyModel()
    before = model.w.detach().clone()
    out = alignment_scores(model, model.weights(), write_vectors(tmp_path), DATA, [0.1, 0.5], "lin")
    assert out["scores"]["A"] == pytest.approx([3.0, 3.0], rel=1e-6)
    assert out["scores"]["B"] == pytest.approx([1 / 0.3, 1 / 0.3], rel=1e-6)
    assert out["mean"]["A"] == pytest.approx(3.0, rel=1e-6)
    assert out["shift"]["A"]["B"] == pytest.approx([0.05, 0.25], rel=1e-6)  # 0.5 * eps
    assert torch.equal(model.w, before)  # every probe step reverted bitwise
    # the input layer does not depend on W: no shift anywhere, so no score
    flat = alignment_scores(model, model.weights(), write_vectors(tmp_path), DATA, [0.3], "in")
    assert flat["scores"] == {"A": [None], "B": [None]} and flat["mean"] == {"A": None, "B": None}


def test_cka_by_layer_negates_each_target_on_its_own_data(tmp_path):
    model = ToyModel()
    data = {"A": batch(np.random.default_rng(1).normal(size=(12, 2))), "B": DATA["B"]}
    out = cka_by_layer(model, model.weights(), {"A": write_vectors(tmp_path)["A"]}, data, 1.0)
    x = data["A"].obs["state"].astype(np.float64)
    negated = np.asarray(W0) - np.asarray(TAU_A)
    assert out["layers"] == ["in", "lin"]
    assert out["targets"]["A"]["values"] == pytest.approx([1.0, hsic_cka(x, x @ negated.T)], rel=1e-6)


def direct_loss(w, data):
    x, a = data.obs["state"].astype(np.float64), data.actions.astype(np.float64)
    return np.abs(x @ w.T - a).mean()


@pytest.mark.parametrize("seed", [3])
def test_sharpness_variants_match_a_direct_computation(seed):
    model = ToyModel([[0.8, -0.3], [0.4, 1.2]])
    data = batch([[1.0, 0.5], [2.0, -1.0], [0.3, 0.3]], [[0.2, 0.1], [1.0, -0.5], [0.0, 0.7]])
    eps, n = 0.05, 6
    out = perturbation_sensitivity(model, data, n=n, eps=eps, seed=seed)
    w = model.w.detach().numpy().astype(np.float64)
    base = direct_loss(w, data)
    scales = {"absolute": eps, "adaptive": eps * np.abs(w), "filter": eps * np.linalg.norm(w) / 2.0}
    for variant, scale in scales.items():
        rises = []
        for k in range(n):
            z = torch.randn((2, 2), generator=torch.Generator().manual_seed(noise_seed(seed, k))).numpy()
            rises.append(direct_loss(w + scale * z, data) - base)
        assert out[variant]["max_increase"] == pytest.approx(max(rises), abs=1e-6)
        assert out[variant]["sens"] == pytest.approx(max(rises) / base, rel=1e-5)
    assert out["loss"] == pytest.approx(base, rel=1e-6)
    assert out["weight_norm"] == pytest.approx(np.linalg.norm(w), rel=1e-6)
    assert np.array_equal(model.w.detach().numpy(), w.astype(np.float32))  # restored bitwise


def test_action_cosine_leaves_out_rows_without_a_direction():
    class Fixed:
        def reset(self, seeds=None):
            self.seeds = seeds

        def predict(self, obs, instructions, slots=None):
            return np.array([[[1.0, 0.0]], [[0.0, 2.0]], [[0.0, 0.0]]])

    policy = Fixed()
    demo = batch(np.zeros((3, 2)), [[1.0, 1.0], [0.0, -1.0], [1.0, 0.0]])
    cos, rows = action_cosine(policy, demo, seed=7)
    assert rows == 2 and cos == pytest.approx((1 / math.sqrt(2) - 1.0) / 2)
    assert policy.seeds == [7, 8, 9]
