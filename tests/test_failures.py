"""Honest failure: a table of bad inputs (API, CLI, TOML), the console entry never printing a
traceback, and a stress batch that never lies.

Every bad input is a one-line ``ValueError`` at the API that contains the row's fragment, and,
where the option has a flag, exit code 2 with exactly one stderr line ``sostiae-jax: error: ...``
(containing the fragment too) on the command line. None of these tunes anything.
"""

import math
import subprocess
import sys

import control
import numpy as np
import pytest
from reference import controller

import sostiae_jax as sj
from sostiae_jax.cli import main
from sostiae_jax.sweep import load_sweep

GOOD = {"num": "1", "den": "1 3 3 1", "ts": "2.5", "po": "1"}
CHUNKSIZE = (
    "chunksize: unknown option (did you mean chunk_size?); valid options: starts, refine",
    "unrecognized arguments: --chunksize 4",
)

# (keyword arguments of sj.tune, the same input on the command line or None where it has no
# flag, the fragment of the message: one for both or (API, CLI))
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
    ({"plant": control.tf([[[1], [1]]], [[[1, 1], [1, 2]]])}, None, "SISO"),
    # search options, misspelt or out of range
    ({"chunksize": 4}, {"chunksize": "4"}, CHUNKSIZE),
    ({"starts": 0}, {"starts": "0"}, "starts="),
    ({"chunk_size": -1}, {"chunk_size": "-1"}, "chunk_size="),
    ({"method": "newton"}, {"method": "newton"}, "choose one of gauss-newton, optax"),
    ({"objective": 3}, None, "objective=3"),
    # the case options: criterion, weights, limits, sampling
    ({"criterion": "x"}, {"criterion": "x"}, "criterion='x': choose one of iae, ise, itae"),
    ({"criterion": 3}, None, "criterion=3"),
    ({"setpoint_weight": 1.5}, {"setpoint_weight": "1.5"}, "setpoint_weight=1.5"),
    ({"setpoint_weight": -0.5}, {"setpoint_weight": "-0.5"}, "setpoint_weight=-0.5"),
    ({"derivative_weight": 2.0}, {"derivative_weight": "2"}, "derivative_weight=2.0"),
    ({"derivative_weight": -1.0}, {"derivative_weight": "-1"}, "must lie in [0, 1]"),
    ({"load_weight": -1.0}, {"load_weight": "-1"}, "load_weight=-1.0: give a weight >= 0"),
    ({"load_weight": float("nan")}, {"load_weight": "nan"}, "load_weight="),
    ({"ms_max": 0.5}, {"ms_max": "0.5"}, "ms_max=0.5"),
    ({"mt_max": 1.0}, {"mt_max": "1"}, "mt_max=1.0: give a limit > 1"),
    ({"mt_max": 0.8}, {"mt_max": "0.8"}, "mt_max=0.8"),
    ({"u_max": 0.0}, {"u_max": "0"}, "u_max=0.0: give a limit > 0"),
    ({"u_max": -2.0}, {"u_max": "-2"}, "u_max=-2.0"),
    ({"u_max": 5.0}, {"u_max": "5"}, "u_max: the ideal derivative kicks u"),  # ideal PID, c = 1
    ({"noise_max": 20.0}, {"noise_max": "20"}, "noise_max: limits the high-frequency gain"),
    (
        {"noise_max": 20.0, "structure": "PI"},
        {"noise_max": "20", "structure": "PI"},
        "structure='PIDF'",
    ),
    ({"sample_time": 0.0}, {"sample_time": "0"}, "sample_time=0"),
    ({"sample_time": -0.1}, {"sample_time": "-0.1"}, "sample_time=-0.1"),
    ({"sample_time": 1.0}, {"sample_time": "1"}, "sample_time=1.0: must be well below ts=2.5"),
    (
        {"delay": 0.25, "sample_time": 0.1},
        {"delay": "0.25", "sample_time": "0.1"},
        "must be a whole number of samples",
    ),
]


def _fragments(fragment):
    return fragment if isinstance(fragment, tuple) else (fragment, fragment)


def _argv(cli):
    values = {**GOOD, **cli}
    argv = ["tune"]
    if "plant" in values:
        argv += ["--plant", values.pop("plant")]
        values.pop("num"), values.pop("den")
    for key, value in values.items():
        argv += [f"--{key.replace('_', '-')}", value]
    return argv


def test_the_table_is_big_enough():
    assert len(BAD_INPUTS) >= 50
    assert sum(cli is not None for _, cli, _ in BAD_INPUTS) >= 45


@pytest.mark.parametrize("api, cli, fragment", BAD_INPUTS)
def test_bad_input_api_raises_one_line_value_error(api, cli, fragment):
    kwargs = {"plant": ([1], [1, 3, 3, 1]), "ts": 2.5, "po": 1.0, **api}
    plant = kwargs.pop("plant")
    with pytest.raises(ValueError) as info:
        sj.tune(plant, **kwargs)
    message = str(info.value)
    assert _fragments(fragment)[0] in message and "\n" not in message


