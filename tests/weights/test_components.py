"""Component maps: built-in maps per layout, layer extraction, selection, YAML maps."""

import pytest
import torch

from tvaudit.errors import TvauditError
from tvaudit.weights import (
    ComponentMap,
    DictSource,
    builtin_component_map,
    component_map_for,
    open_checkpoint,
    open_task_vector,
    parse_layers,
    synthetic,
)


def test_mergevla_components_and_layers(mergevla_base):
    src = open_checkpoint(mergevla_base)
    cmap = component_map_for(src)
    assert cmap.name == "mergevla"
    assert cmap.names == ["vlm", "action_head", "proprio_projector", "noisy_action_projector"]
    expect = {
        "vision_backbone.featurizer.blocks.0.attn.qkv.weight": ("vlm", None),
        "vision_backbone.fused_featurizer.patch_embed.proj.bias": ("vlm", None),
        "projector.fc3.weight": ("vlm", None),
        "language_model.model.embed_tokens.weight": ("vlm", None),
        "language_model.model.layers.1.self_attn.q_proj.weight": ("vlm", 1),
        "language_model.lm_head.weight": ("vlm", None),
        "action_queries.weight": ("vlm", None),
        "action_head.model.fc1.weight": ("action_head", None),
        "action_head.model.mlp_resnet_blocks.1.k_task.weight": ("action_head", 1),
        "proprio_projector.fc2.bias": ("proprio_projector", None),
    }
    for key, (component, layer) in expect.items():
        assert key in src
        assert (cmap.component(key), cmap.layer(key)) == (component, layer), key
    assert all(cmap.component(k) is not None for k in src.keys())


def test_mergevla_task_vector_uses_base_map(mergevla_base, mergevla_expert):
    tau = open_task_vector(mergevla_expert, mergevla_base)
    assert component_map_for(tau).name == "mergevla"


def test_select_components_and_layers(mergevla_base):
    src = open_checkpoint(mergevla_base)
    cmap = builtin_component_map("openvla-oft")
    keys = src.keys()
    heads = cmap.select(keys, ["action_head", "proprio_projector"])
    assert heads == sorted(k for k in keys if k.startswith(("action_head.", "proprio_projector.")))
    band = cmap.select(keys, ["vlm"], layers=[1])
    assert band == sorted(k for k in keys if k.startswith("language_model.model.layers.1."))
    assert cmap.select(keys) == sorted(keys)
    both = cmap.select(keys, None, layers=parse_layers("0-1"))
    assert both == sorted(k for k in keys if ".layers." in k or ".mlp_resnet_blocks." in k)


def test_select_unknown_component_lists_known(mergevla_base):
    cmap = builtin_component_map("mergevla")
    with pytest.raises(TvauditError, match="unknown component.*'vision'.*known: vlm, action_head, proprio_projector"):
        cmap.select(["a"], ["vision"])


def test_select_missing_layers(mergevla_base):
    keys = open_checkpoint(mergevla_base).keys()
    with pytest.raises(TvauditError, match="layers 2-7 do not exist in components vlm.*layers present: 0-1"):
        builtin_component_map("mergevla").select(keys, ["vlm"], layers=range(0, 8))


@pytest.mark.parametrize("policy_type,make", [("pi05", synthetic.pi05_tensors), ("smolvla", synthetic.smolvla_tensors)])
def test_lerobot_maps(tmp_path, policy_type, make):
    src = open_checkpoint(synthetic.write_lerobot_dir(tmp_path / policy_type, make(0), policy_type=policy_type))
    cmap = component_map_for(src)
    assert cmap.name == "lerobot"
    comps = {k: cmap.component(k) for k in src.keys()}
    assert None not in comps.values()
    assert set(comps.values()) == {"vlm", "action_expert", "action_head"}
    if policy_type == "pi05":
        vlm_l = "model.paligemma_with_expert.paligemma.model.language_model.layers.1.mlp.up_proj.weight"
        exp_l = "model.paligemma_with_expert.gemma_expert.model.layers.0.self_attn.q_proj.weight"
        heads = ["model.action_in_proj.weight", "model.time_mlp_out.bias"]
        vision = "model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers.0.self_attn.q_proj.weight"
    else:
        vlm_l = "model.vlm_with_expert.vlm.model.text_model.layers.1.mlp.up_proj.weight"
        exp_l = "model.vlm_with_expert.lm_expert.layers.0.self_attn.q_proj.weight"
        heads = ["model.state_proj.weight", "model.action_time_mlp_in.bias"]
        vision = "model.vlm_with_expert.vlm.model.vision_model.encoder.layers.0.self_attn.q_proj.weight"
    assert (comps[vlm_l], cmap.layer(vlm_l)) == ("vlm", 1)
    assert (comps[exp_l], cmap.layer(exp_l)) == ("action_expert", 0)
    assert (comps[vision], cmap.layer(vision)) == ("vlm", None)  # vision layers are not LLM depth
    assert all(comps[h] == "action_head" for h in heads)


