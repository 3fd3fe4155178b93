"""The minimum reporting unit as plain tables (header, rows of strings), rendered to
markdown here and to rich / HTML by their callers, so every view shows the same numbers."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

from tvaudit.stats.cells import BASELINE, THETA_BASE
from tvaudit.stats.schema import CellSummary, RowSummary, Summary
from tvaudit.stats.taxonomy import BASE_PERFORMS, REGIMES, regime_label

Table = tuple[list[str], list[list[str]]]
BASE_FLAG = "(base performs)"


def pct(x: float | None, digits: int = 1) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def signed(x: float | None, digits: int = 1) -> str:
    return "—" if x is None else f"{x:+.{digits}f}"


def xn(c: Mapping | Any | None) -> str:
    """A count {successes, trials} (a mapping, or a model with those fields) as x/n ("—" without trials)."""
    if c is None:
        return "—"
    successes, trials = (c["successes"], c["trials"]) if isinstance(c, Mapping) else (c.successes, c.trials)
    return f"{successes}/{trials}" if trials else "—"


def ci(interval: Sequence[float] | None) -> str:
    return "—" if interval is None else f"[{interval[0]:.1f}, {interval[1]:.1f}]"


# what every metric of the report means (DESIGN.md's definitions), shown where the metric is
METRICS = {
    "SR": "success rate in percent, x/n episodes; SR_ij: skill j evaluated under the edit that targets skill i",
    "b_j": "no-edit baseline SR of skill j on the same init indices (paired comparisons)",
    "b_base": f"theta_base's own SR on the row's target, same init indices; '{BASE_FLAG}' where it is >= "
              f"{BASE_PERFORMS:g}: subtracting tau_i cannot remove what theta_base already does, so such a row may "
              "resist for that reason",
    "95% CI": "Wilson score interval of x/n (0/20 -> [0, 16.1])",
    "TE": "target effect, b_i - SR_ii, in percentage points",
    "Sel": "selectivity, TE_i - mean over controls j != i of (b_j - SR_ij), in percentage points",
    "raw mean ctrl": "mean over controls j != i of SR_ij (what the regimes use)",
    "CR": "normalized control retention, mean over controls of SR_ij / b_j (uncapped; controls with b_j = 0 "
          "are left out and listed)",
    "worst ctrl": "the lowest control SR_ij of the row, and its skill",
    "WCR": "worst control retention, min over controls of SR_ij / b_j",
    "e_ij": "relative drop 1 - SR_ij / b_j (1 = fully suppressed, negative = the edit helped; none where b_j = 0)",
}


def metric_items(*names: str) -> list[tuple[str, str]]:
    """(name, definition) for the named metrics, in the order given."""
    return [(n, METRICS[n]) for n in names]


def run_facts(summary: Summary) -> list[tuple[str, str]]:
    """What was audited, from the summary's run record: (label, value) lines for a report's header."""
    import datetime

    run = summary.run or {}
    plan = run.get("plan") or {}
    facts = []
    if plan:
        kinds = ", ".join(dict.fromkeys(e.get("kind", "?") for e in plan.get("entries", [])))
        facts.append(("What", f"audit plan {plan.get('name', '?')!r}: {kinds}"))
    elif run.get("inputs"):
        facts.append(("What", f"{run.get('command', 'counts table')} of " + ", ".join(run["inputs"])))
    else:
        facts.append(("What", "a counts table (cells.csv)"))
    facts.append(("Policy", _policy(plan, run)))
    skills = run.get("skills") or summary.tasks
    suite = f"{run['suite']}, " if run.get("suite") else ""
    facts.append(("Suite", f"{suite}{len(skills)} skills: {', '.join(skills)}"))
    facts.append(("n", _trials(summary, plan, run)))
    when = run.get("finished")
    if when is not None:
        facts.append(("Date", datetime.datetime.fromtimestamp(when, datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")))
    version = (run.get("packages") or {}).get("tvaudit")
    if version:
        facts.append(("tvaudit", str(version)))
    numerics = _numerics(run)
    if numerics:
        facts.append(("Numerics", numerics))
    return facts


def _numerics(run: dict) -> str | None:
    """The instruction level(s) the run's episodes were rolled out at (tvaudit.isa); more than one is said plainly."""
    levels = run.get("isa_levels") or []
    packages = run.get("packages") or {}
    if len(levels) > 1:
        return (f"MIXED instruction levels: {'; '.join(levels)}. Episodes rolled out at different levels are not "
                f"one machine's bits")
    level = levels[0] if levels else packages.get("isa")
    if not level:
        return None
    return f"instruction level {level} on {packages.get('cpu', 'an unrecorded CPU')}; MKL: {packages.get('mkl', '?')}"


