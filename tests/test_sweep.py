"""sostiae_jax.sweep and `sostiae-jax sweep` / `plot`: TOML configs (every key validated),
atomic chunked writes, kill and resume.

The tuned configs keep one compiled shape: plants of order <= 4 without dead time, 4 starts, and
Ts in [2.1, 2.5] s (one padded length of the reporting grid).
"""

import csv
import os
import signal

import pytest
from reference import start_held

from sostiae_jax.case import TuneOptions
from sostiae_jax.cli import main
from sostiae_jax.sweep import OPTION_KEYS, PLANT_KEYS, Sweep, load_sweep

CONFIG = """
[grid]
ts = {{start = 2.1, stop = 2.5, num = {n_ts}}}
po = [1.0, 5.0]
[options]
starts = 4
chunk_size = 4
[[plant]]
name = "second"
num = [1]
den = [1, 2, 1]
structures = ["PI", "PID"]
[[plant]]
name = "third"
expr = "1/(s+1)^3"
structure = "PI"
"""

OPTIONS = """
output = "out.csv"
[grid]
ts = [2.0, 4.0]
po = 1.0
[options]
starts = 6
seed = 3
criterion = "ise"
setpoint_weight = 0.5
ms_max = 1.8
[[plant]]
name = "lag"
expr = "exp(-0.5*s)/(s+1)"
structure = "pi"
ms_max = 1.4
load_weight = 2.0
[[plant]]
num = [1]
den = [1, 3, 3, 1]
delay = 0.2
structures = ["PIDF"]
tf = 0.1
derivative_weight = 0.0
mt_max = 1.3
u_max = 8.0
noise_max = 40.0
lower = [0.0, 0.0, 0.0]
upper = [10.0, 10.0, 10.0]
[[plant]]
expr = "1/(s+1)^2"
sample_time = 0.1
criterion = "itae"
"""


def _rows(path):
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


def _write(tmp_path, text, name="sweep.toml"):
    config = tmp_path / name
    config.write_text(text)
    return str(config)


def test_load_sweep_builds_every_case(tmp_path):
    sweep = load_sweep(_write(tmp_path, CONFIG.format(n_ts=3)))
    assert isinstance(sweep, Sweep)
    assert len(sweep.cases) == 3 * 3 * 2  # (PI, PID on one plant + PI on another) x 3 Ts x 2 PO
    assert [d["case"] for d in sweep.descriptions] == list(range(18))
    assert sweep.options == TuneOptions(starts=4, chunk_size=4) and sweep.output is None
    first, last = sweep.descriptions[0], sweep.descriptions[-1]
    assert first == {"case": 0, "name": "second", "structure": "PI", "ts": 2.1, "po": 1.0}
    assert last == {"case": 17, "name": "third", "structure": "PI", "ts": 2.5, "po": 5.0}
    assert [d["structure"] for d in sweep.descriptions[:12:6]] == ["PI", "PID"]  # plant-major
    assert sweep.cases[-1].plant.order == 3 and sweep.cases[-1].name == "third"


def test_case_options_in_options_and_per_plant(tmp_path):
    sweep = load_sweep(_write(tmp_path, OPTIONS))
    assert sweep.output == "out.csv" and sweep.options == TuneOptions(starts=6, seed=3)
    lag, filtered, sampled = sweep.cases[0], sweep.cases[2], sweep.cases[4]
    assert len(sweep.cases) == 6
    assert lag.structure == "PI" and lag.plant.delay == 0.5
    assert (lag.criterion, lag.setpoint_weight, lag.load_weight) == ("ise", 0.5, 2.0)
    assert lag.ms_max == 1.4  # the plant's own wins over [options]
    assert filtered.name == "plant2" and filtered.plant.delay == pytest.approx(0.2)
    assert (filtered.structure, filtered.tf, filtered.derivative_weight) == ("PIDF", 0.1, 0.0)
    assert (filtered.ms_max, filtered.mt_max, filtered.u_max, filtered.noise_max) == (
        1.8,
        1.3,
        8.0,
        40.0,
    )
    assert filtered.lower == (0.0, 0.0, 0.0) and filtered.upper == (10.0, 10.0, 10.0)
    assert (sampled.criterion, sampled.sample_time, sampled.structure) == ("itae", 0.1, "PID")
    assert sweep.cases[5].ts == 4.0 and sweep.cases[5].po == 1.0


