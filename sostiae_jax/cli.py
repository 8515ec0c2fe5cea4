"""The ``sostiae-jax`` command line.

Unix habits: ``--help`` on every command, results on stdout (a table, ``--json`` or CSV), a
one-line ``sostiae-jax: error: ...`` on stderr with exit code 2 for bad input, never a traceback.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import tempfile
from collections.abc import Sequence
from typing import Any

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
    return {
        "starts": args.starts,
        "iterations": args.iterations,
        "seed": args.seed,
    }


def _add_search_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("search")
    group.add_argument("--starts", type=int, default=8, help="starts per case (default 8)")
    group.add_argument(
        "--iterations", type=int, default=200, help="Adam steps on the search grid (default 200)"
    )
    group.add_argument("--seed", type=int, default=0, help="seed of the random starts (default 0)")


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
    tune.add_argument("--json", action="store_true", help="print one JSON object")
    _add_search_options(tune)

    batch = commands.add_parser(
        "tune-batch",
        help="tune every row of a CSV file in one batched call",
        description="CSV columns: num, den (space-separated, highest power first), delay, ts, po, "
        "structure, optional tf and name. One output row per input row, in order.",
    )
    batch.add_argument("cases", help="input CSV file ('-' for stdin)")
    batch.add_argument("-o", "--output", default="-", help="output CSV file (default stdout)")
    batch.add_argument(
        "--strict",
        action="store_true",
        help="stop at the first bad row instead of reporting it and going on",
    )
    batch.add_argument("--progress", action="store_true", help="show a progress bar on stderr")
    _add_search_options(batch)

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
        **_tuning_options(args),
    )
    record = result.to_dict()
    if args.json:
        print(json.dumps(record))
    else:
        _print_table(record, sys.stdout)
    return EXIT_OK


INPUT_COLUMNS = ("num", "den", "delay", "ts", "po", "structure", "tf", "name")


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
            delay = float(row["delay"]) if row.get("delay") else None
            tf = float(row["tf"]) if row.get("tf") else None
            case = make_case(
                (parse_coefficients(row["num"], "num"), parse_coefficients(row["den"], "den")),
                _number(row["ts"], "ts"),
                _number(row["po"], "po"),
                row.get("structure") or "PID",
                tf=tf,
                delay=delay,
                name=row.get("name", ""),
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


def _write_atomic(path: str, text: str) -> None:
    directory = os.path.dirname(os.path.abspath(path))
    handle, temporary = tempfile.mkstemp(dir=directory, prefix=".sostiae-", suffix=".csv")
    try:
        with os.fdopen(handle, "w", encoding="utf-8", newline="") as stream:
            stream.write(text)
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise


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
    good = [c for c in cases if c is not None]
    results = (
        iter(tune_cases(good, TuneOptions(**_tuning_options(args)), progress=args.progress))
        if good
        else iter(())
    )
    input_columns = [c for c in INPUT_COLUMNS if any(c in row for row in rows)]
    extra = [k for k in RESULT_KEYS if k not in input_columns]
    fieldnames = input_columns + extra + ["error"]
    lines: list[dict[str, Any]] = []
    for row, case, message in zip(rows, cases, errors, strict=True):
        out: dict[str, Any] = {c: row.get(c, "") for c in input_columns}
        if case is not None:
            record = next(results).to_dict()
            out.update({k: ("" if record[k] is None else record[k]) for k in extra})
            out["error"] = ""
        else:
            out.update({k: "" for k in extra})
            out["status"] = "invalid_input"
            out["error"] = message
        lines.append(out)
    buffer = _csv_text(fieldnames, lines)
    if args.output == "-":
        sys.stdout.write(buffer)
    else:
        _write_atomic(args.output, buffer)
    return EXIT_OK if not bad else 1


def _command_reproduce(args: argparse.Namespace) -> int:
    from .experiments import EXPERIMENTS
    from .reproduce import run

    only = tuple(args.only) if args.only else EXPERIMENTS
    run(args.out, quick=args.quick, progress=not args.no_progress, only=only)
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
