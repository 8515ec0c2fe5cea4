"""The ``sostiae-jax`` command line.

Unix habits: ``--help`` on every command; results on stdout (a table, ``--json`` or CSV); every
error a single line ``sostiae-jax: error: ...`` on stderr, never a traceback; exit codes 0
(success), 1 (finished, some input rows bad), 2 (bad input), 130 (interrupted; every finished
chunk is kept). The same flags mean the same thing on every command: the search flags
(``--starts``, ``--iterations``, ``--seed``, ...), the case flags (``--criterion``,
``--sample-time``, ...; for ``tune-batch`` defaults for rows that leave the column empty),
``--workers``/``--scheduler``/``--threads`` and ``--progress``/``--no-progress`` (default: a
bar when stderr is a terminal).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from typing import Any, NoReturn

__all__ = ["main", "run"]

EXIT_OK = 0
EXIT_SOME_BAD = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

#: Case options as flags: (flag, destination, type, help).
_CASE_FLAGS = (
    ("--structure", "structure", str, "PI, PID (ideal) or PIDF (default PID)"),
    ("--tf", "tf", float, "PIDF derivative filter time constant, s"),
    ("--delay", "delay", float, "input dead time, s"),
    ("--criterion", "criterion", str, "iae (default), ise or itae of target - y"),
    ("--load-weight", "load_weight", float, "add this multiple of the load-step IAE"),
    ("--setpoint-weight", "setpoint_weight", float, "2-DOF weight b on the setpoint, in [0, 1]"),
    ("--derivative-weight", "derivative_weight", float, "2-DOF weight c in the derivative"),
    ("--ms-max", "ms_max", float, "limit on the maximum sensitivity, e.g. 1.6"),
    ("--mt-max", "mt_max", float, "limit on the maximum complementary sensitivity, e.g. 1.3"),
    ("--u-max", "u_max", float, "limit on the peak |u| after the unit step"),
    ("--noise-max", "noise_max", float, "limit on the PIDF's high-frequency gain Kp + Kd/Tf"),
    ("--sample-time", "sample_time", float, "run the controller every this many seconds"),
)
_SEARCH_FLAGS = (
    ("--starts", "starts", int, "starting points screened per case (default 32)"),
    ("--iterations", "iterations", int, "most Gauss-Newton iterations on the search grid (30)"),
    ("--polish-iterations", "polish_iterations", int, "most iterations on the reporting grid"),
    ("--seed", "seed", int, "seed of the random starts (default 0)"),
    ("--chunk-size", "chunk_size", int, "cases per compiled batch (default 512)"),
    ("--method", "method", str, "gauss-newton (default) or optax"),
)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (and exit code 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"sostiae-jax: error: {message} (see {self.prog} --help)\n")


def _add_flags(parser: argparse.ArgumentParser, flags, title: str) -> None:
    group = parser.add_argument_group(title)
    for flag, dest, kind, text in flags:
        group.add_argument(flag, dest=dest, type=kind, default=None, help=text)


def _add_running(parser: argparse.ArgumentParser, parallel: bool = True) -> None:
    _add_flags(parser, _SEARCH_FLAGS, "search")
    group = parser.add_argument_group("running")
    if parallel:
        group.add_argument(
            "--workers",
            type=int,
            default=None,
            metavar="N",
            help="tune chunks in N local processes (spawned; a process that dies is replaced and "
            "its chunks rerun)",
        )
        group.add_argument(
            "--scheduler",
            default=None,
            metavar="ADDRESS",
            help="tune chunks on the workers of a Dask cluster: its scheduler's address "
            '(tcp://host:8786) or scheduler JSON file; needs pip install "sostiae-jax[dask]"; '
            "not with --workers",
        )
        group.add_argument(
            "--threads",
            type=int,
            default=None,
            metavar="N",
            help="tune N chunks at once in this process (default 2, at most the cores; one more "
            "for many chunks of at most 64 cases; the results do not depend on it); not with "
            "--workers or --scheduler",
        )
    bar = group.add_mutually_exclusive_group()
    bar.add_argument(
        "--progress",
        dest="progress",
        action="store_true",
        default=None,
        help="show a progress bar on stderr (default: when stderr is a terminal)",
    )
    bar.add_argument(
        "--no-progress", dest="progress", action="store_false", help="never show a progress bar"
    )


def _build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(
        prog="sostiae-jax",
        description="SOSTIAE PID tuning: minimise the IAE to a second-order target (Ts, PO).",
    )
    parser.add_argument("--version", action="version", version=f"sostiae-jax {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    tune = commands.add_parser(
        "tune",
        help="tune one plant",
        description="Tune one plant; prints a table, or one JSON object with --json.",
    )
    plant = tune.add_mutually_exclusive_group(required=True)
    plant.add_argument("--num", help="numerator coefficients, highest power first ('1')")
    plant.add_argument("--plant", help="expression in s, e.g. 'exp(-0.5*s)/(s+1)^2'")
    tune.add_argument("--den", help="denominator coefficients with --num ('1 3 3 1')")
    tune.add_argument("--ts", type=float, required=True, help="target settling time, s (2 %% band)")
    tune.add_argument("--po", type=float, required=True, help="target overshoot, percent [0, 100)")
    tune.add_argument("--json", action="store_true", help="print one JSON object")
    _add_flags(tune, _CASE_FLAGS, "case")
    _add_running(tune, parallel=False)

    robust = commands.add_parser(
        "tune-robust",
        help="tune one controller for a plant family",
        description="One PI/PID/PIDF for every member plant: repeat --plant for the members, or "
        "give one --plant with named parameters and a --param range per parameter "
        "(NAME=LOW:HIGH:NUM, NAME=VALUE, or NAME=V1,V2,... for samples). Minimises the worst "
        "(--aggregate max) or the mean member objective; prints a table, or JSON with --json.",
    )
    robust.add_argument(
        "--plant",
        action="append",
        required=True,
        metavar="EXPR",
        help="a member plant, an expression in s (repeat for each member)",
    )
    robust.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=RANGE",
        help="a parameter of the one --plant: k=0.8:1.25:3 (3 points), k=1.0, k=0.8,1.0,1.3",
    )
    robust.add_argument("--ts", type=float, required=True, help="target settling time, s")
    robust.add_argument("--po", type=float, required=True, help="target overshoot, percent")
    robust.add_argument("--aggregate", default="max", help="max (worst member, default) or mean")
    robust.add_argument("--weights", default=None, help="member weights for mean, e.g. '1 2 1'")
    robust.add_argument("--json", action="store_true", help="print one JSON object")
    _add_flags(robust, [f for f in _CASE_FLAGS if f[1] != "delay"], "case (every member)")
    _add_running(robust, parallel=False)

    batch = commands.add_parser(
        "tune-batch",
        help="tune every row of a CSV file in one batched call",
        description="CSV columns: num, den (space-separated, highest power first) or plant (an "
        "expression), ts, po, and optional delay, structure, tf, name, criterion, load_weight, "
        "setpoint_weight, derivative_weight, ms_max, mt_max, u_max, noise_max, sample_time; "
        "the case flags fill cells a row leaves empty. One output row per input row, in "
        "order: its case number, its settings as used, the result's figures and an error "
        "column; with -o the file is written after every chunk, atomically, and --resume "
        "continues an interrupted run.",
    )
    batch.add_argument("cases", help="input CSV file ('-' for stdin)")
    batch.add_argument("-o", "--output", default="-", help="output CSV file (default stdout)")
    batch.add_argument(
        "--strict",
        action="store_true",
        help="stop at the first bad row instead of reporting it and going on",
    )
    batch.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run: keep the rows already in -o",
    )
    _add_flags(batch, _CASE_FLAGS, "defaults for empty columns")
    _add_running(batch)

    sweep = commands.add_parser(
        "sweep",
        help="tune plants x structures x a Ts/PO grid from a TOML file",
        description="Results are written after every chunk (atomically), so an interrupted "
        "sweep keeps what it finished; --resume continues it without repeating rows. Search "
        "flags override the config's [options].",
    )
    sweep.add_argument("config", help="TOML file (see sostiae_jax.sweep for the format)")
    sweep.add_argument("-o", "--output", help="results CSV (default: 'output' in the config)")
    sweep.add_argument("--resume", action="store_true", help="continue an interrupted sweep")
    _add_running(sweep)

    plot = commands.add_parser(
        "plot",
        help="figures from a results CSV",
        description="Achieved vs requested Ts and PO, and heatmaps.",
    )
    plot.add_argument("results", help="a CSV from tune-batch or sweep")
    plot.add_argument("--out", default="figures", help="output folder (default ./figures)")

    reproduce = commands.add_parser(
        "reproduce",
        help="reproduce the paper and run the experiments",
        description="Table 1 and Figures 1-3, Astrom's benchmark, a design grid, a plant family "
        "against SIMC, a sampled target and the studies of the wider options; prints the "
        "tables, writes CSV and PNG files.",
    )
    reproduce.add_argument("--out", default="results", help="output folder (default ./results)")
    reproduce.add_argument("--quick", action="store_true", help="the small forms (for tests)")
    reproduce.add_argument("--only", nargs="+", metavar="NAME", help="run only these experiments")
    bar = reproduce.add_mutually_exclusive_group()
    bar.add_argument(
        "--progress",
        dest="progress",
        action="store_true",
        default=None,
        help="show a progress bar on stderr (default: when stderr is a terminal)",
    )
    bar.add_argument(
        "--no-progress", dest="progress", action="store_false", help="never show a progress bar"
    )
    return parser


def _progress(args: argparse.Namespace) -> bool:
    if args.progress is not None:
        return bool(args.progress)
    return sys.stderr.isatty()


def _values(args: argparse.Namespace, flags) -> dict[str, Any]:
    return {dest: getattr(args, dest) for _, dest, _, _ in flags if getattr(args, dest) is not None}


def _search_options(args: argparse.Namespace):
    from .case import split_options

    return split_options(_values(args, _SEARCH_FLAGS))


def _check_running(args: argparse.Namespace) -> None:
    """Refuse bad --workers / --scheduler / --threads before any work is done."""
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers {args.workers}: give a positive number of processes")
    if args.scheduler is not None and args.workers is not None:
        raise ValueError("--scheduler, --workers: give one (the scheduler's cluster has workers)")
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads {args.threads}: give a positive number of threads")
    elsewhere = "--scheduler" if args.scheduler is not None else "--workers"
    if args.threads not in (None, 1) and (
        args.scheduler is not None or args.workers not in (None, 1)
    ):
        raise ValueError(
            f"--threads, {elsewhere}: --threads runs chunks in this process; leave it out with "
            f"{elsewhere}"
        )


def _executor(args: argparse.Namespace):
    """``(running, close)`` from --workers / --scheduler / --threads: the runner's arguments
    (threads in this process, a local pool of N processes, or an executor on the Dask cluster
    of the scheduler, :mod:`sostiae_jax.cluster`) and the client's ``close``."""
    _check_running(args)
    workers = 1 if args.workers is None else args.workers
    if args.scheduler is None:
        return {"workers": workers, "threads": args.threads}, None
    from .cluster import connect

    client = connect(args.scheduler, name="--scheduler")
    try:
        if not client.nthreads():
            print(
                f"sostiae-jax: warning: --scheduler {args.scheduler}: no workers yet; the chunks "
                "wait until workers join",
                file=sys.stderr,
            )
        return {"executor": client.get_executor(pure=False)}, client.close
    except BaseException:
        client.close()
        raise