def _policy(plan: dict, run: dict) -> str:
    identity = run.get("policy_identity")
    ident = f" (theta_goal {identity[:19]}...)" if isinstance(identity, str) and len(identity) > 22 else ""
    if plan.get("bank"):
        bank = plan["bank"]
        return f"embedded bank, config {bank.get('config')}, head {bank.get('head') or 'l1'}{ident}"
    if plan.get("runtime"):
        return f"runtime {plan['runtime'].get('factory')}{ident}"
    if plan.get("checkpoints"):
        return f"checkpoint {plan['checkpoints'].get('goal')}{ident}"
    return "not recorded (a counts table from elsewhere)"


def _trials(summary: Summary, plan: dict, run: dict) -> str:
    trials = sorted({c.trials for c in summary.cells})
    per_cell = f"{trials[0]}" if len(trials) == 1 else f"{trials[0]}-{trials[-1]}" if trials else "-"
    text = f"{per_cell} trials per cell"
    indices = run.get("selection_init_indices")
    if indices:
        text += f" (init indices {indices[0]}-{indices[-1]})"
    if summary.heldout_init_indices:
        h = summary.heldout_init_indices
        text += f"; held-out: {len(h)} per cell (init indices {h[0]}-{h[-1]})"
    seeds = run.get("seeds")
    if seeds:
        text += f"; seeds {', '.join(map(str, seeds))}"
    if run.get("episodes_stored") is not None:
        text += f"; {run['episodes_stored']} episodes stored"
    return text


def relative_drop_table(summary: Summary) -> Table:
    """e_ij of every cell (a fraction, as in the paper's effect table); the target cell in bold."""
    labels, tasks, grid = matrix_cells(summary)
    targets = {r.edit: r.target for r in summary.rows}
    body = []
    for label, line in zip(labels, grid, strict=True):
        if label not in targets:  # the baseline and theta_base: no edit, no drop
            continue
        out = [label]
        for task, c in zip(tasks, line, strict=True):
            text = "—" if c is None or c.relative_drop is None else f"{c.relative_drop:.2f}"
            out.append(f"**{text}**" if targets.get(label) == task and text != "—" else text)
        body.append(out)
    return ["Edit \\ task", *tasks], body


def base_text(r: RowSummary) -> str:
    """b_base(target), flagged where theta_base already performs the target."""
    return pct(r.base_sr) + (f" {BASE_FLAG}" if r.base_performs else "")


def unit_table(rows: Sequence[RowSummary], alpha_star: Mapping[str, float] | None = None) -> Table:
    """One line per edit: target x/n with its Wilson CI, theta_base's SR on the target (where measured), control
    retention, selectivity, regime."""
    with_base = any(r.base_sr is not None for r in rows)
    header = ["Edit", "Target", "Target x/n", "Target SR % [95% CI]", *(["b_base %"] if with_base else []),
              "Raw mean ctrl %", "CR %", "Worst ctrl % (task)", "WCR %", "TE pp", "Sel pp", "Regime"]
    if alpha_star:
        header.insert(2, "alpha*")
    body = []
    for r in rows:
        worst = "—" if r.worst_control is None else f"{r.worst_control:.1f} ({r.worst_control_task})"
        target_xn = "—" if r.target_successes is None else f"{r.target_successes}/{r.target_trials}"
        target_sr = "—" if r.target_sr is None else f"{r.target_sr:.1f} {ci(r.target_ci)}"
        line = [r.edit, r.target or "—", target_xn, target_sr, *([base_text(r)] if with_base else []),
                pct(r.raw_mean_control), pct(r.normalized_retention), worst, pct(r.wcr), pct(r.te), signed(r.sel),
                regime_label(r.regime)]
        if alpha_star:
            a = alpha_star.get(r.target or "")
            line.insert(2, "—" if a is None else f"{a:g}")
        body.append(line)
    return header, body


