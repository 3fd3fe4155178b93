"""An experiment is one module: a toy entry kind, defined and registered here, with its typed summary section, its
counts table and its report section (a table and a figure), runs end to end."""

from typing import ClassVar, Literal

import pytest
from matplotlib.figure import Figure
from pydantic import BaseModel, ConfigDict, ValidationError

from audit.test_audit import SKILLS, expected_count, plan_dict, read_cells
from tvaudit.audit.kinds import KINDS, register, unregister
from tvaudit.audit.kinds.base import Entry, Planned, PositiveAlpha, neg_label
from tvaudit.audit.plan import parse_plan
from tvaudit.audit.runner import Audit, report_run
from tvaudit.errors import TvauditError
from tvaudit.report.sections import Section


class ToySection(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    target: str
    target_sr: dict[str, float]  # alpha -> the target's SR, percent


class ToyEntry(Entry):
    """Negate one target at two alphas; the second alpha is planned only once the first is stored and
    suppresses the target (a phase dependency); a counts table, a typed summary section and a report section."""

    kind: Literal["toy"] = "toy"
    target: str
    alphas: tuple[PositiveAlpha, PositiveAlpha] = (0.5, 1.0)
    section_model: ClassVar[type[BaseModel]] = ToySection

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
        return {"toy": ToySection(target=self.target, target_sr={str(p.spec.alpha): ctx.sr(p, self.target)
                                                                 for p in self.conditions(ctx)})}

    @classmethod
    def report_sections(cls, summary):
        toy = cls.read_section(summary)
        if toy is None:
            return []
        rows = [[a, f"{sr:.0f}"] for a, sr in toy.target_sr.items()]
        fig = Figure(figsize=(3, 2))
        fig.subplots().plot([float(a) for a in toy.target_sr], list(toy.target_sr.values()), marker="o")
        return [Section("Toy experiment", f"target {toy.target}", (("Target SR by alpha", (["alpha", "SR %"], rows)),),
                        (("toy_sr", fig, "Target SR by alpha"),))]


class BadToyEntry(ToyEntry):
    """Writes a section its model does not allow."""

    kind: Literal["bad_toy"] = "bad_toy"

    def summarize(self, ctx):
        return {"bad_toy": {"target": self.target, "target_sr": {}, "extra": 1}}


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
    expected = {"0.5": 10.0 * expected_count({"s1": 0.5}, "s1", sel), "2.0": 10.0 * expected_count({"s1": 2.0}, "s1", sel)}
    assert summary.section("toy") == {"target": "s1", "target_sr": expected}  # summary.json holds the model's JSON
    assert ToyEntry.read_section(summary) == ToySection(target="s1", target_sr=expected)  # read back typed
    report = (run / "report.md").read_text()
    assert "## Toy experiment" in report and "figures/toy_sr.png" in report
    assert (run / "figures" / "toy_sr.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Toy experiment" in (run / "index.html").read_text()
    # `tvaudit report` on the finished run renders the kind's section again, from summary.json alone
    (run / "report.md").unlink()
    report_run(run)
    assert "Target SR by alpha" in (run / "report.md").read_text()


def test_a_section_that_breaks_its_model_is_refused(tmp_path):
    register(BadToyEntry)
    try:
        d = plan_dict(tmp_path, entries=[{"kind": "matrix"}, {"kind": "bad_toy", "target": "s1"}])
        with pytest.raises(ValidationError, match="extra"):
            Audit(parse_plan(d), tmp_path / "run").run()
    finally:
        unregister("bad_toy")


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