def test_command_line_search_options_win(tmp_path):
    sweep = load_sweep(_write(tmp_path, OPTIONS), {"starts": 2, "chunk_size": 8})
    assert sweep.options == TuneOptions(starts=2, seed=3, chunk_size=8)


def test_valid_keys():
    assert {"starts", "chunk_size", "method", "criterion", "sample_time"} <= set(OPTION_KEYS)
    assert not {"optimizer", "objective", "delay", "tf", "name", "target"} & set(OPTION_KEYS)
    assert {"expr", "num", "den", "structures", "delay", "tf", "u_max"} <= set(PLANT_KEYS)


GRID = "[grid]\nts = [2.5]\npo = [1]\n"
PLANT = "[[plant]]\nexpr = '1/(s+1)^2'\n"


@pytest.mark.parametrize(
    "text, fragment",
    [
        # misspelt keys: one line naming the valid ones
        (
            GRID + "[options]\nchunksize = 4\n" + PLANT,
            "[options]: unknown key 'chunksize' (did you mean chunk_size?); valid keys: starts,",
        ),
        (GRID + "[options]\noptimizer = 'adam'\n" + PLANT, "unknown key 'optimizer'"),
        (GRID + "[options]\ndelay = 1.0\n" + PLANT, "unknown key 'delay'"),
        (GRID + PLANT + "strucure = 'PI'\n", "plant 1: unknown key 'strucure' (did you mean"),
        (GRID + PLANT + "ms_mx = 1.5\n", "valid keys: name, num, den, expr, structure"),
        (GRID + "rid = 1\n" + PLANT, "grid: unknown key 'rid'"),
        ("[gird]\nts = [1]\n", "config: unknown key 'gird' (did you mean grid?)"),
        ("[grid]\nts = {start = 1, stop = 2, nmu = 3}\npo = [1]\n" + PLANT, "'nmu'"),
        ("[[family]]\nname = 'x'\n" + GRID + PLANT, "family 1 (x): give expr"),
        (
            "[[family]]\nexpr = 'k/(s+1)'\nparameters = {k = [1, 2]}\nsize = 2\n" + GRID,
            "unknown key 'size'",
        ),
        # missing or malformed tables
        ("[grid]\nts = [1]\n", "ts and po"),
        (GRID, "[[plant]]"),
        (GRID + "[[plant]]\nname = 'x'\n", "num and den, or expr"),
        (GRID + PLANT + "num = [1]\nden = [1, 1]\n", "not both"),
        (GRID + PLANT + "structure = 'PI'\nstructures = ['PID']\n", "structure or structures"),
        (GRID + PLANT + "structures = []\n", "non-empty list"),
        ("options = 3\n" + GRID + PLANT, "[options]: must be a table"),
        ("[grid]\nts = []\npo = [1]\n" + PLANT, "grid.ts: the list is empty"),
        ("[grid]\nts = {start = 1, stop = 2, num = 0}\npo = [1]\n" + PLANT, "num=0"),
        ("[grid]\nts = {start = 1, stop = 2}\npo = [1]\n" + PLANT, "start, stop and num"),
        ("[grid]\nts = ['a']\npo = [1]\n" + PLANT, "grid.ts: 'a' is not a number"),
        ("[grid]\nts = [true]\npo = [1]\n" + PLANT, "is not a number"),
        ("output = 3\n" + GRID + PLANT, "output must be a file name"),
        ("[grid\n", "not valid TOML"),
        # values are validated as tune validates them
        ("[grid]\nts = [-1]\npo = [1]\n" + PLANT, "plant 1 (plant1): ts="),
        (GRID + "[options]\nstarts = 0\n" + PLANT, "starts=0"),
        (GRID + "[options]\ncriterion = 'mse'\n" + PLANT, "choose one of iae, ise, itae"),
        (GRID + PLANT + "structure = 'PD'\n", "structure='PD'"),
        (GRID + PLANT + "setpoint_weight = 2.0\n", "setpoint_weight=2.0"),
        (GRID + PLANT + "noise_max = 20.0\n", "noise_max"),
        (GRID + PLANT + "sample_time = 1.0\n", "sample_time=1.0"),
        (GRID + "[[plant]]\nexpr = 5\n", "expr must be a string"),
    ],
)
def test_bad_configs_are_one_line_errors(tmp_path, text, fragment, capsys):
    config = _write(tmp_path, text, "bad.toml")
    with pytest.raises(ValueError) as info:
        load_sweep(config)
    assert fragment in str(info.value) and "\n" not in str(info.value)
    assert main(["sweep", config, "-o", str(tmp_path / "out.csv")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sostiae-jax: error:") and fragment in err and err.count("\n") == 1
    assert not (tmp_path / "out.csv").exists()


def test_sweep_needs_an_output(tmp_path, capsys):
    assert main(["sweep", _write(tmp_path, CONFIG.format(n_ts=1))]) == 2
    assert "output: give -o" in capsys.readouterr().err
    assert main(["sweep", str(tmp_path / "missing.toml"), "-o", "x.csv"]) == 2
    assert "config: cannot read" in capsys.readouterr().err


def test_sweep_then_resume_and_plot(tmp_path, capsys):
    config = _write(tmp_path, CONFIG.format(n_ts=2))
    output = tmp_path / "out.csv"
    assert main(["sweep", config, "-o", str(output), "--no-progress"]) == 0
    assert "wrote 12 of 12 cases" in capsys.readouterr().err
    rows = _rows(output)
    assert [int(r["case"]) for r in rows] == list(range(12))
    assert all(r["status"] == "successful" for r in rows)
    assert list(rows[0])[:6] == ["case", "name", "structure", "ts", "po", "delay"]
    assert rows[0]["criterion"] == "iae" and rows[0]["sample_time"] == ""
    assert main(["sweep", config, "-o", str(output)]) == 2  # exists, no --resume
    assert "--resume" in capsys.readouterr().err
    assert main(["sweep", config, "-o", str(output), "--resume"]) == 0
    assert "all 12 cases are done" in capsys.readouterr().err
    assert _rows(output) == rows
    assert main(["plot", str(output), "--out", str(tmp_path / "fig")]) == 0
    written = capsys.readouterr().out.split()
    assert any(p.endswith("achieved_vs_requested.png") for p in written)
    assert len([p for p in written if "grid_" in p]) == 3
    assert all(os.path.getsize(p) > 1000 for p in written)


def test_plot_bad_input(tmp_path, capsys):
    assert main(["plot", str(tmp_path / "missing.csv")]) == 2
    assert "results: cannot read" in capsys.readouterr().err
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n")
    assert main(["plot", str(other)]) == 2
    assert "needs the columns" in capsys.readouterr().err
    binary = tmp_path / "binary.csv"
    binary.write_bytes(bytes(range(128, 256)))
    assert main(["plot", str(binary)]) == 2
    assert capsys.readouterr().err.count("\n") == 1


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_killed_sweep_keeps_finished_rows_and_resumes(tmp_path, sig):
    config = tmp_path / "sweep.toml"
    config.write_text(CONFIG.format(n_ts=8))  # 48 cases in chunks of 4
    output = tmp_path / "out.csv"
    process = start_held(["sweep", str(config), "-o", str(output), "--no-progress"], hold=4)
    assert len(_rows(output)) == 4
    process.send_signal(sig)
    code = process.wait(timeout=120)
    err = process.stderr.read()
    assert code == (130 if sig == signal.SIGINT else -signal.SIGKILL), err
    if sig == signal.SIGINT:
        assert err.strip().splitlines()[-1] == "sostiae-jax: interrupted"
    kept = _rows(output)
    assert len(kept) == 4 and all(r["status"] for r in kept)  # the finished chunk, complete
    assert main(["sweep", str(config), "-o", str(output), "--resume", "--no-progress"]) == 0
    cases = [int(r["case"]) for r in _rows(output)]
    assert cases == list(range(48))  # nothing lost, nothing repeated
