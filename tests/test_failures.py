"""Honest failure: a table of bad inputs (API and CLI), and a stress batch that never lies."""

import math

import control
import numpy as np
import pytest
from reference import independent_figures_of

import sostiae_jax as sj
from sostiae_jax.cli import main

GOOD = {"num": "1", "den": "1 3 3 1", "ts": "2.5", "po": "1"}

# (API keyword arguments for sj.tune, the same input on the command line, fragment of the message)
BAD_INPUTS = [
    ({"po": -1.0}, {"po": "-1"}, "po="),
    ({"po": 100.0}, {"po": "100"}, "po="),
    ({"po": float("nan")}, {"po": "nan"}, "po="),
    ({"ts": 0.0}, {"ts": "0"}, "ts="),
    ({"ts": -2.0}, {"ts": "-2"}, "ts="),
    ({"ts": float("inf")}, {"ts": "inf"}, "ts="),
    ({"plant": ([1], [1, float("nan")])}, {"den": "1 nan"}, "den"),
    ({"plant": ([1], [float("inf"), 1])}, {"den": "inf 1"}, "den"),
    ({"plant": ([], [1, 1])}, {"num": " "}, "num"),
    ({"plant": ([0], [1, 1])}, {"num": "0"}, "num"),
    ({"plant": ([1], [0, 0])}, {"den": "0 0"}, "den"),
    ({"plant": ([1, 2, 3], [1, 1])}, {"num": "1 2 3", "den": "1 1"}, "improper"),
    ({"plant": ([1], [3])}, {"den": "3"}, "static gain"),
    ({"delay": -1.0}, {"delay": "-1"}, "delay"),
    ({"delay": float("nan")}, {"delay": "nan"}, "delay"),
    ({"structure": "PD"}, {"structure": "PD"}, "structure="),
    ({"structure": "PIDF"}, {"structure": "PIDF"}, "tf:"),
    ({"structure": "PIDF", "tf": 0.0}, {"structure": "PIDF", "tf": "0"}, "tf="),
    ({"plant": ([1, 1], [1, 2])}, {"num": "1 1", "den": "1 2"}, "PIDF"),  # ideal PID, biproper
    ({"plant": "1/(x+1)"}, {"plant": "1/(x+1)"}, "unknown name"),
    ({"plant": "__import__('os')"}, {"plant": "__import__('os')"}, "unexpected character"),
    ({"plant": "1/(s+1)^99999"}, {"plant": "1/(s+1)^99999"}, "exponent"),
    ({"plant": "1/(s+1"}, {"plant": "1/(s+1"}, "expected"),
    ({"plant": "exp(s)/(s+1)"}, {"plant": "exp(s)/(s+1)"}, "dead time"),
    ({"plant": "s" * 1000}, {"plant": "s" * 1000}, "longer than"),
    ({"lower": (1, 1, 1), "upper": (0, 0, 0)}, None, "lower, upper"),
    ({"ms_max": 0.5}, None, "ms_max"),
    ({"starts": 0}, {"starts": "0"}, "starts="),
    ({"plant": control.tf([[[1], [1]]], [[[1, 1], [1, 2]]])}, None, "SISO"),
]


def _argv(cli):
    values = {**GOOD, **cli}
    argv = ["tune"]
    if "plant" in values:
        argv += ["--plant", values["plant"]]
    else:
        argv += ["--num", values["num"], "--den", values["den"]]
    for key in ("ts", "po", "delay", "structure", "tf", "starts"):
        if key in values:
            argv += [f"--{key}", values[key]]
    return argv


def test_the_table_is_big_enough():
    assert len(BAD_INPUTS) >= 25


@pytest.mark.parametrize("api, cli, fragment", BAD_INPUTS)
def test_bad_input_api_raises_one_line_value_error(api, cli, fragment):
    kwargs = {"plant": ([1], [1, 3, 3, 1]), "ts": 2.5, "po": 1.0, **api}
    plant = kwargs.pop("plant")
    with pytest.raises(ValueError) as info:
        sj.tune(plant, **kwargs)
    message = str(info.value)
    assert fragment in message and "\n" not in message


