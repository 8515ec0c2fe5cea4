"""Experiment 3: a Ts x PO design grid on each of the paper's plants, in one batched call.

Heatmaps of the achieved settling time, overshoot, IAE, objective and the three gains, and a
plot of achieved against requested Ts and PO, which shows where a spec is beyond what a PID can
reach on the plant (the points leave the diagonal).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ..api import tune_batch
from ._common import pyplot, search_options, write_csv
from .table1 import PAPER_PLANTS

__all__ = ["run", "FIELDS"]

FIELDS = ("settling_time", "overshoot", "iae", "objective", "kp", "ki", "kd")


def _axes(quick: bool) -> tuple[np.ndarray, np.ndarray]:
    if quick:
        return np.linspace(1.5, 10.0, 4), np.linspace(0.0, 20.0, 4)
    return np.linspace(1.5, 10.0, 20), np.linspace(0.0, 20.0, 20)


def run(out_dir: str = "results", quick: bool = False) -> dict[str, Any]:
    """Tune the grid (20 x 20 per plant; 4 x 4 when ``quick``); write ``design_grid.csv``,
    ``design_grid_<n>.png`` per plant and ``design_grid_achieved.png``."""
    os.makedirs(out_dir, exist_ok=True)
    ts_axis, po_axis = _axes(quick)
    ts, po = np.meshgrid(ts_axis, po_axis)  # rows: PO, columns: Ts
    plants = [(num, den) for _, num, den in PAPER_PLANTS]
    batch = tune_batch(
        plants,
        ts,
        po,
        "PID",
        names=[p[0] for p in PAPER_PLANTS],
        **search_options(quick),
    )
    rows = [
        {
            "plant": r.name,
            "ts": r.ts,
            "po": r.po,
            "stable": r.stable,
            "status": r.status.label,
            **{f: getattr(r, f) for f in FIELDS},
        }
        for r in batch
    ]
    files = [write_csv(os.path.join(out_dir, "design_grid.csv"), rows)]
    per_plant = len(ts_axis) * len(po_axis)
    plt = pyplot()
    for index, (label, _, _) in enumerate(PAPER_PLANTS):
        block = rows[index * per_plant : (index + 1) * per_plant]
        figure, axes = plt.subplots(2, 4, figsize=(15, 6.5))
        for axis, field in zip(axes.ravel(), FIELDS, strict=False):
            values = np.array([r[field] for r in block], dtype=float).reshape(ts.shape)
            image = axis.pcolormesh(
                ts_axis, po_axis, np.ma.masked_invalid(values), shading="nearest", cmap="viridis"
            )
            figure.colorbar(image, ax=axis)
            axis.set(title=field, xlabel="requested Ts (s)", ylabel="requested PO (%)")
        axes.ravel()[-1].axis("off")
        figure.suptitle(f"Design grid, PID on {label}")
        figure.tight_layout()
        path = os.path.join(out_dir, f"design_grid_{index + 1}.png")
        figure.savefig(path, dpi=90)
        plt.close(figure)
        files.append(path)
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    for index, (label, _, _) in enumerate(PAPER_PLANTS):
        block = [r for r in rows[index * per_plant : (index + 1) * per_plant] if r["stable"]]
        left.scatter(
            [r["ts"] for r in block], [r["settling_time"] for r in block], s=10, label=label
        )
        right.scatter([r["po"] for r in block], [r["overshoot"] for r in block], s=10, label=label)
    for axis, name, top in (
        (left, "settling time (s)", ts_axis[-1]),
        (right, "overshoot (%)", po_axis[-1]),
    ):
        axis.plot([0, top], [0, top], "k--", lw=1, label="achieved = requested")
        axis.set(xlabel=f"requested {name}", ylabel=f"achieved {name}")
        axis.legend(fontsize=8)
    figure.suptitle("Achieved vs requested: off the diagonal, the spec is beyond a PID's reach")
    figure.tight_layout()
    path = os.path.join(out_dir, "design_grid_achieved.png")
    figure.savefig(path, dpi=100)
    plt.close(figure)
    files.append(path)
    unreachable = sum(
        1 for r in rows if r["stable"] and abs(r["settling_time"] - r["ts"]) > 0.25 * r["ts"]
    )
    text = (
        f"Design grid: {len(rows)} cases ({len(ts_axis)} Ts x {len(po_axis)} PO x 3 plants), "
        f"{sum(r['stable'] for r in rows)} stable; {unreachable} miss the requested settling "
        "time by more than 25 %."
    )
    return {"rows": rows, "files": files, "text": text}
