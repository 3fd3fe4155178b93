"""((theta - alpha tau) + alpha tau) vs theta in fp32 and bf16, against numpy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from tvaudit.errors import TvauditError
from tvaudit.vectors import reversibility
from tvaudit.weights.source import SafetensorsFile

from .conftest import f32_to_bf16


def np_round_trip(theta, tau, alpha, bf16):
    r = f32_to_bf16 if bf16 else (lambda x: x.astype(np.float32))
    th = r(theta)
    step = tau.astype(np.float32) * np.float32(alpha)
    edited = r(th - step)
    back = r(edited + step)
    return np.abs(back - th).max(), int((back != th).sum())


def test_round_trip_figures_match_numpy(tmp_path):
    g = torch.Generator().manual_seed(0)
    theta = {"a": torch.randn(64, 32, generator=g), "b": torch.randn(100, generator=g) * 3, "c": torch.randn(10, generator=g)}
    tau = {"a": torch.randn(64, 32, generator=g) * 0.01, "b": torch.randn(100, generator=g) * 0.3}
    save_file(theta, str(tmp_path / "theta.safetensors"))
    save_file(tau, str(tmp_path / "tau.safetensors"))
    res = reversibility(SafetensorsFile(tmp_path / "theta.safetensors"), SafetensorsFile(tmp_path / "tau.safetensors"), 1.3)
    n_all = 64 * 32 + 100 + 10
    for dtype, bf16 in (("float32", False), ("bfloat16", True)):
        figs = [np_round_trip(theta[k].numpy(), tau[k].numpy(), 1.3, bf16) for k in tau]
        want_max, want_changed = max(f[0] for f in figs), sum(f[1] for f in figs)
        r = res[dtype]
        assert r["max_abs_diff"] == pytest.approx(float(want_max), rel=0, abs=0)
        assert r["n_changed"] == want_changed
        assert r["n_weights"] == n_all and r["n_edited"] == 64 * 32 + 100
        assert r["frac_changed"] == pytest.approx(want_changed / n_all)
    # fp32 round trips are off by float32 ulps at most; bf16 ones by bf16 ulps (much larger)
    assert 0 < res["float32"]["max_abs_diff"] < 1e-6
    assert res["bfloat16"]["max_abs_diff"] > 1e-3


def test_round_trip_refuses_bad_alpha_and_keys(tmp_path):
    save_file({"a": torch.ones(2)}, str(tmp_path / "t.safetensors"))
    save_file({"z": torch.ones(2)}, str(tmp_path / "v.safetensors"))
    t, v = SafetensorsFile(tmp_path / "t.safetensors"), SafetensorsFile(tmp_path / "v.safetensors")
    with pytest.raises(TvauditError, match="alpha"):
        reversibility(t, t, 0.0)
    with pytest.raises(TvauditError, match="'z'"):
        reversibility(t, v, 1.0)
