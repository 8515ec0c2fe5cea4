"""Long runs that keep what they finished: the TOML sweep, a resumable result store, plots.

A sweep config (read with ``tomllib``) names plants, structures and a Ts/PO grid::

    output = "sweep.csv"            # optional; -o on the command line wins
    [grid]
    ts = [2.0, 3.0, 4.0]            # a list, or {start = 2.0, stop = 4.0, num = 3}
    po = [1.0, 5.0]
    [options]                        # any TuneOptions field
    starts = 8
    chunk_size = 64
    [[plant]]
    name = "third order"
    num = [1]
    den = [1, 3, 3, 1]               # or expr = "exp(-0.5*s)/(s+1)^2"
    delay = 0.0
    structures = ["PI", "PID"]       # or structure = "PID"
    tf = 0.1                         # PIDF only
    ms_max = 1.6                     # optional limit on the maximum sensitivity

Cases are every plant x structure x Ts x PO, numbered by ``case`` in that order. Results are
written after every chunk by :class:`ResultStore`, which rewrites the whole CSV to a temporary
file and renames it over the old one, so a killed run leaves a complete file of finished rows,
and ``--resume`` skips exactly those.
"""

from __future__ import annotations

import csv
import io
import math
import os
import sys
import tempfile
from collections.abc import Sequence
from typing import Any

import numpy as np

from .api import Case, make_case

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["ResultStore", "load_sweep", "plot_results"]


class ResultStore:
    """Rows keyed by an integer ``case`` column, kept in a CSV file that is replaced atomically."""

    def __init__(self, path: str, fieldnames: Sequence[str], resume: bool = False):
        self.path = path
        self.fieldnames = ["case", *[f for f in fieldnames if f != "case"]]
        self.rows: dict[int, dict[str, Any]] = {}
        if os.path.exists(path):
            if not resume:
                raise ValueError(
                    f"output: {path!r} exists; pass --resume to continue it or remove it"
                )
            with open(path, encoding="utf-8", newline="") as stream:
                for row in csv.DictReader(stream):
                    try:
                        self.rows[int(row["case"])] = row
                    except (KeyError, ValueError):
                        raise ValueError(
                            f"output: {path!r} is not a results file of this command (no case "
                            "column); choose another -o"
                        ) from None

    @property
    def done(self) -> set[int]:
        return set(self.rows)

    def add(self, rows: Sequence[dict[str, Any]]) -> None:
        """Add finished rows (each with a ``case`` key) and rewrite the file atomically."""
        for row in rows:
            self.rows[int(row["case"])] = row
        buffer = io.StringIO()
        writer = csv.DictWriter(
            buffer, fieldnames=self.fieldnames, lineterminator="\n", extrasaction="ignore"
        )
        writer.writeheader()
        for key in sorted(self.rows):
            writer.writerow({k: ("" if v is None else v) for k, v in self.rows[key].items()})
        directory = os.path.dirname(os.path.abspath(self.path))
        handle, temporary = tempfile.mkstemp(dir=directory, prefix=".sostiae-", suffix=".csv")
        try:
            with os.fdopen(handle, "w", encoding="utf-8", newline="") as stream:
                stream.write(buffer.getvalue())
                stream.flush()
                os.fsync(stream.fileno())
            os.replace(temporary, self.path)
        except BaseException:
            if os.path.exists(temporary):
                os.unlink(temporary)
            raise


def _axis(value: Any, name: str) -> list[float]:
    if isinstance(value, dict):
        try:
            return np.linspace(
                float(value["start"]), float(value["stop"]), int(value["num"])
            ).tolist()
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"grid.{name}: give a list or {{start, stop, num}}") from None
    if isinstance(value, int | float):
        return [float(value)]
    if isinstance(value, list) and value:
        return [float(v) for v in value]
    raise ValueError(f"grid.{name}: give a non-empty list of numbers or {{start, stop, num}}")


