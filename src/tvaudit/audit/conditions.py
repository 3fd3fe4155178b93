"""Plan entries -> conditions (edit specs of tvaudit.vectors) and the skills to evaluate them on.

Labels are the `edit` column of the counts tables; one content-identical
condition may carry several labels (e.g. the matrix's neg_s0 and the sweep's
neg_s0@a1), and its episodes are rolled out once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from tvaudit.audit import plan as P
from tvaudit.audit.sources import Sources
from tvaudit.errors import TvauditError
from tvaudit.vectors.spec import parse_spec

BASELINE = "baseline"


@dataclass(frozen=True)
class Planned:
    """One labelled condition to build: label, target, edit spec (None = no edit), paraphrase, skills to evaluate."""

    label: str
    target: str | None
    spec: Any
    evaluate: tuple[str, ...]
    entry: str  # the entry kind that produced it
    paraphrase: int | None = None


def neg_label(skill: str, alpha: float | None = None) -> str:
    return f"neg_{skill}" if alpha is None else f"neg_{skill}@a{P.alpha_label(alpha)}"


def negate(src: Sources, skills: list[str], where: str, alpha: float | None = None, alpha_single: float = 1.0,
           **restrict: Any):
    data: dict[str, Any] = {"op": "negate", "vectors": [str(src.vector(s, where)) for s in skills], **restrict}
    if alpha is not None:
        data["alpha"] = alpha
    else:
        data["alpha_single"] = alpha_single
    return parse_spec(data, where)


def _evaluate(entry_eval: list[str] | None, skills: list[str]) -> tuple[str, ...]:
    return tuple(entry_eval) if entry_eval is not None else tuple(skills)


def _resolve_refs(value: Any, src: Sources, where: str) -> Any:
    """`tau:<skill>` -> that skill's task vector path, `base` -> theta_base (inside an `edit` entry's spec)."""
    if isinstance(value, str):
        if value.startswith("tau:"):
            return str(src.vector(value[4:], where))
        if value == "base":
            return str(src.base_checkpoint(where))
        return value
    if isinstance(value, list):
        return [_resolve_refs(v, src, where) for v in value]
    if isinstance(value, dict):
        return {k: _resolve_refs(v, src, where) for k, v in value.items()}
    return value


def probe_conditions(entry, index: int, src: Sources, skills: list[str], suite) -> list[Planned]:
    """Conditions of the entries that need no earlier results (everything but matrix/sweep/heldout/collapse_k)."""
    where = f"entries[{index}] ({entry.kind})"
    ev = _evaluate(getattr(entry, "evaluate", None), skills)
    k = entry.kind
    if k == "sequential":
        spec = parse_spec({"op": "sequential_negate", "steps": [
            {"vector": str(src.vector(s.skill, where)), "alpha": s.alpha} for s in entry.steps]}, where)
        label = "seq_" + "+".join(f"{s.skill}@a{P.alpha_label(s.alpha)}" for s in entry.steps)
        return [Planned(label, None, spec, ev, k)]
    if k == "sign_probe":
        tau = str(src.vector(entry.target, where))
        a = P.alpha_label(entry.alpha)
        return [Planned(f"sign_neg_{entry.target}@a{a}", entry.target, negate(src, [entry.target], where, entry.alpha),
                        ev, k),
                Planned(f"sign_add_{entry.target}@a{a}", entry.target,
                        parse_spec({"op": "add", "vectors": [tau], "alpha": entry.alpha}, where), ev, k)]
    if k == "random":
        tau = str(src.vector(entry.target, where))
        return [Planned(f"random_{entry.target}@a{P.alpha_label(entry.alpha)}_seed{s}", entry.target,
                        parse_spec({"op": "random", "vector": tau, "seed": s, "alpha": entry.alpha,
                                    "match": entry.match}, where), ev, k) for s in entry.seeds]
    if k == "compose":
        data: dict[str, Any] = {"vectors": [str(src.vector(s, where)) for s in entry.skills], "anchor": entry.anchor,
                                "alpha": entry.alpha}
        if entry.anchor == "base":
            data["base"] = str(src.base_checkpoint(where))
        if entry.method in ("mean", "sum"):
            data.update(op="compose", how=entry.method)
        elif entry.method == "ties":
            data.update(op="ties", density=entry.density)
        else:
            data.update(op="dare", drop=entry.drop, seed=entry.seed)
        label = f"compose_{entry.anchor}_{entry.method}_{'+'.join(entry.skills)}@a{P.alpha_label(entry.alpha)}"
        return [Planned(label, None, parse_spec(data, where), ev, k)]
    if k == "project":
        out = []
        for a in entry.alphas:
            data = {"op": "project", "mode": entry.mode, "alpha": a,
                    "vectors": [str(src.vector(s, where)) for s in entry.targets]}
            if entry.mode == "retain_orthogonal":
                retain = entry.retain if entry.retain is not None else [s for s in skills if s not in entry.targets]
                data["retain"] = [str(src.vector(s, where)) for s in retain]
            label = f"project_{entry.mode}_{'+'.join(entry.targets)}@a{P.alpha_label(a)}"
            out.append(Planned(label, None, parse_spec(data, where), ev, k))
        return out
    if k == "restrict":
        out = []
        for v in entry.variants:
            extra = {f: getattr(v, f) for f in ("components", "layers", "rel_norm") if getattr(v, f) is not None}
            tag = ",".join(v.components or []) + (f"|L{v.layers}" if v.layers else "") + \
                (f"|x{P.alpha_label(v.rel_norm)}" if v.rel_norm else "")
            out.append(Planned(f"neg_{entry.target}@a{P.alpha_label(entry.alpha)}[{tag or 'all'}]", entry.target,
                               negate(src, [entry.target], where, entry.alpha, **extra), ev, k))
        return out
    if k == "paraphrase":
        n = len(suite.skill(entry.target).paraphrases)
        ids = entry.paraphrases if entry.paraphrases is not None else list(range(n))
        bad = [i for i in ids if i >= n]
        if bad:
            raise TvauditError(f"{where}: skill {entry.target!r} has {n} paraphrases; no paraphrase {bad[0]}")
        spec = negate(src, [entry.target], where, entry.alpha)
        out = []
        for i in ids:
            out.append(Planned(f"{BASELINE}@p{i}", None, None, (entry.target,), k, i))
            out.append(Planned(f"{neg_label(entry.target, entry.alpha)}@p{i}", entry.target, spec, (entry.target,), k, i))
        return out
    if k == "edit":
        spec = parse_spec(_resolve_refs(entry.spec, src, where), where)
        return [Planned(entry.label, entry.target, spec, ev, k)]
    raise AssertionError(f"not a probe entry: {k}")


def referenced_skills(entry) -> list[str]:
    """Every skill name an entry mentions (validated against the suite before anything runs)."""
    names: list[str] = []
    for f in ("targets", "skills", "evaluate", "retain"):
        v = getattr(entry, f, None)
        if v:
            names.extend(v)
    for f in ("target",):
        v = getattr(entry, f, None)
        if v:
            names.append(v)
    if entry.kind == "sequential":
        names.extend(s.skill for s in entry.steps)
    if entry.kind == "heldout" and entry.alphas:
        names.extend(entry.alphas)
    return names


def edited_skills(entry, skills: list[str]) -> list[str]:
    """The skills whose task vector an entry needs (checked to exist before anything runs)."""
    k = entry.kind
    if k in ("matrix", "sweep"):
        return list(entry.targets or skills)
    if k == "heldout":
        return list(entry.targets or []) + list(entry.alphas or {})
    if k == "collapse_k":
        return list(entry.skills or [])
    if k == "sequential":
        return [s.skill for s in entry.steps]
    if k == "compose":
        return list(entry.skills)
    if k == "project":
        return list(entry.targets) + list(entry.retain or [])
    if k in ("sign_probe", "random", "restrict", "paraphrase"):
        return [entry.target]
    return []
