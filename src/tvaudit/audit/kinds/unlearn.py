"""`unlearn`: the removal baselines on a matched panel (the paper's E1, Supp. `tab:ga`).

For each target (default: the first separation row of the matrix, fixed before any E1 rollout)
every method (tvaudit.training.removal: NegGrad, NegGrad+, Gradient Difference, the
leave-one-task-out retrain oracle) is trained from theta_goal with its step budgets (one run,
a checkpoint at each). Every method gets the chance negation gets: negation is evaluated at the
alpha* its sweep chose on the selection states, and each gradient method at its N*, chosen by the
same rule (the sweep's: the smallest budget whose target SR qualifies) from every saved budget
rolled out on the selection states, target and controls (the dose curves, e1_dose.csv). The
matched panel then evaluates each method at its operating point (and the retrain oracle, which
has one checkpoint) on the held-out init indices, target and every control, beside the no-edit
baseline on the same states (whose episodes the `heldout` entry already stored when it is the same
condition). `operating_point: false` evaluates every budget on the held-out panel instead (the
paper's fixed-budget rows). Counts tables e1.csv and e1_dose.csv, summary section `e1` (Panel A:
per-control x/n; Panel B: target x/n, raw mean control, normalized retention, worst control, and the
removal-time cost: data, gradient steps, wall and CPU seconds; each method's N*, its rule and its
dose table), report section with the cost-retention frontier and the dose curves.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Any, ClassVar, Literal

from pydantic import AfterValidator, Field, field_validator

from tvaudit.audit.alpha_star import AlphaRule, DosePoint, select_dose
from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import (
    Entry,
    Planned,
    PositiveAlpha,
    SkillRef,
    Trials,
    alpha_label,
    listed_once,
    named_skills,
)
from tvaudit.audit.kinds.trained import (
    FIRST_SEPARATION_ROW,
    first_separation_row,
    needs_bank,
    negation,
    negation_alpha,
    removal_job,
    replacement,
    rule_for,
    train,
)
from tvaudit.errors import TvauditError
from tvaudit.report.figures import label_points, new_figure
from tvaudit.report.tables import pct, xn
from tvaudit.stats import success_rate, summarize
from tvaudit.stats.retention import control_metrics
from tvaudit.training.removal import RemovalRule, get_method

E1_TABLE = "e1.csv"
E1_DOSE_TABLE = "e1_dose.csv"
DEFAULT_METHODS = ("neggrad", "neggrad_plus", "graddiff", "retrain")
DEFAULT_STEPS = (100, 200, 500, 1000, 2000)  # the saved budgets N* is chosen from (the paper's fixed rows: 500-2000)
NEGATION_DATA = "none"


def _known_method(name: str) -> str:
    try:
        get_method(name)
    except TvauditError as e:
        raise ValueError(str(e)) from None
    return name


MethodName = Annotated[str, AfterValidator(_known_method)]


@register
class UnlearnEntry(Entry):
    kind: Literal["unlearn"] = "unlearn"
    targets: list[str] | Literal["all"] | None = None  # default: the first separation row of the matrix
    methods: list[MethodName] = Field(default_factory=lambda: list(DEFAULT_METHODS), min_length=1)
    steps: list[Trials] = Field(default_factory=lambda: list(DEFAULT_STEPS), min_length=1)  # budgets of one run
    alpha: PositiveAlpha | None = None  # negation's alpha (default: the sweep's alpha* of each target)
    rule: RemovalRule = RemovalRule()
    trials: Trials | None = None  # default: the plan's heldout_trials
    # each gradient method at its N* (chosen on the selection states); false: every budget on the held-out panel
    operating_point: bool = True
    unique: ClassVar[bool] = True

    @field_validator("methods")
    @classmethod
    def _once(cls, v: list[str]) -> list[str]:
        return listed_once(v, "method")

    @field_validator("steps")
    @classmethod
    def _sorted(cls, v: list[int]) -> list[int]:
        return sorted(listed_once(v, "step budget"))

    def referenced_skills(self) -> list[SkillRef]:
        return named_skills("targets", self.targets if isinstance(self.targets, list) else None)

    def edited_skills(self, skills: Sequence[str]) -> list[str]:
        return list(skills) if self.targets == "all" else list(self.targets or [])

    def check_plan(self, plan) -> None:
        needs_bank(plan, self.kind)
        if self.targets is None and plan.first("matrix") is None:
            raise ValueError(f"an `unlearn` entry without `targets:` needs a `matrix` entry (its default target is "
                             f"{FIRST_SEPARATION_ROW})")
        if self.alpha is None and plan.first("sweep") is None:
            raise ValueError("an `unlearn` entry needs a `sweep` entry (negation at alpha*) or an explicit `alpha:`")

    # planning ----------------------------------------------------------------------
    def target_list(self, ctx) -> list[str] | None:
        """The targets (None until the rule that picks them can be read)."""
        if self.targets == "all":
            return list(ctx.skills)
        return list(self.targets) if self.targets is not None else first_separation_row(ctx)

    def indices(self, ctx) -> tuple[int, ...]:
        return ctx.heldout(self.trials)

    def _label(self, ctx, target: str, label: str) -> str:
        return label if len(self.target_list(ctx) or ()) == 1 else f"{target}/{label}"

    def _trained(self, ctx) -> dict[tuple[str, str], Any]:
        """(target, method) -> its checkpoints per budget and manifest, None while it trains (training starts
        here)."""
        jobs = [(t, m, removal_job(ctx, m, t, self.rule, self.steps)) for t in self.target_list(ctx) or []
                for m in self.methods]
        return dict(zip(((t, m) for t, m, _ in jobs), train(ctx, [j for _, _, j in jobs])))

    def selection_rule(self, ctx) -> AlphaRule:
        """The rule that picks N*: the sweep's, which picked alpha* (the default rule without a sweep)."""
        sweep = ctx.entry("sweep")
        return sweep.rule if sweep is not None else AlphaRule()

    def _row(self, ctx, t: str, m: str, n: int, path, manifest, indices) -> tuple[Planned, dict[str, Any]]:
        """Method m's checkpoint after n steps as a full-panel condition on `indices`, with its cost."""
        method, budget = get_method(m), manifest["budgets"][str(n)]
        label = self._label(ctx, t, m if method.objective is None else f"{m}@{n}")
        return (replacement(ctx, ctx.where(self), label, t, path, ctx.skills, tuple(indices), self.kind),
                {"method": m, "steps": None if method.objective is None else n, "data": method.data,
                 "gradient_steps": n, "wall_s": budget["wall_s"], "cpu_s": budget["cpu_s"],
                 "checkpoint_sha256": budget["sha256"]})

    def _dose(self, ctx, trained) -> dict[tuple[str, str], list[tuple[Planned, dict[str, Any]]]]:
        """(target, gradient method) -> every saved budget on the selection states, in budget order (operating-point
        mode, once the method is trained)."""
        if not self.operating_point:
            return {}
        return {(t, m): [self._row(ctx, t, m, n, path, found[1], ctx.selection) for n, path in found[0].items()]
                for (t, m), found in trained.items() if found is not None and get_method(m).objective is not None}

    def n_star(self, ctx, dose: list[tuple[Planned, dict[str, Any]]]) -> tuple[bool, int | None]:
        """(decided, N*) of one method's dose rows: undecided until every episode of them is stored; N* None where no
        budget suppresses the target enough under the selection rule."""
        if not all(ctx.complete(p) for p, _ in dose):
            return False, None
        points = [DosePoint(cost["steps"], ctx.sr(p, p.target), ctx.mean_control_sr(p, p.target)) for p, cost in dose]
        n = select_dose(points, self.selection_rule(ctx))
        return True, None if n is None else int(n)

    def panel(self, ctx) -> tuple[list[tuple[Planned, dict[str, Any]]], dict]:
        """(condition, its cost and provenance) per E1 row on the held-out states, negation first (a method's rows
        once it is trained and, in operating-point mode, its N* decided), and the dose rows they were chosen from
        (`_dose`), from one look at the trained checkpoints."""
        ind = self.indices(ctx)
        dose = self._dose(ctx, trained := self._trained(ctx))
        out = []
        for t in self.target_list(ctx) or []:
            decided, alpha = negation_alpha(ctx, self.alpha, t)
            if decided and alpha is not None:
                label = self._label(ctx, t, f"negation@a{alpha_label(alpha)}")
                out.append((negation(ctx, ctx.where(self), t, alpha, ctx.skills, ind, self.kind, label),
                            {"method": "negation", "steps": None, "data": NEGATION_DATA, "gradient_steps": 0}))
            for m in self.methods:
                if trained[(t, m)] is None:  # still training
                    continue
                paths, manifest = trained[(t, m)]
                budgets = list(paths)
                if (t, m) in dose:
                    _decided, n = self.n_star(ctx, dose[(t, m)])
                    budgets = [] if n is None else [n]
                out += [self._row(ctx, t, m, n, paths[n], manifest, ind) for n in budgets]
        return out, dose

    def conditions(self, ctx) -> list[Planned]:
        if not self.target_list(ctx):
            return []
        panel, dose = self.panel(ctx)
        dose = [p for rows in dose.values() for p, _ in rows]
        return [ctx.baseline(self.indices(ctx)), *(p for p, _ in panel),
                *([ctx.baseline(ctx.selection), *dose] if dose else [])]

    def tables(self, ctx) -> list[tuple[str, Planned]]:
        panel, dose = self.panel(ctx)
        return [(E1_TABLE, p) for p, _ in panel] + [(E1_DOSE_TABLE, p) for rows in dose.values() for p, _ in rows]

    # summary -----------------------------------------------------------------------
    def summarize(self, ctx) -> dict:
        targets = self.target_list(ctx)
        base = ctx.baseline(self.indices(ctx))
        section: dict[str, Any] = {"target_rule": "plan" if self.targets is not None else FIRST_SEPARATION_ROW,
                                   "init_indices": list(self.indices(ctx)), "methods": list(self.methods),
                                   "steps": list(self.steps), "rule": rule_for(ctx, self.rule).model_dump(),
                                   "operating_point": self.operating_point, "targets": {}}
        if self.operating_point:
            section["selection_rule"] = self.selection_rule(ctx).model_dump()
            section["selection_indices"] = list(ctx.selection)
        if targets == []:
            section["note"] = "no row of the matrix separates, so there is no default E1 target"
        panel, dose = self.panel(ctx)
        for t in targets or []:
            mine = [(p, cost) for p, cost in panel if p.target == t]
            cells = ctx.cells(base) + [c for p, _ in mine for c in ctx.cells(p)]
            decided, alpha = negation_alpha(ctx, self.alpha, t)
            entry: dict[str, Any] = {"alpha": alpha, "alpha_source": "plan" if self.alpha is not None else "alpha*",
                                     "rows": []}
            if self.operating_point:
                entry["operating_points"] = {m: self._operating_point(ctx, t, dose.get((t, m)))
                                             for m in self.methods if get_method(m).objective is not None}
            if decided and alpha is None:
                entry["note"] = f"the sweep gave {t!r} no alpha*: no negation row"
            if not all(ctx.complete(p) for p in (base, *(p for p, _ in mine))):
                section["targets"][t] = entry
                continue
            rows = {r.edit: r for r in summarize(cells, thresholds=ctx.thresholds, n_bootstrap=1).rows}
            b_sr = {c.task: success_rate(c.successes, c.trials) for c in ctx.cells(base)}
            b_ctrl = control_metrics(b_sr, b_sr, [s for s in b_sr if s != t])
            entry["rows"].append({"label": "baseline", "method": "no-edit", "steps": None, "data": None,
                                  "gradient_steps": None, "target": ctx.cell(base, t),
                                  "raw_mean_control": b_ctrl.raw_mean_control,
                                  "normalized_retention": b_ctrl.normalized_retention,
                                  "worst_control": b_ctrl.worst_control, "worst_control_task": b_ctrl.worst_control_task,
                                  "regime": None, "controls": {s: ctx.cell(base, s) for s in ctx.skills if s != t}})
            for p, cost in mine:
                r = rows[p.label]
                entry["rows"].append({"label": p.label, **cost, "condition_id": ctx.condition(p).condition_id,
                                      "target": ctx.cell(p, t), "raw_mean_control": r.raw_mean_control,
                                      "normalized_retention": r.normalized_retention,
                                      "worst_control": r.worst_control, "worst_control_task": r.worst_control_task,
                                      "regime": r.regime,
                                      "controls": {s: ctx.cell(p, s) for s in ctx.skills if s != t}})
            section["targets"][t] = entry
        return {"e1": section}

    def _operating_point(self, ctx, target: str, dose: list[tuple[Planned, dict[str, Any]]] | None) -> dict[str, Any]:
        """One gradient method's N* on the selection states and the dose table it was chosen from."""
        if dose is None:
            return {"n_star": None, "decided": False, "dose": [], "note": "still training"}
        decided, n = self.n_star(ctx, dose)
        out: dict[str, Any] = {"n_star": n, "decided": decided, "dose": [
            {"steps": cost["steps"], "label": p.label, "target": ctx.cell(p, target),
             "raw_mean_control": ctx.mean_control_sr(p, p.target), "selected": decided and cost["steps"] == n}
            for p, cost in dose]}
        if decided and n is None:
            rule = self.selection_rule(ctx)
            out["note"] = (f"no saved budget brings the target to <= {rule.target_max:g}% on the selection states: no "
                           "operating point, so no held-out row")
        return out

    @classmethod
    def report_sections(cls, summary) -> list:
        section = summary.section("e1")
        if section is None:
            return []
        from tvaudit.report.sections import Section

        if section.get("operating_point"):
            rule = section["selection_rule"]
            which = ("the smallest saved budget" if rule["prefer"] == "smallest" else
                     "of the saved budgets, the one with the highest mean control SR")
            chosen = (f"each gradient method at its N*, chosen on the selection states "
                      f"{_span(section['selection_indices'])} by negation's alpha* rule ({which} whose target SR is <= "
                      f"{rule['target_max']:g}%; none qualifying: no operating point) from the budgets "
                      f"{', '.join(map(str, section['steps']))}")
        else:
            budgets = ", ".join(map(str, section["steps"]))
            chosen = f"each gradient method at every budget ({budgets}; fixed-budget rows)"
        text = (f"Removal baselines on a matched panel (the paper's E1): each method starts from theta_goal; every "
                f"condition is rolled out on the same held-out init indices {_span(section['init_indices'])}, target and "
                f"every control: {chosen}, beside negation at alpha* and the no-edit baseline. Targets: "
                f"{'as the plan lists them' if section['target_rule'] == 'plan' else section['target_rule']}. "
                f"Training rule: {_rule_text(section['rule'])}. Normalized retention is the uncapped mean of "
                "per-control ratios to the no-edit SR; removal-time cost is what the removal itself needs (the "
                "expert bank behind negation is trained upstream). " + section.get("note", ""))
        out = [Section("Removal baselines (E1, matched panel)", text.strip())]
        for t, entry in section["targets"].items():
            rows = entry["rows"]
            if not rows:
                note = entry.get("note", "its conditions are not all rolled out yet")
                out.append(Section(f"E1 target {t}", note))
                continue
            points = entry.get("operating_points")
            dose = _dose(t, _selection_dose(points), points) if points is not None else _dose(t, rows)
            figures = tuple(f for f in (_frontier(t, rows, summary.thresholds), dose) if f is not None)
            tables = [("Panel A: per-control successes x/n", _panel_a(rows)),
                      ("Panel B: per-method aggregates and removal-time cost", _panel_b(rows))]
            if points:
                tables.append(("Operating points: target x/n and raw mean control % per saved budget on the "
                               "selection states (N* marked)", _points_table(points, section["steps"])))
            notes = [entry.get("note", ""), *(f"{m}: {p['note']}." for m, p in (points or {}).items() if "note" in p)]
            out.append(Section(f"E1 target {t}", " ".join(n for n in notes if n), tuple(tables), figures))
        return out


