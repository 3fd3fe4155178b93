"""open_checkpoint on every layout: detection, keys, dtypes, prefixes, errors."""

import json

import pytest
import torch

from tvaudit.errors import TvauditError
from tvaudit.weights import PtFile, open_checkpoint, synthetic
from tvaudit.weights.synthetic import write_pt, write_safetensors, write_sharded


def tensors():
    g = torch.Generator().manual_seed(3)
    return {
        "a.weight": torch.randn(4, 3, generator=g),
        "a.bias": torch.randn(4, generator=g).to(torch.bfloat16),
        "b.weight": torch.randn(2, 2, generator=g).to(torch.float16),
        "c.count": torch.tensor([7], dtype=torch.int64),
        "d.scalar": torch.tensor(1.5),
    }


def assert_same(source, expected):
    assert source.keys() == sorted(expected)
    for k, v in expected.items():
        got = source.get(k)
        assert source.info(k).shape == tuple(v.shape) and source.info(k).dtype == v.dtype
        assert got.dtype == v.dtype and torch.equal(got, v), k


def test_single_file_mixed_dtypes_preserved(tmp_path):
    t = tensors()
    src = open_checkpoint(write_safetensors(tmp_path / "m.safetensors", t))
    assert src.layout == "safetensors"
    assert_same(src, t)
    got = src.get("a.weight")
    got.mul_(0)  # callers may modify what they get; the next read is unaffected
    assert torch.equal(src.get("a.weight"), t["a.weight"])


@pytest.mark.parametrize("n_shards", [2, 3])
def test_sharded_equals_single(tmp_path, n_shards):
    t = tensors()
    single = open_checkpoint(write_safetensors(tmp_path / "single" / "model.safetensors", t).parent)
    sharded = open_checkpoint(write_sharded(tmp_path / "sharded", t, n_shards))
    assert (single.layout, sharded.layout) == ("safetensors", "sharded")
    assert len(list((tmp_path / "sharded").glob("model-*-of-*.safetensors"))) == n_shards
    assert sharded.keys() == single.keys()
    for k in single.keys():
        assert torch.equal(sharded.get(k), single.get(k)) and sharded.get(k).dtype == single.get(k).dtype
    assert len(sharded.files()) == n_shards + 1


def test_lerobot_pi05_mixed_bf16_fp32(tmp_path):
    t = synthetic.pi05_tensors(seed=0)
    src = open_checkpoint(synthetic.write_lerobot_dir(tmp_path / "pi05", t, policy_type="pi05"))
    assert src.layout == "lerobot" and src.policy_type == "pi05"
    assert {src.info(k).dtype for k in src.keys()} == {torch.bfloat16, torch.float32}
    assert_same(src, t)


def test_hf_single_file_dir_is_not_lerobot(tmp_path):
    d = tmp_path / "hf"
    write_safetensors(d / "model.safetensors", tensors())
    (d / "config.json").write_text(json.dumps({"architectures": ["X"], "model_type": "x"}))
    assert open_checkpoint(d).layout == "safetensors"


@pytest.mark.parametrize("n_shards", [1, 2])
def test_mergevla_full_dir(tmp_path, n_shards):
    d = synthetic.write_mergevla_base(tmp_path / "m", seed=0, n_shards=n_shards)
    src = open_checkpoint(d)
    assert src.layout == "mergevla"
    head = synthetic.action_head_tensors(100)
    proprio = synthetic.proprio_projector_tensors(200)
    vlm = synthetic.openvla_vlm_tensors(0)
    expected = {**vlm, **{f"action_head.{k}": v for k, v in head.items()},
                **{f"proprio_projector.{k}": v for k, v in proprio.items()}}
    assert_same(src, expected)  # DDP `module.` prefix stripped
    assert "action_head.model.mlp_resnet_blocks.1.q_proj_adapter.weight" in src
    assert any(f.name.startswith("action_head--") for f in src.files())
    assert open_checkpoint(d, layout="openvla-oft").keys() == src.keys()


def test_mergevla_expert_dir_is_not_full_weights(mergevla_expert):
    with pytest.raises(TvauditError, match="holds a LoRA adapter.*open_task_vector"):
        open_checkpoint(mergevla_expert)


def test_peft_dir_is_not_full_weights(tmp_path):
    d = synthetic.write_peft_adapter(tmp_path / "ad", {"x": (torch.ones(1, 2), torch.ones(2, 1))}, 1, 1)
    with pytest.raises(TvauditError, match="PEFT adapter.*LoraAdapter"):
        open_checkpoint(d)


