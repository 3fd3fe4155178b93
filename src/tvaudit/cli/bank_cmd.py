"""`tvaudit bank build | eval | info`: the embedded model bank."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.table import Table

from tvaudit.cli.help import BANK
from tvaudit.cli.terminal import plain_table, print_legend, short_labels
from tvaudit.errors import TvauditError
from tvaudit.files import write_json

bank_app = typer.Typer(help="Build, evaluate and inspect the embedded Meta-World model bank.", no_args_is_help=True)

SuiteOpt = Annotated[str, typer.Option("--suite", help="Evaluated suite: mt10 or button.")]
HeadOpt = Annotated[str, typer.Option("--head", help="Action head: l1, discrete or flow.")]
GoalOpt = Annotated[str, typer.Option("--goal", help="theta_goal: multitask (fine-tune) or merged (base + sum of tau_i).")]
ConfigOpt = Annotated[str, typer.Option("--config", help="Bank recipe: default (the full bank), quick (four skills, "
                                                         "the quick demo's) or tiny (seconds; for tests).")]
DirOpt = Annotated[Optional[Path], typer.Option("--bank-dir", help="Use the bank in this directory instead.")]


def _config(suite: str, head: str, goal: str, config: str):
    from tvaudit.bank import resolve_config
    from tvaudit.bank.config import PRESETS

    if head not in ("l1", "discrete", "flow"):
        raise TvauditError(f"--head {head!r}: choose l1, discrete or flow")
    if goal not in ("multitask", "merged"):
        raise TvauditError(f"--goal {goal!r}: choose multitask or merged")
    if config not in PRESETS:
        raise TvauditError(f"--config {config!r}: choose {', '.join(PRESETS)}")
    return resolve_config(config=PRESETS[config](suite, head, goal))


def _bank(suite: str, head: str, goal: str, config: str, bank_dir: Path | None):
    from tvaudit.bank import load_bank, open_bank

    return open_bank(bank_dir) if bank_dir is not None else load_bank(config=_config(suite, head, goal, config))


def build(suite: SuiteOpt = "mt10", head: HeadOpt = "l1", goal: GoalOpt = "multitask", config: ConfigOpt = "default",
          force: Annotated[bool, typer.Option("--force", help="Rebuild even if the bank is cached.")] = False,
          workers: Annotated[Optional[int], typer.Option(
              "--workers", help="Processes for the experts and the goal (default: one per CPU; the bank is the same "
                                "for any number).")] = None) -> None:
    """Build theta_base, the LoRA experts, their task vectors and theta_goal (cached: a rebuild is a no-op)."""
    from tvaudit.bank import build_bank

    console = Console(stderr=True)
    bank = build_bank(config=_config(suite, head, goal, config), force=force, workers=workers,
                      log=lambda m: console.print(m, highlight=False, markup=False))
    console.print(f"bank ready ({bank.manifest['timing_s'].get('total', 0):.0f}s to build): {bank.root}", highlight=False)
    typer.echo(str(bank.root))


MODELS = ("goal", "base", "expert")
EVAL_LEGEND = ("x/n [95% Wilson interval, %]: no-edit successes of theta_goal, theta_base and each skill's expert on "
               "its own skill; mean: the mean rate over the skills")


def _cell(r, fold: str) -> str:
    """One model on one skill: x/n, its rate (fold "rate") and the Wilson interval in percent, on one line or, folded
    ("two lines"), the interval under x/n."""
    if r is None:
        return "-"
    if not r.trials:
        return "0/0"
    xn, ci = f"{r.successes}/{r.trials}", f"[{r.ci[0]:.0f}, {r.ci[1]:.0f}]"
    if fold == "rate":
        return f"{xn} {100 * r.successes / r.trials:.0f}% {ci}"
    return f"{xn} {ci}" if fold == "one line" else f"{xn}\n{ci}"


def _means(rows) -> list[str]:
    out = []
    for m in MODELS:
        rates = [r.successes / r.trials for r in rows if r.model == m and r.trials]
        out.append(f"{100 * sum(rates) / len(rates):.1f}%" if rates else "-")
    return out


def eval_table(rows, skills, title: str, width: int) -> tuple[Table, dict[str, str]]:
    """The no-edit table of `bank eval` (rows: `tvaudit.bank.EvalRow`s) and its skill labels, fitted to `width`
    columns the way the audit summary is. In order, the first that fits: x/n, rate and interval per model with the
    full skill names; the same without the rate (x/n says it); distinct abbreviations of the names, which the
    legend resolves; the interval under x/n. Nothing is wrapped by the console or cut with an ellipsis."""
    by = {(r.model, r.skill): r for r in rows}

    def table(labels: dict[str, str], fold: str) -> Table:
        body = [[labels[s], *(_cell(by.get((m, s)), fold) for m in MODELS)] for s in skills]
        out = plain_table((["skill", *MODELS], [*body, ["mean", *_means(rows)]]), title)
        out.show_lines = fold == "two lines"  # a blank line between the two-line rows
        return out

    def wide(t: Table) -> int:
        return Console(width=10**4).measure(t).maximum

    full = {s: s for s in skills}
    for fold in ("rate", "one line"):
        if wide(t := table(full, fold)) <= width:
            return t, full
    for fold in ("one line", "two lines"):
        room = width - wide(table({s: "" for s in skills}, fold)) + len("skill")
        labels = short_labels(skills, max(room, 4))
        if wide(t := table(labels, fold)) <= width or fold == "two lines":
            return t, labels
    raise AssertionError("unreachable")


def print_eval(rows, skills, title: str, console: Console) -> None:
    """`eval_table` at the console's width, the legend of any abbreviated skill and of the cells."""
    table, labels = eval_table(rows, skills, title, console.width)
    console.print(table)
    print_legend(labels, console)
    console.print(EVAL_LEGEND, highlight=False, markup=False, style="dim")


