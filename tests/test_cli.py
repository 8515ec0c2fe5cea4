"""sostiae_jax.cli: the commands, their shared flags, output formats, exit codes and resume.

In-process ``main([...])`` calls; tuning is tiny (``--starts 4``, Ts = 2.5, plants of order
<= 4, ``--chunk-size 1`` for tune-batch) so that one compiled shape serves every test. The
console entry in a subprocess is tested in test_failures.py (no traceback, whatever the input).
"""

import csv
import io
import json

import pytest

import sostiae_jax as sj
from sostiae_jax.cli import main

TUNE = ["tune", "--num", "1", "--den", "1 3 3 1", "--ts", "2.5", "--po", "1", "--starts", "4"]
SEARCH_FLAGS = (
    "--starts",
    "--iterations",
    "--polish-iterations",
    "--seed",
    "--chunk-size",
    "--method",
)
CASE_FLAGS = (
    "--criterion",
    "--load-weight",
    "--setpoint-weight",
    "--derivative-weight",
    "--ms-max",
    "--mt-max",
    "--u-max",
    "--noise-max",
    "--sample-time",
    "--structure",
    "--tf",
    "--delay",
)
PROGRESS_FLAGS = ("--progress", "--no-progress")
PARALLEL_FLAGS = ("--workers", "--scheduler")
COMMAND_FLAGS = {
    "tune": SEARCH_FLAGS + CASE_FLAGS + PROGRESS_FLAGS + ("--json", "--plant", "--num", "--den"),
    "tune-batch": SEARCH_FLAGS + CASE_FLAGS + PROGRESS_FLAGS + PARALLEL_FLAGS + ("--resume",),
    "sweep": SEARCH_FLAGS + PROGRESS_FLAGS + PARALLEL_FLAGS + ("--resume", "--output"),
    "reproduce": PROGRESS_FLAGS + ("--quick", "--only", "--out"),
    "plot": ("--out",),
}


def _csv(text):
    return list(csv.DictReader(io.StringIO(text)))


def _one_error_line(capsys):
    err = capsys.readouterr().err
    assert err.startswith("sostiae-jax: error:") and err.count("\n") == 1, err
    assert "Traceback" not in err
    return err


# --- help, version, conventions -----------------------------------------------------------


@pytest.mark.parametrize("command", list(COMMAND_FLAGS))
def test_help_lists_the_shared_flags(command, capsys):
    assert main([command, "--help"]) == 0
    out = capsys.readouterr().out
    for flag in COMMAND_FLAGS[command]:
        assert flag in out, flag
    if command == "tune":
        assert "--workers" not in out and "--scheduler" not in out
    if command == "sweep":  # case options come from the config
        assert "--criterion" not in out


def test_top_level_help_version_and_no_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for command in COMMAND_FLAGS:
        assert command in out
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"sostiae-jax {sj.__version__}"
    assert main([]) == 2 and "usage" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (TUNE + ["--chunksize", "4"], "unrecognized arguments: --chunksize"),
        (TUNE + ["--workers", "2"], "unrecognized arguments: --workers"),
        (TUNE + ["--progress", "--no-progress"], "not allowed with argument"),
        (TUNE + ["--starts", "x"], "--starts: invalid int value"),
        (["tune", "--plant", "1/(s+1)", "--num", "1", "--ts", "1", "--po", "1"], "not allowed"),
        (["tune", "--plant", "1/(s+1)"], "required"),
        (["tune", "--plant", "1/(s+1)^3", "--ts", "-1", "--po", "1"], "ts="),
        (["tune", "--plant", "__import__('os').system('x')", "--ts", "1", "--po", "1"], "plant"),
        (["tune", "--num", "1", "--den", "1 a", "--ts", "1", "--po", "1"], "den:"),
        (["tune", "--num", "1", "--ts", "1", "--po", "1"], "den: --num needs --den"),
        (["tune", "--plant", "1/(s+1)", "--den", "1 1", "--ts", "1", "--po", "1"], "den: use"),
        (TUNE + ["--method", "newton"], "method='newton': choose one of gauss-newton, optax"),
        (TUNE + ["--criterion", "mse"], "criterion='mse'"),
        (["tune-batch", "/nonexistent/cases.csv"], "cases: cannot read"),
        (["tune-batch", "-", "--resume"], "--resume: continues an output file"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, fragment, capsys):
    assert main(argv) == 2
    assert fragment in _one_error_line(capsys)


