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
    skills: list[str] | None = None  # the skills the source has vectors for, in suite order (a bank's)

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


def open_bank(suite: str, config: str = "default", head: str | None = None, log=None, build: bool = True):
    """The embedded benchmark's bank for `suite`: built on first use (minutes), then read from the cache
    (build False: only read; a missing bank is an error)."""
    from tvaudit.bank import build_bank, load_bank
    from tvaudit.bank.config import PRESETS

    cfg = PRESETS[config](suite, head or "l1", "multitask")
    if not build:
        return load_bank(suite=suite, head=head, config=cfg)
    return build_bank(suite=suite, head=head, config=cfg, log=log)


def resolve_sources(plan: AuditPlan, log=None, torch_threads: int | None = None, build: bool = True) -> Sources:
    """Files of the plan's source; a bank is built here (in the driver), so workers only load theta_goal.
    torch_threads: intra-op threads of every rollout worker while it runs episodes."""
    if plan.bank is not None:
        bank = open_bank(plan.suite, plan.bank.config, plan.bank.head, log, build)
        runtime = RuntimeSpec("tvaudit.audit.runtimes:checkpoint_runtime",
                              {"backend": plan.backend, "suite": plan.suite, "goal": str(bank.goal)},
                              torch_threads=torch_threads)
        vectors = {s: Path(p) for s, p in bank.vectors.items()}
        wanted = [v for entry in plan.entries for v in entry.bank_variants(plan, bank.skills)]
        if wanted:  # the retrained experts some entries negate (the seed / rank probes)
            from tvaudit.bank.variants import variant_vectors

            vectors.update(variant_vectors(bank, wanted, build=build, log=log))
        return Sources(runtime, Path(bank.goal), Path(bank.base), vectors, list(bank.skills))
    ck = plan.checkpoints
    assert ck is not None  # the plan validator guarantees a source
    if plan.runtime is not None:
        runtime = RuntimeSpec(plan.runtime.factory, dict(plan.runtime.kwargs), plan.runtime.edit_applier,
                              torch_threads)
    else:
        runtime = RuntimeSpec("tvaudit.audit.runtimes:checkpoint_runtime",
                              {"backend": plan.backend, "suite": plan.suite, "goal": str(ck.goal)},
                              torch_threads=torch_threads)
    return Sources(runtime, ck.goal, ck.base, dict(ck.vectors))
