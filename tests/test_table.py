"""sostiae_jax.table: the cases CSV of tune-batch, the CSV writer, atomic files, ResultStore.

Nothing here tunes: cases are validated, never run (the CLI tests run them).
"""

import csv
import io
import math
import os
import stat

import numpy as np
import pytest

from sostiae_jax.table import (
    DEFAULT_OPTIONS,
    INPUT_COLUMNS,
    ResultStore,
    csv_text,
    parse_coefficients,
    read_cases_csv,
    write_atomic,
    write_csv,
)


def _read(path):
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


# --- reading cases ------------------------------------------------------------------------


def test_num_den_and_expression_rows():
    rows, cases, errors = read_cases_csv(
        "num,den,plant,delay,ts,po,structure,tf,name\n"
        "1,1 3 3 1,,0.5,2.5,1,PID,,third\n"
        ",,exp(-0.2*s)/(s+1)^2,,4,2,pidf,0.1,\n"
        '"2, 1",1 2 1,,,3,0,PI,,\n'
    )
    assert errors == ["", "", ""]
    first, second, third = cases
    assert first.plant.order == 3 and first.plant.delay == 0.5 and first.name == "third"
    assert (first.ts, first.po, first.structure) == (2.5, 1.0, "PID")
    assert second.plant.delay == pytest.approx(0.2) and second.structure == "PIDF"
    assert second.tf == 0.1
    assert third.plant.num.tolist() == pytest.approx([2.0, 1.0])  # commas work too
    assert rows[1]["plant"] == "exp(-0.2*s)/(s+1)^2" and rows[0]["name"] == "third"


def test_every_case_option_column_is_read():
    header = (
        "num,den,ts,po,structure,tf,criterion,load_weight,setpoint_weight,derivative_weight,"
        "ms_max,mt_max,u_max,noise_max,sample_time\n"
    )
    _, cases, errors = read_cases_csv(
        header
        + "1,1 3 3 1,2.5,1,PIDF,0.1,itae,0.5,0.6,0.2,1.6,1.3,5,30,0.05\n"
        + "1,1 3 3 1,2.5,1,PID,,,,,,,,,,\n"
    )
    assert errors == ["", ""]
    full, plain = cases
    assert full.criterion == "itae" and full.load_weight == 0.5
    assert (full.setpoint_weight, full.derivative_weight) == (0.6, 0.2)
    assert (full.ms_max, full.mt_max, full.u_max, full.noise_max) == (1.6, 1.3, 5.0, 30.0)
    assert full.sample_time == 0.05
    assert plain.criterion == "iae" and plain.load_weight == 0.0
    assert (plain.setpoint_weight, plain.derivative_weight) == (1.0, 1.0)
    assert plain.ms_max is plain.mt_max is plain.u_max is plain.noise_max is None
    assert plain.sample_time is None


def test_defaults_fill_only_empty_cells():
    defaults = {
        "structure": "PI",
        "criterion": "ise",
        "setpoint_weight": 0.5,
        "ms_max": 1.8,
        "sample_time": 0.1,
        "delay": 0.2,
    }
    _, cases, errors = read_cases_csv(
        "num,den,ts,po,structure,criterion,ms_max\n1,1 1,2.5,1,,,\n1,1 2 1,2.5,1,PID,itae,1.4\n",
        defaults,
    )
    assert errors == ["", ""]
    default, own = cases
    assert (default.structure, default.criterion, default.ms_max) == ("PI", "ise", 1.8)
    assert (own.structure, own.criterion, own.ms_max) == ("PID", "itae", 1.4)
    for case in cases:  # no column: the default applies to every row
        assert case.setpoint_weight == 0.5 and case.sample_time == 0.1
        assert case.plant.delay == pytest.approx(0.2)


