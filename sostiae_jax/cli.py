"""The ``sostiae-jax`` command line.

Unix habits: ``--help`` on every command, results on stdout (a table, ``--json`` or CSV), a
one-line ``sostiae-jax: error: ...`` on stderr with exit code 2 for bad input, never a traceback.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Sequence
from typing import Any

from .sweep import ResultStore

__all__ = ["main", "parse_coefficients", "read_cases_csv"]

EXIT_OK = 0
EXIT_USAGE = 2


class CliError(ValueError):
    """Bad input detected by the command line (reported in one line, exit code 2)."""


def parse_coefficients(text: str, name: str) -> list[float]:
    """Space- (or comma-) separated numbers, highest power first, e.g. ``"1 3 3 1"``."""
    parts = text.replace(",", " ").split()
    if not parts:
        raise CliError(f"{name}: give coefficients, highest power first, e.g. --{name} '1 3 3 1'")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise CliError(f"{name}: {text!r} is not a list of numbers, e.g. '1 3 3 1'") from None
    if not all(math.isfinite(v) for v in values):
        raise CliError(f"{name}: coefficients must be finite numbers (no nan or inf)")
    return values


def _tuning_options(args: argparse.Namespace) -> dict[str, Any]:
    values = {"starts": args.starts, "iterations": args.iterations, "seed": args.seed}
    return {k: v for k, v in values.items() if v is not None}


def _add_search_options(parser: argparse.ArgumentParser, defaults: bool = True) -> None:
    """--starts/--iterations/--seed; with ``defaults=False`` unset ones stay None (the config's)."""
    group = parser.add_argument_group("search")
    group.add_argument(
        "--starts",
        type=int,
        default=32 if defaults else None,
        help="starting points screened per case (default 32)",
    )
    group.add_argument(
        "--iterations",
        type=int,
        default=30 if defaults else None,
        help="most Gauss-Newton iterations on the search grid (default 30)",
    )
    group.add_argument(
        "--seed",
        type=int,
        default=0 if defaults else None,
        help="seed of the random starts (default 0)",
    )
    group.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes that tune chunks of cases in parallel (default 1)",
    )


def _build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="sostiae-jax",
        description="SOSTIAE PID tuning: minimise the IAE to a second-order target (Ts, PO).",
    )
    parser.add_argument("--version", action="version", version=f"sostiae-jax {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    tune = commands.add_parser(
        "tune",
        help="tune one plant",
        description="Tune one plant; prints a table, or one JSON object with --json.",
    )
    plant = tune.add_mutually_exclusive_group(required=True)
    plant.add_argument("--num", help="numerator coefficients, highest power first ('1')")
    plant.add_argument("--plant", help="expression in s, e.g. 'exp(-0.5*s)/(s+1)^2'")
    tune.add_argument("--den", help="denominator coefficients with --num ('1 3 3 1')")
    tune.add_argument("--delay", type=float, default=None, help="input dead time in seconds")
    tune.add_argument("--ts", type=float, required=True, help="target settling time, s (2 %% band)")
    tune.add_argument("--po", type=float, required=True, help="target overshoot, percent [0, 100)")
    tune.add_argument("--structure", default="PID", help="PI, PID (ideal) or PIDF (default PID)")
    tune.add_argument("--tf", type=float, default=None, help="PIDF derivative filter constant, s")
    tune.add_argument(
        "--ms-max", type=float, default=None, help="limit on the maximum sensitivity, e.g. 1.6"
    )
    tune.add_argument("--json", action="store_true", help="print one JSON object")
    _add_search_options(tune)

    batch = commands.add_parser(
        "tune-batch",
        help="tune every row of a CSV file in one batched call",
        description="CSV columns: num, den (space-separated, highest power first), delay, ts, po, "
        "structure, optional tf, ms_max and name. One output row per input row, in order.",
    )
    batch.add_argument("cases", help="input CSV file ('-' for stdin)")
    batch.add_argument("-o", "--output", default="-", help="output CSV file (default stdout)")
    batch.add_argument(
        "--strict",
        action="store_true",
        help="stop at the first bad row instead of reporting it and going on",
    )
    batch.add_argument("--progress", action="store_true", help="show a progress bar on stderr")
    batch.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run: keep the rows already in -o",
    )
    _add_search_options(batch)

    sweep = commands.add_parser(
        "sweep",
        help="tune plants x structures x a Ts/PO grid from a TOML file",
        description="Results are written after every chunk (atomically), so an interrupted "
        "sweep keeps what it finished; --resume continues it without repeating rows.",
    )
    sweep.add_argument("config", help="TOML file (see sostiae_jax.sweep for the format)")
    sweep.add_argument("-o", "--output", help="results CSV (default: 'output' in the config)")
    sweep.add_argument("--resume", action="store_true", help="continue an interrupted sweep")
    sweep.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _add_search_options(sweep, defaults=False)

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
        "against SIMC and a sampled target; prints the tables, writes CSV and PNG files.",
    )
    reproduce.add_argument("--out", default="results", help="output folder (default ./results)")
    reproduce.add_argument("--quick", action="store_true", help="fewer starts (for tests)")
    reproduce.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    reproduce.add_argument(
        "--only",
        nargs="+",
        metavar="NAME",
        help="run only these experiments (table1 astrom design_grid plant_family user_target)",
    )
    return parser


