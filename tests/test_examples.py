"""The scripts in examples/ run in-process (sharing compiled functions) and print sense."""

import pathlib
import runpy
import sys

import pytest

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


def _run(name, argv, capsys):
    old = sys.argv
    sys.argv = [name, *argv]
    try:
        runpy.run_path(str(EXAMPLES / name), run_name="__main__")
    finally:
        sys.argv = old
    return capsys.readouterr().out


def test_tune_one_plant(tmp_path, capsys):
    out = _run("tune_one_plant.py", [str(tmp_path)], capsys)
    assert "Kp=2.86" in out and "successful" in out
    assert (tmp_path / "tune_one_plant.png").stat().st_size > 0


def test_design_grid(capsys):
    out = _run("design_grid.py", [], capsys)
    assert "chosen:" in out or "no design" in out
    assert len([line for line in out.splitlines() if line.startswith(("  2.", "  3."))]) == 9


def test_plant_family_csv(tmp_path, capsys):
    out = _run("plant_family_csv.py", [str(tmp_path)], capsys)
    rows = (tmp_path / "fopdt_family.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[0].startswith("name,")
    assert out.count("successful") == 3
    assert pytest.approx(0.2) == float(rows[1].split(",")[4])


def test_custom_objective(capsys):
    out = _run("custom_objective.py", [], capsys)
    lines = out.splitlines()
    tuned = [line for line in lines if "peak |u|" in line]
    assert len(tuned) == 3 and all(line.endswith("successful") for line in tuned)
    for line in tuned:  # the effort term lowers the peak control signal
        ours, reference = (
            float(x.split(")")[0]) for x in line.split("|u|")[1].split("(IAE tuning")
        )
        assert ours < reference
    sensitivities = [line for line in lines if "(tuner:" in line]
    assert len(sensitivities) == 3
    for line in sensitivities:  # the differentiable IAE is the tuner's
        value, tuner = float(line.split()[3]), float(line.split("tuner:")[1].rstrip(")"))
        assert abs(value - tuner) <= 1e-4 * tuner
