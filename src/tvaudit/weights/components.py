"""Component maps: named parts of the weights (vlm, action_head, ...) from ordered key-pattern rules.

Each rule names a component, a key regex (re.search; first matching rule wins)
and optionally a layer regex with one capture group giving the depth index of
a key (e.g. language_model.model.layers.(N).), so depth bands can be selected.
Built-in maps exist for every checkpoint layout; user maps come from YAML:

    name: my-policy
    rules:
      - component: vlm
        pattern: '^language_model\\.'
        layer: '^language_model\\.model\\.layers\\.(\\d+)\\.'
      - component: action_head
        pattern: '^action_head\\.'
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from functools import cached_property
from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from tvaudit.errors import TvauditError
from tvaudit.weights.source import TensorSource


class Rule(BaseModel):
    """One rule: keys matching `pattern` belong to `component`; `layer` extracts the depth index."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    component: str = Field(min_length=1)
    pattern: str
    layer: str | None = None

    @field_validator("component")
    @classmethod
    def _name(cls, v: str) -> str:
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_\-]*", v):
            raise ValueError(f"component name {v!r} must be an identifier (letters, digits, _ or -)")
        return v

    @field_validator("pattern")
    @classmethod
    def _pattern(cls, v: str) -> str:
        try:
            re.compile(v)
        except re.error as e:
            raise ValueError(f"pattern {v!r} is not a valid regular expression: {e}") from None
        return v

    @field_validator("layer")
    @classmethod
    def _layer(cls, v: str | None) -> str | None:
        if v is None:
            return v
        try:
            groups = re.compile(v).groups
        except re.error as e:
            raise ValueError(f"layer {v!r} is not a valid regular expression: {e}") from None
        if groups != 1:
            raise ValueError(f"layer {v!r} must have exactly one capture group (the depth index), has {groups}")
        return v


