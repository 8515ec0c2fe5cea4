"""Shared helpers of the experiments: CSV writing, markdown tables, matplotlib set-up."""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from typing import Any


def search_options(quick: bool) -> dict[str, Any]:
    """Tuning options of an experiment: the defaults, or 4 starts in its quick form."""
    return {"starts": 4} if quick else {}


def pyplot():
    """matplotlib's pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_csv(path: str, rows: Sequence[dict[str, Any]]) -> str:
    """Write dict rows (keys starting with '_' are left out); returns the path."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    keys = [k for k in rows[0] if not k.startswith("_")]
    with open(path, "w", encoding="utf-8", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=keys, lineterminator="\n")
        writer.writeheader()
        writer.writerows({k: r[k] for k in keys} for r in rows)
    return path


def fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return "" if value is None else str(value)


def markdown(rows: Sequence[dict[str, Any]], keys: Sequence[str]) -> str:
    """A markdown table of the given keys."""
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines)
