import pytest

from tvaudit.errors import TvauditError
from tvaudit.stats import Cell, read_cells, validate_cells, write_cells

HEADER = "edit,target,task,successes,trials\n"
GOOD = HEADER + "baseline,,t0,20,20\nbaseline,,t1,19,20\nneg_t0,t0,t0,0,20\nneg_t0,t0,t1,20,20\n"


def write(tmp_path, text, name="cells.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_read_good_table(tmp_path):
    cells = read_cells(write(tmp_path, GOOD))
    assert [(c.edit, c.target, c.task, c.successes, c.trials) for c in cells] == [
        ("baseline", None, "t0", 20, 20), ("baseline", None, "t1", 19, 20),
        ("neg_t0", "t0", "t0", 0, 20), ("neg_t0", "t0", "t1", 20, 20),
    ]


def test_trials_may_differ_and_columns_may_be_reordered(tmp_path):
    text = "task,edit,trials,successes,target\nt0,baseline,10,9,\nt0,neg,20,3,t0\n"
    cells = read_cells(write(tmp_path, text))
    assert [(c.trials, c.successes) for c in cells] == [(10, 9), (20, 3)]


@pytest.mark.parametrize(
    "text,fragment",
    [
        ("edit,target,task,successes\nbaseline,,t0,1\n", "line 1: missing column(s) trials"),
        (HEADER + "baseline,,t0,21,20\n", "line 2: successes must be between 0 and trials (20), got 21"),
        (HEADER + "baseline,,t0,-1,20\n", "line 2: successes must be between 0 and trials"),
        (HEADER + "baseline,,t0,2.5,20\n", "line 2: `successes` must be a non-negative integer, got '2.5'"),
        (HEADER + "baseline,,t0,0,0\n", "line 2: trials must be >= 1"),
        (HEADER + "baseline,,t0,1,20\nbaseline,,t0,2,20\n", "line 3: duplicate cell edit='baseline' task='t0'"),
        (HEADER + "baseline,,t0,1,20\nneg,t0,t0,0,20\nneg,t0,t9,0,20\n", "line 4: task 't9' has no baseline cell"),
        (HEADER + "baseline,,t0,1,20\nneg,t1,t0,0,20\n", "line 3: edit 'neg' targets 't1', which has no baseline cell"),
        (HEADER + "neg,t0,t0,0,20\n", "no `baseline` row"),
        (HEADER + "baseline,t0,t0,20,20\n", "the `baseline` row has no target"),
        (HEADER + "baseline,,t0,1,20\nbaseline,,t1,1,20\nneg,t0,t0,0,20\nneg,t1,t1,0,20\n",
         "line 5: edit 'neg' has target 't1' here but 't0'"),
        (HEADER + "baseline,,t0,1,20,extra\n", "line 2: expected 5 fields"),
        (HEADER, "no cells"),
    ],
)
def test_bad_tables_name_file_and_line(tmp_path, text, fragment):
    path = write(tmp_path, text)
    with pytest.raises(TvauditError) as err:
        read_cells(path)
    assert fragment in str(err.value)
    assert str(path) in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(TvauditError, match="cannot read counts table"):
        read_cells(tmp_path / "nope.csv")


def test_in_memory_cells_are_validated_with_positions():
    with pytest.raises(TvauditError, match=r"cell #2: successes must be between 0 and trials"):
        validate_cells([Cell("baseline", None, "t0", 1, 2), Cell("neg", "t0", "t0", 3, 2)])
    with pytest.raises(TvauditError, match="`trials` must be an integer"):
        validate_cells([Cell("baseline", None, "t0", 1, 2.0)])


def test_write_round_trip_and_no_overwrite(tmp_path):
    cells = read_cells(write(tmp_path, GOOD))
    out = tmp_path / "out" / "cells.csv"
    # edits first in the input: the writer still puts the baseline first
    write_cells(cells[2:] + cells[:2], out)
    assert out.read_text() == GOOD
    assert read_cells(out) == cells
    with pytest.raises(TvauditError, match="exists; pass force"):
        write_cells(cells, out)
    assert out.read_text() == GOOD
    write_cells(cells[:2], out, force=True)
    assert len(read_cells(out)) == 2


def test_reader_does_not_modify_input(tmp_path):
    path = write(tmp_path, GOOD)
    read_cells(path)
    assert path.read_text() == GOOD


def test_binary_file_is_a_clear_error(tmp_path):
    p = tmp_path / "cells.csv"
    p.write_bytes(HEADER.encode() + b"baseline,,t0,\x93\xff\x00,20\n")
    with pytest.raises(TvauditError, match=r"cells\.csv: not UTF-8 text"):
        read_cells(p)


def test_counts_too_large_for_the_exact_tests_are_refused(tmp_path):
    path = tmp_path / "cells.csv"
    path.write_text(HEADER + f"baseline,,t0,{2**63},{2**63}\nneg,t0,t0,0,{2**63}\n")
    with pytest.raises(TvauditError, match=r"line 2: trials must be at most 2\*\*62"):
        read_cells(path)
