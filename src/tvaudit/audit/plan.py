"""Audit plans: what to roll out, as YAML (validated with pydantic) or as Python objects.

A plan names the env backend and suite, where theta_goal / theta_base / tau_i come from (an
embedded bank, explicit checkpoints, or a custom runtime factory), the trials, seeds and
thresholds, and a list of entries, each one experiment of the paper. Every entry kind is one
module of `tvaudit.audit.kinds` (its model, the skills it references and edits, the conditions it
plans and its summary section); `tvaudit.audit.kinds.KINDS` lists them.

Validation happens before any rollout and names the plan file, the line and the field, for the
errors pydantic finds and for the ones found later against the suite and the sources.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    create_model,
    field_validator,
)

from tvaudit.audit.kinds import KINDS, load_plugins, registry_version
from tvaudit.audit.kinds.base import Entry, Seeds, Trials
from tvaudit.envs.base import HELDOUT_SPLIT, SELECTION_SPLIT
from tvaudit.errors import TvauditError, closest
from tvaudit.stats.taxonomy import Thresholds


def _one_component(v: str) -> str:
    # the default run directory is $TVAUDIT_CACHE/runs/<name>: a name must stay one directory inside it
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}", v):
        raise ValueError(f"a name is one path component of letters, digits, '.', '_' and '-' (starting with a letter "
                         f"or digit, at most 100), got {v!r}")
    return v


RunName = Annotated[str, AfterValidator(_one_component)]


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class BankSource(_Model):
    """The embedded benchmark's model bank (built on first use, then cached)."""

    config: Literal["default", "quick", "tiny"] = "default"  # tvaudit.bank.build.PRESETS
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

    @field_validator("kwargs")
    @classmethod
    def _no_secrets(cls, v: dict[str, Any]) -> dict[str, Any]:
        if "token" in v:
            raise ValueError("a policy-server token does not belong in the plan (the plan is recorded in the run "
                             "directory's store and summary.json); set TVAUDIT_SERVE_TOKEN in the environment instead")
        return v


