"""Experiment 6: the servo/regulator trade-off of a load weight, PID on 1/(s+1)^3.

``load_weight = w`` minimises the IAE to the paper's target (Ts = 2.5 s, PO = 1 %) plus ``w``
times the IAE after a unit load step at the plant input, here with ``ms_max = 2`` (without a
robustness limit, weights above 1 drive the ideal PID to its gain cap: Ms 4.5, measured). For
w from 0 (the paper's design) to 10, one batched call gives the front of tracking against load
rejection; the figure shows it with the setpoint and load responses of three of the designs.
"""

from __future__ import annotations

import os
from typing import Any

from ..api import tune_cases
from ..case import make_case, split_options
from ..table import write_csv
from ._common import markdown, pyplot, search_options

__all__ = ["WEIGHTS", "run"]

PLANT = "1/(s+1)^3"
TS, PO = 2.5, 1.0
MS_MAX = 2.0
WEIGHTS = (0.0, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0)


def run(out_dir: str = "results", quick: bool = False) -> dict[str, Any]:
    """Tune one design per weight; write ``load_tradeoff.csv`` and ``load_tradeoff.png``."""
    os.makedirs(out_dir, exist_ok=True)
    weights = (0.0, 1.0, 10.0) if quick else WEIGHTS
    cases = [make_case(PLANT, TS, PO, "PID", load_weight=w, ms_max=MS_MAX) for w in weights]
    results = tune_cases(cases, split_options(search_options(quick)))
    rows = []
    for weight, r in zip(weights, results, strict=True):
        tracking = r.objective - weight * r.load_iae
        rows.append(
            {
                "load_weight": weight,
                "kp": r.kp,
                "ki": r.ki,
                "kd": r.kd,
                "tracking_iae": tracking,
                "load_iae": r.load_iae,
                "load_peak": r.load_peak,
                "iae": r.iae,
                "overshoot": r.overshoot,
                "settling_time": r.settling_time,
                "ms": r.ms,
                "status": r.status.label,
                "_result": r,
            }
        )
    files = [write_csv(os.path.join(out_dir, "load_tradeoff.csv"), rows)]
    files.append(_figure(rows, os.path.join(out_dir, "load_tradeoff.png")))
    keys = ["load_weight", "kp", "ki", "kd", "tracking_iae", "load_iae", "load_peak", "ms"]
    text = (
        f"Servo/regulator trade-off, PID on {PLANT}, Ts = {TS} s, PO = {PO} %, Ms <= {MS_MAX} "
        "(objective = IAE to the target + w * load IAE):\n\n" + markdown(rows, keys)
    )
    return {"rows": rows, "files": files, "text": text}


def _figure(rows, path: str) -> str:
    plt = pyplot()
    figure, (front, setpoint, load) = plt.subplots(1, 3, figsize=(14, 3.8))
    front.plot([r["load_iae"] for r in rows], [r["tracking_iae"] for r in rows], "o-")
    for r in rows:
        front.annotate(f"w={r['load_weight']:g}", (r["load_iae"], r["tracking_iae"]), fontsize=7)
    front.set(xlabel="IAE after a unit load step", ylabel="IAE to the target", title="trade-off")
    shown = [rows[0], rows[len(rows) // 2], rows[-1]]
    target = rows[0]["_result"]
    setpoint.plot(target.t, target.y_target, "k--", lw=1, label="target")
    for r in shown:
        result = r["_result"]
        setpoint.plot(result.t, result.y, lw=1.3, label=f"w = {r['load_weight']:g}")
        load.plot(result.t, result.y_load, lw=1.3, label=f"w = {r['load_weight']:g}")
    setpoint.set(xlabel="t (s)", ylabel="y", title="setpoint step")
    load.set(xlabel="t (s)", ylabel="y", title="unit load step at the plant input")
    setpoint.legend(fontsize=7)
    load.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path
