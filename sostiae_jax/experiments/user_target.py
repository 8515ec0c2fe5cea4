"""Experiment 5: tune to a target given as samples (the paper's second path).

The target is a measured-style first-order-plus-delay curve, ``1 - exp(-(t - 0.5)/2)`` after
0.5 s, sampled every 0.1 s with seeded noise of 0.5 %, for the plant ``e^{-0.5 s}/(s+1)^2`` with PI.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ..api import tune
from ._common import pyplot, search_options, write_csv

__all__ = ["measured_target", "run"]


def measured_target(horizon: float = 15.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The sampled target ``(t, y)``."""
    t = np.arange(0.0, horizon + 1e-9, 0.1)
    y = np.where(t > 0.5, 1.0 - np.exp(-(t - 0.5) / 2.0), 0.0)
    noise = np.random.default_rng(seed).normal(0.0, 0.005, t.size)
    return t, y + np.where(t > 0.5, noise, 0.0)


def run(out_dir: str = "results", quick: bool = False) -> dict[str, Any]:
    """Tune; write ``user_target.csv`` and ``user_target.png``."""
    os.makedirs(out_dir, exist_ok=True)
    t, y = measured_target()
    result = tune("exp(-0.5*s)/(s+1)^2", structure="PI", target=(t, y), **search_options(quick))
    rows = [
        {"t": float(a), "target": float(b), "response": float(c)}
        for a, b, c in zip(result.t[::10], result.y_target[::10], result.y[::10], strict=True)
    ]
    plt = pyplot()
    figure, axis = plt.subplots(figsize=(6, 3.5))
    axis.plot(t, y, ".", ms=3, color="0.5", label="target samples")
    axis.plot(result.t, result.y, lw=1.6, label="tuned loop")
    axis.set(xlabel="t (s)", ylabel="y", title="PI on e^{-0.5s}/(s+1)^2 tuned to samples")
    axis.legend()
    figure.tight_layout()
    path = os.path.join(out_dir, "user_target.png")
    figure.savefig(path, dpi=100)
    plt.close(figure)
    files = [write_csv(os.path.join(out_dir, "user_target.csv"), rows), path]
    text = (
        f"User target: Kp={result.kp:.4f}, Ki={result.ki:.4f}, IAE to the samples "
        f"{result.objective:.4f} over {result.t[-1]:g} s, {result.status.label}."
    )
    return {"result": result, "files": files, "text": text}