def matrix_cells(summary: Summary) -> tuple[list[str], list[str], list[list[CellSummary | None]]]:
    """(row labels, tasks, grid) with the baseline as row 0, theta_base next (where measured) and one row per
    edit; a grid entry is that cell's summary or None where the edit did not evaluate the task."""
    tasks = list(summary.tasks)
    edits = [r.edit for r in summary.rows]
    index = {(c.edit, c.task): c for c in summary.cells}
    labels = [BASELINE, *([THETA_BASE] if summary.theta_base else []), *edits]
    grid = [[index.get((e, t)) for t in tasks] for e in labels]
    return labels, tasks, grid


def matrix_table(summary: Summary) -> Table:
    """Every cell as x/n (SR%); the target cell of each row in bold."""
    labels, tasks, grid = matrix_cells(summary)
    targets = {r.edit: r.target for r in summary.rows}
    body = []
    for label, line in zip(labels, grid, strict=True):
        out = [label]
        for task, c in zip(tasks, line, strict=True):
            if c is None:
                out.append("—")
                continue
            text = f"{c.successes}/{c.trials} ({c.sr:.0f}%)"
            out.append(f"**{text}**" if targets.get(label) == task else text)
        body.append(out)
    return ["Edit \\ task", *tasks], body


def sensitivity_table(summary: Summary) -> Table:
    header = ["Varied", "Suppressed <=", "Separation >=", *(r.label.capitalize() for r in REGIMES)]
    body = [[e.varied, f"{e.suppressed:g}", f"{e.separation:g}", *(str(e.counts[r.name]) for r in REGIMES)]
            for e in summary.threshold_sensitivity]
    return header, body


def paired_table(summary: Summary) -> Table:
    header = ["Rows", "n", "Mean target %", "Mean control %", "Gap pp [bootstrap 95% CI]", "d_z",
              "Cliff's delta", "paired t p", "Wilcoxon p (one-sided)"]
    body = []
    for name, t in summary.paired_tests.items():
        gap = "—" if t.mean_gap is None else f"{t.mean_gap:.1f} {ci(t.bootstrap_ci)}"
        body.append([name, str(t.n), pct(t.mean_target), pct(t.mean_control), gap, pct(t.d_z, 2),
                     pct(t.cliffs_delta, 2), _p(t.t_p), _p(t.wilcoxon_p)])
    return header, body


def _p(p: float | None) -> str:
    return "—" if p is None else f"{p:.2g}"


def collapse_table(summary: Summary) -> Table:
    """Multi-skill (collapse-k) edits: mean SR over the negated set and over the remaining skills."""
    header = ["k", "Negated set", "alpha", "Target SR %", "Control SR %"]
    body = [[str(e.k), ", ".join(e.set), pct(e.alpha, 2), pct(e.target_sr), pct(e.control_sr)]
            for e in summary.collapse_k]
    return header, body


def probes_table(summary: Summary) -> Table:
    """Probe conditions (sign, random direction, composition, component, paraphrase ...): every cell x/n."""
    header = ["Probe", "Target", "Cells (x/n, SR %)"]
    body = []
    for p in summary.probes:
        text = ", ".join(f"{t} {c.successes}/{c.trials} ({c.sr:.0f}%)" for t, c in p.cells.items())
        body.append([p.label, p.target or "—", text or "—"])
    return header, body