def _print_table(record: dict[str, Any], out) -> None:
    for key, value in record.items():
        if value is None:
            text = "-"
        else:
            text = f"{value:.6g}" if isinstance(value, float) else str(value)
        print(f"{key:>17}  {text}", file=out)


def _command_tune(args: argparse.Namespace) -> int:
    from .api import tune_cases
    from .case import make_case
    from .table import parse_coefficients

    if args.num is not None:
        if args.den is None:
            raise ValueError("den: --num needs --den, e.g. --num 1 --den '1 3 3 1'")
        plant: Any = (parse_coefficients(args.num, "num"), parse_coefficients(args.den, "den"))
    else:
        if args.den is not None:
            raise ValueError("den: use --den with --num, not with --plant")
        plant = args.plant
    values = _values(args, _CASE_FLAGS)
    structure = values.pop("structure", "PID")
    case = make_case(plant, args.ts, args.po, structure, **values)
    result = tune_cases([case], _search_options(args), progress=_progress(args))[0]
    record = result.to_dict()
    if args.json:
        print(json.dumps(record))
    else:
        _print_table(record, sys.stdout)
    return EXIT_OK


def _test_hold(rows_stored: int) -> None:
    """Test hook: with ``SOSTIAE_JAX_TEST_HOLD=N`` in the environment, once at least N rows are
    stored, say so on stderr and wait, mid-run, until Ctrl-C (so that an interrupt test cannot
    race the run). Nothing happens without the variable."""
    wanted = os.environ.get("SOSTIAE_JAX_TEST_HOLD")
    if not wanted or rows_stored < int(wanted):
        return
    from . import interrupt

    print(f"sostiae-jax: test hold: {rows_stored} rows stored", file=sys.stderr, flush=True)
    while not interrupt.requested():
        time.sleep(0.01)


