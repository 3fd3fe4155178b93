"""An experiment is one module: a toy entry kind, defined and registered here, runs end to end."""

from typing import Literal

import pytest

from audit.test_audit import SKILLS, expected_count, plan_dict, read_cells
from tvaudit.audit.kinds import KINDS, register, unregister
from tvaudit.audit.kinds.base import Entry, Planned, PositiveAlpha, neg_label
from tvaudit.audit.plan import parse_plan
from tvaudit.audit.runner import Audit, report_run
from tvaudit.errors import TvauditError
from tvaudit.report.sections import Section


class ToyEntry(Entry):
    """Negate one target at two alphas; the second alpha is planned only once the first is stored and
    suppresses the target (a phase dependency); a counts table, a summary section and a report section."""

    kind: Literal["toy"] = "toy"
    target: str
    alphas: tuple[PositiveAlpha, PositiveAlpha] = (0.5, 1.0)

    def referenced_skills(self):
        return [(("target",), self.target)]

    def edited_skills(self, skills):
        return [self.target]

    def _at(self, ctx, alpha):
        return Planned(f"toy_{neg_label(self.target, alpha)}", self.target,
                       ctx.negate([self.target], ctx.where(self), alpha), ctx.skills, ctx.selection, self.kind)

    def conditions(self, ctx):
        first = self._at(ctx, self.alphas[0])
        if not ctx.complete(first):
            return [first]
        return [first] + ([self._at(ctx, self.alphas[1])] if ctx.sr(first, self.target) > 50 else [])

    def tables(self, ctx):
        return [("toy.csv", p) for p in self.conditions(ctx)]

    def summarize(self, ctx):
        return {"toy": {"target": self.target,
                        "target_sr": {str(p.spec.alpha): ctx.sr(p, self.target) for p in self.conditions(ctx)}}}

    @classmethod
    def report_sections(cls, summary):
        toy = summary.section("toy")
        if toy is None:
            return []
        rows = [[a, f"{sr:.0f}"] for a, sr in toy["target_sr"].items()]
        return [Section("Toy experiment", f"target {toy['target']}", (("Target SR by alpha", (["alpha", "SR %"], rows)),))]


@pytest.fixture
def toy_kind():
    register(ToyEntry)
    yield ToyEntry
    unregister("toy")


def test_a_kind_registered_from_one_file_runs_end_to_end(tmp_path, toy_kind):
    run = tmp_path / "run"
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}, {"kind": "toy", "target": "s1", "alphas": [0.5, 2.0]}])
    summary = Audit(parse_plan(d), run).run()
    sel = range(10)
    toy = read_cells(run / "toy.csv")
    # s1 resists alpha 0.5 (by hand: its gain only drops by 0.15), so the second alpha was planned and rolled out
    assert expected_count({"s1": 0.5}, "s1", sel) > 5
    for a in (0.5, 2.0):
        for s in SKILLS:
            assert toy[(f"toy_neg_s1@a{a:g}", s)] == (expected_count({"s1": a}, s, sel), 10)
    assert toy[("baseline", "s1")] == (expected_count({}, "s1", sel), 10)
    assert summary.section("toy")["target_sr"] == {"0.5": 10.0 * expected_count({"s1": 0.5}, "s1", sel),
                                                    "2.0": 10.0 * expected_count({"s1": 2.0}, "s1", sel)}
    assert "## Toy experiment" in (run / "report.md").read_text()
    assert "Toy experiment" in (run / "index.html").read_text()
    # `tvaudit report` on the finished run renders the kind's section again, from summary.json alone
    (run / "report.md").unlink()
    report_run(run)
    assert "Target SR by alpha" in (run / "report.md").read_text()


def test_an_unregistered_kind_is_a_plan_error_with_a_suggestion(tmp_path):
    assert "toy" not in KINDS
    with pytest.raises(TvauditError, match=r"unknown entry kind 'matrx'; did you mean 'matrix'\?"):
        parse_plan(plan_dict(tmp_path, entries=[{"kind": "matrx"}]))
    with pytest.raises(TvauditError, match=r"unknown field `alpha`; did you mean `alphas`\?"):
        parse_plan(plan_dict(tmp_path, entries=[{"kind": "sweep", "alpha": [0.5]}]))


def test_registering_a_kind_twice_under_one_name_is_refused(toy_kind):
    class Other(ToyEntry):
        kind: Literal["toy"] = "toy"

    with pytest.raises(TypeError, match="registered twice"):
        register(Other)
