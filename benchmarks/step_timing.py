"""One Gauss-Newton evaluation of each shape the search runs, timed alone (issue 15).

    python benchmarks/step_timing.py                       # this checkout, set (a)
    PYTHONPATH=/tmp/other python benchmarks/step_timing.py # another checkout's package

A first ``tune_cases`` call on set (a) of ``throughput.py`` records the arguments of every
``gauss_newton.linearise_step`` call (the objective, its forward-difference linearisation and
the step, one jitted program per shape); the script then times one call of each distinct shape
(``--calls`` times, after a warm-up) and reports the minimum and the median: the refinement's
evaluation (search grid, IRLS) and the polish's (reporting grid, Newton) at each compaction
level. Run it for two checkouts one after the other, twice, to compare them side by side.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=15, help="timed calls per shape")
    parser.add_argument("--set", default="a", choices=["a", "b"])
    args = parser.parse_args()
    import jax
    import throughput

    import sostiae_jax as sj
    import sostiae_jax.gauss_newton as gauss_newton
    import sostiae_jax.search as search

    recorded: dict = {}
    original = gauss_newton.linearise_step

    def recording(*call_args, **kwargs):
        arrays, theta, spec = call_args[:3]
        key = (spec.kind, spec.n_steps, tuple(theta.shape), bool(kwargs.get("newton", False)))
        recorded.setdefault(key, (call_args, kwargs))
        return original(*call_args, **kwargs)

    search.linearise_step = recording
    sj.tune_cases(throughput._cases(throughput.SETS[args.set][1]()))
    search.linearise_step = original
    print(
        f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M %Z')}; "
        f"package at {os.path.dirname(sj.__file__)}\n"
    )
    print(
        "| kernel | grid steps | points x lanes | step | ms min / median |\n|---|---|---|---|---|"
    )
    for (kind, steps, shape, newton), (call_args, kwargs) in sorted(recorded.items()):
        jax.block_until_ready(original(*call_args, **kwargs))
        times = []
        for _ in range(args.calls):
            start = time.perf_counter()
            jax.block_until_ready(original(*call_args, **kwargs))
            times.append(time.perf_counter() - start)
        step = "Newton (polish)" if newton else "IRLS (refine)"
        print(
            f"| {kind} | {steps} | {shape[0]} x {shape[1]} | {step} | "
            f"{1e3 * min(times):.1f} / {1e3 * np.median(times):.1f} |"
        )


if __name__ == "__main__":
    main()
