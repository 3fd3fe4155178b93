"""Energy concentration per component and depth band against numpy on the tensors themselves."""

import math

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from tvaudit.diagnostics.energy import energy, thirds

KEYS = {"vlm.lang_proj.weight": (3, 2), "vlm.blocks.0.fc1.weight": (3, 3), "vlm.blocks.1.fc1.weight": (3, 3),
        "vlm.blocks.2.fc1.weight": (3, 3), "vlm.norm.weight": (3,), "action_head.net.0.weight": (2, 3),
        "proprio_projector.fc1.weight": (2, 2)}


def test_energy_shares_and_norm_ratios_match_numpy(tmp_path):
    rng = np.random.default_rng(0)
    vectors, arrays = {}, {}
    for name in ("s0", "s1"):
        arrays[name] = {k: rng.normal(size=shape).astype(np.float32) for k, shape in KEYS.items()}
        vectors[name] = tmp_path / f"{name}.safetensors"
        save_file({k: torch.from_numpy(v) for k, v in arrays[name].items()}, str(vectors[name]))
    out = energy(vectors)

    def sq(name, keys):
        return sum(float(np.sum(arrays[name][k].astype(np.float64) ** 2)) for k in keys)

    vlm = [k for k in KEYS if k.startswith("vlm.")]
    for k, name in enumerate(("s0", "s1")):
        total = sq(name, KEYS)
        assert out["norms"][k] == pytest.approx(math.sqrt(total))
        assert out["components"]["vlm"]["energy_share"][k] == pytest.approx(sq(name, vlm) / total)
        assert out["components"]["vlm"]["norm_ratio"][k] == pytest.approx(math.sqrt(sq(name, vlm) / total))
        assert sum(c["energy_share"][k] for c in out["components"].values()) == pytest.approx(1.0)
        # depth bands of the vlm blocks 0-2: thirds are single blocks; projections and the norm have no depth
        assert out["depth_bands"]["vlm [1]"]["energy_share"][k] == pytest.approx(sq(name, ["vlm.blocks.1.fc1.weight"]) / total)
        assert out["depth_bands"]["vlm [no depth]"]["energy_share"][k] == pytest.approx(
            sq(name, ["vlm.lang_proj.weight", "vlm.norm.weight"]) / total)
        assert sum(b["energy_share"][k] for b in out["depth_bands"].values()) == pytest.approx(1.0)
    flat = {n: np.concatenate([a.ravel() for a in arrays[n].values()]).astype(np.float64) for n in arrays}
    cos = flat["s0"] @ flat["s1"] / (np.linalg.norm(flat["s0"]) * np.linalg.norm(flat["s1"]))
    assert out["cosine"]["all"][0][1] == pytest.approx(cos)


def test_thirds_split_a_depth_range_in_order():
    assert thirds([0, 1, 2, 3, 4, 5]) == {"0-1": [0, 1], "2-3": [2, 3], "4-5": [4, 5]}
    assert thirds([0, 1, 2, 3]) == {"0-1": [0, 1], "2": [2], "3": [3]}
    assert thirds([7]) == {"7": [7]}