class _MapFile(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str | None = None  # default: the file's stem
    rules: list[Rule] = Field(min_length=1)


class ComponentMap:
    """Ordered rules key -> component (first match wins) and key -> depth index."""

    def __init__(self, name: str, rules: Sequence[Rule | dict | tuple]):
        self.name = name
        self.rules = [_as_rule(r) for r in rules]
        self._compiled = [
            (r.component, re.compile(r.pattern), re.compile(r.layer) if r.layer else None) for r in self.rules
        ]

    @classmethod
    def from_yaml(cls, path: str | Path) -> ComponentMap:
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as e:
            raise TvauditError(f"{path}: cannot read the component map YAML: {e}") from e
        if isinstance(data, list):
            data = {"rules": data}
        if not isinstance(data, dict):
            raise TvauditError(f"{path}: a component map is a mapping with 'name' and 'rules' (a list of rules)")
        try:
            parsed = _MapFile.model_validate(data)
        except ValidationError as e:
            problems = []
            for err in e.errors():
                loc = err["loc"]
                where = f"rule {loc[1] + 1}" if len(loc) >= 2 and loc[0] == "rules" else ".".join(map(str, loc))
                field = f" field {loc[2]!r}" if len(loc) >= 3 and loc[0] == "rules" else ""
                problems.append(f"{where}{field}: {err['msg']}")
            raise TvauditError(f"{path}: invalid component map: {'; '.join(problems)}") from None
        return cls(parsed.name or path.stem, parsed.rules)

    @cached_property
    def names(self) -> list[str]:
        """Component names in rule order, each once."""
        return list(dict.fromkeys(r.component for r in self.rules))

    def _match(self, key: str):
        for component, pattern, layer in self._compiled:
            if pattern.search(key):
                return component, layer
        return None, None

    def component(self, key: str) -> str | None:
        return self._match(key)[0]

    def layer(self, key: str) -> int | None:
        """Depth index of a key inside its component, or None (no layer rule, or no match)."""
        _, layer = self._match(key)
        if layer is None:
            return None
        m = layer.search(key)
        return int(m.group(1)) if m else None

    def covered(self, keys: Iterable[str]) -> int:
        """How many of the keys some rule assigns to a component."""
        return sum(self.component(k) is not None for k in keys)

    def select(
        self,
        keys: Iterable[str],
        components: Sequence[str] | None = None,
        layers: Iterable[int] | None = None,
        strict: bool = True,
    ) -> list[str]:
        """Keys in the given components (None: all keys) and, if layers are given, at those depth indices.

        With layers, keys that have no depth index (embeddings, norms outside the
        layer stack, components without a layer rule) are left out. strict: a
        requested layer that none of the keys has is an error (a typo'd band
        would otherwise select nothing); pass False for key sets that cover only
        some layers (an adapter on layers 0-11 restricted to 8-15).
        """
        keys = list(keys)
        if components is not None:
            unknown = [c for c in components if c not in self.names]
            if unknown:
                raise TvauditError(
                    f"unknown component(s) {', '.join(map(repr, unknown))} for component map {self.name!r}; "
                    f"known: {', '.join(self.names)}"
                )
            wanted = set(components)
            keys = [k for k in keys if self.component(k) in wanted]
        if layers is None:
            return sorted(keys)
        want = set(layers)
        present = {self.layer(k) for k in keys} - {None}
        missing = sorted(want - present)
        if missing and strict:
            scope = f"components {', '.join(components)}" if components else "the checkpoint"
            have = _ranges(sorted(present)) if present else "none"
            raise TvauditError(
                f"layers {_ranges(missing)} do not exist in {scope} (map {self.name!r}); layers present: {have}"
            )
        return sorted(k for k in keys if self.layer(k) in want)

    def __repr__(self) -> str:
        return f"ComponentMap({self.name!r}, {len(self.rules)} rules: {', '.join(self.names)})"


def _as_rule(r: Rule | dict | tuple) -> Rule:
    if isinstance(r, Rule):
        return r
    if isinstance(r, dict):
        return Rule(**r)
    return Rule(**dict(zip(("component", "pattern", "layer"), r)))


def _ranges(nums: list[int]) -> str:
    out, start = [], None
    for i, n in enumerate(nums):
        if start is None:
            start = n
        if i + 1 == len(nums) or nums[i + 1] != n + 1:
            out.append(str(start) if start == n else f"{start}-{n}")
            start = None
    return ",".join(out)


def parse_layers(text: str) -> list[int]:
    """'0-7' -> [0..7]; '0-3,8,10-11' -> [0,1,2,3,8,10,11]."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise TvauditError(f"layer spec {text!r}: {part!r} is not N or N-M (e.g. 0-7 or 0-3,8)")
        lo, hi = int(m[1]), int(m[2] or m[1])
        if hi < lo:
            raise TvauditError(f"layer spec {text!r}: range {part!r} runs backwards")
        out.extend(range(lo, hi + 1))
    return sorted(set(out))


# -- built-in maps -------------------------------------------------------------
# OpenVLA / OpenVLA-OFT / MergeVLA: Prismatic VLM keys + separately saved heads.
_MERGEVLA = [
    ("vlm", r"^language_model\.", r"^language_model\.model\.layers\.(\d+)\."),
    ("vlm", r"^(vision_backbone|projector|action_queries)\."),
    ("action_head", r"^action_head\.", r"^action_head\.model\.mlp_resnet_blocks\.(\d+)\."),
    ("proprio_projector", r"^proprio_projector\."),
    ("noisy_action_projector", r"^noisy_action_projector\."),
]
# LeRobot pi0 / pi05 (PaliGemma + Gemma action expert) and SmolVLA (SmolVLM + expert).
_LEROBOT = [
    (
        "vlm",
        r"^model\.paligemma_with_expert\.paligemma\.",
        r"^model\.paligemma_with_expert\.paligemma\.(?:model\.language_model|language_model\.model)\.layers\.(\d+)\.",
    ),
    ("action_expert", r"^model\.paligemma_with_expert\.gemma_expert\.", r"\.gemma_expert\.model\.layers\.(\d+)\."),
    ("vlm", r"^model\.vlm_with_expert\.vlm\.", r"^model\.vlm_with_expert\.vlm\.model\.text_model\.layers\.(\d+)\."),
    ("action_expert", r"^model\.vlm_with_expert\.lm_expert\.", r"\.lm_expert\.(?:model\.)?layers\.(\d+)\."),
    ("action_head", r"^model\.(action_in_proj|action_out_proj|time_mlp_\w+|action_time_mlp_\w+|state_proj)\."),
]
# The model bank tvaudit builds itself.
_TVAUDIT = [
    ("vlm", r"^vlm\.", r"^vlm\.blocks\.(\d+)\."),
    ("proprio_projector", r"^proprio_projector\."),
    ("action_head", r"^action_head\.", r"^action_head\.blocks\.(\d+)\."),
]
_GENERIC = [("all", r"")]

BUILTIN = {"mergevla": _MERGEVLA, "lerobot": _LEROBOT, "tvaudit": _TVAUDIT, "generic": _GENERIC}
ALIASES = {"openvla-oft": "mergevla", "openvla": "mergevla", "oft": "mergevla", "pi05": "lerobot",
           "pi0": "lerobot", "smolvla": "lerobot", "all": "generic"}


def builtin_component_map(layout: str) -> ComponentMap:
    """The built-in map of a layout or model family (mergevla/openvla-oft, lerobot/pi05/smolvla, tvaudit, generic)."""
    name = ALIASES.get(layout, layout)
    if name not in BUILTIN:
        raise TvauditError(
            f"no built-in component map {layout!r}; known: {', '.join([*BUILTIN, *ALIASES])}; "
            "or write one in YAML (ComponentMap.from_yaml)"
        )
    return ComponentMap(name, BUILTIN[name])


def component_map_for(source: TensorSource) -> ComponentMap:
    """The built-in map that fits a source: its layout's map if it names every key, else the
    built-in map covering most keys (a bare safetensors file or a task vector says nothing by
    its layout), else the generic one-component map 'all'."""
    keys = source.keys()
    own = ALIASES.get(source.layout, source.layout)
    if own in BUILTIN and own != "generic":
        m = builtin_component_map(own)
        if m.covered(keys) == len(keys):
            return m
    candidates = [builtin_component_map(n) for n in BUILTIN if n != "generic"]
    best = max(candidates, key=lambda m: (m.covered(keys), m.name == own))
    return best if best.covered(keys) > 0 else builtin_component_map("generic")
