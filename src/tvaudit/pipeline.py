"""The whole audit of one plan, as the CLI runs it and a Python caller can: check, audit, diagnose, report.

    run_audit(plan, run_dir)   what `tvaudit audit plan.yaml` does, without the terminal

Above the audit and the diagnostics (it calls both), below the CLI. Every check comes before the first
rollout, the diagnostics' included (a bad layer or component fails before anything runs); the report
is written once, with every section, after the diagnostics.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from tvaudit.audit.plan import AuditPlan
from tvaudit.audit.runner import Audit, check_executor, report_run
from tvaudit.diagnostics.run import Diagnose, Progress, check_before_audit
from tvaudit.report import load_summary
from tvaudit.rollout.engine import Progress as RolloutProgress
from tvaudit.stats import Summary


def default_executor(plan: AuditPlan) -> str:
    """The audit is simulator-bound and its episodes independent, so one process per core (the results are
    the same on every executor); a custom runtime's policy may be one served process."""
    return "local" if plan.runtime is not None else "process"


def run_audit(plan: AuditPlan, run_dir: str | Path, executor: str | None = None, workers: int | None = None,
              address: str | None = None, torch_threads: int | None = 1, extend: bool = False,
              on_progress: Callable[[str, RolloutProgress], None] | None = None,
              on_diagnose: Progress | None = None, log: Callable[[str], None] | None = None) -> Summary:
    """Roll out what the run directory lacks, compute the plan's diagnostics, write the report; the summary as
    summary.json holds it (with its `diagnostics` section). Rerunning resumes; see Audit and Diagnose."""
    run_dir = Path(run_dir)
    executor = executor or default_executor(plan)
    check_executor(executor, workers)
    diagnosed = check_before_audit(plan, log)
    audit = Audit(plan, run_dir, executor, workers, address, on_progress=on_progress, report=not diagnosed, log=log,
                  torch_threads=torch_threads, extend=extend)
    summary = audit.run()
    if not diagnosed:
        return summary
    Diagnose(run_dir, defaults=False, on_progress=on_diagnose, log=log).run()
    report_run(run_dir)
    return load_summary(run_dir)[0]
