"""Tables in and out: the cases CSV of ``tune-batch``, every CSV the package writes (one writer,
atomic), the resumable result store of long runs, and DataFrames.

Every CSV goes through :func:`csv_text` (header in a given order, ``None`` as an empty cell) and,
for files, :func:`write_atomic` (a temporary file renamed over the old one, so a reader or a
killed run never sees half a file). :class:`ResultStore` keeps rows keyed by an integer ``case``
column and rewrites its file atomically after every chunk, so an interrupted run keeps every
finished row and ``--resume`` skips exactly those.
"""

from __future__ import annotations

import csv
import io
import math
import os
import tempfile
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

__all__ = [
    "INPUT_COLUMNS",
    "csv_text",
    "write_atomic",
    "write_csv",
    "ResultStore",
    "read_cases_csv",
    "parse_coefficients",
    "DEFAULT_OPTIONS",
    "dataframe",
]

#: Columns of a ``tune-batch`` cases file: a plant as ``num`` and ``den`` (space-separated,
#: highest power first) or an expression ``plant``, a spec, and any case option.
INPUT_COLUMNS = (
    "num",
    "den",
    "plant",
    "delay",
    "ts",
    "po",
    "structure",
    "tf",
    "name",
    "criterion",
    "load_weight",
    "setpoint_weight",
    "derivative_weight",
    "ms_max",
    "mt_max",
    "u_max",
    "noise_max",
    "sample_time",
)
_NUMBERS = (
    "delay",
    "ts",
    "po",
    "tf",
    "load_weight",
    "setpoint_weight",
    "derivative_weight",
    "ms_max",
    "mt_max",
    "u_max",
    "noise_max",
    "sample_time",
)


def _cell(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, float | np.floating) and not math.isfinite(value):
        return ""
    return value


def csv_text(fieldnames: Sequence[str], rows: Iterable[dict[str, Any]]) -> str:
    """CSV text with the header ``fieldnames``; keys not in it are left out, missing ones and
    ``None`` are empty cells."""
    buffer = io.StringIO()
    writer = csv.DictWriter(
        buffer, fieldnames=list(fieldnames), lineterminator="\n", extrasaction="ignore"
    )
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _cell(v) for k, v in row.items()})
    return buffer.getvalue()


