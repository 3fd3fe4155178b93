"""Edit specs: one frozen pydantic model per operator, discriminated by `op`.

Every edit is `anchor + delta`: the anchor is theta_goal (or theta_base for
composition from the base), the delta is built from task vectors tau_i by the
operator. Fields shared by every operator:

- `components` / `layers`: restrict the delta to these components and depth
  band (layer indices "0-7", "0-3,8"); elsewhere the output equals the anchor.
  Global quantities (Gram matrices, norms of the delta) are taken over the
  selected tensors only.
- `rel_norm`: rescale the final delta so that ||delta|| = rel_norm * ||tau_ref||,
  where tau_ref is the spec's `norm_ref`-th vector and its norm is taken over
  ALL its tensors (not only the selected ones), so norm-matched band or
  component ablations are expressible.
- `dtype`: output dtype of every tensor (default: the anchor's, per tensor).
- `goal`: the checkpoint to edit; None for an in-place edit of resident weights.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, field_validator, model_validator

from tvaudit.errors import TvauditError
from tvaudit.weights.components import parse_layers


class _EditBase(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    goal: Path | None = None
    components: tuple[str, ...] | None = None
    layers: str | None = None
    rel_norm: float | None = None
    norm_ref: int = 0
    dtype: Literal["float32", "bfloat16", "float16"] | None = None

    @field_validator("alpha", check_fields=False)
    @classmethod
    def _alpha_positive(cls, v: float | None) -> float | None:
        # one rule for every operator that has an alpha (None: negate's default from alpha_single)
        return v if v is None else check_alpha(cls.model_fields["op"].default, v)

    @field_validator("components", mode="before")
    @classmethod
    def _split_components(cls, v: Any) -> Any:
        if isinstance(v, str):
            v = [c.strip() for c in v.split(",") if c.strip()]
        return v

    @field_validator("layers")
    @classmethod
    def _check_layers(cls, v: str | None) -> str | None:
        if v is not None:
            parse_layers(v)
        return v

    @field_validator("rel_norm")
    @classmethod
    def _check_rel_norm(cls, v: float | None) -> float | None:
        if v is not None and not (v > 0 and math.isfinite(v)):
            raise TvauditError(f"rel_norm must be a positive finite multiple of ||tau||, got {v}")
        return v

    @model_validator(mode="after")
    def _check_norm_ref(self):
        n = len(self.vector_paths())
        if not 0 <= self.norm_ref < n:
            raise TvauditError(f"norm_ref {self.norm_ref} is not an index into the spec's {n} vectors")
        return self

    @property
    def layer_indices(self) -> tuple[int, ...] | None:
        return None if self.layers is None else tuple(parse_layers(self.layers))

    @property
    def anchor_kind(self) -> str:
        return "goal"

    def vector_paths(self) -> list[Path]:
        """The task vectors the operator combines, in the order the operator indexes them."""
        raise NotImplementedError

    def anchor_path(self) -> Path | None:
        return getattr(self, "base", None) if self.anchor_kind == "base" else self.goal

    def inputs(self) -> list[Path]:
        """Every file or dir this edit reads (for condition hashes), without duplicates: the
        anchor (theta_goal, or theta_base for a base-anchored edit) and the vectors."""
        seen: list[Path] = []
        for p in [self.anchor_path(), *self.vector_paths()]:
            if p is not None and p not in seen:
                seen.append(p)
        return seen

    def with_goal(self, goal: Path | None):
        return self.model_copy(update={"goal": goal})


FLOAT32_MAX = 3.4028234663852886e38  # edits are computed in float32: a larger factor cannot be applied


def check_alpha(op: str, alpha: float) -> float:
    """alpha > 0 and representable in float32 (NaN and inf refused)."""
    if not 0 < alpha <= FLOAT32_MAX:
        raise TvauditError(
            f"{op}: alpha must be > 0 (the sign is set by the operator) and at most {FLOAT32_MAX:.4g} "
            f"(float32 arithmetic), got {alpha}"
        )
    return alpha


class _Vectors(_EditBase):
    vectors: tuple[Path, ...] = Field(min_length=1)

    @field_validator("vectors", mode="before")
    @classmethod
    def _one_or_many(cls, v: Any) -> Any:
        return [v] if isinstance(v, (str, Path)) else v

    def vector_paths(self) -> list[Path]:
        return list(self.vectors)


class _Anchored(_Vectors):
    anchor: Literal["goal", "base"] = "goal"
    base: Path | None = None

    @property
    def anchor_kind(self) -> str:
        return self.anchor

    @model_validator(mode="after")
    def _base_given(self):
        if self.anchor == "base" and self.base is None:
            raise TvauditError(f"{self.op}: anchor 'base' needs `base:` (theta_base checkpoint)")
        return self


class NegateSpec(_Vectors):
    """theta_goal - alpha * sum_S tau_i; default alpha = alpha_single / sqrt(|S|)."""

    op: Literal["negate"] = "negate"
    alpha: float | None = None
    alpha_single: float = 1.0

    @model_validator(mode="after")
    def _check_alpha(self):
        check_alpha("negate", self.effective_alpha)
        return self

    @property
    def effective_alpha(self) -> float:
        return self.alpha if self.alpha is not None else self.alpha_single / math.sqrt(len(self.vectors))


class Step(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    vector: Path
    alpha: float

    @field_validator("alpha")
    @classmethod
    def _check(cls, v: float) -> float:
        return check_alpha("sequential_negate", v)


class SequentialNegateSpec(_EditBase):
    """((theta_goal - a_1 tau_1) - a_2 tau_2) - ..., applied in the listed order."""

    op: Literal["sequential_negate"] = "sequential_negate"
    steps: tuple[Step, ...] = Field(min_length=1)

    def vector_paths(self) -> list[Path]:
        return [s.vector for s in self.steps]


class AddSpec(_Vectors):
    """theta_goal + alpha * sum_S tau_i."""

    op: Literal["add"] = "add"
    alpha: float = 1.0


class ComposeSpec(_Anchored):
    """anchor + alpha * (mean or sum of tau_i), anchor theta_goal or theta_base."""

    op: Literal["compose"] = "compose"
    how: Literal["mean", "sum"] = "mean"
    alpha: float = 1.0


class TiesSpec(_Anchored):
    """TIES merge (trim to top-density magnitude per tensor, elect sign by summed mass,
    disjoint mean), then anchor +/- alpha * merged."""

    op: Literal["ties"] = "ties"
    density: float = Field(gt=0, le=1)
    alpha: float = 1.0
    direction: Literal["add", "subtract"] = "add"


class DareSpec(_Anchored):
    """DARE: drop each entry of each tau_i with probability `drop`, rescale survivors by
    1/(1-drop), combine by sum or mean, then anchor +/- alpha * combined. Masks are seeded
    per (seed, vector index, key), so the result does not depend on tensor order."""

    op: Literal["dare"] = "dare"
    drop: float = Field(ge=0, lt=1)
    rescale: bool = True
    how: Literal["sum", "mean"] = "sum"
    seed: int
    alpha: float = 1.0
    direction: Literal["add", "subtract"] = "add"


class ProjectSpec(_Vectors):
    """Projected multi-negation theta_goal - alpha * sum_t P(tau_t).

    retain_orthogonal: each target tau_t is projected orthogonal to span(retain);
    mutual_orthogonal: each target is projected orthogonal to the span of the other
    targets (symmetric, independent of order). Inner products are global over the
    selected tensors, accumulated in float64."""

    op: Literal["project"] = "project"
    mode: Literal["retain_orthogonal", "mutual_orthogonal"]
    retain: tuple[Path, ...] = ()
    alpha: float = 1.0
    direction: Literal["add", "subtract"] = "subtract"

    @model_validator(mode="after")
    def _check_mode(self):
        if self.mode == "retain_orthogonal" and not self.retain:
            raise TvauditError("project: mode retain_orthogonal needs at least one `retain` vector")
        if self.mode == "mutual_orthogonal" and (self.retain or len(self.vectors) < 2):
            raise TvauditError("project: mode mutual_orthogonal takes >= 2 `vectors` and no `retain`")
        return self

    def vector_paths(self) -> list[Path]:
        return [*self.vectors, *self.retain]


class RandomSpec(_EditBase):
    """theta_goal -/+ alpha * r, r a seeded Gaussian direction on the tensors where tau_i is
    not all zero, norm-matched to tau_i: globally by default (||r|| = ||tau_i|| over the
    selected tensors), or per tensor (match: per_tensor)."""

    op: Literal["random"] = "random"
    vector: Path
    seed: int
    alpha: float = 1.0
    match: Literal["global", "per_tensor"] = "global"
    direction: Literal["add", "subtract"] = "subtract"

    def vector_paths(self) -> list[Path]:
        return [self.vector]


EditSpec = Annotated[
    Union[NegateSpec, SequentialNegateSpec, AddSpec, ComposeSpec, TiesSpec, DareSpec, ProjectSpec, RandomSpec],
    Field(discriminator="op"),
]
_ADAPTER: TypeAdapter = TypeAdapter(EditSpec)


def parse_spec(data: Any, where: str = "edit spec") -> EditSpec:
    """A dict -> the matching spec; errors name `where` and the offending field."""
    if not isinstance(data, dict):
        raise TvauditError(f"{where}: expected a mapping with an `op` field, got {type(data).__name__}")
    try:
        return _ADAPTER.validate_python(data)
    except ValidationError as e:
        lines = [f"{'.'.join(str(x) for x in err['loc']) or '<root>'}: {err['msg']}" for err in e.errors()]
        raise TvauditError(f"{where}: invalid edit spec: " + "; ".join(lines)) from None
    except TvauditError as e:
        raise TvauditError(f"{where}: {e}") from None


def load_spec(path: str | Path) -> EditSpec:
    """Read an edit spec from YAML; relative paths inside it are taken relative to the file."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise TvauditError(f"{path}: cannot read edit spec ({e})") from e
    except UnicodeDecodeError as e:
        raise TvauditError(f"{path}: not a text file (byte {e.start} is not UTF-8); an edit spec is YAML") from None
    except yaml.YAMLError as e:
        raise TvauditError(f"{path}: not valid YAML ({e})") from e
    return parse_spec(_resolve_paths(data, path.parent), where=str(path))


PATH_FIELDS = ("goal", "base", "vector", "vectors", "retain")  # fields that hold checkpoint paths


def _resolve_paths(data: Any, root: Path) -> Any:
    if not isinstance(data, dict):
        return data

    def fix(v: Any) -> Any:
        if isinstance(v, str):
            p = Path(v).expanduser()
            return p if p.is_absolute() else root / p
        if isinstance(v, list):
            return [fix(x) for x in v]
        return v

    out = {k: fix(v) if k in PATH_FIELDS else v for k, v in data.items()}
    if isinstance(out.get("steps"), list):
        out["steps"] = [
            {**s, "vector": fix(s["vector"])} if isinstance(s, dict) and "vector" in s else s for s in out["steps"]
        ]
    return out


def spec_params(spec: EditSpec) -> dict[str, Any]:
    """The spec as plain JSON-able values (for manifests and condition hashes)."""
    return spec.model_dump(mode="json")
