"""The streaming writer: readable by safetensors, atomic, never overwrites without force."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from tvaudit.errors import TvauditError
from tvaudit.vectors import (
    StreamingSafetensorsWriter,
    edit_to_file,
    manifest_path,
    parse_spec,
)


def entries(ts):
    return [(k, tuple(v.shape), v.dtype) for k, v in ts.items()]


def test_output_is_readable_by_safetensors_with_every_dtype(tmp_path):
    ts = {
        "a": torch.randn(3, 4),
        "b": torch.randn(5).to(torch.bfloat16),
        "c": torch.randn(2, 2).to(torch.float16),
        "d": torch.arange(7, dtype=torch.int64),
        "e": torch.tensor(3.5),
        "f": torch.zeros(0, 4),
        "g": torch.tensor([True, False]),
    }
    out = tmp_path / "x.safetensors"
    with StreamingSafetensorsWriter(out, entries(ts), metadata={"k": "v"}) as w:
        for k, v in ts.items():
            w.write(k, v)
    back = load_file(str(out))
    assert set(back) == set(ts)
    for k in ts:
        assert back[k].dtype == ts[k].dtype and torch.equal(back[k], ts[k]), k
    with safe_open(str(out), framework="pt") as f:
        assert f.metadata() == {"k": "v"}
    assert list(tmp_path.iterdir()) == [out]  # no temp file left


def test_error_midway_leaves_nothing(tmp_path):
    out = tmp_path / "x.safetensors"
    ts = {"a": torch.ones(2), "b": torch.ones(3)}
    with pytest.raises(RuntimeError):
        with StreamingSafetensorsWriter(out, entries(ts)) as w:
            w.write("a", ts["a"])
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_wrong_tensor_or_missing_tensor_is_refused_and_nothing_left(tmp_path):
    out = tmp_path / "x.safetensors"
    ts = {"a": torch.ones(2), "b": torch.ones(3)}
    with pytest.raises(TvauditError, match="expected 'a'"):
        with StreamingSafetensorsWriter(out, entries(ts)) as w:
            w.write("b", ts["b"])
    with pytest.raises(TvauditError, match="never written"):
        with StreamingSafetensorsWriter(out, entries(ts)) as w:
            w.write("a", ts["a"])
    assert list(tmp_path.iterdir()) == []


def test_existing_output_needs_force(ckpt, tmp_path):
    spec = parse_spec({"op": "negate", "goal": ckpt["goal"], "vectors": [ckpt["tau0"]], "alpha": 1.0})
    out = tmp_path / "o.safetensors"
    out.write_bytes(b"keep me")
    with pytest.raises(TvauditError, match="--force"):
        edit_to_file(spec, out)
    assert out.read_bytes() == b"keep me"
    assert not manifest_path(out).exists()
    edit_to_file(spec, out, force=True)
    assert len(load_file(str(out))) == len(load_file(str(ckpt["goal"])))


def test_manifest_records_inputs_operator_and_versions(ckpt, tmp_path):
    import hashlib

    spec = parse_spec({"op": "negate", "goal": ckpt["goal"], "vectors": [ckpt["tau0"], ckpt["tau1"]],
                       "components": "vlm", "layers": "0-1"})
    out = edit_to_file(spec, tmp_path / "o.safetensors")
    m = json.loads(manifest_path(out).read_text())
    assert m["operator"] == "negate"
    for name in ("goal", "tau0", "tau1"):
        assert m["inputs_sha256"][str(ckpt[name])] == hashlib.sha256(ckpt[name].read_bytes()).hexdigest()
    assert m["params"]["effective_alpha"] == pytest.approx(1 / 2 ** 0.5)
    assert m["params"]["components"] == ["vlm"] and m["params"]["layers"] == "0-1"
    assert m["versions"]["torch"] == torch.__version__ and "safetensors" in m["versions"]
    assert "created_utc" in m


def test_non_finite_goal_aborts_without_output_and_inputs_unchanged(ckpt, tmp_path):
    import hashlib

    from safetensors.torch import save_file

    goal = load_file(str(ckpt["goal"]))
    goal["projector.fc1.weight"][0, 0] = float("nan")
    bad = tmp_path / "badgoal.safetensors"
    save_file(goal, str(bad))
    before = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in (bad, ckpt["tau0"])}
    spec = parse_spec({"op": "negate", "goal": bad, "vectors": [ckpt["tau0"]], "alpha": 1.0})
    out = tmp_path / "o" / "o.safetensors"
    out.parent.mkdir()
    with pytest.raises(TvauditError, match=r"projector\.fc1\.weight.*non-finite|non-finite.*projector"):
        edit_to_file(spec, out)
    assert list(out.parent.iterdir()) == []
    assert before == {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in before}


def test_input_hash_cache_notices_changed_files(tmp_path, monkeypatch):
    import hashlib

    from tvaudit import provenance

    monkeypatch.setenv("TVAUDIT_CACHE", str(tmp_path / "cache"))
    f = tmp_path / "x.bin"
    f.write_bytes(b"a" * 100)
    calls = []
    orig = provenance.file_sha256
    monkeypatch.setattr(provenance, "file_sha256", lambda p: calls.append(p) or orig(p))
    assert provenance.cached_file_sha256(f) == hashlib.sha256(b"a" * 100).hexdigest()
    assert provenance.cached_file_sha256(f) == hashlib.sha256(b"a" * 100).hexdigest()
    assert len(calls) == 1  # remembered
    f.write_bytes(b"b" * 101)
    assert provenance.cached_file_sha256(f) == hashlib.sha256(b"b" * 101).hexdigest()
    assert len(calls) == 2  # size/mtime changed: hashed again


@pytest.mark.parametrize("link", ["same path", "symlink", "hard link"])
def test_output_that_is_an_input_is_refused_even_with_force(ckpt, tmp_path, link):
    import hashlib
    import os

    goal = tmp_path / "g.safetensors"
    goal.write_bytes(ckpt["goal"].read_bytes())
    out = {"same path": goal, "symlink": tmp_path / "sym.safetensors", "hard link": tmp_path / "hard.safetensors"}[link]
    if link == "symlink":
        out.symlink_to(goal.name)
    elif link == "hard link":
        os.link(goal, out)
    before = hashlib.sha256(goal.read_bytes()).hexdigest()
    for op_fields in ({"goal": goal, "vectors": [ckpt["tau0"]]}, {"goal": ckpt["goal"], "vectors": [out]}):
        spec = parse_spec({"op": "negate", "alpha": 1.0, **op_fields})
        with pytest.raises(TvauditError, match=f"{out.name} is one of the inputs"):
            edit_to_file(spec, out, force=True)
    assert hashlib.sha256(goal.read_bytes()).hexdigest() == before
    assert not manifest_path(out).exists()


def test_vector_output_that_is_an_input_is_refused(ckpt, expert):
    from tvaudit.vectors import write_task_vector

    for out in (expert, ckpt["base"]):
        before = out.read_bytes()
        with pytest.raises(TvauditError, match="is one of the inputs"):
            write_task_vector(expert, ckpt["base"], out, force=True)
        assert out.read_bytes() == before


def test_inputs_are_hashed_before_the_output_exists(ckpt, expert, tmp_path, monkeypatch):
    from tvaudit.vectors import apply, taskvector

    out = tmp_path / "o" / "o.safetensors"
    out.parent.mkdir()
    seen = []

    def spy(original):
        def hashes(sources):
            seen.append(sorted(p.name for p in out.parent.iterdir()))  # nothing written yet, not even a temp file
            return original(sources)
        return hashes

    monkeypatch.setattr(apply, "file_hashes", spy(apply.file_hashes))
    monkeypatch.setattr(taskvector, "file_hashes", spy(taskvector.file_hashes))
    edit_to_file(parse_spec({"op": "negate", "goal": ckpt["goal"], "vectors": [ckpt["tau0"]], "alpha": 1.0}), out)
    out.unlink(), manifest_path(out).unlink()
    taskvector.write_task_vector(expert, ckpt["base"], out)
    assert seen == [[], []]


def test_manifest_names_keep_decimal_alphas_apart(ckpt, tmp_path):
    assert manifest_path(tmp_path / "neg.safetensors") == tmp_path / "neg.manifest.json"
    assert manifest_path(tmp_path / "neg_a1.5") == tmp_path / "neg_a1.5.manifest.json"
    assert manifest_path(tmp_path / "neg_a1.25") == tmp_path / "neg_a1.25.manifest.json"
    assert manifest_path(tmp_path / "neg_a1.5.safetensors") == tmp_path / "neg_a1.5.manifest.json"
    for alpha in ("1.5", "1.25"):
        spec = parse_spec({"op": "negate", "goal": ckpt["goal"], "vectors": [ckpt["tau0"]], "alpha": float(alpha)})
        edit_to_file(spec, tmp_path / f"neg_a{alpha}")
    for alpha in ("1.5", "1.25"):
        m = json.loads((tmp_path / f"neg_a{alpha}.manifest.json").read_text())
        assert m["params"]["alpha"] == float(alpha)
    assert not (tmp_path / "neg_a1.manifest.json").exists()


def test_manifest_counts_the_changed_tensors(ckpt, tmp_path):
    # tau_part covers layers.0 and the action head; restricted to the vlm, 2 tensors change
    spec = parse_spec({"op": "negate", "goal": ckpt["goal"], "vectors": [ckpt["tau_part"]], "alpha": 1.0,
                       "components": ["vlm"]})
    out = edit_to_file(spec, tmp_path / "o.safetensors")
    got, goal = load_file(str(out)), load_file(str(ckpt["goal"]))
    changed = sorted(k for k in goal if not torch.equal(got[k], goal[k]))
    assert changed == ["language_model.model.layers.0.mlp.up_proj.weight",
                       "language_model.model.layers.0.self_attn.q_proj.weight"]
    assert json.loads(manifest_path(out).read_text())["params"]["n_changed_tensors"] == len(changed)


@pytest.mark.parametrize("fields", [
    {"vectors": ["tau0"], "alpha": 1e-6, "dtype": "bfloat16"},  # the cast to bf16 rounds 1e-6 * tau away
    {"vectors": ["tau_part"], "alpha": 1.0, "components": ["proprio_projector"]},  # tau_part has no such tensor
])
def test_edit_that_changes_nothing_warns_or_is_refused_in_strict_mode(ckpt, tmp_path, fields):
    from tvaudit.errors import TvauditWarning

    spec = parse_spec({"op": "negate", "goal": ckpt["goal"], **{k: [ckpt[x] for x in v] if k == "vectors" else v
                                                                for k, v in fields.items()}})
    out = tmp_path / "o" / "o.safetensors"
    out.parent.mkdir()
    with pytest.raises(TvauditError, match="the edit changes no weight"):
        edit_to_file(spec, out, strict=True)
    assert list(out.parent.iterdir()) == []
    with pytest.warns(TvauditWarning, match="o.safetensors: the edit changes no weight"):
        edit_to_file(spec, out)
    assert out.read_bytes() != b"" and json.loads(manifest_path(out).read_text())["params"]["n_changed_tensors"] == 0
    got, goal = load_file(str(out)), load_file(str(ckpt["goal"]))
    assert all(torch.equal(got[k], goal[k].to(got[k].dtype)) for k in goal)  # indeed the goal, in the output dtype