def naive_line(rows) -> str:
    """Whether theta_base is task-naive on these rows: the skills where its SR is above the suppression threshold."""
    from tvaudit.stats import Thresholds, success_rate

    above = [r.skill for r in rows if r.model == "base" and r.trials
             and not Thresholds().suppresses(success_rate(r.successes, r.trials))]
    limit = f"{Thresholds().suppressed:g}%"
    return (f"theta_base is NOT task-naive on: {', '.join(above)} (above {limit}); an audit shows b_base beside their "
            "rows"
            if above else f"theta_base is task-naive here: at or below {limit} on every skill")


def evaluate(suite: SuiteOpt = "mt10", head: HeadOpt = "l1", goal: GoalOpt = "multitask", config: ConfigOpt = "default",
             bank_dir: DirOpt = None,
             indices: Annotated[str, typer.Option("--indices", help="Init indices a-b (inclusive); default the selection split.")] = "0-19",
             json_out: Annotated[Optional[Path], typer.Option("--json", help="Also write the rows as JSON here.")] = None) -> None:
    """No-edit success table with 95% Wilson intervals: goal and base on every skill, each expert on its own."""
    from tvaudit.bank import evaluate_bank

    try:
        lo, hi = (int(x) for x in indices.split("-"))
    except ValueError:
        raise TvauditError(f"--indices {indices!r}: give a range like 0-19") from None
    if lo < 0 or hi < lo:
        raise TvauditError(f"--indices {indices!r}: need 0 <= a <= b")
    if json_out is not None and json_out.exists():
        raise TvauditError(f"{json_out} already exists; remove it or choose another --json path")
    bank = _bank(suite, head, goal, config, bank_dir)
    rows = evaluate_bank(bank, range(lo, hi + 1), log=lambda m: Console(stderr=True).print(m, highlight=False, markup=False))
    console = Console()
    print_eval(rows, bank.skills, f"{bank.root.name}: init indices {lo}-{hi}, max {rows[0].max_steps} steps", console)
    console.print(naive_line(rows), highlight=False)
    if json_out is not None:
        write_json(json_out, [{**r.__dict__, "rate": r.rate} for r in rows])


def info(suite: SuiteOpt = "mt10", head: HeadOpt = "l1", goal: GoalOpt = "multitask", config: ConfigOpt = "default",
         bank_dir: DirOpt = None) -> None:
    """Where the bank is, what it holds, how it was built."""
    bank = _bank(suite, head, goal, config, bank_dir)
    m = bank.manifest
    console = Console()
    console.print(f"[bold]{bank.root}[/]", highlight=False)
    console.print(f"suite {bank.config.suite} ({len(bank.skills)} skills, max {m['max_steps']} steps), head {bank.config.policy.head}, "
                  f"goal {bank.config.goal}, init seed {m['seeds']['init_seed']}, seed {m['seeds']['seed']}", highlight=False)
    console.print(f"base:  {bank.base}\ngoal:  {bank.goal}", highlight=False)
    table = Table("skill", "expert (PEFT adapter)", "tau_i", "DAgger rollout success", title_justify="left")
    for skill in bank.skills:
        rates = m["dagger_success"].get(f"expert/{skill}", [])
        table.add_row(skill, str(bank.experts[skill].relative_to(bank.root)), str(bank.vectors[skill].relative_to(bank.root)),
                      " -> ".join(f"{r[skill]:.2f}" for r in rates))
    console.print(table)
    if "base_success" in m:
        naive = ", ".join(f"{s} {x}/{n}" for s, (x, n) in m["base_success"].items())
        flagged = m["base_not_naive"]
        console.print(f"theta_base on the suite (init indices 0-19): {naive}; "
                      + (f"NOT task-naive on {', '.join(flagged)}" if flagged else "task-naive on every skill"),
                      highlight=False)
    console.print("build time: " + ", ".join(f"{k} {v:.0f}s" for k, v in m["timing_s"].items() if "/" not in k), highlight=False)
    console.print("versions: " + ", ".join(f"{k} {v}" for k, v in m["versions"].items()), highlight=False)


def register(app: typer.Typer) -> None:
    bank_app.command("build")(build)
    bank_app.command("eval")(evaluate)
    bank_app.command("info")(info)
    app.add_typer(bank_app, name="bank", rich_help_panel=BANK)