def test_pt_file_module_prefix_stripped(tmp_path):
    t = {"fc1.weight": torch.randn(3, 2), "fc1.bias": torch.zeros(3).to(torch.bfloat16)}
    src = open_checkpoint(write_pt(tmp_path / "head.pt", t, ddp=True))
    assert isinstance(src, PtFile) and src.layout == "pt"
    assert_same(src, t)


def test_pt_nested_state_dict(tmp_path):
    t = {"fc.weight": torch.randn(2, 2)}
    torch.save({"state_dict": {f"module.{k}": v for k, v in t.items()}, "step": 10}, tmp_path / "x.pt")
    assert_same(open_checkpoint(tmp_path / "x.pt"), t)


def test_pt_needing_pickle_refused(tmp_path):
    torch.save(torch.nn.Linear(2, 2), tmp_path / "module.pt")  # a whole module: needs arbitrary unpickling
    with pytest.raises(TvauditError) as e:
        open_checkpoint(tmp_path / "module.pt")
    msg = str(e.value)
    assert "module.pt" in msg and "weights_only=True" in msg
    assert "never unpickles arbitrary code" in msg and "safetensors" in msg


def test_pt_not_a_state_dict(tmp_path):
    torch.save([torch.ones(1)], tmp_path / "list.pt")
    with pytest.raises(TvauditError, match="holds a list, not a state dict"):
        open_checkpoint(tmp_path / "list.pt")