def test_unknown_default_is_refused():
    with pytest.raises(ValueError, match="unknown case option.*ms_mx; valid: delay"):
        read_cases_csv("num,den,ts,po\n1,1 1,1,1\n", {"ms_mx": 1.5})
    assert "ms_max" in DEFAULT_OPTIONS and "ts" not in DEFAULT_OPTIONS


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("", "empty"),
        ("num,den,ts,po,Ts\n", "unknown column(s) Ts; valid columns: num, den, plant"),
        ("num,den,ts,po,ms_mx\n", "unknown column(s) ms_mx"),
        ("num,den,ts\n", "missing column(s) po"),
        ("plant,po\n", "missing column(s) ts"),
        ("den,ts,po\n", "missing column(s) num"),
        ("num,den,ts,po,\n", "column 5 of the header has no name"),
        ("num,den,ts,po,ts\n", "ts given more than once"),
    ],
)
def test_bad_headers_are_errors_of_the_file(text, fragment):
    with pytest.raises(ValueError) as info:
        read_cases_csv(text)
    message = str(info.value)
    assert message.startswith("cases:") and fragment in message and "\n" not in message


def test_header_tolerates_spaces_and_a_byte_order_mark():
    _, cases, errors = read_cases_csv("\ufeffnum , den,ts ,po\n 1 , 1 1 , 2.5, 1\n")
    assert errors == [""] and cases[0].ts == 2.5


def test_bad_rows_are_reported_by_line_and_the_rest_kept():
    rows, cases, errors = read_cases_csv(
        "num,den,plant,ts,po,structure,criterion,setpoint_weight\n"
        "1,1 1,,2.5,1,PID,,\n"  # line 2: good
        "1,1 1,,x,1,PID,,\n"  # line 3: ts not a number
        "\n"  # line 4: blank, skipped
        "1,1 1,1/(s+1),2.5,1,PID,,\n"  # line 5: both plant forms
        "1,1 1,,2.5,1,PID,mse,\n"  # line 6: criterion
        "1,1 1,,2.5,1,PID,,1.5\n"  # line 7: weight out of range
        "1,1 1,,2.5,1,PID,,,extra\n"  # line 8: too many fields
        "1,1 1,,2.5\n"  # line 9: too few fields: po empty
        ",,1/(s+1,2.5,1,PID,,\n"  # line 10: bad expression
    )
    assert len(rows) == len(cases) == len(errors) == 8
    assert cases[0] is not None and errors[0] == ""
    assert all(c is None for c in cases[1:])
    expected = [
        "row 3: ts: 'x' is not a number",
        "row 5: plant: give num and den, or plant, not both",
        "row 6: criterion='mse': choose one of iae, ise, itae",
        "row 7: setpoint_weight=1.5",
        "row 8: more fields",
        "row 9: ts, po",
        "row 10: plant",
    ]
    for message, start in zip(errors[1:], expected, strict=True):
        assert message.startswith(start) and "\n" not in message


def test_parse_coefficients():
    assert parse_coefficients("1 3 3 1", "den") == [1.0, 3.0, 3.0, 1.0]
    assert parse_coefficients(" 1, 2 ,3 ", "den") == [1.0, 2.0, 3.0]
    for text, fragment in (("", "give coefficients"), ("1 a", "not a list"), ("1 inf", "finite")):
        with pytest.raises(ValueError, match=f"^num: .*{fragment}"):
            parse_coefficients(text, "num")


# --- writing ------------------------------------------------------------------------------


def test_csv_text_order_empty_cells_and_extra_keys():
    text = csv_text(
        ["b", "a", "c"],
        [
            {"a": 1, "b": "x", "c": None, "ignored": 5},
            {"a": math.inf, "b": np.float32("nan"), "c": np.float64(2.5)},
            {"a": True},
        ],
    )
    assert text == "b,a,c\nx,1,\n,,2.5\n,True,\n"


def test_write_atomic_replaces_and_leaves_nothing_behind(tmp_path):
    path = tmp_path / "sub" / "out.csv"
    write_atomic(str(path), "a\n1\n")  # creates the folder
    assert path.read_text() == "a\n1\n"
    write_atomic(str(path), "a\n2\n")
    assert path.read_text() == "a\n2\n"
    assert os.listdir(path.parent) == ["out.csv"]


def test_write_atomic_keeps_the_old_file_when_it_fails(tmp_path, monkeypatch):
    path = tmp_path / "out.csv"
    path.write_text("old\n")

    def broken(source, target):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError):
        write_atomic(str(path), "new\n")
    assert path.read_text() == "old\n" and os.listdir(tmp_path) == ["out.csv"]