def _family_from_flags(args: argparse.Namespace) -> list[Any]:
    """Members from repeated --plant, or one --plant and its --param ranges or samples."""
    from .robust import plant_family

    if not args.param:
        return list(args.plant)
    if len(args.plant) != 1:
        raise ValueError("--param: give one --plant with parameters, or several --plant, not both")
    ranges: dict[str, Any] = {}
    samples: dict[str, Any] = {}
    for text in args.param:
        name, sep, value = text.partition("=")
        name = name.strip()
        if not sep or not name or not value.strip():
            raise ValueError(f"--param {text!r}: give NAME=LOW:HIGH:NUM, NAME=VALUE or NAME=V1,V2")
        try:
            if ":" in value:
                parts = [float(v) for v in value.split(":")]
                if len(parts) not in (2, 3):
                    raise ValueError
                ranges[name] = tuple(parts)
            elif "," in value:
                samples[name] = [float(v) for v in value.split(",")]
            else:
                ranges[name] = float(value)
        except ValueError:
            raise ValueError(f"--param {text!r}: the values must be numbers") from None
    if samples and ranges:
        fixed = {k: v for k, v in ranges.items() if isinstance(v, float)}
        if len(fixed) != len(ranges):
            raise ValueError("--param: give ranges (a:b:n) or samples (v1,v2,...), not both")
        count = len(next(iter(samples.values())))
        samples.update({k: [v] * count for k, v in fixed.items()})
        ranges = {}
    if samples:
        return plant_family(args.plant[0], samples=samples)
    return plant_family(args.plant[0], **ranges)


