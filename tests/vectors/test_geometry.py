"""Geometry: norms, energy shares and the cosine matrix in one pass, against numpy."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tvaudit.vectors import component_norms, cosine_matrix
from tvaudit.weights.source import SafetensorsFile

from .conftest import load_f32


def np_cos(vs, keys):
    G = np.array([[sum(np.dot(a[k].ravel().astype(np.float64), b[k].ravel().astype(np.float64)) for k in keys if k in a and k in b)
                   for b in vs] for a in vs])
    d = np.sqrt(np.diag(G))
    return G, G / np.outer(d, d)


def test_cosine_matrix_and_norms_match_numpy(ckpt):
    names = ["tau0", "tau1", "tau2", "tau_part"]
    vs = [load_f32(ckpt[n]) for n in names]
    geo = cosine_matrix([SafetensorsFile(ckpt[n]) for n in names])
    G, C = np_cos(vs, sorted(vs[0]))
    np.testing.assert_allclose(np.array(geo.gram), G, rtol=1e-12)
    np.testing.assert_allclose(np.array(geo.cosine, dtype=float), C, rtol=1e-12)
    np.testing.assert_allclose(geo.norms, np.sqrt(np.diag(G)), rtol=1e-12)
    assert geo.names == names
    assert geo.off_diagonal_mean() == pytest.approx(C[~np.eye(4, dtype=bool)].mean())


def test_one_pass_reads_every_tensor_exactly_once(ckpt, monkeypatch):
    calls = []
    orig = SafetensorsFile.get
    monkeypatch.setattr(SafetensorsFile, "get", lambda self, key: calls.append((self.path.name, key)) or orig(self, key))
    names = ["tau0", "tau1", "tau2", "tau_part"]
    srcs = [SafetensorsFile(ckpt[n]) for n in names]
    cosine_matrix(srcs, per_component=True)
    expected = {(s.path.name, k) for s in srcs for k in s.keys()}
    assert sorted(calls) == sorted(expected)  # each once, none missed


def test_per_component_norms_energy_shares_and_cosines(ckpt):
    names = ["tau0", "tau1"]
    vs = [load_f32(ckpt[n]) for n in names]
    geo = cosine_matrix([SafetensorsFile(ckpt[n]) for n in names], per_component=True)
    comps = {"vlm": [k for k in vs[0] if k.startswith(("language_model.", "projector."))],
             "action_head": [k for k in vs[0] if k.startswith("action_head.")],
             "proprio_projector": [k for k in vs[0] if k.startswith("proprio_projector.")]}
    assert set(geo.per_component) == set(comps)
    G_all, _ = np_cos(vs, list(vs[0]))
    for c, keys in comps.items():
        G, C = np_cos(vs, keys)
        got = geo.per_component[c]
        np.testing.assert_allclose(got["norms"], np.sqrt(np.diag(G)), rtol=1e-12)
        np.testing.assert_allclose(got["energy_share"], np.diag(G) / np.diag(G_all), rtol=1e-12)
        np.testing.assert_allclose(np.array(got["cosine"], dtype=float), C, rtol=1e-12)
    assert sum(v["energy_share"][0] for v in geo.per_component.values()) == pytest.approx(1.0)
    norms = component_norms(SafetensorsFile(ckpt["tau0"]))
    assert norms["action_head"]["norm"] == pytest.approx(geo.per_component["action_head"]["norms"][0])


def test_json_and_png(ckpt, tmp_path):
    geo = cosine_matrix([SafetensorsFile(ckpt[n]) for n in ("tau0", "tau1")], per_component=True)
    d = json.loads(geo.write_json(tmp_path / "g.json").read_text())
    assert d["cosine"][0][0] == pytest.approx(1.0) and "vlm" in d["per_component"]
    png = geo.plot(tmp_path / "g.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_zero_vector_has_no_cosine(tmp_path):
    import torch
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(3)}, str(tmp_path / "z.safetensors"))
    save_file({"w": torch.ones(3)}, str(tmp_path / "o.safetensors"))
    geo = cosine_matrix([SafetensorsFile(tmp_path / "z.safetensors"), SafetensorsFile(tmp_path / "o.safetensors")])
    assert geo.cosine[0][1] is None and geo.cosine[1][1] == pytest.approx(1.0)