@pytest.mark.parametrize("api, cli, fragment", [b for b in BAD_INPUTS if b[1] is not None])
def test_bad_input_cli_exits_2_with_one_line(api, cli, fragment, capsys):
    assert main(_argv(cli)) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("sostiae-jax: error:") and captured.err.count("\n") == 1
    assert _fragments(fragment)[1] in captured.err and captured.out == ""


def test_misspelt_option_lists_the_valid_ones():
    with pytest.raises(ValueError) as info:
        sj.tune(([1], [1, 1]), ts=1, po=1, chunksize=4)
    message = str(info.value)
    for name in sj.TuneOptions.names():
        assert name in message
    with pytest.raises(ValueError, match="chunksize"):
        sj.tune_batch([([1], [1, 1])], ts=1, po=1, chunksize=4)
    with pytest.raises(ValueError, match="ms_mx: not an argument of evaluate"):
        sj.evaluate(([1], [1, 1]), 1.0, 1.0, ts=1, po=1, ms_mx=1.5)


TOML_GRID = "[grid]\nts = [2.5]\npo = [1.0]\n"
TOML_PLANT = "[[plant]]\nexpr = '1/(s+1)^3'\n"
BAD_CONFIGS = [
    (
        TOML_GRID + "[options]\nchunksize = 4\n" + TOML_PLANT,
        "[options]: unknown key 'chunksize' (did you mean chunk_size?); valid keys: starts",
    ),
    (TOML_GRID + TOML_PLANT + "structurs = ['PI']\n", "plant 1: unknown key 'structurs'"),
    (TOML_GRID + TOML_PLANT + "criterion = 'x'\n", "choose one of iae, ise, itae"),
    (TOML_GRID + "[options]\nu_max = 5.0\n" + TOML_PLANT, "u_max: the ideal derivative"),
    (TOML_GRID + TOML_PLANT + "mt_max = 1.0\n", "mt_max=1.0"),
    (TOML_GRID + TOML_PLANT + "delay = 0.25\nsample_time = 0.1\n", "whole number of samples"),
]


@pytest.mark.parametrize("text, fragment", BAD_CONFIGS)
def test_bad_sweep_config_api_and_cli(text, fragment, tmp_path, capsys):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    with pytest.raises(ValueError) as info:
        load_sweep(str(config))
    assert fragment in str(info.value) and "\n" not in str(info.value)
    assert main(["sweep", str(config), "-o", str(tmp_path / "out.csv")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sostiae-jax: error:") and err.count("\n") == 1 and fragment in err


def test_console_entry_never_prints_a_traceback(tmp_path):
    """`python -m sostiae_jax` on bad inputs of each kind (argparse's, a ValueError of the
    package, an error of a file the package does not check itself): exit 2, one line, no
    traceback. The processes run side by side."""
    config = tmp_path / "bad.toml"
    config.write_text(BAD_CONFIGS[0][0])
    binary = tmp_path / "binary.csv"
    binary.write_bytes(bytes(range(128, 256)))
    runs = [
        ["tune", "--num", "1", "--den", "1 1", "--ts", "1", "--po", "1", "--chunksize", "4"],
        ["sweep", str(config), "-o", str(tmp_path / "out.csv")],
        ["plot", str(binary), "--out", str(tmp_path / "figures")],
    ]
    processes = [
        subprocess.Popen(
            [sys.executable, "-m", "sostiae_jax", *argv],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for argv in runs
    ]
    for argv, process in zip(runs, processes, strict=True):
        out, err = process.communicate(timeout=120)
        assert process.returncode == 2, (argv, err)
        assert "Traceback" not in err and err.count("\n") == 1, (argv, err)
        assert err.startswith("sostiae-jax: error:") and out == "", (argv, err)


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
    fast = ["--starts", "4", "--chunk-size", "1", "--no-progress"]
    assert main(["tune-batch", str(cases), "-o", str(out), *fast]) == 1
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 4 and "Traceback" not in "".join(err)
    for line, row in zip(err, (3, 4, 5, 6), strict=True):
        assert line.startswith(f"sostiae-jax: warning: row {row}: ")
    lines = out.read_text().splitlines()
    assert len(lines) == 6 and lines[1].split(",")[-1] == ""  # the good row ran
    strict = ["tune-batch", str(cases), "-o", str(tmp_path / "strict.csv"), "--strict", *fast]
    assert main(strict) == 2
    err = capsys.readouterr().err
    assert err.startswith("sostiae-jax: error: row 3:") and err.count("\n") == 1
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


def _python_control_stable(result):
    """The closed loop's stability by python-control: poles of feedback(C G) (a dead time by its
    Pade(8) stand-in)."""
    plant = control.tf(result.plant.num, result.plant.den)
    if result.delay > 0.0:
        plant = plant * control.tf(*control.pade(result.delay, 8))
    loop = controller(result.kp, result.ki, result.kd, result.structure, result.tf) * plant
    return bool(np.all(control.poles(control.feedback(loop, 1)).real < 0))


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
        assert result.stable == _python_control_stable(result), case.plant.label()


def test_stress_batch_statuses(stress):
    _, results = stress
    labels = [r.status.label for r in results]
    assert labels[6] == "zero_gains"  # -1/(s+1)^3
    assert results[0].stable and results[0].max_pole_real < 0  # stabilised the unstable plant
    assert all(np.isfinite(r.iae) for r in results)