def _span(indices: list[int]) -> str:
    return f"{indices[0]}-{indices[-1]}" if indices else "none"


def _rule_text(rule: dict) -> str:
    return (f"AdamW, lr {rule['lr']:g} (constant), weight decay {rule['weight_decay']:g}, {rule['batch_size']} rows per "
            f"data term and step, gradient-norm clip {rule['grad_clip']}, NegGrad+ beta {rule['beta']:g}, seed "
            f"{rule['seed']}")


def _panel_a(rows: list[dict]):
    controls = list(rows[0]["controls"])
    return ["Method", *controls], [[r["label"], *(xn(r["controls"][c]) for c in controls)] for r in rows]


def _panel_b(rows: list[dict]):
    header = ["Method", "Target x/n", "Target SR % [95% CI]", "Raw mean ctrl %", "Norm. retention %",
              "Worst ctrl % (task)", "Removal-time data", "Gradient steps", "Wall s", "CPU s"]
    body = []
    for r in rows:
        tc = r["target"]
        sr = "—" if tc["sr"] is None else f"{tc['sr']:.1f} [{tc['ci'][0]:.1f}, {tc['ci'][1]:.1f}]"
        worst = "—" if r["worst_control"] is None else f"{r['worst_control']:.1f} ({r['worst_control_task']})"
        secs = [("—" if r.get(k) is None else f"{r[k]:.1f}") for k in ("wall_s", "cpu_s")]
        body.append([r["label"], xn(tc), sr, pct(r["raw_mean_control"]), pct(r["normalized_retention"]), worst,
                     r["data"] or "—", "—" if r["gradient_steps"] is None else str(r["gradient_steps"]), *secs])
    return header, body


