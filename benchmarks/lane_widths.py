"""Is a lane's evaluation the same whatever the width of the batch around it? (issue 15)

    python benchmarks/lane_widths.py            # set (a)'s evaluations, widths 1 to 288
    python benchmarks/lane_widths.py --set b --widths 1 2 8 24

A first ``tune_cases`` call on set (a) (or b) of ``throughput.py`` records one call of each
distinct shape of ``gauss_newton.linearise_step`` (the refinement's and the polish's evaluation:
the objective, its linearisation and the Gauss-Newton step), with each chunk evaluated whole
(no tiles). The script then runs each recorded call again on only its first N lanes per point,
for each width N of ``--widths``, together with ``objective.objective`` at the same points, and
reports, for the first lane, whether ``f``, the step and the objective are bit-identical to the
widest run's, and by how much they differ. No timing: the answer says whether a search that
compares values to the last bit would take the same path alone and in a batch.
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
    parser.add_argument("--set", default="a", choices=["a", "b"])
    parser.add_argument("--widths", type=int, nargs="+", default=[1, 3, 4, 8, 12, 16, 32, 48, 288])
    args = parser.parse_args()
    from step_timing import _first_lanes, record_evaluations

    import sostiae_jax as sj
    import sostiae_jax.gauss_newton as gauss_newton
    from sostiae_jax.objective import objective

    original = gauss_newton.linearise_step
    recorded = record_evaluations(args.set, whole=True)
    print(
        f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M %Z')}; "
        f"package at {os.path.dirname(sj.__file__)}, set ({args.set})\n"
    )
    print(
        "| kernel | grid steps | step | lanes | f same | step same | objective same "
        "| f diff | step diff |\n|---|---|---|---|---|---|---|---|---|"
    )
    for (kind, steps, shape, newton), (call_args, kwargs) in sorted(recorded.items()):
        widths = [w for w in args.widths if w <= shape[1]]
        runs = {}
        for width in widths:
            sliced = _first_lanes(call_args, width)
            f, step = original(*sliced, **kwargs)
            value = objective(sliced[0], sliced[1], sliced[2])
            runs[width] = (
                np.asarray(f)[0],
                np.asarray(step)[0],
                np.asarray(value).reshape(-1)[0],
            )
        f_ref, step_ref, value_ref = runs[max(widths)]
        for width, (f, step, value) in runs.items():
            print(
                f"| {kind} | {steps} | {'Newton' if newton else 'IRLS'} | {width} | "
                f"{f == f_ref} | {bool(np.array_equal(step, step_ref))} | {value == value_ref} | "
                f"{abs(f - f_ref):.1e} | {np.max(np.abs(step - step_ref)):.1e} |"
            )


if __name__ == "__main__":
    main()