def _print_table(record: dict[str, Any], out) -> None:
    for key, value in record.items():
        text = f"{value:.6g}" if isinstance(value, float) else str(value)
        print(f"{key:>15}  {text}", file=out)


def _command_tune(args: argparse.Namespace) -> int:
    from .api import tune

    if args.num is not None:
        if args.den is None:
            raise CliError("den: --num needs --den, e.g. --num 1 --den '1 3 3 1'")
        plant: Any = (parse_coefficients(args.num, "num"), parse_coefficients(args.den, "den"))
    else:
        if args.den is not None:
            raise CliError("den: use --den with --num, not with --plant")
        plant = args.plant
    result = tune(
        plant,
        args.ts,
        args.po,
        args.structure,
        tf=args.tf,
        delay=args.delay,
        ms_max=args.ms_max,
        **_tuning_options(args),
    )
    record = result.to_dict()
    if args.json:
        print(json.dumps(record))
    else:
        _print_table(record, sys.stdout)
    return EXIT_OK


INPUT_COLUMNS = ("num", "den", "delay", "ts", "po", "structure", "tf", "ms_max", "name")


def read_cases_csv(text: str):
    """Parse tune-batch CSV text into ``(rows, cases, errors)``.

    ``cases[i]`` is a validated :class:`~sostiae_jax.api.Case` or ``None``; ``errors[i]`` the
    one-line message for a bad row (row numbers count the header as row 1).
    """
    from .api import make_case

    reader = csv.DictReader(text.splitlines())
    if reader.fieldnames is None:
        raise CliError("cases: the CSV file is empty; it needs a header num,den,delay,ts,po,...")
    fields = [f.strip() for f in reader.fieldnames]
    missing = [c for c in ("num", "den", "ts", "po") if c not in fields]
    if missing:
        raise CliError(f"cases: missing column(s) {', '.join(missing)}; header needs num,den,ts,po")
    rows: list[dict[str, str]] = []
    cases: list[Any] = []
    errors: list[str] = []
    for number, raw in enumerate(reader, start=2):
        row = {k.strip(): (v or "").strip() for k, v in raw.items() if k is not None}
        rows.append(row)
        try:
            if None in raw:
                raise CliError("more fields than the header has columns")
            delay = _number(row["delay"], "delay") if row.get("delay") else None
            tf = _number(row["tf"], "tf") if row.get("tf") else None
            case = make_case(
                (parse_coefficients(row["num"], "num"), parse_coefficients(row["den"], "den")),
                _number(row["ts"], "ts"),
                _number(row["po"], "po"),
                row.get("structure") or "PID",
                tf=tf,
                delay=delay,
                name=row.get("name", ""),
                ms_max=_number(row["ms_max"], "ms_max") if row.get("ms_max") else None,
            )
            cases.append(case)
            errors.append("")
        except ValueError as error:
            cases.append(None)
            errors.append(f"row {number}: {error}")
    return rows, cases, errors