def test_unknown_dir_lists_what_was_looked_for(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("hi")
    with pytest.raises(TvauditError) as e:
        open_checkpoint(tmp_path / "x")
    msg = str(e.value)
    for looked in ("model.safetensors.index.json", "model.safetensors", "action_head--*checkpoint.pt",
                   "adapter_config.json", "notes.txt"):
        assert looked in msg


def test_forced_layout_mismatch_and_unknown(tmp_path):
    d = write_sharded(tmp_path / "s", tensors(), 2)
    with pytest.raises(TvauditError, match="layout 'lerobot' needs"):
        open_checkpoint(d, layout="lerobot")
    with pytest.raises(TvauditError, match="unknown checkpoint layout 'zip'"):
        open_checkpoint(d, layout="zip")


def test_two_action_head_steps_is_ambiguous(tmp_path):
    d = synthetic.write_mergevla_base(tmp_path / "m", step=5)
    write_pt(d / "action_head--9_checkpoint.pt", synthetic.action_head_tensors(1))
    with pytest.raises(TvauditError, match="2 action_head checkpoints.*action_head--5_checkpoint.pt"):
        open_checkpoint(d)


def test_truncated_safetensors(tmp_path):
    f = write_safetensors(tmp_path / "m.safetensors", tensors())
    data = f.read_bytes()
    f.write_bytes(data[:-7])
    with pytest.raises(TvauditError, match="truncated"):
        open_checkpoint(f)


def test_corrupt_safetensors_header(tmp_path):
    f = tmp_path / "bad.safetensors"
    f.write_bytes((10**9).to_bytes(8, "little") + b"{}")
    with pytest.raises(TvauditError, match="corrupt"):
        open_checkpoint(f)
    f.write_bytes((5).to_bytes(8, "little") + b"{nope")
    with pytest.raises(TvauditError, match="cannot read safetensors header"):
        open_checkpoint(f)
    f.write_bytes(b"abc")
    with pytest.raises(TvauditError, match="corrupt"):
        open_checkpoint(f)


def test_truncated_shard_in_sharded_dir(tmp_path):
    d = write_sharded(tmp_path / "s", tensors(), 2)
    shard = sorted(d.glob("model-*.safetensors"))[1]
    shard.write_bytes(shard.read_bytes()[:-3])
    with pytest.raises(TvauditError, match=f"{shard.name}.*truncated"):
        open_checkpoint(d)


def test_index_pointing_at_wrong_shard(tmp_path):
    d = write_sharded(tmp_path / "s", tensors(), 2)
    index = json.loads((d / "model.safetensors.index.json").read_text())
    shards = sorted(set(index["weight_map"].values()))
    key = next(k for k, v in index["weight_map"].items() if v == shards[0])
    index["weight_map"][key] = shards[1]
    (d / "model.safetensors.index.json").write_text(json.dumps(index))
    with pytest.raises(TvauditError, match=f"index puts '{key}' in {shards[1]}, which does not hold it"):
        open_checkpoint(d)


def test_corrupt_pt(tmp_path):
    f = write_pt(tmp_path / "h.pt", {"w": torch.ones(3)})
    f.write_bytes(f.read_bytes()[:40])
    with pytest.raises(TvauditError, match="h.pt"):
        open_checkpoint(f)


def test_legacy_pt_format(tmp_path):
    t = {"w": torch.randn(2, 3)}
    torch.save({f"module.{k}": v for k, v in t.items()}, tmp_path / "old.pt", _use_new_zipfile_serialization=False)
    assert_same(open_checkpoint(tmp_path / "old.pt"), t)


def test_index_file_path_opens_sharded(tmp_path):
    t = tensors()
    d = write_sharded(tmp_path / "s", t, 2)
    src = open_checkpoint(d / "model.safetensors.index.json")
    assert src.layout == "sharded"
    assert_same(src, t)


def test_head_key_defined_twice(tmp_path):
    d = synthetic.write_mergevla_base(tmp_path / "m")
    vlm = synthetic.openvla_vlm_tensors(0)
    vlm["action_head.model.fc1.weight"] = torch.zeros(1)
    write_safetensors(d / "model.safetensors", vlm)
    with pytest.raises(TvauditError, match="'action_head.model.fc1.weight' is defined twice"):
        open_checkpoint(d)


def raw_safetensors(path, header: dict, data: bytes):
    blob = json.dumps(header).encode()
    path.write_bytes(len(blob).to_bytes(8, "little") + blob + data)
    return path


def test_header_offsets_disagree_with_shape(tmp_path):
    f = raw_safetensors(tmp_path / "x.safetensors", {"w": {"dtype": "F32", "shape": [4], "data_offsets": [0, 8]}},
                        bytes(8))
    src = open_checkpoint(f)
    with pytest.raises(TvauditError, match="corrupt safetensors header: 'w' has 8 bytes for shape \\(4,\\)"):
        src.get("w")


def test_unsupported_dtype(tmp_path):
    f = raw_safetensors(tmp_path / "x.safetensors", {"w": {"dtype": "C64", "shape": [1], "data_offsets": [0, 8]}},
                        bytes(8))
    with pytest.raises(TvauditError, match="unsupported tensor dtype 'C64'"):
        open_checkpoint(f)


def test_fp8_and_unsigned_dtypes_read(tmp_path):
    t = {"f8": torch.randn(4).to(torch.float8_e4m3fn), "u16": torch.tensor([1, 2, 60000], dtype=torch.int32).to(torch.uint16)}
    src = open_checkpoint(write_safetensors(tmp_path / "x.safetensors", t))
    assert src.info("f8").dtype == torch.float8_e4m3fn
    assert torch.equal(src.get("f8").view(torch.uint8), t["f8"].view(torch.uint8))
    assert torch.equal(src.get("u16").to(torch.int32), t["u16"].to(torch.int32))


def test_file_truncated_after_opening(tmp_path):
    t = tensors()
    f = write_safetensors(tmp_path / "m.safetensors", t)
    src = open_checkpoint(f)
    f.write_bytes(f.read_bytes()[:-4])
    last = max(src.keys(), key=lambda k: src._offsets[k][1])
    with pytest.raises(TvauditError, match=f"truncated while reading '{last}'"):
        src.get(last)


def test_read_into_reuses_buffer(tmp_path):
    t = tensors()
    src = open_checkpoint(write_safetensors(tmp_path / "m.safetensors", t))
    pt = open_checkpoint(write_pt(tmp_path / "m.pt", t))
    for s in (src, pt):
        buf = torch.empty(4, 3)
        ptr = buf.data_ptr()
        got = s.read_into("a.weight", buf)
        assert got.data_ptr() == ptr and torch.equal(buf, t["a.weight"])
        with pytest.raises(TvauditError, match=r"read_into\('a.weight'\) needs a contiguous torch.float32 tensor of shape \(4, 3\)"):
            s.read_into("a.weight", torch.empty(3, 4))
        with pytest.raises(TvauditError, match="not contiguous"):
            s.read_into("a.weight", torch.empty(3, 4).T)


def test_read_into_sharded_and_mergevla(tmp_path):
    t = tensors()
    sharded = open_checkpoint(write_sharded(tmp_path / "s", t, 2))
    buf = torch.empty(2, 2, dtype=torch.float16)
    assert torch.equal(sharded.read_into("b.weight", buf), t["b.weight"])
    m = open_checkpoint(synthetic.write_mergevla_base(tmp_path / "m"))
    for k in ("projector.fc1.weight", "action_head.model.fc1.weight"):
        buf = torch.empty(m.info(k).shape, dtype=m.info(k).dtype)
        assert torch.equal(m.read_into(k, buf), m.get(k))