def _command_tune_robust(args: argparse.Namespace) -> int:
    from .robust import tune_robust_batch
    from .table import parse_coefficients

    members = _family_from_flags(args)
    values = _values(args, [f for f in _CASE_FLAGS if f[1] != "delay"])
    structure = values.pop("structure", "PID")
    weights = None if args.weights is None else parse_coefficients(args.weights, "weights")
    search = _values(args, _SEARCH_FLAGS)
    result = tune_robust_batch(
        [members],
        args.ts,
        args.po,
        structure,
        aggregate=args.aggregate,
        weights=weights,
        progress=_progress(args),
        **values,
        **search,
    )[0]
    record = result.to_dict()
    if args.json:
        print(json.dumps(record))
        return EXIT_OK
    members_table = record.pop("members")
    _print_table(record, sys.stdout)
    print(
        "\nmember           objective       iae  settling  overshoot    ms  stable", file=sys.stdout
    )
    for member, row in zip(result.members, members_table, strict=True):
        print(
            f"{member.name[:14]:14s}  {row['objective'] or float('nan'):10.5g} "
            f"{row['iae'] or float('nan'):9.4g} {row['settling_time'] or float('inf'):9.4g} "
            f"{row['overshoot'] if row['overshoot'] is not None else float('inf'):10.4g} "
            f"{row['ms'] or float('nan'):5.3g}  {row['stable']}",
            file=sys.stdout,
        )
    return EXIT_OK


