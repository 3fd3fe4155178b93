"""Audit plans: what to roll out, as YAML (validated with pydantic) or as Python objects.

A plan names the env backend and suite, where theta_goal / theta_base / tau_i
come from (an embedded bank, explicit checkpoints, or a custom runtime factory)
and a list of entries, each one experiment of the paper:

    matrix      every skill's -alpha tau_i on its target and all controls (+ the baseline row)
    sweep       alpha sweep per target; alpha* by the constrained operating-point rule
    heldout     each alpha* re-evaluated on init indices 20-39 with the full control panel
    collapse_k  cumulative multi-skill negation at alpha = alpha_single / sqrt(k)
    sequential  negate one vector after another
    sign_probe  -tau vs +tau at matched norm
    random      a norm-matched random direction
    compose     goal- or base-anchored mean / sum / TIES / DARE composition
    project     retain-orthogonal / mutually orthogonal multi-negation
    restrict    component-only and depth-band negations
    paraphrase  the target's paraphrased instructions, with and without the edit
    edit        any edit spec of tvaudit.vectors (vectors named `tau:<skill>`, `base`)

Validation happens before any rollout and names the plan file, the entry and the field.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from tvaudit.audit.alpha_star import AlphaRule
from tvaudit.envs.base import HELDOUT_SPLIT, SELECTION_SPLIT
from tvaudit.errors import TvauditError

DEFAULT_ALPHAS = (0.5, 0.75, 1.0, 1.25, 1.5)


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


PositiveAlpha = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Trials = Annotated[int, Field(gt=0)]


class MatrixEntry(_Model):
    kind: Literal["matrix"] = "matrix"
    alpha: PositiveAlpha = 1.0
    targets: list[str] | None = None  # default: every plan skill


class SweepEntry(_Model):
    kind: Literal["sweep"] = "sweep"
    alphas: list[PositiveAlpha] = Field(default_factory=lambda: list(DEFAULT_ALPHAS), min_length=1)
    targets: list[str] | None = None
    rule: AlphaRule = AlphaRule()


class HeldoutEntry(_Model):
    kind: Literal["heldout"] = "heldout"
    targets: list[str] | None = None  # default: every target the sweep gave an alpha*
    alphas: dict[str, PositiveAlpha] | None = None  # explicit alpha* per target (no sweep needed)
    trials: Trials | None = None  # default: the plan's trials


class CollapseKEntry(_Model):
    kind: Literal["collapse_k"] = "collapse_k"
    skills: list[str] | None = None  # default: the matrix's separation rows, in suite order
    alpha_single: PositiveAlpha = 1.0
    max_k: Trials | None = None


class SequentialStep(_Model):
    skill: str
    alpha: PositiveAlpha = 1.0


class SequentialEntry(_Model):
    kind: Literal["sequential"] = "sequential"
    steps: list[SequentialStep] = Field(min_length=2)
    evaluate: list[str] | None = None


class SignProbeEntry(_Model):
    kind: Literal["sign_probe"] = "sign_probe"
    target: str
    alpha: PositiveAlpha = 1.0
    evaluate: list[str] | None = None


class RandomEntry(_Model):
    kind: Literal["random"] = "random"
    target: str
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1)
    alpha: PositiveAlpha = 1.0
    match: Literal["global", "per_tensor"] = "global"
    evaluate: list[str] | None = None


class ComposeEntry(_Model):
    kind: Literal["compose"] = "compose"
    skills: list[str] = Field(min_length=1)
    anchor: Literal["goal", "base"] = "goal"
    method: Literal["mean", "sum", "ties", "dare"] = "mean"
    alpha: PositiveAlpha = 1.0
    density: float = Field(0.3, gt=0, le=1)  # TIES
    drop: float = Field(0.9, ge=0, lt=1)  # DARE
    seed: int = 0  # DARE masks
    evaluate: list[str] | None = None


class ProjectEntry(_Model):
    kind: Literal["project"] = "project"
    targets: list[str] = Field(min_length=1)
    mode: Literal["retain_orthogonal", "mutual_orthogonal"]
    retain: list[str] | None = None  # retain_orthogonal: default every other plan skill
    alphas: list[PositiveAlpha] = Field(default_factory=lambda: [0.5, 1.0], min_length=1)
    evaluate: list[str] | None = None


class RestrictVariant(_Model):
    components: list[str] | None = None
    layers: str | None = None
    rel_norm: PositiveAlpha | None = None  # ||delta|| = rel_norm * ||tau_i||: norm-matched ablations


class RestrictEntry(_Model):
    kind: Literal["restrict"] = "restrict"
    target: str
    alpha: PositiveAlpha = 1.0
    variants: list[RestrictVariant] = Field(min_length=1)
    evaluate: list[str] | None = None


class ParaphraseEntry(_Model):
    kind: Literal["paraphrase"] = "paraphrase"
    target: str
    alpha: PositiveAlpha = 1.0
    paraphrases: list[Annotated[int, Field(ge=0)]] | None = None  # default: all of the skill's


class EditEntry(_Model):
    kind: Literal["edit"] = "edit"
    label: str = Field(min_length=1)
    target: str | None = None
    spec: dict[str, Any]
    evaluate: list[str] | None = None


_KINDS = ("matrix", "sweep", "heldout", "collapse_k", "sequential", "sign_probe", "random", "compose", "project",
          "restrict", "paraphrase", "edit")

Entry = Annotated[
    Union[MatrixEntry, SweepEntry, HeldoutEntry, CollapseKEntry, SequentialEntry, SignProbeEntry, RandomEntry,
          ComposeEntry, ProjectEntry, RestrictEntry, ParaphraseEntry, EditEntry],
    Field(discriminator="kind"),
]


class BankSource(_Model):
    """The embedded benchmark's model bank (built on first use, then cached)."""

    config: Literal["default", "tiny"] = "default"
    head: str | None = None


