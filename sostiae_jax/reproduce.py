"""``sostiae-jax reproduce``: run every experiment, print the tables, write CSV and PNG files."""

from __future__ import annotations

import importlib
import os
from typing import Any

from .experiments import EXPERIMENTS

__all__ = ["run"]


def run(
    out_dir: str = "results",
    quick: bool = False,
    progress: bool = True,
    only: tuple[str, ...] = EXPERIMENTS,
) -> dict[str, Any]:
    """Run the experiments named in ``only`` (all by default) into ``out_dir``.

    ``quick`` runs each in its small form (what the tests run). Returns a dict of the
    experiments' summaries by name.
    """
    unknown = [name for name in only if name not in EXPERIMENTS]
    if unknown:
        raise ValueError(
            f"only: unknown experiment(s) {', '.join(unknown)}; choose from "
            f"{', '.join(EXPERIMENTS)}"
        )
    os.makedirs(out_dir, exist_ok=True)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(only), desc="reproduce", unit="experiment")
    summaries: dict[str, Any] = {}
    try:
        for name in only:
            if bar is not None:
                bar.set_postfix_str(name)
            module = importlib.import_module(f".experiments.{name}", __package__)
            summaries[name] = module.run(out_dir, quick=quick)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    for name, summary in summaries.items():
        print(f"\n## {name}\n\n{summary['text']}")
    files = [path for summary in summaries.values() for path in summary["files"]]
    print(f"\nwrote {len(files)} files to {out_dir}")
    return summaries