def _file_mode(path: str) -> int:
    """The mode a rewritten ``path`` keeps: its own, or a new file's (0o666 less the umask)."""
    try:
        return os.stat(path).st_mode & 0o7777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def write_atomic(path: str, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder, then rename.

    A reader (or a run killed meanwhile) sees the old file or the new one, never half of one;
    the file keeps its permissions (a new one gets the usual ``0o666`` less the umask). The
    folder is created if needed. Raises ``OSError`` if the folder is not writable.
    """
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    mode = _file_mode(path)
    handle, temporary = tempfile.mkstemp(dir=directory, prefix=".sostiae-", suffix=".tmp")
    try:
        with os.fdopen(handle, "w", encoding="utf-8", newline="") as stream:
            stream.write(text)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, mode)
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise


def write_csv(path: str, rows: Sequence[dict[str, Any]], fieldnames: Sequence[str] | None = None):
    """Write dict rows to ``path`` atomically; the header is ``fieldnames``, or the keys of the
    first row that do not start with ``_``. Returns the path."""
    if fieldnames is None:
        if not rows:
            raise ValueError(f"{path}: no rows to write; pass fieldnames for an empty table")
        fieldnames = [k for k in rows[0] if not k.startswith("_")]
    write_atomic(path, csv_text(list(fieldnames), rows))
    return path


class ResultStore:
    """Rows keyed by an integer ``case`` column, kept in a CSV file that is replaced atomically.

    A new store refuses an existing file unless ``resume`` (then it reads the rows back; the
    file's header must be ``fieldnames``, so a file of another command or another input is not
    mixed in). The folder is checked to be writable at once, not after the first chunk.
    """

    def __init__(self, path: str, fieldnames: Sequence[str], resume: bool = False):
        self.path = path
        self.fieldnames = ["case", *[f for f in fieldnames if f != "case"]]
        self.rows: dict[int, dict[str, Any]] = {}
        if os.path.isdir(path):
            raise ValueError(f"output: {path!r} is a folder; give a file name, e.g. results.csv")
        if os.path.exists(path):
            if not resume:
                raise ValueError(
                    f"output: {path!r} exists; pass --resume to continue it or remove it"
                )
            self._read()
        else:
            self._check_writable()

    def _read(self) -> None:
        foreign = (
            f"output: {self.path!r} is not a results file of this command and input; choose "
            "another -o"
        )
        try:
            with open(self.path, encoding="utf-8", newline="") as stream:
                reader = csv.DictReader(stream)
                if reader.fieldnames is not None and list(reader.fieldnames) != self.fieldnames:
                    raise ValueError(foreign)
                for row in reader:
                    try:
                        self.rows[int(row["case"])] = row
                    except (KeyError, TypeError, ValueError):
                        raise ValueError(foreign) from None
        except OSError as error:
            raise ValueError(f"output: cannot read {self.path!r} ({error.strerror})") from None
        except UnicodeDecodeError:
            raise ValueError(foreign) from None

    def _check_writable(self) -> None:
        directory = os.path.dirname(os.path.abspath(self.path))
        try:
            os.makedirs(directory, exist_ok=True)
            handle, temporary = tempfile.mkstemp(dir=directory, prefix=".sostiae-")
            os.close(handle)
            os.unlink(temporary)
        except OSError as error:
            raise ValueError(f"output: cannot write in {directory!r} ({error.strerror})") from None

    @property
    def done(self) -> set[int]:
        """The ``case`` numbers already in the file."""
        return set(self.rows)

    def add(self, rows: Sequence[dict[str, Any]]) -> None:
        """Add finished rows (each with a ``case`` key) and rewrite the file atomically."""
        for row in rows:
            self.rows[int(row["case"])] = row
        text = csv_text(self.fieldnames, (self.rows[k] for k in sorted(self.rows)))
        try:
            write_atomic(self.path, text)
        except OSError as error:
            raise ValueError(f"output: cannot write {self.path!r} ({error.strerror})") from None


def parse_coefficients(text: str, name: str) -> list[float]:
    """Space- (or comma-) separated numbers, highest power first, e.g. ``"1 3 3 1"``."""
    parts = text.replace(",", " ").split()
    if not parts:
        raise ValueError(f"{name}: give coefficients, highest power first, e.g. --{name} '1 3 3 1'")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"{name}: {text!r} is not a list of numbers, e.g. '1 3 3 1'") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name}: coefficients must be finite numbers (no nan or inf)")
    return values


def _number(text: str, name: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{name}: {text!r} is not a number") from None


#: Case options that may come as defaults for empty cells (e.g. from command-line flags).
DEFAULT_OPTIONS = tuple(c for c in INPUT_COLUMNS if c not in ("num", "den", "plant", "ts", "po"))


def _header(reader: csv.DictReader) -> list[str]:
    if reader.fieldnames is None:
        raise ValueError("cases: the CSV file is empty; it needs a header num,den,ts,po,...")
    fields = [f.strip() for f in reader.fieldnames]
    if "" in fields:
        raise ValueError(
            f"cases: column {fields.index('') + 1} of the header has no name; remove the empty "
            "column (a trailing comma?)"
        )
    repeated = sorted({f for f in fields if fields.count(f) > 1})
    if repeated:
        raise ValueError(f"cases: column(s) {', '.join(repeated)} given more than once")
    unknown = [f for f in fields if f not in INPUT_COLUMNS]
    if unknown:
        raise ValueError(
            f"cases: unknown column(s) {', '.join(unknown)}; valid columns: "
            f"{', '.join(INPUT_COLUMNS)}"
        )
    missing = [c for c in ("ts", "po") if c not in fields]
    if "plant" not in fields:
        missing = [c for c in ("num", "den") if c not in fields] + missing
    if missing:
        raise ValueError(
            f"cases: missing column(s) {', '.join(missing)}; the header needs num,den (or "
            "plant),ts,po"
        )
    return fields


def read_cases_csv(text: str, defaults: dict[str, Any] | None = None):
    """Parse ``tune-batch`` CSV text into ``(rows, cases, errors)``, one entry per data row.

    The columns are :data:`INPUT_COLUMNS`: a plant as ``num`` and ``den`` (space-separated,
    highest power first) or ``plant`` (an expression in ``s``), ``ts``, ``po``, and any case
    option. ``rows[i]`` is the row's cells (stripped); ``cases[i]`` a validated
    :class:`~sostiae_jax.case.Case` or ``None``; ``errors[i]`` ``""`` or the one-line message
    for a bad row, ``"row N: ..."`` with ``N`` its line in the file (the header is line 1).
    ``defaults`` (case options of :data:`DEFAULT_OPTIONS`, e.g. from command-line flags) fill
    the cells a row leaves empty. A header that lacks a required column, or has an unknown,
    empty or repeated one, is an error of the whole file (``ValueError``).
    """
    from .case import make_case

    defaults = dict(defaults or {})
    unknown = [k for k in defaults if k not in DEFAULT_OPTIONS]
    if unknown:
        raise ValueError(
            f"defaults: unknown case option(s) {', '.join(unknown)}; valid: "
            f"{', '.join(DEFAULT_OPTIONS)}"
        )
    reader = csv.DictReader(text.removeprefix("\ufeff").splitlines())
    _header(reader)
    rows: list[dict[str, str]] = []
    cases: list[Any] = []
    errors: list[str] = []
    for raw in reader:
        row = {k.strip(): (v or "").strip() for k, v in raw.items() if k is not None}
        rows.append(row)
        try:
            if None in raw:
                raise ValueError("more fields than the header has columns")
            if row.get("plant"):
                if row.get("num") or row.get("den"):
                    raise ValueError("plant: give num and den, or plant, not both")
                plant: Any = row["plant"]
            else:
                plant = (
                    parse_coefficients(row.get("num", ""), "num"),
                    parse_coefficients(row.get("den", ""), "den"),
                )
            values = {
                k: v for k, v in defaults.items() if k not in ("structure", "criterion", "name")
            }
            values.update({k: _number(row[k], k) for k in _NUMBERS if row.get(k)})
            case = make_case(
                plant,
                values.pop("ts", None),
                values.pop("po", None),
                row.get("structure") or defaults.get("structure") or "PID",
                name=row.get("name") or defaults.get("name", ""),
                criterion=row.get("criterion") or defaults.get("criterion") or "iae",
                **values,
            )
            cases.append(case)
            errors.append("")
        except ValueError as error:
            cases.append(None)
            errors.append(f"row {reader.line_num}: {error}")
    return rows, cases, errors


def dataframe(records: Sequence[dict[str, Any]], columns: Sequence[str]):
    """A ``pandas.DataFrame`` of ``records`` with ``columns``, one row per record; ``None``
    becomes NaN (a column that is ``None`` throughout is a float column of NaN)."""
    try:
        import pandas
    except ImportError:
        raise ValueError("to_dataframe: needs pandas; install it with pip install pandas") from None
    frame = pandas.DataFrame.from_records(list(records), columns=list(columns))
    for column in frame.columns:
        if frame[column].dtype == object and frame[column].isna().all():
            frame[column] = frame[column].astype(float)
    return frame