class CheckpointSource(_Model):
    """Explicit checkpoints: theta_goal, theta_base, tau_i per skill (paths relative to the plan file)."""

    goal: Path
    base: Path | None = None
    vectors: dict[str, Path] = Field(min_length=1)


class RuntimeSource(_Model):
    """A custom env backend + resident policy: factory(**kwargs) -> tvaudit.rollout.runtime.Runtime."""

    factory: str
    kwargs: dict[str, Any] = Field(default_factory=dict)
    edit_applier: str = "tvaudit.vectors:apply_inplace"


class ThresholdConfig(_Model):
    suppressed: float = Field(20.0, ge=0, le=100)
    separation: float = Field(40.0, ge=0, le=100)
    floor: float = Field(50.0, ge=0, le=100)


class AuditPlan(_Model):
    name: str = "audit"
    backend: str = "metaworld"
    suite: str
    bank: BankSource | None = None
    checkpoints: CheckpointSource | None = None
    runtime: RuntimeSource | None = None
    skills: list[str] | None = None  # default: the whole suite, in suite order
    trials: Trials = 20  # per cell, on init indices 0..trials-1 (the selection split)
    heldout_trials: Trials = 20  # on init indices 20..
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1)
    thresholds: ThresholdConfig = ThresholdConfig()
    batch_episodes: Trials = 100  # envs per lockstep call; smaller batches leave less idle tail per worker
    entries: list[Entry] = Field(min_length=1)

    @field_validator("trials")
    @classmethod
    def _selection_fits(cls, v: int) -> int:
        if v > len(SELECTION_SPLIT):
            raise ValueError(f"at most {len(SELECTION_SPLIT)} trials per cell fit the selection split (init indices "
                             f"{SELECTION_SPLIT.start}-{SELECTION_SPLIT.stop - 1}); add seeds for more episodes")
        return v

    @field_validator("heldout_trials")
    @classmethod
    def _heldout_fits(cls, v: int) -> int:
        if v > len(HELDOUT_SPLIT):
            raise ValueError(f"at most {len(HELDOUT_SPLIT)} held-out trials fit init indices "
                             f"{HELDOUT_SPLIT.start}-{HELDOUT_SPLIT.stop - 1}")
        return v

    def model_post_init(self, _context: Any) -> None:
        sources = [s for s in (self.bank, self.checkpoints, self.runtime) if s is not None]
        if self.runtime is None and len(sources) != 1:
            raise ValueError("give exactly one of `bank:` or `checkpoints:` (or a custom `runtime:`)")
        if len(sources) > 2 or (self.runtime is not None and self.bank is not None):
            raise ValueError("a custom `runtime:` takes its task vectors from `checkpoints:`, not from `bank:`")
        kinds = [e.kind for e in self.entries]
        if "heldout" in kinds:
            h = next(e for e in self.entries if e.kind == "heldout")
            if h.alphas is None and "sweep" not in kinds:
                raise ValueError("a `heldout` entry needs a `sweep` entry (for alpha*) or explicit `alphas:`")
        if "collapse_k" in kinds:
            c = next(e for e in self.entries if e.kind == "collapse_k")
            if c.skills is None and "matrix" not in kinds:
                raise ValueError("a `collapse_k` entry without `skills:` needs a `matrix` entry (its separation rows)")
        for kind in ("matrix", "sweep", "heldout", "collapse_k"):
            if kinds.count(kind) > 1:
                raise ValueError(f"at most one `{kind}` entry per plan")

    @property
    def selection_indices(self) -> tuple[int, ...]:
        return tuple(SELECTION_SPLIT[: self.trials])

    def heldout_indices(self, trials: int | None = None) -> tuple[int, ...]:
        return tuple(HELDOUT_SPLIT[: trials or self.heldout_trials])