def test_write_atomic_file_modes(tmp_path):
    umask = os.umask(0o022)
    try:
        fresh = tmp_path / "fresh.csv"
        write_atomic(str(fresh), "x\n")
        assert stat.S_IMODE(os.stat(fresh).st_mode) == 0o644  # not mkstemp's 0o600
        kept = tmp_path / "kept.csv"
        kept.write_text("x\n")
        os.chmod(kept, 0o640)
        write_atomic(str(kept), "y\n")
        assert stat.S_IMODE(os.stat(kept).st_mode) == 0o640
    finally:
        os.umask(umask)


def test_write_csv(tmp_path):
    path = tmp_path / "rows.csv"
    assert write_csv(str(path), [{"a": 1, "_hidden": 2, "b": None}]) == str(path)
    assert path.read_text() == "a,b\n1,\n"
    write_csv(str(path), [], fieldnames=["a"])
    assert path.read_text() == "a\n"
    with pytest.raises(ValueError, match="no rows"):
        write_csv(str(path), [])


# --- ResultStore --------------------------------------------------------------------------


def test_result_store_writes_sorted_rows_after_every_add(tmp_path):
    path = tmp_path / "results.csv"
    store = ResultStore(str(path), ["name", "kp"])
    assert not path.exists() and store.done == set()  # nothing written before the first chunk
    store.add([{"case": 2, "name": "c", "kp": 3.0}, {"case": 0, "name": "a", "kp": math.nan}])
    assert [r["case"] for r in _read(path)] == ["0", "2"]
    store.add([{"case": 1, "name": "b", "kp": 2.0}])
    rows = _read(path)
    assert [r["case"] for r in rows] == ["0", "1", "2"] and rows[0]["kp"] == ""
    assert list(rows[0]) == ["case", "name", "kp"] and store.done == {0, 1, 2}


def test_result_store_resume(tmp_path):
    path = tmp_path / "results.csv"
    ResultStore(str(path), ["kp"]).add([{"case": 0, "kp": 1.5}, {"case": 3, "kp": 2.5}])
    with pytest.raises(ValueError, match="exists; pass --resume"):
        ResultStore(str(path), ["kp"])
    store = ResultStore(str(path), ["kp"], resume=True)
    assert store.done == {0, 3} and store.rows[3]["kp"] == "2.5"  # read back, as written
    store.add([{"case": 1, "kp": 9.0}])
    assert [r["kp"] for r in _read(path)] == ["1.5", "9.0", "2.5"]
    assert ResultStore(str(tmp_path / "new.csv"), ["kp"], resume=True).done == set()


@pytest.mark.parametrize(
    "text", ["case,kp,extra\n0,1,2\n", "name,kp\nx,1\n", "case,kp\nzero,1\n", "\x80\x81\n"]
)
def test_result_store_refuses_a_foreign_file(tmp_path, text):
    path = tmp_path / "other.csv"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(ValueError, match="not a results file of this command"):
        ResultStore(str(path), ["kp"], resume=True)


def test_result_store_checks_the_output_path_at_once(tmp_path):
    with pytest.raises(ValueError, match="is a folder"):
        ResultStore(str(tmp_path), ["kp"])
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ValueError, match="^output: cannot write in"):
        ResultStore(str(blocker / "results.csv"), ["kp"])


def test_result_store_file_is_always_complete(tmp_path, monkeypatch):
    """A failed rewrite (disk full, say) leaves the previous complete file, not half of one."""
    path = tmp_path / "results.csv"
    store = ResultStore(str(path), ["kp"])
    store.add([{"case": 0, "kp": 1.0}])
    before = path.read_text()

    def broken(source, target):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(ValueError, match="^output: cannot write .*No space left"):
        store.add([{"case": 1, "kp": 2.0}])
    assert path.read_text() == before and os.listdir(tmp_path) == ["results.csv"]


def test_input_columns_cover_every_case_option():
    from sostiae_jax.case import CASE_OPTIONS

    options = {c for c in CASE_OPTIONS if c not in ("target", "lower", "upper")}
    assert options <= set(INPUT_COLUMNS)
    assert list(csv.reader(io.StringIO(csv_text(INPUT_COLUMNS, []))))[0] == list(INPUT_COLUMNS)