class _Source(BaseModel):
    """Where a plan came from: the file and its composed YAML tree (for line numbers)."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    where: str
    node: Any = None


class AuditPlan(_Model):
    name: RunName = "audit"
    backend: str = "metaworld"
    suite: str
    bank: BankSource | None = None
    checkpoints: CheckpointSource | None = None
    runtime: RuntimeSource | None = None
    skills: list[str] | None = None  # default: the whole suite, in suite order
    trials: Trials = 20  # per cell, on init indices 0..trials-1 (the selection split)
    heldout_trials: Trials = 20  # on init indices 20..
    seeds: Seeds = Field(default_factory=lambda: [0])
    thresholds: Thresholds = Thresholds()
    batch_episodes: Trials = 100  # envs per lockstep call; smaller batches leave less idle tail per worker
    entries: list[Entry] = Field(min_length=1)
    _source: _Source = PrivateAttr(default_factory=lambda: _Source(where="<plan>"))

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
        for kind in {e.kind for e in self.entries if e.unique}:
            if sum(e.kind == kind for e in self.entries) > 1:
                raise ValueError(f"at most one `{kind}` entry per plan")
        for entry in self.entries:
            entry.check_plan(self)

    def __eq__(self, other: object) -> bool:  # the same plan wherever it was read from
        return isinstance(other, AuditPlan) and self.model_dump() == other.model_dump()

    __hash__ = None  # type: ignore[assignment]  # plans hold lists

    # where things are ---------------------------------------------------------
    @property
    def selection_indices(self) -> tuple[int, ...]:
        return tuple(SELECTION_SPLIT[: self.trials])

    def heldout_indices(self, trials: int | None = None) -> tuple[int, ...]:
        return tuple(HELDOUT_SPLIT[: trials or self.heldout_trials])

    def first(self, kind: str) -> Entry | None:
        return next((e for e in self.entries if e.kind == kind), None)

    def where(self, *loc: str | int) -> str:
        """'plan.yaml:12: `entries.3.target`' for a field of this plan (the line where the YAML has it)."""
        line = _yaml_line(self._source.node, loc) if self._source.node is not None else None
        at = f"{self._source.where}:{line}" if line else self._source.where
        return f"{at}: `{'.'.join(map(str, loc)) or '<plan>'}`"

    def entry_where(self, entry: Entry, *loc: str | int) -> str:
        index = next(i for i, e in enumerate(self.entries) if e is entry)
        return self.where("entries", index, *loc)


@cache
def _plan_model(version: int) -> type[AuditPlan]:
    """AuditPlan with its entries a discriminated union of every registered kind."""
    union = Annotated[Union[tuple(KINDS.values())], Field(discriminator="kind")]  # noqa: UP007
    return create_model("AuditPlan", __base__=AuditPlan, entries=(list[union], Field(min_length=1)))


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


def _fields_at(model: type[BaseModel] | None, loc: tuple) -> list[str]:
    """The field names a model accepts at `loc` (for "did you mean")."""
    for key in loc:
        if model is None:
            return []
        if isinstance(key, int):
            continue
        if key in KINDS and model is AuditPlan:
            model = KINDS[key]
            continue
        field = model.model_fields.get(str(key))
        if field is None:
            model = KINDS.get(str(key))
            continue
        ann = field.annotation
        model = next((a for a in getattr(ann, "__args__", (ann,)) if isinstance(a, type) and issubclass(a, BaseModel)),
                     None)
    return list(model.model_fields) if model is not None else []


def _format_errors(e: ValidationError, where: str, root: yaml.Node | None) -> str:
    lines = []
    for err in e.errors():
        loc = tuple(err["loc"])
        if len(loc) > 2 and loc[0] == "entries" and loc[2] in KINDS:
            kind = loc[2]
            loc = loc[:2] + loc[3:]  # drop pydantic's discriminator tag from the path
        else:
            kind = None
        field = ".".join(str(x) for x in loc) or "<plan>"
        line = _yaml_line(root, loc) if root is not None else None
        at = f"{where}:{line}" if line else where
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            known = _fields_at(KINDS[kind] if kind else AuditPlan, loc[2:-1] if kind else loc[:-1])
            close = closest(loc[-1], known)
            msg = f"unknown field `{loc[-1]}`" + (f"; did you mean `{close}`?" if close else
                                                  f"; known: {', '.join(known)}" if known else "")
        elif err["type"] == "union_tag_invalid":
            tag = str(err.get("ctx", {}).get("tag", ""))
            close = closest(tag, KINDS)
            msg = f"unknown entry kind {tag!r}" + (f"; did you mean {close!r}?" if close else "") + \
                f" (known: {', '.join(KINDS)})"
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
        load_plugins()
        plan = _plan_model(registry_version()).model_validate(data)
    except ValidationError as e:
        raise TvauditError(f"{where}: " + _format_errors(e, where, node)) from None
    plan._source = _Source(where=where, node=node)
    return plan


def plan_diff(old: Any, new: Any, path: str = "") -> list[str]:
    """What changed between two plans (their JSON dumps), one `field: old -> new` line per leaf."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [line for k in dict.fromkeys([*old, *new])
                for line in plan_diff(old.get(k, "<absent>"), new.get(k, "<absent>"), f"{path}.{k}" if path else k)]
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        return [line for i, (a, b) in enumerate(zip(old, new)) for line in plan_diff(a, b, f"{path}.{i}")]
    return [] if old == new else [f"`{path or '<plan>'}`: {_brief(old)} -> {_brief(new)}"]


def _brief(value: Any) -> str:
    text = value if isinstance(value, str) and value == "<absent>" else yaml.safe_dump(
        value, default_flow_style=True, width=10**6).strip().removesuffix("...").strip()
    return text if len(text) <= 120 else text[:117] + "..."


def read_yaml(path: str | Path, what: str = "the audit plan") -> tuple[Any, yaml.Node | None]:
    """A YAML file's value and its composed tree (for line numbers); unreadable, binary or invalid YAML is a
    TvauditError naming the file (and the line)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as e:
        raise TvauditError(f"{path}: cannot read {what} ({e.strerror or e})") from e
    except UnicodeDecodeError as e:
        raise TvauditError(f"{path}: not a text file (byte {e.start} is not UTF-8); {what} is YAML") from None
    try:
        return yaml.safe_load(text), yaml.compose(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark is not None else str(path)
        problem = getattr(e, "problem", None) or str(e)
        raise TvauditError(f"{at}: not valid YAML ({problem})") from None


def load_plan(path: str | Path) -> AuditPlan:
    """Read and validate a plan file; relative checkpoint paths are taken relative to it."""
    path = Path(path)
    data, node = read_yaml(path)
    return parse_plan(data, str(path), path.parent.resolve(), node)
