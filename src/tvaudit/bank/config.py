"""What a bank is built from: BankConfig (the recipe, whose hash keys the bank), its presets and the fields
theta_base depends on.

A plan (`bank: {config: NAME}`) and `tvaudit bank build --config NAME` name a preset; resolve_config applies
the suite / head / goal overrides and checks every name against the Meta-World suites before anything trains.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.envs.metaworld_suites import NAIVE_PRETRAIN, PRETRAIN
from tvaudit.errors import TvauditError
from tvaudit.policies.embedded import PolicyConfig
from tvaudit.training.bc import Sampling
from tvaudit.training.dagger import Relabel

BANK_FORMAT = 6  # 2: DAgger keeps its best-measured round; 3: instruction embeddings encoded one text at a time;
# 4: reach experts aim the TCP (envs.metaworld_expert.TCP_AIMED), skill-balanced minibatches, DAgger relabels failed
# rollouts;
# 5: DAgger rollouts through the audit's episode runner, so the flow head's noise is drawn per episode (the flow
# banks change; the deterministic l1 and discrete banks are bitwise the same tensors as format 4's);
# 6: theta_base trains on the task-naive pretrain set by default (envs.metaworld_suites.NAIVE_PRETRAIN), and the
# manifest records its success on the suite (`base_success`)


class BankConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    suite: str = "mt10"
    policy: PolicyConfig = PolicyConfig()
    goal: Literal["multitask", "merged"] = "multitask"
    skills: tuple[str, ...] | None = None  # a subset of the suite (None: all of it)
    pretrain_skills: tuple[str, ...] | None = None  # None: the task-naive ones (metaworld_suites.NAIVE_PRETRAIN)
    init_seed: int = 42  # shared initialization of theta_base
    seed: int = 0  # demonstrations, minibatches, DAgger
    demo_sigma: float = Field(0.3, ge=0)
    pretrain_demos: int = Field(15, ge=1)  # successful episodes per pretrain task
    suite_demos: int = Field(30, ge=1)  # successful episodes per suite skill
    batch_size: int = Field(256, ge=1)
    sampling: Sampling = "skills"  # minibatch rows: uniform over skills, then rows ("rows": uniform over rows)
    base_steps: int = Field(3000, ge=1)
    base_lr: float = 1e-3
    goal_steps: int = Field(3000, ge=1)
    goal_lr: float = 5e-4
    expert_steps: int = Field(800, ge=1)
    expert_lr: float = 2e-3
    dagger_rounds: int = Field(2, ge=0)
    dagger_episodes: int = Field(40, ge=1)  # rollouts per skill per round
    dagger_relabel: Relabel = "failed"  # which rollouts join the data: only the "failed" ones, or "all"
    goal_dagger_steps: int = Field(1500, ge=1)
    expert_dagger_steps: int = Field(400, ge=1)
    lora_rank: int = Field(16, ge=1)
    lora_alpha: float = 32.0
    merge_scale: float = 1.0  # goal="merged": theta_base + merge_scale * sum_i tau_i

    @classmethod
    def tiny(cls, suite: str = "mt10", head: str = "l1", goal: str = "multitask") -> BankConfig:
        """A bank that builds in seconds on one core: two skills, a narrow net, a few steps.
        Its success rates mean nothing; its structure is the full bank's."""
        backend = MetaWorldBackend()
        return cls(suite=suite, policy=PolicyConfig(head=head, width=32, proprio_width=8, head_width=32, bins=256),
                   goal=goal, skills=tuple(backend.suite(suite).names[:2]),
                   pretrain_skills=("door-close", "reach-wall"),
                   pretrain_demos=1, suite_demos=1, batch_size=32, base_steps=20, goal_steps=20, expert_steps=20,
                   dagger_rounds=1, dagger_episodes=1, goal_dagger_steps=10, expert_dagger_steps=10, lora_rank=4,
                   lora_alpha=8.0)

    @classmethod
    def quick(cls, suite: str = "mt10", head: str = "l1", goal: str = "multitask") -> BankConfig:
        """The quick demo's bank: four skills, theta_base on twelve pretrain tasks, a narrow net and short
        training, no DAgger; it builds in minutes where the full bank takes a quarter hour and, unlike `tiny`,
        it learns (its goal and experts solve their skills' episodes)."""
        return cls(suite=suite, policy=PolicyConfig(head=head, width=128, depth=4, proprio_width=32, head_width=128),
                   goal=goal, skills=QUICK_SKILLS.get(suite), pretrain_skills=QUICK_PRETRAIN, pretrain_demos=3,
                   suite_demos=15, batch_size=128, base_steps=1000, goal_steps=600, expert_steps=200,
                   dagger_rounds=0, dagger_episodes=5, lora_rank=8, lora_alpha=16.0)

    def key(self) -> str:
        fields = {"format": BANK_FORMAT, **self.model_dump(mode="json")}
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:12]