def _read_text(path: str, what: str) -> str:
    if path == "-":
        return sys.stdin.read()
    try:
        with open(path, encoding="utf-8") as stream:
            return stream.read()
    except OSError as error:
        raise ValueError(f"{what}: cannot read {path!r} ({error.strerror})") from None


def _command_tune_batch(args: argparse.Namespace) -> int:
    from .api import tune_cases
    from .result import RESULT_KEYS
    from .table import INPUT_COLUMNS, ResultStore, csv_text, read_cases_csv

    _check_running(args)
    if args.resume and args.output == "-":
        raise ValueError("--resume: continues an output file; give it with -o RESULTS.csv")
    options = _search_options(args)
    text = _read_text(args.cases, "cases")
    rows, cases, errors = read_cases_csv(text, _values(args, _CASE_FLAGS))
    bad = [e for e in errors if e]
    if bad and args.strict:
        raise ValueError(bad[0])
    for message in bad:
        print(f"sostiae-jax: warning: {message}; row skipped", file=sys.stderr)
    input_columns = [c for c in INPUT_COLUMNS if any(c in row for row in rows)]
    extra = [k for k in RESULT_KEYS if k not in input_columns]
    fieldnames = ["case", *input_columns, *extra, "error"]

    def record(index: int, result: Any | None) -> dict[str, Any]:
        """A bad row keeps its cells; a tuned row shows the settings as used (defaults filled
        in) and the result's figures."""
        out: dict[str, Any] = {"case": index, **{c: rows[index].get(c, "") for c in input_columns}}
        if result is None:
            out.update({k: "" for k in extra}, status="invalid_input", error=errors[index])
        else:
            out.update({k: v for k, v in result.to_dict().items() if k in fieldnames}, error="")
        return out

    store = ResultStore(args.output, fieldnames, resume=args.resume) if args.output != "-" else None
    done = store.done if store is not None else set()
    lines: dict[int, dict[str, Any]] = {}
    bad_rows = [record(i, None) for i, c in enumerate(cases) if c is None and i not in done]
    if store is not None and bad_rows:
        store.add(bad_rows)
    lines.update({int(r["case"]): r for r in bad_rows})
    todo = [i for i, c in enumerate(cases) if c is not None and i not in done]

    def finished(indices: list[int], results: list[Any]) -> None:
        new = [record(todo[i], r) for i, r in zip(indices, results, strict=True)]
        lines.update({int(r["case"]): r for r in new})
        if store is not None:
            store.add(new)
            _test_hold(len(store.rows))

    if todo:
        running, close = _executor(args)
        try:
            tune_cases(
                [cases[i] for i in todo],
                options,
                progress=_progress(args),
                on_chunk=finished,
                **running,
            )
        except KeyboardInterrupt:
            if store is None:  # to stdout: the finished rows are all there is to keep
                sys.stdout.write(csv_text(fieldnames, [lines[i] for i in sorted(lines)]))
            raise
        finally:
            if close is not None:
                close()
    if store is None:
        sys.stdout.write(csv_text(fieldnames, [lines[i] for i in sorted(lines)]))
    return EXIT_OK if not bad else EXIT_SOME_BAD


