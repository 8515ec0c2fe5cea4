"""Experiment 1: the paper's Table 1 and Figures 1-3.

Tunes the paper's three plants ``1/(s+1)^n`` (n = 1, 2, 3) at Ts = 2.5 s, PO = 1 % in one batched
call, re-evaluates the paper's published SOSTIAE and pidtune gains with the same metrics, prints a
markdown table, and writes ``table1.csv`` and ``figure{1,2,3}.png`` to the output folder.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

from ..api import evaluate, tune_batch
from ..result import TuneResult
from ._common import pyplot, search_options, write_csv

__all__ = ["PAPER_TABLE1", "PAPER_PLANTS", "table1", "markdown", "run"]

#: The paper's plants, as (label, num, den).
PAPER_PLANTS = (
    ("1/(s+1)", [1.0], [1.0, 1.0]),
    ("1/(s+1)^2", [1.0], [1.0, 2.0, 1.0]),
    ("1/(s+1)^3", [1.0], [1.0, 3.0, 3.0, 1.0]),
)

#: Table 1 of the paper as published: plant -> method -> (Kp, Ki, Kd, Ts, PO, IAE).
PAPER_TABLE1: dict[str, dict[str, tuple[float, ...]]] = {
    "1/(s+1)": {
        "SOSTIAE": (0.8218, 1.3517, 0.0, 4.2876, 3.1773, 0.8696),
        "pidtune": (1.4316, 2.5948, 0.0, 3.1654, 6.0819, 0.5622),
    },
    "1/(s+1)^2": {
        "SOSTIAE": (2.2108, 1.1993, 0.5475, 3.0364, 2.1342, 0.8803),
        "pidtune": (2.0456, 1.4540, 0.6997, 4.7494, 6.5644, 0.9526),
    },
    "1/(s+1)^3": {
        "SOSTIAE": (2.8653, 1.1718, 2.6221, 1.8624, 1.9107, 0.9555),
        "pidtune": (2.1751, 0.8474, 1.3958, 4.2598, 4.2932, 1.2993),
    },
}

TS, PO = 2.5, 1.0


def table1(**options: Any) -> list[dict[str, Any]]:
    """Rows of the Table 1 reproduction: ours, and the paper's gains re-evaluated, per plant.

    Each row has ``plant, method, kp, ki, kd, settling_time, overshoot, iae, objective`` plus the
    paper's published ``paper_settling_time, paper_overshoot, paper_iae`` for its own rows.
    """
    plants = [(num, den) for _, num, den in PAPER_PLANTS]
    ours = tune_batch(plants, TS, PO, "PID", names=[p[0] for p in PAPER_PLANTS], **options)
    rows: list[dict[str, Any]] = []
    for (label, num, den), result in zip(PAPER_PLANTS, ours, strict=True):
        rows.append(_row(label, "sostiae-jax", result, None))
        for method, published in PAPER_TABLE1[label].items():
            kp, ki, kd = published[:3]
            evaluated = evaluate((num, den), kp, ki, kd, ts=TS, po=PO)
            rows.append(_row(label, f"paper {method}", evaluated, published))
    return rows


def _row(label: str, method: str, result: TuneResult, published: Sequence[float] | None):
    row: dict[str, Any] = {
        "plant": label,
        "method": method,
        "kp": result.kp,
        "ki": result.ki,
        "kd": result.kd,
        "settling_time": result.settling_time,
        "overshoot": result.overshoot,
        "iae": result.iae,
        "objective": result.objective,
        "paper_settling_time": "",
        "paper_overshoot": "",
        "paper_iae": "",
        "_result": result,
    }
    if published is not None:
        row.update(
            paper_settling_time=published[3], paper_overshoot=published[4], paper_iae=published[5]
        )
    return row


def markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The Table 1 reproduction as a markdown table (ours beside the paper's)."""
    lines = [
        "| plant | method | Kp | Ki | Kd | Ts (s) | PO (%) | IAE | objective | paper Ts | "
        "paper PO | paper IAE |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        paper = [
            f"{r[k]:.4f}" if r[k] != "" else ""
            for k in ("paper_settling_time", "paper_overshoot", "paper_iae")
        ]
        lines.append(
            f"| {r['plant']} | {r['method']} | {r['kp']:.4f} | {r['ki']:.4f} | {r['kd']:.4f} | "
            f"{r['settling_time']:.2f} | {r['overshoot']:.3f} | {r['iae']:.4f} | "
            f"{r['objective']:.5f} | {' | '.join(paper)} |"
        )
    return "\n".join(lines)


def _figures(rows: Sequence[dict[str, Any]], out_dir: str) -> list[str]:
    plt = pyplot()
    paths = []
    for index, (label, _, _) in enumerate(PAPER_PLANTS, start=1):
        ours = next(r for r in rows if r["plant"] == label and r["method"] == "sostiae-jax")
        pidtune = next(r for r in rows if r["plant"] == label and r["method"] == "paper pidtune")
        figure, axis = plt.subplots(figsize=(6, 3.6))
        result = ours["_result"]
        axis.plot(result.t, result.y_target, "k--", lw=1.2, label="target (Ts=2.5, PO=1 %)")
        axis.plot(result.t, result.y, lw=1.8, label="sostiae-jax")
        axis.plot(pidtune["_result"].t, pidtune["_result"].y, lw=1.2, label="pidtune (paper)")
        axis.axhspan(0.98, 1.02, color="0.9", zorder=0)
        axis.set(xlabel="t (s)", ylabel="y", title=f"Figure {index}: G(s) = {label}")
        axis.legend(loc="lower right")
        axis.grid(alpha=0.3)
        figure.tight_layout()
        path = os.path.join(out_dir, f"figure{index}.png")
        figure.savefig(path, dpi=110)
        plt.close(figure)
        paths.append(path)
    return paths


def run(out_dir: str = "results", quick: bool = False) -> dict[str, Any]:
    """Tune, print the table, write ``table1.csv`` and ``figure{1,2,3}.png`` to ``out_dir``.

    ``quick`` uses 4 starts instead of 8. Returns ``{"rows", "files", "text"}``.
    """
    os.makedirs(out_dir, exist_ok=True)
    rows = table1(**search_options(quick))
    files = [write_csv(os.path.join(out_dir, "table1.csv"), rows), *_figures(rows, out_dir)]
    text = (
        "Table 1 reproduction (sostiae-jax on t = 0:0.01:12.5; 'paper' columns are the published"
        " values;\nsettling times are on the grid, MATLAB interpolates):\n\n" + markdown(rows)
    )
    return {"rows": rows, "files": files, "text": text}