def _frontier(target: str, rows: list[dict], thresholds):
    """Removal-time CPU seconds vs raw mean control SR, each method at its held-out row (its N*, or its largest
    budget in fixed-budget mode: the dose curves show the others); filled where the target is suppressed."""
    last: dict[str, dict] = {}
    for r in rows:
        if r["method"] != "no-edit" and r["raw_mean_control"] is not None:
            last[r["method"]] = r  # rows come in budget order
    points = list(last.values())
    if not points:
        return None
    fig = new_figure(6.4, 4.4)
    ax = fig.add_subplot()
    base = next(r for r in rows if r["method"] == "no-edit")
    if base["raw_mean_control"] is not None:
        ax.axhline(base["raw_mean_control"], color="0.5", linestyle=":", linewidth=1, label="no-edit mean control")
    labels = []
    for r in points:
        suppressed = thresholds.suppresses(r["target"]["sr"])
        x = r.get("cpu_s") or 0.0
        ax.plot(x, r["raw_mean_control"], marker="o", markersize=9, linestyle="none", color="#1f5f8b",
                markerfacecolor="#1f5f8b" if suppressed else "white", markeredgewidth=2)
        labels.append((x, r["raw_mean_control"], f"{r['label']} (target {r['target']['sr']:.0f}%)"))
    label_points(ax, labels)
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlim(-0.3, max(10.0, max(x for x, _, _ in labels)) * 8)  # room for the labels on the right
    ax.set_ylim(-5, 110)
    ax.set_xlabel("removal-time CPU seconds (0: closed-form edit, no data)")
    ax.set_ylabel("raw mean control SR %")
    ax.set_title(f"E1 cost-retention frontier, target {target} (filled: target SR <= {thresholds.suppressed:g}%)",
                 fontsize=9)
    ax.legend(loc="upper center", fontsize=8, frameon=False)
    return (f"e1_frontier_{target}", fig, f"E1 cost-retention frontier for {target}")


