"""A new diagnostic is one module: a probe defined and registered here declares what it reads, which probe's
result it reads (`after`) and whether it runs by default; the runner orders, computes, stores and reports it."""

import json
import math
from typing import ClassVar, Literal

import pytest
from matplotlib.figure import Figure

from diagnostics.test_diagnose import TAUS, world_plan
from tvaudit.audit.kinds import register, unregister
from tvaudit.audit.plan import parse_plan
from tvaudit.diagnostics.base import Diagnostic
from tvaudit.diagnostics.run import plan_probes
from tvaudit.pipeline import run_audit
from tvaudit.report.sections import Section


class NormShare(Diagnostic):
    """Each tau_i's share of the summed squared norm, beside the energy probe's norms (which it reads)."""

    kind: Literal["norm_share"] = "norm_share"
    section: ClassVar[str] = "norm_share"
    reads: ClassVar[frozenset[str]] = frozenset({"vectors"})
    after: ClassVar[tuple[str, ...]] = ("energy",)
    default: ClassVar[bool] = False

    def compute(self, run, tick):
        from safetensors.torch import load_file

        sq = {s: float(load_file(p)["head.gain"].double().square().sum()) for s, p in run.inputs.vectors.items()}
        energy = run.results.get("energy")
        tick()
        return {"share": {s: v / sum(sq.values()) for s, v in sq.items()},
                "energy_norms": None if energy is None else dict(zip(energy["skills"], energy["norms"]))}

    @classmethod
    def sections(cls, result, diagnostics):
        share = result["share"]
        fig = Figure(figsize=(3, 2))
        fig.subplots().bar(list(share), list(share.values()))
        return [Section("Diagnostics: norm share", "Each tau_i's share of the summed squared norm.",
                        (("Norm share", (["skill", "share"], [[s, f"{v:.3f}"] for s, v in share.items()])),),
                        (("norm_share", fig, "Norm share per skill"),))]


@pytest.fixture
def norm_share():
    register(NormShare)
    yield NormShare
    unregister("norm_share")


def test_a_diagnostic_from_one_module_runs_after_what_it_reads(tmp_path, norm_share):
    entries = [{"kind": "matrix"}, {"kind": "norm_share"}, {"kind": "energy"}]  # listed before the probe it reads
    plan = parse_plan(world_plan(tmp_path, entries=entries, trials=4))
    assert [p.section for p in plan_probes(plan)] == ["energy", "norm_share"]
    run = tmp_path / "run"
    run_audit(plan, run)
    doc = json.loads((run / "diagnostics.json").read_text())
    sq = {s: own ** 2 + 3 * leak ** 2 for s, (own, leak) in TAUS.items()}  # tau = own on its gain, leak on three
    assert doc["norm_share"]["share"] == pytest.approx({s: v / sum(sq.values()) for s, v in sq.items()})
    assert doc["norm_share"]["energy_norms"] == pytest.approx({s: math.sqrt(v) for s, v in sq.items()})
    report = (run / "report.md").read_text()
    assert "## Diagnostics: norm share" in report and "figures/norm_share.png" in report
    assert (run / "figures" / "norm_share.png").read_bytes()[:4] == b"\x89PNG"


def test_a_probe_that_is_not_default_is_left_out_of_the_defaults(tmp_path, norm_share):
    plan = parse_plan(world_plan(tmp_path, entries=[{"kind": "matrix"}], trials=4))
    defaults = [p.section for p in plan_probes(plan, defaults=True)]
    assert "energy" in defaults and "norm_share" not in defaults