@pytest.mark.parametrize("command", ["tune-batch", "sweep"])
@pytest.mark.parametrize(
    "flags, fragment",
    [
        (["--scheduler", "tcp://localhost:8786", "--workers", "2"], "--scheduler, --workers"),
        (["--workers", "0"], "--workers 0"),
        (["--threads", "0"], "--threads 0: give a positive number of threads"),
        (["--threads", "2", "--workers", "2"], "--threads, --workers: --threads runs chunks in"),
        (["--threads", "2", "--scheduler", "tcp://localhost:8786"], "--threads, --scheduler"),
    ],
)
def test_workers_and_scheduler_are_checked_first(command, flags, fragment, tmp_path, capsys):
    output = tmp_path / "out.csv"
    assert main([command, str(tmp_path / "missing"), "-o", str(output), *flags]) == 2
    assert fragment in _one_error_line(capsys)  # before the missing input is even read
    assert not output.exists()


def test_the_help_states_the_runners_default_threads(capsys):
    from sostiae_jax.runner import THREADS

    assert main(["tune-batch", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert f"(default {THREADS}, at most the cores; one more for many chunks of at most" in text


# --- tune -----------------------------------------------------------------------------------


def test_tune_json_has_every_result_key(capsys):
    assert main([*TUNE, "--json"]) == 0
    captured = capsys.readouterr()
    record = json.loads(captured.out)
    assert list(record) == list(sj.RESULT_KEYS)
    for key in (
        "criterion",
        "load_iae",
        "load_peak",
        "mt",
        "setpoint_weight",
        "derivative_weight",
        "sample_time",
    ):
        assert key in record
    assert record["kp"] == pytest.approx(2.8653, rel=0.01)
    assert record["status"] == "successful" and record["starts"] == 4
    assert record["criterion"] == "iae" and record["sample_time"] is None
    assert record["mt"] >= 1.0 and record["load_iae"] > 0.0
    assert captured.err == ""  # stderr is not a terminal: no progress bar by default


@pytest.fixture
def captured_cases(monkeypatch):
    """Record the cases and options a command would tune, and tune nothing."""
    calls = []

    def fake_tune_cases(cases, options=None, **kwargs):
        calls.append((list(cases), options, kwargs))
        raise KeyboardInterrupt  # stop there: the command reports it and exits 130

    def fake_tune_problems(problems, options, **kwargs):  # the sweep's door (it has families)
        return fake_tune_cases([p.lead for p in problems], options, **kwargs)

    monkeypatch.setattr(sj.api, "tune_cases", fake_tune_cases)
    monkeypatch.setattr(sj.runner, "tune_problems", fake_tune_problems)
    return calls


def test_every_case_and_search_flag_reaches_tune(captured_cases, capsys):
    argv = ["tune", "--plant", "1/(s+1)^3", "--ts", "2.5", "--po", "1", "--structure", "pidf"]
    argv += ["--tf", "0.1", "--delay", "0.2", "--criterion", "ise", "--load-weight", "0.5"]
    argv += ["--setpoint-weight", "0.6", "--derivative-weight", "0", "--ms-max", "1.6"]
    argv += ["--mt-max", "1.3", "--u-max", "9", "--noise-max", "40", "--sample-time", "0.1"]
    argv += ["--starts", "5", "--iterations", "7", "--polish-iterations", "0", "--seed", "3"]
    argv += ["--chunk-size", "2", "--method", "optax", "--progress"]
    assert main(argv) == 130
    assert "interrupted" in capsys.readouterr().err
    [(cases, options, kwargs)] = captured_cases
    case = cases[0]
    assert (case.structure, case.tf, case.plant.delay, case.criterion) == ("PIDF", 0.1, 0.2, "ise")
    assert (case.load_weight, case.setpoint_weight, case.derivative_weight) == (0.5, 0.6, 0.0)
    assert (case.ms_max, case.mt_max, case.u_max, case.noise_max) == (1.6, 1.3, 9.0, 40.0)
    assert case.sample_time == 0.1
    assert options == sj.TuneOptions(
        starts=5, iterations=7, polish_iterations=0, seed=3, chunk_size=2, method="optax"
    )
    assert kwargs["progress"] is True


def test_tune_batch_flags_are_defaults_for_empty_cells(captured_cases, tmp_path):
    cases = tmp_path / "cases.csv"
    cases.write_text(
        "num,den,ts,po,structure,ms_max,name\n1,1 3 3 1,2.5,1,,,a\n1,1 1,2.5,1,PI,1.4,b\n"
    )
    argv = ["tune-batch", str(cases), "--structure", "PIDF", "--tf", "0.2", "--ms-max", "1.7"]
    assert main([*argv, "--sample-time", "0.05", "--starts", "3", "--workers", "2"]) == 130
    [(batch, options, kwargs)] = captured_cases
    assert [c.structure for c in batch] == ["PIDF", "PI"]
    assert [c.ms_max for c in batch] == [1.7, 1.4] and batch[0].tf == 0.2
    assert [c.sample_time for c in batch] == [0.05, 0.05] and [c.name for c in batch] == ["a", "b"]
    assert options.starts == 3 and kwargs["workers"] == 2 and kwargs["progress"] is False


def test_sweep_search_flags_override_the_config(captured_cases, tmp_path):
    config = tmp_path / "sweep.toml"
    config.write_text(
        "[grid]\nts = [2.5]\npo = [1.0]\n[options]\nstarts = 8\nseed = 2\n"
        "[[plant]]\nexpr = '1/(s+1)^3'\nstructures = ['PI', 'PID']\nms_max = 1.5\n"
    )
    argv = ["sweep", str(config), "-o", str(tmp_path / "out.csv"), "--starts", "3"]
    assert main([*argv, "--method", "optax", "--workers", "2", "--progress"]) == 130
    [(cases, options, kwargs)] = captured_cases
    assert [c.structure for c in cases] == ["PI", "PID"] and cases[0].ms_max == 1.5
    assert options == sj.TuneOptions(starts=3, seed=2, method="optax")
    assert kwargs["workers"] == 2 and kwargs["progress"] is True


def test_tune_table_and_progress_flags(capsys):
    assert main(["tune", "--plant", "1/(s+1)^3", "--ts", "2.5", "--po", "1", "--starts", "4"]) == 0
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert len(lines) == len(sj.RESULT_KEYS) and captured.err == ""
    table = dict(line.split(None, 1) for line in lines)
    assert table["status"] == "successful" and table["sample_time"] == "-"
    assert float(table["kp"]) == pytest.approx(2.8653, rel=0.01)
    assert main([*TUNE, "--progress"]) == 0
    assert "tuning" in capsys.readouterr().err  # forced on, although stderr is no terminal
    assert main([*TUNE, "--no-progress"]) == 0
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("flags, shown", [([], True), (["--no-progress"], False)])
def test_progress_bar_by_default_on_a_terminal(flags, shown, captured_cases, monkeypatch):
    monkeypatch.setattr("sys.stderr.isatty", lambda: True)
    assert main([*TUNE, *flags]) == 130
    assert captured_cases[0][2]["progress"] is shown


# --- tune-batch -----------------------------------------------------------------------------

BATCH = ["--starts", "4", "--chunk-size", "1", "--no-progress"]


def test_tune_batch_keeps_row_order_and_reports_bad_rows(tmp_path, capsys):
    cases = tmp_path / "cases.csv"
    cases.write_text(
        "num,den,delay,ts,po,structure,tf,name\n"
        "1,1 3 3 1,0,2.5,1,PID,,third\n"
        "1,1 1 1,,x,1,PID,,bad\n"
        "1,1 1,0,2.5,1,PID,,first\n"
    )
    output = tmp_path / "results.csv"
    assert main(["tune-batch", str(cases), "-o", str(output), *BATCH]) == 1
    err = capsys.readouterr().err
    assert "sostiae-jax: warning: row 3: ts: 'x' is not a number; row skipped" in err
    rows = _csv(output.read_text())
    assert [r["name"] for r in rows] == ["third", "bad", "first"]
    assert [r["case"] for r in rows] == ["0", "1", "2"]
    assert float(rows[0]["kp"]) == pytest.approx(2.8653, rel=0.01)
    assert rows[1]["status"] == "invalid_input" and "ts" in rows[1]["error"]
    assert rows[1]["kp"] == "" and rows[1]["ts"] == "x"  # a bad row keeps its cells
    assert float(rows[2]["kp"]) == pytest.approx(0.8218, rel=0.01)
    header = list(rows[0])
    assert header[:9] == ["case", "num", "den", "delay", "ts", "po", "structure", "tf", "name"]
    assert header[-1] == "error" and set(sj.RESULT_KEYS) <= set(header)
    strict = tmp_path / "strict.csv"
    assert main(["tune-batch", str(cases), "-o", str(strict), "--strict", *BATCH]) == 2
    assert "row 3" in _one_error_line(capsys) and not strict.exists()


def test_tune_batch_new_columns_expressions_and_flag_defaults(tmp_path, capsys):
    cases = tmp_path / "cases.csv"
    cases.write_text(
        "plant,ts,po,criterion,setpoint_weight\n1/(s+1)^3,2.5,1,itae,\n1/(s+1)^2,2.5,1,,0.5\n"
    )
    argv = ["tune-batch", str(cases), *BATCH, "--criterion", "ise", "--derivative-weight", "0"]
    assert main(argv) == 0  # no -o: CSV on stdout
    rows = _csv(capsys.readouterr().out)
    assert [r["criterion"] for r in rows] == ["itae", "ise"]  # the flag fills the empty cell
    assert [r["setpoint_weight"] for r in rows] == ["1.0", "0.5"]
    assert [r["derivative_weight"] for r in rows] == ["0.0", "0.0"]  # no column: the flag
    assert rows[0]["plant"] == "1/(s+1)^3"
    # with c = 0 the optimum may run off to the gain cap (DESIGN-NOTES); the status says so
    assert all(r["status"] in ("successful", "gain_at_upper_bound") for r in rows)
    assert list(rows[0])[:6] == ["case", "plant", "ts", "po", "criterion", "setpoint_weight"]


def test_tune_batch_reads_stdin(monkeypatch, capsys):
    monkeypatch.setattr("sys.stdin", io.StringIO("num,den,ts,po\n1,1 3 3 1,2.5,1\n"))
    assert main(["tune-batch", "-", *BATCH]) == 0
    rows = _csv(capsys.readouterr().out)
    assert len(rows) == 1 and float(rows[0]["kp"]) == pytest.approx(2.8653, rel=0.01)


def test_tune_batch_bad_file(tmp_path, capsys):
    cases = tmp_path / "cases.csv"
    cases.write_text("num,den,ts,po,chunksize\n1,1 1,2.5,1,4\n")
    assert main(["tune-batch", str(cases)]) == 2
    assert "unknown column(s) chunksize; valid columns: num" in _one_error_line(capsys)


def test_tune_batch_resume_fills_in_missing_rows(tmp_path, capsys):
    cases = tmp_path / "cases.csv"
    cases.write_text("num,den,ts,po\n1,1 3 3 1,2.5,1\n1,1 2 1,2.5,1\n1,1 1,2.5,1\n")
    output = tmp_path / "results.csv"
    assert main(["tune-batch", str(cases), "-o", str(output), *BATCH]) == 0
    lines = output.read_text().splitlines()
    output.write_text("\n".join(lines[:2]) + "\n")  # as if stopped after the first row
    assert main(["tune-batch", str(cases), "-o", str(output), *BATCH]) == 2  # needs --resume
    assert "--resume" in _one_error_line(capsys)
    assert main(["tune-batch", str(cases), "-o", str(output), "--resume", *BATCH]) == 0
    rows = _csv(output.read_text())
    assert [r["case"] for r in rows] == ["0", "1", "2"]
    first = next(csv.DictReader(io.StringIO("\n".join(lines[:2]))))
    assert rows[0] == first  # the kept row is read back, not recomputed
    assert output.read_text().splitlines() == lines
    other = tmp_path / "other.csv"
    other.write_text("case,kp\n0,1\n")
    assert main(["tune-batch", str(cases), "-o", str(other), "--resume", *BATCH]) == 2
    assert "not a results file" in _one_error_line(capsys)


def test_interrupted_tune_batch_exits_130_keeps_rows_and_resumes(tmp_path):
    import signal

    from reference import start_held

    cases = tmp_path / "cases.csv"  # chunks of one case: the run holds after two of four,
    cases.write_text("num,den,ts,po,structure\n" + "1,1 2 1,2.5,5,PI\n" * 4)  # two threads
    output = tmp_path / "out.csv"  # (with three, the third chunk runs beside the first two)
    args = ["tune-batch", str(cases), "-o", str(output), "--starts", "4", "--chunk-size", "1"]
    args += ["--threads", "2"]
    process = start_held(args, hold=2)
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=120) == 130
    assert process.stderr.read().strip().endswith("sostiae-jax: interrupted")
    with open(output, newline="") as stream:
        assert [int(r["case"]) for r in csv.DictReader(stream)] == [0, 1]
    assert main([*args, "--resume"]) == 0
    with open(output, newline="") as stream:
        assert [int(r["case"]) for r in csv.DictReader(stream)] == [0, 1, 2, 3]


def test_console_script_delivers_its_output_runs_exit_functions_and_keeps_the_code():
    # run() (the console script, python -m sostiae_jax) ends the process by os._exit once the
    # exit functions have run: every byte of stdout still arrives through a pipe, a handler
    # registered with atexit still runs, and the exit code is the command's
    import subprocess
    import sys

    child = (
        "import atexit, sys\n"
        "atexit.register(lambda: print('handler ran', file=sys.stderr))\n"
        "from sostiae_jax.cli import run\n"
        "sys.argv = ['sostiae-jax', *sys.argv[1:]]\n"
        "run()\n"
    )
    helped = subprocess.run(
        [sys.executable, "-c", child, "tune-batch", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert helped.returncode == 0 and helped.stderr == "handler ran\n"
    import contextlib

    with contextlib.redirect_stdout(io.StringIO()) as expected:  # the text in this process
        assert main(["tune-batch", "--help"]) == 0
    assert helped.stdout == expected.getvalue() and len(helped.stdout) > 2000
    usage = subprocess.run(
        [sys.executable, "-m", "sostiae_jax"], capture_output=True, text=True, timeout=120
    )
    assert usage.returncode == 2 and usage.stdout == "" and "usage" in usage.stderr


def test_console_script_waits_for_a_running_thread(monkeypatch):
    # a thread that is not a daemon still runs: the normal exit (which waits for it), not
    # os._exit; without one, os._exit after the exit functions, with the command's code
    import atexit
    import threading

    import sostiae_jax.cli as cli

    calls = []

    class Exited(Exception):
        pass

    def fake_exit(code):
        calls.append(("os._exit", code))
        raise Exited

    monkeypatch.setattr(cli, "main", lambda: 3)
    monkeypatch.setattr(cli.os, "_exit", fake_exit)
    monkeypatch.setattr(atexit, "_run_exitfuncs", lambda: calls.append(("atexit",)))
    release = threading.Event()
    worker = threading.Thread(target=release.wait, daemon=False)
    worker.start()
    try:
        with pytest.raises(SystemExit) as stop:
            cli.run()
        assert stop.value.code == 3 and calls == []
    finally:
        release.set()
        worker.join()
    monkeypatch.setattr(threading, "enumerate", lambda: [threading.current_thread()])
    with pytest.raises(Exited):
        cli.run()
    assert calls == [("atexit",), ("os._exit", 3)]