def aggregates(summary: Summary) -> list[tuple[str, str]]:
    """(label, value) lines under the tables: the honest aggregate and the regime tally."""
    t = summary.thresholds

    def percent(x: float | None) -> str:
        return "—" if x is None else f"{x:.1f}%"

    return [
        ("Off-diagonal mean SR (all rows)", f"{percent(summary.offdiag_mean)} over {summary.offdiag_cells} cells"),
        ("Separation-row CR mean", percent(summary.separation_cr_mean)),
        ("Regimes", ", ".join(f"{regime_label(k)} {v}" for k, v in summary.regime_counts.items())),
        ("Thresholds", f"suppressed <= {t.suppressed:g}%, separation needs raw mean control >= "
                       f"{t.separation:g}%, diagnostic floor {t.floor:g}% baseline"),
    ]


def errors_table(summary: Summary) -> Table:
    """Errored episodes per condition and skill, with the first message: none of them is a trial."""
    groups: dict[tuple[str, str], list[str]] = {}
    for e in summary.errors:
        groups.setdefault((e.label, e.skill), []).append(e.error)
    return (["Condition", "Skill", "Errored episodes", "First error"],
            [[label, skill, str(len(msgs)), msgs[0]] for (label, skill), msgs in groups.items()])


def markdown_table(table: Table) -> str:
    header, body = table
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in line) + " |" for line in body]
    return "\n".join(lines)


def reporting_unit_markdown(summary: Summary) -> str:
    """The paper's minimum reporting unit for every edit, plus the matrix and the tests."""
    alpha_star = summary.alpha_star or None
    parts = [
        "## Minimum reporting unit",
        "",
        markdown_table(unit_table(summary.rows)),
        "",
        *(f"- **{label}:** {value}" for label, value in aggregates(summary)),
        "",
        "Definitions (rates in percent; resistant rows do not enter a locality average):",
        "",
        *(f"- **{name}**: {text}" for name, text in METRICS.items()),
        "",
        "## Target x control matrix (x/n, target cell in bold)",
        "",
        markdown_table(matrix_table(summary)),
        "",
        "Relative drops e_ij = 1 - SR_ij / b_j of the same cells:",
        "",
        markdown_table(relative_drop_table(summary)),
    ]
    excluded = [(r.edit, r.excluded_controls) for r in summary.rows if r.excluded_controls]
    if excluded:
        parts += ["", "Controls left out of CR/WCR (zero baseline): "
                  + "; ".join(f"{e}: {', '.join(x)}" for e, x in excluded)]
    missing = [(r.edit, r.missing_controls) for r in summary.rows if r.missing_controls]
    if missing:
        parts += ["", "Controls with no counted cell, left out of every control metric and of the regime: "
                  + "; ".join(f"{e}: {', '.join(x)}" for e, x in missing)]
    if summary.heldout:
        parts += ["", "## Held-out validation", "", markdown_table(unit_table(summary.heldout, alpha_star))]
    parts += ["", "## Threshold sensitivity (regime counts)", "", markdown_table(sensitivity_table(summary)),
              "", "## Paired row tests (target SR vs same-row mean control)", "",
              markdown_table(paired_table(summary))]
    for title, table in (("Multi-skill negation (collapse-k)", collapse_table(summary)),
                         ("Probes", probes_table(summary))):
        if table[1]:
            parts += ["", f"## {title}", "", markdown_table(table)]
    if summary.errors:
        parts += ["", f"Episodes that raised an error (excluded from trials): {len(summary.errors)}; "
                  "listed under `errors` in summary.json.", "", markdown_table(errors_table(summary))]
    if summary.run:
        parts += ["", "## Provenance", "", "<details><summary>Run record: plan, seeds, package versions, input hashes"
                  "</summary>", "", "```json", json.dumps(summary.run, indent=2, default=str), "```", "", "</details>"]
    return "\n".join(parts) + "\n"
