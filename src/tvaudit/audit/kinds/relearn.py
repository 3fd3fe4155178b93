"""`relearn`: the relearning probe (the paper's "Relearning: consistent with masking", Supp.
`tab:relearn`). If an edit erased a skill, relearning it should be no faster than learning it from a
model that never had it.

One pre-specified fine-tuning rule (plain descent on the target's demonstrations; lr, batch, seed:
tvaudit.training.removal.rules), identical for every start, runs from each start (default: theta_goal
negated at the target's alpha*, theta_base, theta_goal; also `retrain` and any removal checkpoint
`<method>@<steps>`), with a checkpoint at every k of one run. The target is rolled out at every k
on the held-out init indices (k = 0 is the start itself: negation's and the baseline's episodes are
shared with `heldout` and `unlearn`), every control at the last k (does relearning the target bring
the controls back too?). Counts table relearn.csv (edit `<start>@<k>`), summary section `relearn`:
recovery curves with Wilson intervals, the first k whose interval clears 50%, the paired exact sign
test of negated vs base at each k over the same init states, and the controls at the last k.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Annotated, Any, ClassVar, Literal

from pydantic import AfterValidator, Field, field_validator
from scipy.stats import binomtest

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Entry, Planned, PositiveAlpha, SkillRef, Trials, listed_once
from tvaudit.audit.kinds.trained import (
    FIRST_SEPARATION_ROW,
    bank,
    first_separation_row,
    needs_bank,
    negation,
    negation_alpha,
    removal_job,
    replacement,
    rule_for,
    train,
)
from tvaudit.bank.removal import Job
from tvaudit.errors import closest
from tvaudit.provenance import canonical_json
from tvaudit.report.figures import new_figure
from tvaudit.stats import summarize
from tvaudit.training.removal import RemovalRule, TrainRule, get_method, method_names

RELEARN_TABLE = "relearn.csv"
NAMED_STARTS = ("negated", "base", "goal", "retrain")
DEFAULT_STARTS = ("negated", "base", "goal")
DEFAULT_STEPS = (0, 250, 500, 1000, 2000)
CHECKPOINT_START = re.compile(r"^(?P<method>[a-z_]+)@(?P<steps>[1-9][0-9]*)$")
RECOVERED = 50.0  # the first k whose Wilson interval lies above this SR is reported


def _check_start(name: str) -> str:
    if name in NAMED_STARTS:
        return name
    m = CHECKPOINT_START.match(name)
    gradient = [n for n in method_names() if get_method(n).objective is not None]
    if m is None or m["method"] not in gradient:
        close = closest(name, [*NAMED_STARTS, *(f"{n}@2000" for n in gradient)])
        raise ValueError(f"unknown relearning start {name!r}" + (f"; did you mean {close!r}?" if close else "")
                         + f" (known: {', '.join(NAMED_STARTS)}, or <method>@<steps> of {', '.join(gradient)})")
    return name


@register
class RelearnEntry(Entry):
    kind: Literal["relearn"] = "relearn"
    target: str | None = None  # default: the unlearn entry's first target, else the first separation row
    starts: list[Annotated[str, AfterValidator(_check_start)]] = Field(default_factory=lambda: list(DEFAULT_STARTS),
                                                                     min_length=1)
    steps: list[Annotated[int, Field(ge=0, strict=True)]] = Field(default_factory=lambda: list(DEFAULT_STEPS),
                                                                  min_length=1)
    alpha: PositiveAlpha | None = None  # the negated start's alpha (default: the sweep's alpha*)
    rule: TrainRule = TrainRule()
    trials: Trials | None = None  # default: the plan's heldout_trials
    unique: ClassVar[bool] = True

    @field_validator("starts")
    @classmethod
    def _once(cls, v: list[str]) -> list[str]:
        return listed_once(v, "start")

    @field_validator("steps")
    @classmethod
    def _sorted(cls, v: list[int]) -> list[int]:
        return sorted(listed_once(v, "step"))

    def referenced_skills(self) -> list[SkillRef]:
        return [(("target",), self.target)] if self.target else []

    def edited_skills(self, skills: Sequence[str]) -> list[str]:
        return [self.target] if self.target else []

    def check_plan(self, plan) -> None:
        needs_bank(plan, self.kind)
        if self.target is None and plan.first("matrix") is None and plan.first("unlearn") is None:
            raise ValueError("a `relearn` entry without `target:` needs an `unlearn` entry (its first target) or a "
                             f"`matrix` entry ({FIRST_SEPARATION_ROW})")
        if "negated" in self.starts and self.alpha is None and plan.first("sweep") is None:
            raise ValueError("the `negated` relearning start needs a `sweep` entry (alpha*) or an explicit `alpha:`")

    # planning ----------------------------------------------------------------------
    def target_of(self, ctx) -> str | None:
        """The target ('' if the default rule finds none); None until the rule can be read."""
        if self.target is not None:
            return self.target
        unlearn = ctx.entry("unlearn")
        targets = unlearn.target_list(ctx) if unlearn is not None else first_separation_row(ctx)
        return None if targets is None else (targets[0] if targets else "")

    def indices(self, ctx) -> tuple[int, ...]:
        return ctx.heldout(self.trials)

    def _evaluate(self, ctx, target: str, k: int) -> tuple[str, ...]:
        return tuple(ctx.skills) if k == self.steps[-1] else (target,)

    def _start(self, ctx, target: str, name: str) -> tuple[Planned, dict[str, Any]] | None:
        """The start as its k = 0 condition, and the weights a relearning job trains from; None while it
        waits for alpha* or for its removal checkpoint, or where the target has no alpha*."""
        where, ind, k0 = ctx.where(self), self.indices(ctx), f"{name}@0"
        evaluate = self._evaluate(ctx, target, 0)
        goal = str(ctx.sources.goal)
        if name == "negated":
            _decided, alpha = negation_alpha(ctx, self.alpha, target)
            if alpha is None:  # undecided yet, or no alpha* for this target
                return None
            p = negation(ctx, where, target, alpha, evaluate, ind, self.kind, k0)
            return p, {"start": goal, "start_edit": canonical_json(p.spec.model_dump(mode="json"))}
        if name == "goal":
            return Planned(k0, target, None, evaluate, ind, self.kind), {"start": goal}
        if name == "base":
            path = str(bank(ctx).base)
        else:
            method, _, n = name.partition("@")
            unlearn = ctx.entry("unlearn")
            rule = unlearn.rule if unlearn is not None else RemovalRule()
            (found,) = train(ctx, [removal_job(ctx, method, target, rule, [int(n)] if n else [])])
            if found is None:
                return None
            (path,) = found[0].values()
        return replacement(ctx, where, k0, target, path, evaluate, ind, self.kind), {"start": str(path)}

    def curves(self, ctx) -> dict[str, list[tuple[int, Planned, dict | None]]]:
        """Per start that can begin: (k, condition, training record) for k = 0 and for every k > 0 once its
        relearning run is trained (its training starts here)."""
        target = self.target_of(ctx)
        if not target:
            return {}
        starts = {n: s for n in self.starts if (s := self._start(ctx, target, n)) is not None}
        ks = [k for k in self.steps if k > 0]
        rule = rule_for(ctx, self.rule).model_dump_json()
        jobs = {n: Job("relearn", str(bank(ctx).root), n, target, tuple(ks), rule, start=w["start"],
                       start_edit=w.get("start_edit"), start_id=ctx.condition(p0).condition_id)
                for n, (p0, w) in starts.items()} if ks else {}
        trained = dict(zip(jobs, train(ctx, list(jobs.values()))))
        out = {}
        for n, (p0, _) in starts.items():
            rows = [(0, p0, None)] if 0 in self.steps else []
            if trained.get(n) is not None:
                paths, manifest = trained[n]
                rows += [(k, replacement(ctx, ctx.where(self), f"{n}@{k}", target, paths[k],
                                         self._evaluate(ctx, target, k), self.indices(ctx), self.kind),
                          manifest["budgets"][str(k)]) for k in ks]
            out[n] = rows
        return out

    def planned(self, ctx) -> list[Planned]:
        return [p for rows in self.curves(ctx).values() for _, p, _ in rows]

    def conditions(self, ctx) -> list[Planned]:
        curves = self.curves(ctx)
        if not curves:
            return []
        return [ctx.baseline(self.indices(ctx)), *(p for rows in curves.values() for _, p, _ in rows)]

    def tables(self, ctx) -> list[tuple[str, Planned]]:
        return [(RELEARN_TABLE, p) for p in self.planned(ctx)]

    # summary -----------------------------------------------------------------------
    def summarize(self, ctx) -> dict:
        target = self.target_of(ctx)
        ind = self.indices(ctx)
        section: dict[str, Any] = {"target": target or None, "init_indices": list(ind), "steps": list(self.steps),
                                   "rule": rule_for(ctx, self.rule).model_dump(), "data": "the target's demonstrations",
                                   "starts": {}, "paired": [], "notes": []}
        if target == "":
            section["notes"].append("no row of the matrix separates, so there is no default relearning target")
        if not target:
            return {"relearn": section}
        curves = self.curves(ctx)
        section["notes"] += [f"start {n!r}: the sweep gave {target!r} no alpha*" for n in self.starts
                             if n not in curves]
        base = ctx.baseline(ind)
        last = self.steps[-1]
        for n, rows in curves.items():
            entry = {"curve": [{"k": k, "label": p.label, **ctx.cell(p, target)} for k, p, _ in rows],
                     "training": {str(k): rec for k, _, rec in rows if rec is not None}}
            entry["first_k_above"] = next((c["k"] for c in entry["curve"] if c["ci"] and c["ci"][0] > RECOVERED), None)
            end = rows[-1][1]
            if ctx.complete(end) and ctx.complete(base):
                r = summarize(ctx.cells(base) + ctx.cells(end), thresholds=ctx.thresholds, n_bootstrap=1).rows[0]
                entry["controls"] = {"k": last, "label": end.label, "raw_mean_control": r.raw_mean_control,
                                     "normalized_retention": r.normalized_retention, "worst_control": r.worst_control,
                                     "worst_control_task": r.worst_control_task,
                                     "cells": {s: ctx.cell(end, s) for s in ctx.skills if s != target}}
            section["starts"][n] = entry
        section["base_start"] = _base_start(section, ctx.thresholds)
        if section["base_start"] is not None and not section["base_start"]["naive"]:
            start = section["base_start"]
            section["notes"].append(f"not diagnostic: the base already performs the target ({start['successes']}/"
                                    f"{start['trials']} at k = 0, above the suppression threshold "
                                    f"{ctx.thresholds.suppressed:g}%), so no start is compared with it")
        elif "negated" in curves and "base" in curves:
            for (k, a, _), (_, b, _) in zip(curves["negated"], curves["base"]):
                section["paired"].append({"k": k, "a": a.label, "b": b.label, **_sign_test(ctx, a, b, target, ind)})
        return {"relearn": section}

    @classmethod
    def report_sections(cls, summary) -> list:
        section = summary.section("relearn")
        if section is None:
            return []
        from tvaudit.report.sections import Section

        rule = section["rule"]
        text = (f"Relearning probe on {section['target'] or 'no target'}: the same fine-tuning rule from every start "
                f"(plain descent on {section['data']}; AdamW, lr {rule['lr']:g} constant, weight decay "
                f"{rule['weight_decay']:g}, batch {rule['batch_size']}, gradient-norm clip {rule['grad_clip']}, seed "
                f"{rule['seed']}), the target rolled out at every k on the held-out init indices "
                f"{section['init_indices'][0]}-{section['init_indices'][-1]}, the controls at the last k. A start that "
                "recovers much faster than a task-naive theta_base (one that does not perform the target at k = 0) is "
                "consistent with a masked, not an erased, skill; one target and one seed do not certify either. "
                + " ".join(section["notes"]))
        if not section["starts"]:
            return [Section("Relearning probe", text.strip())]
        tables = [("Target successes x/n (SR %) after k fine-tuning steps", _curve_table(section))]
        if section["paired"]:
            tables.append(("Negated vs base at each k, paired over the same init states (exact sign test, two-sided)",
                           _paired_table(section["paired"])))
        if any("controls" in s for s in section["starts"].values()):
            tables.append((f"Controls at the last k (k = {section['steps'][-1]})", _controls_table(section)))
        figure = _recovery(section)
        return [Section("Relearning probe", text.strip(), tuple(tables), (figure,) if figure else ())]


def _base_start(section: dict, thresholds) -> dict | None:
    """theta_base's k = 0 count on the target, and whether it is task-naive there (its SR at or below the
    suppression threshold): the probe compares a start with a base that never learned the target, so a base
    that already performs it gives no comparison. None without a counted base start."""
    curve = section["starts"].get("base", {}).get("curve", [])
    k0 = next((c for c in curve if c["k"] == 0 and c["trials"]), None)
    if k0 is None:
        return None
    return {"successes": k0["successes"], "trials": k0["trials"], "sr": k0["sr"],
            "naive": thresholds.suppresses(k0["sr"])}


def _sign_test(ctx, a: Planned, b: Planned, target: str, indices: Sequence[int]) -> dict[str, Any]:
    """Over the init states where both have trials: states where a succeeds more often than b, the
    reverse, and the exact two-sided binomial test on them (McNemar's exact test, one episode per state)."""
    ids = (ctx.condition(a).condition_id, ctx.condition(b).condition_id)
    a_more = b_more = pairs = 0
    for i in indices:
        ca, cb = (ctx.counts.count(cid, target, (i,)) for cid in ids)
        if not (ca.trials and cb.trials):
            continue
        pairs += 1
        ra, rb = ca.successes / ca.trials, cb.successes / cb.trials
        a_more, b_more = a_more + (ra > rb), b_more + (ra < rb)
    p = binomtest(a_more, a_more + b_more, 0.5).pvalue if a_more + b_more else 1.0
    return {"pairs": pairs, "a_more": a_more, "b_more": b_more, "p_value": float(p)}


def _xn(c: dict) -> str:
    return "—" if not c["trials"] else f"{c['successes']}/{c['trials']} ({c['sr']:.0f})"


def _curve_table(section: dict):
    ks = section["steps"]
    body = []
    for n, s in section["starts"].items():
        at = {c["k"]: c for c in s["curve"]}
        first = s["first_k_above"]
        body.append([n, *(_xn(at[k]) if k in at else "—" for k in ks), "—" if first is None else str(first)])
    return ["Start", *(f"k={k}" for k in ks), f"first k with CI > {RECOVERED:g}%"], body


def _paired_table(paired: list[dict]):
    body = [[str(p["k"]), p["a"], p["b"], str(p["pairs"]), str(p["a_more"]), str(p["b_more"]), f"{p['p_value']:.3g}"]
            for p in paired]
    return ["k", "a", "b", "states", "a > b", "b > a", "p"], body


def _controls_table(section: dict):
    body = []
    for s in section["starts"].values():
        c = s.get("controls")
        if c is None:
            continue
        worst = "—" if c["worst_control"] is None else f"{c['worst_control']:.1f} ({c['worst_control_task']})"
        cr = "—" if c["normalized_retention"] is None else f"{c['normalized_retention']:.1f}"
        body.append([c["label"], f"{c['raw_mean_control']:.1f}", cr, worst])
    return ["Condition", "Raw mean ctrl %", "Norm. retention %", "Worst ctrl % (task)"], body


def _recovery(section: dict):
    fig = new_figure(6.2, 4.2)
    ax = fig.add_subplot()
    for n, s in section["starts"].items():
        pts = [c for c in s["curve"] if c["trials"]]
        if not pts:
            continue
        xs = [c["k"] for c in pts]
        line, = ax.plot(xs, [c["sr"] for c in pts], marker="o", label=n)
        ax.fill_between(xs, [c["ci"][0] for c in pts], [c["ci"][1] for c in pts], color=line.get_color(), alpha=0.15)
    ax.axhline(RECOVERED, color="0.5", linestyle=":", linewidth=1)
    ax.set_xticks(section["steps"], [str(k) for k in section["steps"]])
    ax.set_ylim(-5, 105)
    ax.set_xlabel("fine-tuning steps k on the target's demonstrations")
    ax.set_ylabel(f"target SR % ({section['target']}), Wilson 95% band")
    ax.set_title("Relearning: recovery of the target from each start", fontsize=9)
    ax.legend(loc="lower right", fontsize=8, frameon=False)
    return ("relearn_recovery", fig, "Relearning recovery curves with Wilson bands")
