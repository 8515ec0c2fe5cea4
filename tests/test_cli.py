import csv
import io
import json
import subprocess
import sys

import pytest

from sostiae_jax.cli import main

KEYS = {
    "kp",
    "ki",
    "kd",
    "tf",
    "objective",
    "iae",
    "settling_time",
    "overshoot",
    "stable",
    "status",
    "dt",
}


def test_tune_json(capsys):
    assert (
        main(["tune", "--num", "1", "--den", "1 3 3 1", "--ts", "2.5", "--po", "1", "--json"]) == 0
    )
    record = json.loads(capsys.readouterr().out)
    assert KEYS <= set(record)
    assert record["kp"] == pytest.approx(2.8653, rel=0.01)
    assert record["status"] == "successful"


def test_tune_expression_table(capsys):
    assert main(["tune", "--plant", "1/(s+1)^3", "--ts", "2.5", "--po", "1"]) == 0
    out = capsys.readouterr().out
    assert "kp" in out and "settling_time" in out


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["tune", "--plant", "1/(s+1)^3", "--ts", "-1", "--po", "1"], "ts="),
        (["tune", "--plant", "__import__('os').system('x')", "--ts", "1", "--po", "1"], "plant"),
        (["tune", "--num", "1", "--den", "1 a", "--ts", "1", "--po", "1"], "den:"),
        (["tune", "--num", "1", "--ts", "1", "--po", "1"], "den:"),
        (
            ["tune", "--plant", "1/(s+1)", "--ts", "1", "--po", "1", "--structure", "X"],
            "structure=",
        ),
        (["tune-batch", "/nonexistent/cases.csv"], "cases:"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, fragment, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sostiae-jax: error:") and fragment in err
    assert "\n" not in err


def test_tune_batch_keeps_row_order_and_reports_bad_rows(tmp_path, capsys):
    cases = tmp_path / "cases.csv"
    cases.write_text(
        "num,den,delay,ts,po,structure,tf,name\n"
        "1,1 3 3 1,0,2.5,1,PID,,third\n"
        "1,1 1 1,,x,1,PID,,bad\n"
        "1,1 1,0,2.5,1,PID,,first\n"
    )
    output = tmp_path / "results.csv"
    assert main(["tune-batch", str(cases), "-o", str(output)]) == 1
    assert "row 3" in capsys.readouterr().err
    rows = list(csv.DictReader(io.StringIO(output.read_text())))
    assert [r["name"] for r in rows] == ["third", "bad", "first"]
    assert float(rows[0]["kp"]) == pytest.approx(2.8653, rel=0.01)
    assert rows[1]["status"] == "invalid_input" and "ts" in rows[1]["error"]
    assert float(rows[2]["kp"]) == pytest.approx(0.8218, rel=0.01)
    assert main(["tune-batch", str(cases), "-o", str(output), "--strict"]) == 2


def test_console_script_help_and_errors_have_no_traceback():
    run = subprocess.run(
        [sys.executable, "-m", "sostiae_jax", "--help"], capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0 and "tune-batch" in run.stdout
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "sostiae_jax",
            "tune",
            "--plant",
            "1/(s+1",
            "--ts",
            "1",
            "--po",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2
    assert "Traceback" not in run.stderr and run.stderr.count("\n") == 1
    run = subprocess.run(
        [sys.executable, "-m", "sostiae_jax", "--version"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0 and run.stdout.startswith("sostiae-jax ")


def test_tune_batch_resume_fills_in_missing_rows(tmp_path):
    cases = tmp_path / "cases.csv"
    cases.write_text("num,den,ts,po\n1,1 3 3 1,2.5,1\n1,1 2 1,2.5,1\n1,1 1,2.5,1\n")
    output = tmp_path / "results.csv"
    assert main(["tune-batch", str(cases), "-o", str(output)]) == 0
    lines = output.read_text().splitlines()
    output.write_text("\n".join(lines[:2]) + "\n")  # as if stopped after the first row
    assert main(["tune-batch", str(cases), "-o", str(output)]) == 2  # exists: needs --resume
    assert main(["tune-batch", str(cases), "-o", str(output), "--resume"]) == 0
    rows = list(csv.DictReader(io.StringIO(output.read_text())))
    assert [r["case"] for r in rows] == ["0", "1", "2"]
    first = next(csv.DictReader(io.StringIO("\n".join(lines[:2]))))
    assert rows[0]["kp"] == first["kp"]  # the kept row is read back, not recomputed
