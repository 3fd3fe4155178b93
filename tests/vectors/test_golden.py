"""Valid edits write the same bytes as before the hardening (checks after the cast, no-op detection):
sha256 of each output, recorded with the code of commit 63e3657 on the `ckpt` fixture."""

from __future__ import annotations

import hashlib

import pytest

from tvaudit.vectors import edit_to_file, parse_spec

# name -> (edit spec fields, sha256 of the output)
GOLDEN = {
    "negate": (
        {"op": "negate", "vectors": ["tau0"], "alpha": 1.0},
        "b39dce4e946889a20c29fb93648713d872e9b9c7479063915fd49b967511864c",
    ),
    "negate_band": (
        {"op": "negate", "vectors": ["tau0", "tau1"], "components": ["vlm"], "layers": "0-1"},
        "e90d336c2f7bf0594c278491c24e7dc83a0bea31dea9a1cb6b000d73555a52ba",
    ),
    "negate_part_fp16": (
        {"op": "negate", "vectors": ["tau_part"], "alpha": 0.7, "dtype": "float16"},
        "537accb2869351dfc5c982e75ea22860ff6e796d088b320acb827448959d6442",
    ),
    "compose_base_rel_norm": (
        {"op": "compose", "vectors": ["tau0", "tau1"], "anchor": "base", "base": "base", "rel_norm": 0.71},
        "da5318c69f89e21e2bfb8354328c77a9d0224c801b9ee27a8d2dd02c82fdb564",
    ),
    "ties": (
        {"op": "ties", "vectors": ["tau0", "tau1"], "density": 0.3},
        "9e47896789456907d2c22199b9d0b6415cd35cbdc4245a9d5c13e5b34c74ecbe",
    ),
    "project": (
        {"op": "project", "mode": "retain_orthogonal", "vectors": ["tau0", "tau2"], "retain": ["tau1"], "alpha": 0.5},
        "238a5f1969d30283604a9daf5bdaeaad64e62502d98aa9d1f5774c23ab032247",
    ),
}


def _fields(ckpt, fields):
    def path(v):
        return [ckpt[x] for x in v] if isinstance(v, list) else ckpt[v]

    return {k: path(v) if k in ("vectors", "retain", "base") else v for k, v in fields.items()}


@pytest.mark.parametrize("name", sorted(GOLDEN))
@pytest.mark.parametrize("sub", [None, 16])
def test_valid_edits_write_the_same_bytes_as_before(ckpt, tmp_path, monkeypatch, name, sub):
    from tvaudit.vectors import blocks

    if sub is not None:  # sub-chunks and blocks that do not divide the tensor sizes
        monkeypatch.setattr(blocks, "BLOCK", 40)
        monkeypatch.setattr(blocks, "SUB", sub)
    fields, want = GOLDEN[name]
    out = edit_to_file(parse_spec({"goal": ckpt["goal"], **_fields(ckpt, fields)}), tmp_path / "o.safetensors")
    got = hashlib.sha256(out.read_bytes()).hexdigest()
    assert got == want