# loading ---------------------------------------------------------------------
def _yaml_line(node: yaml.Node | None, loc: tuple) -> int | None:
    """1-based line of the deepest node on the path `loc` in a composed YAML tree."""
    line = None
    for key in loc:
        if node is None:
            break
        line = node.start_mark.line + 1
        if isinstance(node, yaml.MappingNode):
            node = next((v for k, v in node.value if k.value == str(key)), None)
            if node is not None:
                line = node.start_mark.line + 1
        elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and key < len(node.value):
            node = node.value[key]
            line = node.start_mark.line + 1
        else:
            node = None
    return line


def _format_errors(e: ValidationError, where: str, root: yaml.Node | None) -> str:
    lines = []
    for err in e.errors():
        loc = tuple(err["loc"])
        if len(loc) > 2 and loc[0] == "entries" and loc[2] in _KINDS:
            loc = loc[:2] + loc[3:]  # drop pydantic's discriminator tag from the path
        field = ".".join(str(x) for x in loc) or "<plan>"
        line = _yaml_line(root, loc) if root is not None else None
        at = f"{where}:{line}" if line else where
        msg = err["msg"].removeprefix("Value error, ")
        lines.append(f"{at}: `{field}`: {msg}")
    return "invalid audit plan:\n  " + "\n  ".join(lines)


def _resolve_paths(data: dict, root: Path) -> dict:
    ck = data.get("checkpoints")
    if not isinstance(ck, dict):
        return data

    def fix(v: Any) -> Any:
        if isinstance(v, str):
            p = Path(v).expanduser()
            return str(p if p.is_absolute() else root / p)
        return v

    ck = dict(ck)
    for k in ("goal", "base"):
        if k in ck:
            ck[k] = fix(ck[k])
    if isinstance(ck.get("vectors"), dict):
        ck["vectors"] = {s: fix(p) for s, p in ck["vectors"].items()}
    return {**data, "checkpoints": ck}


def parse_plan(data: Any, where: str = "<plan>", root: Path | None = None, node: yaml.Node | None = None) -> AuditPlan:
    if not isinstance(data, dict):
        raise TvauditError(f"{where}: an audit plan is a mapping (suite:, bank: or checkpoints:, entries:), "
                           f"got {type(data).__name__}")
    if root is not None:
        data = _resolve_paths(data, root)
    try:
        return AuditPlan.model_validate(data)
    except ValidationError as e:
        raise TvauditError(f"{where}: " + _format_errors(e, where, node)) from None
    except TvauditError as e:
        raise TvauditError(f"{where}: {e}") from None


def load_plan(path: str | Path) -> AuditPlan:
    """Read and validate a plan file; relative checkpoint paths are taken relative to it."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise TvauditError(f"{path}: cannot read the audit plan ({e})") from e
    try:
        data = yaml.safe_load(text)
        node = yaml.compose(text)
    except yaml.YAMLError as e:
        raise TvauditError(f"{path}: not valid YAML ({e})") from e
    return parse_plan(data, str(path), path.parent.resolve(), node)


def alpha_label(alpha: float) -> str:
    return f"{alpha:g}" if math.isfinite(alpha) else str(alpha)