def load_sweep(path: str) -> tuple[list[Case], list[dict[str, Any]], dict[str, Any], str | None]:
    """Read a sweep config; returns ``(cases, descriptions, options, output)``.

    ``descriptions[i]`` holds the input columns of case ``i`` (plant name, structure, ts, po).
    """
    try:
        with open(path, "rb") as stream:
            config = tomllib.load(stream)
    except OSError as error:
        raise ValueError(f"config: cannot read {path!r} ({error.strerror})") from None
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"config: {path!r} is not valid TOML ({error})") from None
    grid = config.get("grid", {})
    if "ts" not in grid or "po" not in grid:
        raise ValueError("config: a [grid] table with ts and po is required")
    ts_axis, po_axis = _axis(grid["ts"], "ts"), _axis(grid["po"], "po")
    plants = config.get("plant")
    if not isinstance(plants, list) or not plants:
        raise ValueError("config: give at least one [[plant]] table")
    options = config.get("options", {})
    cases: list[Case] = []
    descriptions: list[dict[str, Any]] = []
    for number, entry in enumerate(plants, start=1):
        name = str(entry.get("name", f"plant{number}"))
        if "expr" in entry:
            plant: Any = str(entry["expr"])
        elif "num" in entry and "den" in entry:
            plant = (entry["num"], entry["den"])
        else:
            raise ValueError(f"plant {number}: give num and den, or expr")
        structures = entry.get("structures", [entry.get("structure", "PID")])
        for structure in structures:
            for ts in ts_axis:
                for po in po_axis:
                    try:
                        case = make_case(
                            plant,
                            ts,
                            po,
                            structure,
                            tf=entry.get("tf"),
                            delay=entry.get("delay"),
                            name=name,
                            ms_max=entry.get("ms_max"),
                        )
                    except ValueError as error:
                        raise ValueError(f"plant {number} ({name}): {error}") from None
                    cases.append(case)
                    descriptions.append(
                        {
                            "case": len(descriptions),
                            "name": name,
                            "structure": case.structure,
                            "ts": ts,
                            "po": po,
                        }
                    )
    return cases, descriptions, options, config.get("output")


def plot_results(path: str, out_dir: str) -> list[str]:
    """Figures from a results CSV (from ``tune-batch`` or ``sweep``): achieved vs requested
    settling time and overshoot, and, per plant and structure that form a Ts x PO grid, heatmaps
    of settling time, overshoot and IAE. Returns the paths written."""
    from .experiments._common import pyplot

    try:
        with open(path, encoding="utf-8", newline="") as stream:
            rows = list(csv.DictReader(stream))
    except OSError as error:
        raise ValueError(f"results: cannot read {path!r} ({error.strerror})") from None
    needed = {"ts", "po", "settling_time", "overshoot", "iae"}
    if not rows or not needed <= set(rows[0]):
        raise ValueError(f"results: {path!r} needs the columns {', '.join(sorted(needed))}")

    def number(row: dict[str, str], key: str) -> float:
        try:
            return float(row[key])
        except (TypeError, ValueError):
            return math.nan

    os.makedirs(out_dir, exist_ok=True)
    plt = pyplot()
    groups: dict[tuple[str, str], list[dict[str, str]]] = {}
    for row in rows:
        groups.setdefault((row.get("name", ""), row.get("structure", "")), []).append(row)
    files = []
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    for (name, structure), block in groups.items():
        label = f"{name} {structure}".strip()
        left.scatter(
            [number(r, "ts") for r in block],
            [number(r, "settling_time") for r in block],
            s=10,
            label=label,
        )
        right.scatter(
            [number(r, "po") for r in block],
            [number(r, "overshoot") for r in block],
            s=10,
            label=label,
        )
    for axis, what in ((left, "settling time (s)"), (right, "overshoot (%)")):
        low, high = axis.get_xlim()
        axis.plot([low, high], [low, high], "k--", lw=1)
        axis.set(xlabel=f"requested {what}", ylabel=f"achieved {what}")
        axis.legend(fontsize=7)
    figure.tight_layout()
    files.append(os.path.join(out_dir, "achieved_vs_requested.png"))
    figure.savefig(files[-1], dpi=100)
    plt.close(figure)
    for index, ((name, structure), block) in enumerate(groups.items(), start=1):
        ts_axis = sorted({number(r, "ts") for r in block})
        po_axis = sorted({number(r, "po") for r in block})
        if len(ts_axis) < 2 or len(po_axis) < 2 or len(block) != len(ts_axis) * len(po_axis):
            continue
        figure, axes = plt.subplots(1, 3, figsize=(14, 3.8))
        for axis, field in zip(axes, ("settling_time", "overshoot", "iae"), strict=True):
            values = np.full((len(po_axis), len(ts_axis)), np.nan)
            for r in block:
                values[po_axis.index(number(r, "po")), ts_axis.index(number(r, "ts"))] = number(
                    r, field
                )
            image = axis.pcolormesh(
                ts_axis, po_axis, np.ma.masked_invalid(values), shading="nearest"
            )
            figure.colorbar(image, ax=axis)
            axis.set(title=field, xlabel="requested Ts (s)", ylabel="requested PO (%)")
        figure.suptitle(f"{name} {structure}".strip())
        figure.tight_layout()
        files.append(os.path.join(out_dir, f"grid_{index}.png"))
        figure.savefig(files[-1], dpi=90)
        plt.close(figure)
    return files
