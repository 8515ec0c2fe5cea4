"""Shared helpers of the experiments: search options, markdown tables, matplotlib, CSV."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ..plots import pyplot
from ..table import write_csv

__all__ = ["search_options", "pyplot", "write_csv", "fmt", "markdown"]


def search_options(quick: bool) -> dict[str, Any]:
    """Tuning options of an experiment: the defaults, or 4 starts in its quick form."""
    return {"starts": 4} if quick else {}


def fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return "" if value is None else str(value)


def markdown(rows: Sequence[dict[str, Any]], keys: Sequence[str]) -> str:
    """A markdown table of the given keys."""
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines)
