"""The demo's diagnostics: every probe is in its plan, and its edit paths are conditions of their own
(VLM-only), so the demo's cells.csv, sweep.csv and heldout.csv cannot change."""

from pathlib import Path

from tvaudit.audit.context import Binder, Context
from tvaudit.audit.counts import CountsView
from tvaudit.audit.sources import Sources
from tvaudit.cli.audit_cmd import demo_plan
from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.rollout.runtime import RuntimeSpec


def test_the_demo_plan_runs_every_probe_and_its_paths_share_no_condition(tmp_path):
    plan = demo_plan(False)
    kinds = [e.kind for e in plan.entries]
    for k in ("alignment", "calibration", "cka", "sharpness", "interference", "action_agreement", "energy", "path"):
        assert k in kinds
    suite = MetaWorldBackend().suite("mt10")
    vectors = {}
    for s in suite.names:  # stand-in files: condition ids hash the bytes of the inputs
        vectors[s] = tmp_path / f"{s}.safetensors"
        vectors[s].write_bytes(s.encode())
    sources = Sources(RuntimeSpec("unused:factory"), Path("goal"), None, vectors, suite.names)
    ctx = Context(plan, sources, suite, tuple(suite.names), CountsView((), plan.seeds), Binder("sha256:goal"))
    path, sweep, matrix = (plan.first(k) for k in ("path", "sweep", "matrix"))
    path_ids = {ctx.condition(p).condition_id for p in path.conditions(ctx)}
    others = {ctx.condition(p).condition_id for p in matrix.rows(ctx)}
    others |= {ctx.condition(sweep.point(ctx, t, a, ctx.skills)).condition_id for t in suite.names for a in sweep.alphas}
    assert len(path_ids) == 5 * 2 * 3 and not path_ids & others
    assert len(path.conditions(ctx)[0].indices) == 10