def _command_sweep(args: argparse.Namespace) -> int:
    from .result import RESULT_KEYS
    from .runner import tune_problems
    from .sweep import load_sweep
    from .table import ResultStore

    _check_running(args)
    sweep = load_sweep(args.config, _values(args, _SEARCH_FLAGS))
    output = args.output or sweep.output
    if not output:
        raise ValueError("output: give -o RESULTS.csv or 'output = ...' in the config")
    keys = [k for k in RESULT_KEYS if k not in ("name", "structure", "ts", "po")]
    families = any("members" in d for d in sweep.descriptions)
    columns = ["case", "name", "structure", "ts", "po", *keys]
    if families:
        columns += ["members", "aggregate"]
    store = ResultStore(output, columns, resume=args.resume)
    total = len(sweep.problems)
    todo = [i for i in range(total) if i not in store.done]
    if not todo:
        print(f"sostiae-jax: {output}: all {total} cases are done", file=sys.stderr)
        return EXIT_OK

    def finished(indices: list[int], results: list[Any]) -> None:
        rows = []
        for i, result in zip(indices, results, strict=True):
            values = result.to_dict()
            figures = {k: values.get(k) for k in keys}
            if "members" in values:  # a family: its worst member's IAE with its shared figures
                figures["iae"] = max(m["iae"] or float("inf") for m in values["members"])
            rows.append({**sweep.descriptions[todo[i]], **figures})
        store.add(rows)
        _test_hold(len(store.rows))

    running, close = _executor(args)
    try:
        tune_problems(
            [sweep.problems[i] for i in todo],
            sweep.options,
            progress=_progress(args),
            on_chunk=finished,
            **running,
        )
    finally:
        if close is not None:
            close()
    print(f"sostiae-jax: wrote {len(store.rows)} of {total} cases to {output}", file=sys.stderr)
    return EXIT_OK


def _command_reproduce(args: argparse.Namespace) -> int:
    from .experiments import EXPERIMENTS
    from .reproduce import run

    only = tuple(args.only) if args.only else EXPERIMENTS
    run(args.out, quick=args.quick, progress=_progress(args), only=only)
    return EXIT_OK


def _command_plot(args: argparse.Namespace) -> int:
    from .plots import plot_results

    for path in plot_results(args.results, args.out):
        print(path)
    return EXIT_OK


def _one_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sostiae-jax`` console script; returns the exit code."""
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as stop:  # --help, --version, or a usage error already printed
        return int(stop.code or 0) if isinstance(stop.code, int) else EXIT_USAGE
    if args.command is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    handlers = {
        "tune": _command_tune,
        "tune-robust": _command_tune_robust,
        "tune-batch": _command_tune_batch,
        "reproduce": _command_reproduce,
        "sweep": _command_sweep,
        "plot": _command_plot,
    }
    try:
        return handlers[args.command](args)
    except ValueError as error:
        print(f"sostiae-jax: error: {_one_line(error)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("sostiae-jax: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    except OSError as error:  # a file that cannot be read or written
        where = f"{error.filename}: " if error.filename else ""
        print(f"sostiae-jax: error: {where}{error.strerror or error}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as error:  # noqa: BLE001 - the CLI never prints a traceback
        print(
            f"sostiae-jax: internal error: {type(error).__name__}: {_one_line(error)} "
            "(please report it)",
            file=sys.stderr,
        )
        return 3


def run() -> NoReturn:
    """The ``sostiae-jax`` console script and ``python -m sostiae_jax``: :func:`main`, then
    the process ends without tearing down the interpreter.

    Once a command has returned, its files are closed and its threads are done; what a normal
    exit still does is a last garbage collection and the freeing of every object JAX, SciPy
    and NumPy made, 0.2-0.3 s of every process (a quarter-second of the 2.5-3 s a warm
    ``tune-batch`` of the 264-case grid takes; ``benchmarks/README.md``). So the exit functions
    (``atexit``: JAX's, logging's, Dask's) run and the standard streams are flushed, and then
    the process exits at once with the command's code. Where a thread that is not a daemon is
    still running (nothing of this package's), the exit is the normal one, which waits for it.
    """
    code = main()
    import atexit
    import threading

    others = [t for t in threading.enumerate() if t is not threading.current_thread()]
    run_exit_functions = getattr(atexit, "_run_exitfuncs", None)
    if run_exit_functions is None or any(not t.daemon for t in others):
        sys.exit(code)
    run_exit_functions()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a reader gone, or a closed stream: nothing to lose
            pass
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