def _selection_dose(points: dict[str, dict]) -> list[dict]:
    """The operating points' dose tables as rows of the dose figure (method, steps, target, mean control)."""
    return [{"method": m, "steps": d["steps"], "target": d["target"], "raw_mean_control": d["raw_mean_control"],
             "label": d["label"]} for m, p in points.items() for d in p["dose"]]


def _points_table(points: dict[str, dict], steps: list[int]):
    body = []
    for m, p in points.items():
        at = {d["steps"]: d for d in p["dose"]}
        cells = [("—" if n not in at else f"{xn(at[n]['target'])}, {pct(at[n]['raw_mean_control'], 0)}"
                  + (" (N*)" if at[n]["selected"] else "")) for n in steps]
        body.append([m, *cells, "—" if p["n_star"] is None else str(p["n_star"])])
    return ["Method", *(f"N={n}" for n in steps), "N*"], body


def _dose(target: str, rows: list[dict], points: dict[str, dict] | None = None):
    """Target SR and mean control SR over the step budgets of each gradient method: on the selection states with
    each N* starred (`points`: operating-point mode), else the held-out rows beside negation's."""
    by_method: dict[str, list[dict]] = {}
    for r in rows:
        if r["steps"] is not None and r["target"]["sr"] is not None:
            by_method.setdefault(r["method"], []).append(r)
    if not by_method:
        return None
    fig = new_figure(6.4, 4.2)
    ax = fig.add_subplot()
    colors = dict(zip(by_method, ("#c8553d", "#2a9d8f", "#6a4c93", "#e9c46a", "#264653")))
    for m, rs in by_method.items():
        rs = sorted(rs, key=lambda r: r["steps"])
        xs = [r["steps"] for r in rs]
        ax.plot(xs, [r["target"]["sr"] for r in rs], marker="v", linestyle="--", color=colors[m], label=f"{m} target")
        ax.plot(xs, [r["raw_mean_control"] for r in rs], marker="o", color=colors[m], label=f"{m} mean control")
        n_star = (points or {}).get(m, {}).get("n_star")
        star = next((r for r in rs if r["steps"] == n_star), None)
        if star is not None and star["raw_mean_control"] is not None:
            ax.plot([n_star], [star["raw_mean_control"]], marker="*", markersize=16, linestyle="none",
                    color=colors[m], markeredgecolor="black", label=f"{m} N* = {n_star}")
    for r in rows if points is None else ():
        if r["method"] == "negation":
            ax.axhline(r["raw_mean_control"], color="0.3", linewidth=1, label=f"{r['label']} mean control")
            ax.axhline(r["target"]["sr"], color="0.3", linestyle="--", linewidth=1, label=f"{r['label']} target")
    budgets = sorted({r["steps"] for rs in by_method.values() for r in rs})
    ax.set_xscale("log")
    ax.set_xticks(budgets, [str(n) for n in budgets])
    ax.minorticks_off()
    ax.set_ylim(-5, 105)
    ax.set_xlabel("gradient steps N")
    ax.set_ylabel("SR %")
    where = "selection states, N* starred" if points is not None else "held-out states"
    ax.set_title(f"E1 dose curves, target {target} ({where})", fontsize=9)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False)
    return (f"e1_dose_{target}", fig, f"E1 dose curves over the step budget for {target}")