# what theta_base depends on (with the pretrain tasks): banks that agree on these share one (`bank.build.Builder.base`)
BASE_FIELDS = ("policy", "init_seed", "seed", "demo_sigma", "pretrain_demos", "batch_size", "sampling", "base_steps",
               "base_lr")


def base_recipe(cfg: BankConfig) -> dict:
    fields = cfg.model_dump(mode="json")
    return {f: fields[f] for f in BASE_FIELDS}


def pretrain_tasks(cfg: BankConfig) -> list[str]:
    """theta_base's tasks: the config's, else the task-naive default."""
    return list(cfg.pretrain_skills or NAIVE_PRETRAIN)


def base_key(cfg: BankConfig, pretrain: list[str]) -> str:
    recipe = {"format": BANK_FORMAT, "pretrain": pretrain, **base_recipe(cfg)}
    return hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:12]


# the quick bank's skills per suite (None: the whole suite) and its theta_base tasks (a theta_base trained briefly on
# them does none of its four skills: the quick demo's theta_base row)
QUICK_SKILLS = {"mt10": ("reach", "door-open", "drawer-open", "button-press-topdown")}
QUICK_PRETRAIN = PRETRAIN[:12]

# the configs a plan (`bank: {config: NAME}`) and `tvaudit bank build --config NAME` can name:
# (suite, head, goal) -> config
PRESETS: dict[str, Callable[[str, str, str], BankConfig]] = {
    "default": lambda suite, head, goal: BankConfig(suite=suite, goal=goal, policy=PolicyConfig(head=head)),
    "quick": BankConfig.quick,
    "tiny": BankConfig.tiny,
}


def resolve_config(suite: str | None = None, head: str | None = None, config: BankConfig | None = None,
                   goal: str | None = None) -> BankConfig:
    """`config` (default BankConfig()) with any of suite / head / goal given here replacing its own; names checked."""
    fields = (config or BankConfig()).model_dump()
    fields.update({k: v for k, v in (("suite", suite), ("goal", goal)) if v is not None})
    if head is not None:
        fields["policy"]["head"] = head
    try:
        cfg = BankConfig.model_validate(fields)
    except ValidationError as e:
        problems = "; ".join(f"{'.'.join(map(str, err['loc']))}: {err['msg']} (got {err['input']!r})"
                             for err in e.errors())
        raise TvauditError(f"bad bank config: {problems}") from None
    backend = MetaWorldBackend()
    backend.suite(cfg.suite)
    if cfg.suite == "pretrain":
        raise TvauditError("the bank's suite cannot be 'pretrain' (theta_base is trained on it); choose one of: "
                           + ", ".join(n for n in backend.suites() if n != "pretrain"))
    for s in cfg.skills or ():
        backend.skill(cfg.suite, s)
    for s in cfg.pretrain_skills or ():
        backend.skill("pretrain", s)
    return cfg
