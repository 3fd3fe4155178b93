"""The MergeVLA LIBERO-Goal plan of docs/libero.md is a valid audit plan over the real suite's skill names."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from tvaudit.audit.plan import parse_plan
from tvaudit.audit.runtimes import served_runtime

DOC = Path(__file__).resolve().parents[2] / "docs" / "libero.md"
# the suite's task names in task order 0 (checked against LIBERO in test_libero_env.py)
GOAL_SKILLS = [
    "open_the_middle_drawer_of_the_cabinet", "put_the_bowl_on_the_stove", "put_the_wine_bottle_on_top_of_the_cabinet",
    "open_the_top_drawer_and_put_the_bowl_inside", "put_the_bowl_on_top_of_the_cabinet",
    "push_the_plate_to_the_front_of_the_stove", "put_the_cream_cheese_in_the_bowl", "turn_on_the_stove",
    "put_the_bowl_on_the_plate", "put_the_wine_bottle_on_the_rack",
]


def test_documented_plan_parses_and_names_every_goal_skill(tmp_path):
    section = DOC.read_text().split("## The paper's MergeVLA LIBERO-Goal matrix", 1)[1]
    block = re.search(r"```yaml\n(# The paper's MergeVLA.*?)```", section, re.S).group(1)
    plan = parse_plan(yaml.safe_load(block), "docs/libero.md", root=tmp_path)
    assert plan.suite == "libero_goal" and plan.trials == 20 and plan.heldout_trials == 20
    assert [e.kind for e in plan.entries] == ["matrix", "sweep", "heldout"] and plan.entries[0].alpha == 1.0
    assert list(plan.checkpoints.vectors) == GOAL_SKILLS
    assert plan.runtime.factory == f"tvaudit.audit.runtimes:{served_runtime.__name__}"
