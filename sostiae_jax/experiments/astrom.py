"""Experiment 2: PI on 1/(s+1)^3 against Astrom's benchmark (paper section 4.1, last part).

Sweeps a Ts x PO grid (PO down to 0) in one batched call and finds (a) the fastest design with
zero overshoot (achieved PO < 0.1 %) and (b) the design whose achieved (Ts, PO) is closest to
Astrom's Ms = 1.6 figures (8.12 s, 8.80 %), measured by the relative distance
``hypot((Ts - 8.12)/8.12, (PO - 8.80)/8.80)``. It also evaluates the published Astrom (Ms = 1.6),
Lambda and Ziegler-Nichols PI gains with the same metrics and prints them beside the figures the
paper quotes, saying where they differ.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from ..api import evaluate, tune_batch
from ._common import markdown, pyplot, search_options, write_csv

__all__ = ["PUBLISHED", "run"]

PLANT = ([1.0], [1.0, 3.0, 3.0, 1.0])
TARGET_TS, TARGET_PO = 8.12, 8.80
#: PI rows the paper quotes: method -> (Kp, Ki, Ts, PO, IAE) as published.
PUBLISHED = {
    "Astrom et al., Ms = 1.6": (1.2118, 0.4944, 8.12, 8.80, 2.5013),
    "paper SOSTIAE, zero overshoot": (0.6524, 0.3134, 6.8223, 0.0, 3.1903),
    "paper SOSTIAE, closest to Astrom": (1.2041, 0.4573, 10.5764, 8.3980, 2.4763),
    "Lambda tuning": (0.278, 0.145, 25.8, 0.0, 6.90),
    "Ziegler-Nichols": (3.60, 1.19, 18.0, 35.9, 1.40),
}
#: Horizon for evaluating the published rows (the loop with Lambda gains takes ~24 s to settle).
EVALUATION_TS = 16.0


def _grid(quick: bool) -> tuple[np.ndarray, np.ndarray]:
    if quick:
        return np.array([7.0, 8.0, 9.0, 10.0]), np.array([0.0, 0.5, 8.0])
    return np.linspace(5.0, 14.0, 19), np.array([0.0, 0.25, 0.5, 1, 2, 4, 6, 7, 8, 9, 10, 12])


def _row(method: str, result, spec: str, published=None) -> dict[str, Any]:
    row = {
        "method": method,
        "spec": spec,
        "kp": result.kp,
        "ki": result.ki,
        "settling_time": result.settling_time,
        "overshoot": result.overshoot,
        "iae": result.iae,
        "paper_settling_time": None,
        "paper_overshoot": None,
        "paper_iae": None,
        "note": "",
        "_result": result,
    }
    if published is not None:
        _, _, ts, po, iae = published
        row.update(paper_settling_time=ts, paper_overshoot=po, paper_iae=iae)
        differs = [
            name
            for name, ours, theirs, tol in (
                ("Ts", result.settling_time, ts, 0.05 * ts + 0.05),
                ("PO", result.overshoot, po, 0.1 * po + 0.1),
                ("IAE", result.iae, iae, 0.005 * iae),
            )
            if not abs(ours - theirs) <= tol
        ]
        row["note"] = ("differs from the paper in " + ", ".join(differs)) if differs else "agrees"
    return row


def run(out_dir: str = "results", quick: bool = False) -> dict[str, Any]:
    """Sweep, select, evaluate the published rows; write ``astrom.csv``, ``astrom_grid.csv``
    and ``astrom.png``. Returns ``{"rows", "zero_overshoot", "closest", "files", "text"}``."""
    os.makedirs(out_dir, exist_ok=True)
    ts_values, po_values = _grid(quick)
    ts, po = np.meshgrid(ts_values, po_values)
    sweep = tune_batch(PLANT, ts, po, "PI", **search_options(quick))
    stable = [r for r in sweep if r.stable]
    flat = [r for r in stable if r.overshoot < 0.1]
    zero = min(flat, key=lambda r: r.settling_time) if flat else None
    closest = min(
        stable,
        key=lambda r: math.hypot(
            (r.settling_time - TARGET_TS) / TARGET_TS, (r.overshoot - TARGET_PO) / TARGET_PO
        ),
    )
    rows = []
    if zero is not None:
        rows.append(_row("sostiae-jax, zero overshoot", zero, f"Ts={zero.ts:g}, PO={zero.po:g}"))
    rows.append(
        _row("sostiae-jax, closest to Astrom", closest, f"Ts={closest.ts:g}, PO={closest.po:g}")
    )
    for method, published in PUBLISHED.items():
        kp, ki = published[:2]
        result = evaluate(PLANT, kp, ki, 0.0, ts=EVALUATION_TS, po=1.0, structure="PI")
        rows.append(_row(method, result, "published gains", published))
    grid_rows = [
        {
            "ts": r.ts,
            "po": r.po,
            "kp": r.kp,
            "ki": r.ki,
            "settling_time": r.settling_time,
            "overshoot": r.overshoot,
            "iae": r.iae,
            "objective": r.objective,
            "stable": r.stable,
        }
        for r in sweep
    ]
    files = [
        write_csv(os.path.join(out_dir, "astrom.csv"), rows),
        write_csv(os.path.join(out_dir, "astrom_grid.csv"), grid_rows),
        _figure(rows, sweep, os.path.join(out_dir, "astrom.png")),
    ]
    keys = [
        "method",
        "spec",
        "kp",
        "ki",
        "settling_time",
        "overshoot",
        "iae",
        "paper_settling_time",
        "paper_overshoot",
        "paper_iae",
        "note",
    ]
    text = (
        "Astrom's benchmark, PI on 1/(s+1)^3 (published rows evaluated on t = 0:0.01:80):\n\n"
        + markdown(rows, keys)
    )
    return {"rows": rows, "zero_overshoot": zero, "closest": closest, "files": files, "text": text}


def _figure(rows, sweep, path: str) -> str:
    plt = pyplot()
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    for row in rows:
        result = row["_result"]
        left.plot(result.t, result.y, lw=1.3, label=row["method"])
    left.axhspan(0.98, 1.02, color="0.9", zorder=0)
    left.set(xlabel="t (s)", ylabel="y", title="PI on 1/(s+1)^3: step responses", xlim=(0, 40))
    left.legend(fontsize=7)
    stable = [r for r in sweep if r.stable]
    scatter = right.scatter(
        [r.settling_time for r in stable],
        [r.overshoot for r in stable],
        c=[r.iae for r in stable],
        cmap="viridis",
        s=18,
    )
    right.plot([TARGET_TS], [TARGET_PO], "r*", ms=12, label="Astrom Ms=1.6 (8.12 s, 8.8 %)")
    right.set(
        xlabel="achieved settling time (s)",
        ylabel="achieved overshoot (%)",
        title="the Ts x PO sweep",
    )
    figure.colorbar(scatter, ax=right, label="IAE")
    right.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path
