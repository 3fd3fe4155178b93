"""The `path` entry kind: both edit paths rolled out by the engine, counted against the
independent closed loop of the point-mass world, and their selective points by hand."""

import pytest

from audit.test_audit import SKILLS, expected_count, plan_dict, read_cells
from tvaudit.audit.kinds.path import seeded_pairs
from tvaudit.audit.plan import parse_plan
from tvaudit.audit.runner import Audit
from tvaudit.errors import TvauditError


@pytest.mark.slow
def test_paths_are_rolled_out_counted_and_their_selective_points_found(tmp_path):
    pairs = [["s0", "s3"], ["s2", "s1"]]
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}, {"kind": "path", "pairs": pairs, "betas": [0, 0.5, 1.0]}])
    run = tmp_path / "run"
    summary = Audit(parse_plan(d), run).run()
    sel = range(10)
    table = read_cells(run / "paths.csv")
    section = summary.section("paths")
    assert section["rule"] == "given" and section["pairs"] == pairs and section["betas"] == [0.0, 0.5, 1.0]
    for (a, b), result in zip(pairs, section["results"], strict=True):
        assert table[("baseline", a)] == (expected_count({}, a, sel), 10)
        for beta in (0.5, 1.0):
            negation, composition = {a: beta}, {a: -beta, b: -beta}  # composition adds: theta + beta (tau_a + tau_b)
            for s in (a, b):
                assert table[(f"path_neg_{a}@b{beta:g}", s)] == (expected_count(negation, s, sel), 10)
                assert table[(f"path_add_{a}+{b}@b{beta:g}", s)] == (expected_count(composition, s, sel), 10)
        for path, edit in (("negation", lambda beta: {a: beta}), ("composition", lambda beta: {a: -beta, b: -beta})):
            flags = []
            for point in result[path]["points"]:
                sr_a = 10.0 * expected_count(edit(point["beta"]) if point["beta"] else {}, a, sel)
                sr_b = 10.0 * expected_count(edit(point["beta"]) if point["beta"] else {}, b, sel)
                assert (point["a"]["sr"], point["b"]["sr"]) == (sr_a, sr_b)
                flags.append(sr_a <= 20 and sr_b >= 40)
                assert point["selective"] is flags[-1]
            assert result[path]["selective"] is any(flags)
    # s0 / s3 under -beta tau_s0 (leak 0.1): s0 falls, s3 keeps its gain above the floor -> selective at beta 1
    assert section["results"][0]["negation"]["selective_betas"] == [1.0]
    assert "Edit paths: negation vs composition" in (run / "report.md").read_text()
    assert (run / "figures" / "paths.png").exists()


def test_the_seeded_pair_rule_is_fixed_by_the_skills_and_the_seed(tmp_path):
    first = seeded_pairs(SKILLS, 5, 0)
    assert first == seeded_pairs(SKILLS, 5, 0) and len(set(first)) == 5 and all(a != b for a, b in first)
    assert seeded_pairs(SKILLS, 5, 1) != first
    assert len(seeded_pairs(["a", "b"], 5, 0)) == 2  # fewer ordered pairs than asked: all of them
    plan = parse_plan(plan_dict(tmp_path, entries=[{"kind": "path", "n_pairs": 3, "pair_seed": 4}]))
    assert plan.entries[0].chosen(SKILLS) == seeded_pairs(SKILLS, 3, 4)


@pytest.mark.parametrize("path, message", [
    ({"betas": []}, r"`entries.0.betas`: List should have at least 1 item"),
    ({"betas": [0.0]}, r"needs a beta > 0"),
    ({"betas": [0.5, 0.5]}, r"listed twice"),
    ({"betas": [-0.5, 1.0]}, r"greater than or equal to 0"),
    ({"pairs": [["s0", "s0"]]}, r"two different skills"),
    ({"trials": 50}, r"exceeds the plan's selection split"),
])
def test_bad_path_entries_are_plan_errors(tmp_path, path, message):
    with pytest.raises(TvauditError, match=message):
        parse_plan(plan_dict(tmp_path, entries=[{"kind": "path", **path}]))


def test_an_unknown_pair_skill_names_the_field(tmp_path):
    d = plan_dict(tmp_path, entries=[{"kind": "path", "pairs": [["s0", "nope"]]}])
    with pytest.raises(TvauditError, match=r"`entries.0.pairs.0.1`: unknown skill 'nope'"):
        Audit(parse_plan(d), tmp_path / "run").run()
    assert not (tmp_path / "run").exists()