def _number(text: str, name: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise CliError(f"{name}: {text!r} is not a number") from None


def _command_tune_batch(args: argparse.Namespace) -> int:
    from .api import TuneOptions, tune_cases
    from .result import RESULT_KEYS

    if args.cases == "-":
        text = sys.stdin.read()
    else:
        try:
            with open(args.cases, encoding="utf-8") as stream:
                text = stream.read()
        except OSError as error:
            raise CliError(f"cases: cannot read {args.cases!r} ({error.strerror})") from None
    rows, cases, errors = read_cases_csv(text)
    bad = [e for e in errors if e]
    if bad and args.strict:
        raise CliError(bad[0])
    for message in bad:
        print(f"sostiae-jax: warning: {message}; row skipped", file=sys.stderr)
    input_columns = [c for c in INPUT_COLUMNS if any(c in row for row in rows)]
    extra = [k for k in RESULT_KEYS if k not in input_columns]
    fieldnames = ["case", *input_columns, *extra, "error"]

    def record(index: int, result: Any | None) -> dict[str, Any]:
        out: dict[str, Any] = {"case": index, **{c: rows[index].get(c, "") for c in input_columns}}
        if result is None:
            out.update({k: "" for k in extra}, status="invalid_input", error=errors[index])
        else:
            values = result.to_dict()
            out.update({k: ("" if values[k] is None else values[k]) for k in extra}, error="")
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

    if todo:
        tune_cases(
            [cases[i] for i in todo],
            TuneOptions(**_tuning_options(args)),
            progress=args.progress,
            on_chunk=finished,
            workers=args.workers,
        )
    if store is None:
        sys.stdout.write(_csv_text(fieldnames, [lines[i] for i in sorted(lines)]))
    return EXIT_OK if not bad else 1


def _command_sweep(args: argparse.Namespace) -> int:
    from .api import TuneOptions, tune_cases
    from .result import RESULT_KEYS
    from .sweep import load_sweep

    cases, descriptions, options, output = load_sweep(args.config)
    output = args.output or output
    if not output:
        raise CliError("output: give -o RESULTS.csv or 'output = ...' in the config")
    settings = {**options, **{k: v for k, v in _tuning_options(args).items() if v is not None}}
    keys = [k for k in RESULT_KEYS if k not in ("name", "structure", "ts", "po")]
    store = ResultStore(
        output, ["case", "name", "structure", "ts", "po", *keys], resume=args.resume
    )
    todo = [i for i in range(len(cases)) if i not in store.done]
    if not todo:
        print(f"sostiae-jax: {output}: all {len(cases)} cases are done", file=sys.stderr)
        return EXIT_OK

    def finished(indices: list[int], results: list[Any]) -> None:
        rows = []
        for i, result in zip(indices, results, strict=True):
            values = result.to_dict()
            rows.append({**descriptions[todo[i]], **{k: values[k] for k in keys}})
        store.add(rows)

    tune_cases(
        [cases[i] for i in todo],
        TuneOptions(**settings),
        progress=not args.no_progress,
        on_chunk=finished,
        workers=args.workers,
    )
    print(
        f"sostiae-jax: wrote {len(store.rows)} of {len(cases)} cases to {output}", file=sys.stderr
    )
    return EXIT_OK


def _command_reproduce(args: argparse.Namespace) -> int:
    from .experiments import EXPERIMENTS
    from .reproduce import run

    only = tuple(args.only) if args.only else EXPERIMENTS
    run(args.out, quick=args.quick, progress=not args.no_progress, only=only)
    return EXIT_OK


def _command_plot(args: argparse.Namespace) -> int:
    from .sweep import plot_results

    for path in plot_results(args.results, args.out):
        print(path)
    return EXIT_OK


def _csv_text(fieldnames: Sequence[str], rows: Sequence[dict[str, Any]]) -> str:
    import io

    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(fieldnames), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sostiae-jax`` console script; returns the exit code.

    Exit codes: 0 success, 1 finished with some bad rows reported (tune-batch), 2 bad input.
    """
    parser = _build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    handlers = {
        "tune": _command_tune,
        "tune-batch": _command_tune_batch,
        "reproduce": _command_reproduce,
        "sweep": _command_sweep,
        "plot": _command_plot,
    }
    try:
        return handlers[args.command](args)
    except ValueError as error:
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        print(f"sostiae-jax: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("sostiae-jax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
