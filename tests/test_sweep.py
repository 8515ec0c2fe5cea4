"""`sostiae-jax sweep` and `plot`: TOML configs, atomic chunked writes, kill and resume."""

import csv
import os
import signal
import subprocess
import sys
import time

import pytest

from sostiae_jax.cli import main
from sostiae_jax.sweep import load_sweep

CONFIG = """
[grid]
ts = {{start = 2.0, stop = 4.0, num = {n_ts}}}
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
name = "fopdt"
expr = "exp(-0.5*s)/(s+1)"
structure = "PI"
"""


def _rows(path):
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


def test_load_sweep_builds_every_case(tmp_path):
    config = tmp_path / "sweep.toml"
    config.write_text(CONFIG.format(n_ts=3))
    cases, descriptions, options, output = load_sweep(str(config))
    assert len(cases) == 3 * 2 * 3  # (PI, PID on one plant + PI on another) x 3 Ts x 2 PO
    assert [d["case"] for d in descriptions] == list(range(18))
    assert options == {"starts": 4, "chunk_size": 4} and output is None
    assert cases[-1].plant.delay == 0.5 and descriptions[-1]["structure"] == "PI"


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("[grid]\nts = [1]\n", "ts and po"),
        ("[grid]\nts = [1]\npo = [1]\n", "[[plant]]"),
        ("[grid]\nts = [1]\npo = [1]\n[[plant]]\nname = 'x'\n", "num and den"),
        ("[grid]\nts = [-1]\npo = [1]\n[[plant]]\nexpr = '1/(s+1)'\n", "ts="),
        ("[grid\n", "not valid TOML"),
    ],
)
def test_bad_configs_exit_2(tmp_path, text, fragment, capsys):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    assert main(["sweep", str(config), "-o", str(tmp_path / "out.csv")]) == 2
    err = capsys.readouterr().err
    assert fragment in err and err.count("\n") == 1


def test_sweep_then_resume_and_plot(tmp_path, capsys):
    config = tmp_path / "sweep.toml"
    config.write_text(CONFIG.format(n_ts=2))
    output = tmp_path / "out.csv"
    assert main(["sweep", str(config), "-o", str(output), "--no-progress"]) == 0
    rows = _rows(output)
    assert [int(r["case"]) for r in rows] == list(range(12))
    assert all(r["status"] == "successful" for r in rows)
    assert main(["sweep", str(config), "-o", str(output)]) == 2  # exists, no --resume
    assert main(["sweep", str(config), "-o", str(output), "--resume"]) == 0
    assert len(_rows(output)) == 12
    assert main(["plot", str(output), "--out", str(tmp_path / "fig")]) == 0
    written = capsys.readouterr().out.split()
    assert any(p.endswith("achieved_vs_requested.png") for p in written)
    assert len([p for p in written if "grid_" in p]) == 3


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_killed_sweep_keeps_finished_rows_and_resumes(tmp_path, sig):
    config = tmp_path / "sweep.toml"
    config.write_text(CONFIG.format(n_ts=8))  # 48 cases in chunks of 4
    output = tmp_path / "out.csv"
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sostiae_jax",
            "sweep",
            str(config),
            "-o",
            str(output),
            "--no-progress",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=os.environ.copy(),
    )
    deadline = time.time() + 240
    while time.time() < deadline and process.poll() is None:
        if output.exists() and len(_rows(output)) >= 4:
            break
        time.sleep(0.05)
    assert process.poll() is None, "the sweep finished before it could be interrupted"
    process.send_signal(sig)
    code = process.wait(timeout=120)
    assert code == (130 if sig == signal.SIGINT else -signal.SIGKILL)
    kept = _rows(output)
    assert 4 <= len(kept) < 48 and all(r["status"] for r in kept)  # complete rows only
    assert main(["sweep", str(config), "-o", str(output), "--resume", "--no-progress"]) == 0
    cases = [int(r["case"]) for r in _rows(output)]
    assert cases == list(range(48))  # nothing lost, nothing repeated
