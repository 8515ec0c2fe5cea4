"""Experiment 7: a sampled (digital) PID on the paper's plants, as the sample time grows.

Each of the paper's plants 1/(s+1)^n (n = 1, 2, 3) is tuned at the paper's spec (Ts = 2.5 s,
PO = 1 %) with a backward-Euler PID sampled every h (zero-order hold, the response between the
samples counted), for h / Ts from 1/100 to 1/5, beside the continuous design: how the best
objective degrades as the controller samples more slowly. One batched call per sample time.
"""

from __future__ import annotations

import os
from typing import Any

from ..api import tune_cases
from ..case import make_case, split_options
from ..table import write_csv
from ._common import markdown, pyplot, search_options
from .table1 import PAPER_PLANTS

__all__ = ["RATIOS", "run"]

TS, PO = 2.5, 1.0
RATIOS = (0.0, 0.01, 0.02, 0.04, 0.1, 0.2)


def run(out_dir: str = "results", quick: bool = False) -> dict[str, Any]:
    """Tune every plant at every h / Ts; write ``sampling.csv`` and ``sampling.png``."""
    os.makedirs(out_dir, exist_ok=True)
    ratios = (0.0, 0.04, 0.2) if quick else RATIOS
    options = split_options(search_options(quick))
    rows: list[dict[str, Any]] = []
    for ratio in ratios:
        h = ratio * TS or None
        cases = [
            make_case((num, den), TS, PO, "PID", sample_time=h) for _, num, den in PAPER_PLANTS
        ]
        for (label, _, _), r in zip(PAPER_PLANTS, tune_cases(cases, options), strict=True):
            rows.append(
                {
                    "plant": label,
                    "h_over_ts": ratio,
                    "sample_time": h,
                    "kp": r.kp,
                    "ki": r.ki,
                    "kd": r.kd,
                    "objective": r.objective,
                    "iae": r.iae,
                    "overshoot": r.overshoot,
                    "settling_time": r.settling_time,
                    "stable": r.stable,
                    "status": r.status.label,
                }
            )
    continuous = {r["plant"]: r["objective"] for r in rows if r["h_over_ts"] == 0.0}
    for row in rows:
        row["vs_continuous"] = row["objective"] / continuous[row["plant"]]
    files = [write_csv(os.path.join(out_dir, "sampling.csv"), rows)]
    files.append(_figure(rows, os.path.join(out_dir, "sampling.png")))
    keys = ["plant", "h_over_ts", "kp", "ki", "kd", "objective", "vs_continuous", "overshoot"]
    text = (
        f"Sampled PID (backward Euler, ZOH) at Ts = {TS} s, PO = {PO} %, against h / Ts "
        "(0 = continuous):\n\n" + markdown(rows, keys)
    )
    return {"rows": rows, "files": files, "text": text}


def _figure(rows, path: str) -> str:
    plt = pyplot()
    figure, axis = plt.subplots(figsize=(6, 3.8))
    for label, _, _ in PAPER_PLANTS:
        block = [r for r in rows if r["plant"] == label and r["h_over_ts"] > 0]
        axis.plot(
            [r["h_over_ts"] for r in block], [r["vs_continuous"] for r in block], "o-", label=label
        )
    axis.axhline(1.0, color="k", lw=0.8)
    axis.set(
        xscale="log",
        xlabel="h / Ts",
        ylabel="best objective / continuous",
        title="Sampled PID: the cost of sampling",
    )
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path
