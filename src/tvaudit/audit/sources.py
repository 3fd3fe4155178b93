"""Where a plan's theta_goal, theta_base and tau_i come from, resolved to files."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tvaudit.audit.plan import AuditPlan
from tvaudit.errors import TvauditError
from tvaudit.rollout.runtime import RuntimeSpec


@dataclass(frozen=True)
class Sources:
    runtime: RuntimeSpec
    goal: Path | None
    base: Path | None
    vectors: dict[str, Path]

    def vector(self, skill: str, where: str) -> Path:
        if skill not in self.vectors:
            raise TvauditError(f"{where}: no task vector for skill {skill!r} (have: {', '.join(self.vectors) or 'none'})")
        return self.vectors[skill]

    def base_checkpoint(self, where: str) -> Path:
        if self.base is None:
            raise TvauditError(f"{where}: needs theta_base; give `checkpoints: {{base: ...}}` or use a bank")
        return self.base

    def files(self) -> list[Path]:
        return [p for p in (self.goal, self.base, *self.vectors.values()) if p is not None]


def open_bank(suite: str, config: str = "default", head: str | None = None):
    """The embedded benchmark's bank for `suite` (built on first use, cached in tvaudit.paths.cache_dir())."""
    try:
        from tvaudit.bank import BankConfig, build_bank
    except ImportError as e:
        raise TvauditError(f"the model bank (tvaudit.bank) is not available ({e})") from e
    cfg = BankConfig.tiny() if config == "tiny" else BankConfig()
    return build_bank(suite, head=head, config=cfg)


def resolve_sources(plan: AuditPlan) -> Sources:
    if plan.bank is not None:
        bank = open_bank(plan.suite, plan.bank.config, plan.bank.head)
        runtime = RuntimeSpec("tvaudit.audit.runtimes:bank_runtime",
                              {"backend": plan.backend, "suite": plan.suite, "config": plan.bank.config,
                               "head": plan.bank.head})
        return Sources(runtime, Path(bank.goal), Path(bank.base), {s: Path(p) for s, p in bank.vectors.items()})
    ck = plan.checkpoints
    assert ck is not None  # the plan validator guarantees a source
    if plan.runtime is not None:
        runtime = RuntimeSpec(plan.runtime.factory, dict(plan.runtime.kwargs), plan.runtime.edit_applier)
    else:
        runtime = RuntimeSpec("tvaudit.audit.runtimes:checkpoint_runtime",
                              {"backend": plan.backend, "suite": plan.suite, "goal": str(ck.goal)})
    return Sources(runtime, ck.goal, ck.base, dict(ck.vectors))