def test_old_paligemma_key_naming_layer():
    cmap = builtin_component_map("pi05")
    key = "model.paligemma_with_expert.paligemma.language_model.model.layers.3.mlp.up_proj.weight"
    assert (cmap.component(key), cmap.layer(key)) == ("vlm", 3)


def test_tvaudit_bank_map():
    keys = ["vlm.embed.weight", "vlm.blocks.0.attn.weight", "vlm.blocks.11.mlp.weight",
            "proprio_projector.fc.weight", "action_head.out.weight"]
    src = DictSource({k: torch.zeros(1) for k in keys})
    cmap = component_map_for(src)
    assert cmap.name == "tvaudit"
    assert [cmap.component(k) for k in keys] == ["vlm", "vlm", "vlm", "proprio_projector", "action_head"]
    assert [cmap.layer(k) for k in keys] == [None, 0, 11, None, None]


def test_generic_fallback():
    src = DictSource({"encoder.w": torch.zeros(1), "decoder.w": torch.zeros(1)})
    cmap = component_map_for(src)
    assert cmap.name == "generic" and cmap.names == ["all"]
    assert cmap.component("encoder.w") == "all" and cmap.layer("encoder.w") is None


def test_unknown_builtin_map():
    with pytest.raises(TvauditError, match="no built-in component map 'gpt'.*ComponentMap.from_yaml"):
        builtin_component_map("gpt")


def test_first_rule_wins_and_unmatched_is_none():
    cmap = ComponentMap("t", [("special", r"^a\.b\."), ("a", r"^a\.", r"^a\.(\d+)\.")])
    assert cmap.component("a.b.c") == "special" and cmap.component("a.3.w") == "a" and cmap.layer("a.3.w") == 3
    assert cmap.component("z") is None and cmap.layer("z") is None


def test_yaml_map(tmp_path):
    f = tmp_path / "map.yaml"
    f.write_text(
        "name: mine\n"
        "rules:\n"
        "  - component: trunk\n"
        "    pattern: '^encoder\\.'\n"
        "    layer: '^encoder\\.layer\\.(\\d+)\\.'\n"
        "  - {component: head, pattern: '^head\\.'}\n"
    )
    cmap = ComponentMap.from_yaml(f)
    assert cmap.name == "mine" and cmap.names == ["trunk", "head"]
    assert (cmap.component("encoder.layer.4.w"), cmap.layer("encoder.layer.4.w")) == ("trunk", 4)
    assert cmap.component("head.w") == "head"


@pytest.mark.parametrize("body,match", [
    ("rules:\n  - component: a\n    pattern: '(['\n", r"rule 1 field 'pattern'.*not a valid regular expression"),
    ("rules:\n  - {component: a, pattern: x}\n  - {component: b, pattern: y, layer: 'l\\.\\d+'}\n",
     r"rule 2 field 'layer'.*exactly one capture group"),
    ("rules:\n  - {component: 'a b', pattern: x}\n", r"rule 1 field 'component'.*identifier"),
    ("rules:\n  - {component: a, patern: x}\n", r"rule 1"),
    ("rules: []\n", r"rules"),
    ("- [unclosed\n", r"cannot read the component map YAML"),
    ("just a string\n", r"a component map is a mapping"),
])
def test_bad_yaml_names_file_and_rule(tmp_path, body, match):
    f = tmp_path / "bad.yaml"
    f.write_text(body)
    with pytest.raises(TvauditError, match=match) as e:
        ComponentMap.from_yaml(f)
    assert "bad.yaml" in str(e.value)


def test_parse_layers():
    assert parse_layers("0-3,8, 10-11") == [0, 1, 2, 3, 8, 10, 11]
    assert parse_layers("5") == [5]
    for bad in ("a", "3-1", "1-", ""):
        with pytest.raises(TvauditError):
            parse_layers(bad)


def test_plain_sharded_openvla_gets_mergevla_map(tmp_path):
    src = open_checkpoint(synthetic.write_sharded(tmp_path / "hf", synthetic.openvla_vlm_tensors(0), 2))
    assert src.layout == "sharded"
    cmap = component_map_for(src)
    assert cmap.name == "mergevla" and cmap.covered(src.keys()) == len(src.keys())


def test_select_non_strict_keeps_present_layers(mergevla_base):
    keys = open_checkpoint(mergevla_base).keys()
    got = builtin_component_map("mergevla").select(keys, ["vlm"], layers=range(1, 8), strict=False)
    assert got == sorted(k for k in keys if k.startswith("language_model.model.layers.1."))


def test_yaml_map_as_bare_list_named_after_file(tmp_path):
    f = tmp_path / "heads.yaml"
    f.write_text("- {component: head, pattern: '^head\\.'}\n")
    cmap = ComponentMap.from_yaml(f)
    assert cmap.name == "heads" and cmap.component("head.w") == "head" and cmap.component("x") is None
