"""Figures from a results CSV (``sostiae-jax plot``) and the matplotlib set-up of the package.

matplotlib is imported only when a figure is drawn, on the Agg backend (no display needed).
"""

from __future__ import annotations

import csv
import math
import os

import numpy as np

__all__ = ["pyplot", "plot_results"]


def pyplot():
    """matplotlib's pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_results(path: str, out_dir: str) -> list[str]:
    """Figures from a results CSV (from ``tune-batch`` or ``sweep``): achieved vs requested
    settling time and overshoot (``achieved_vs_requested.png``), and, per plant and structure
    whose rows form a full Ts x PO grid (at least 2 x 2), heatmaps of settling time, overshoot
    and IAE (``grid_N.png``). Empty cells (a figure never reached, a bad row) are left out.
    Returns the paths written; a file that cannot be read is a one-line ``ValueError``."""
    try:
        with open(path, encoding="utf-8", newline="") as stream:
            rows = list(csv.DictReader(stream))
    except OSError as error:
        raise ValueError(f"results: cannot read {path!r} ({error.strerror})") from None
    except (UnicodeDecodeError, csv.Error):
        raise ValueError(f"results: {path!r} is not a CSV file of tune-batch or sweep") from None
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
    groups: dict[tuple[str, str], list[dict[str, str]]] = {}  # by (name, structure)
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
        if any(f"{n} {s}".strip() for n, s in groups):
            axis.legend(fontsize=7)
    figure.tight_layout()
    files.append(os.path.join(out_dir, "achieved_vs_requested.png"))
    figure.savefig(files[-1], dpi=100)
    plt.close(figure)
    for index, ((name, structure), rows_of_group) in enumerate(groups.items(), start=1):
        block = [r for r in rows_of_group if math.isfinite(number(r, "ts") + number(r, "po"))]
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