@pytest.mark.parametrize("api, cli, fragment", [b for b in BAD_INPUTS if b[1] is not None])
def test_bad_input_cli_exits_2_with_one_line(api, cli, fragment, capsys):
    assert main(_argv(cli)) == 2
    err = capsys.readouterr().err
    assert err.startswith("sostiae-jax: error:") and err.count("\n") == 1


def test_malformed_csv_rows_are_reported_with_row_numbers(tmp_path, capsys):
    cases = tmp_path / "cases.csv"
    cases.write_text(
        "num,den,ts,po,structure\n"
        "1,1 1,2.5,1,PID\n"
        "1,1 1,2.5\n"  # too few fields: empty po
        "1,1 a,2.5,1,PID\n"
        "1,1 1,2.5,1,PID,extra\n"
        "1,1 1 1,2.5,1,XYZ\n"
    )
    out = tmp_path / "out.csv"
    assert main(["tune-batch", str(cases), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    for row in (3, 4, 5, 6):
        assert f"row {row}:" in err
    lines = out.read_text().splitlines()
    assert len(lines) == 6 and lines[1].split(",")[-1] == ""  # the good row ran
    assert main(["tune-batch", str(cases), "-o", str(tmp_path / "strict.csv"), "--strict"]) == 2
    assert main(["tune-batch", str(tmp_path / "missing.csv")]) == 2


STRESS = [
    ("1/((s-1)*(s+2))", 4.0, 5.0, "PID"),  # open-loop unstable
    ("1/(s*(s+1))", 6.0, 5.0, "PID"),  # integrator
    ("(1-2*s)/(s+1)^3", 15.0, 2.0, "PI"),  # non-minimum-phase zero
    ("1/(s+1)^8", 25.0, 2.0, "PID"),  # order 8
    ("1/(0.001*s+1)^2", 0.005, 2.0, "PID"),  # time constants 1e-3 s
    ("1/(1000*s+1)", 3000.0, 2.0, "PI"),  # and 1e3 s
    ("-1/(s+1)^3", 2.5, 1.0, "PID"),  # negative gain
    ("1/(s+1)^3", 0.05, 1.0, "PID"),  # a spec no PID can reach
    ("exp(-10*s)/(s+1)", 60.0, 2.0, "PI"),  # dead time dominant, L/T = 10
    ("exp(-s)/((s-0.2)*(s+1))", 20.0, 10.0, "PI"),  # unstable plant with delay
]


@pytest.fixture(scope="module")
def stress():
    cases = [sj.make_case(text, ts, po, structure) for text, ts, po, structure in STRESS]
    return cases, sj.tune_cases(cases, sj.TuneOptions(starts=4))


def test_stress_batch_never_lies(stress):
    cases, results = stress
    for case, result in zip(cases, results, strict=True):
        record = result.to_dict()
        numbers = [v for v in record.values() if isinstance(v, float)]
        assert not any(math.isnan(v) for v in numbers), case.plant.label()
        if result.stable:
            assert result.status in (
                sj.Status.SUCCESSFUL,
                sj.Status.GAIN_AT_UPPER_BOUND,
                sj.Status.ZERO_GAINS,
            ), case.plant.label()
        else:
            assert result.status == sj.Status.NO_STABLE_SOLUTION
            assert record["settling_time"] is None
        ref = independent_figures_of(result)
        assert result.stable == ref["stable"], case.plant.label()


def test_stress_batch_statuses(stress):
    _, results = stress
    labels = [r.status.label for r in results]
    assert labels[6] == "zero_gains"  # -1/(s+1)^3
    assert results[0].stable and results[0].max_pole_real < 0  # stabilised the unstable plant
    assert all(np.isfinite(r.iae) for r in results)
