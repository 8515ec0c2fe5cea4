"""What a robust design grid costs against the members' individual design grids (issue 12).

    python benchmarks/robust_cost.py [--members 3] [--grid 4]

A family k/(s+1)^3 with k over [0.7, 1.4] (``--members`` points) and a ``--grid`` x ``--grid``
Ts/PO grid (Ts 3..8 s, PO 1..10 %), PID. In one process, each twice (the first call compiles,
the second is timed warm), same search options:

* ``tune_robust_batch``: one worst-case (``aggregate="max"``) design per spec, members x specs x
  starts as lanes of one batch;
* ``tune_batch``: every member tuned on its own at every spec (members x specs cases): the cost
  of the members' individual grids.

Prints the wall times and their ratio; with ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

os.environ.setdefault("SOSTIAE_JAX_CACHE_DIR", "")

import sostiae_jax as sj  # noqa: E402


def _timed(fn):
    fn()
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=3)
    parser.add_argument("--grid", type=int, default=4)
    parser.add_argument("--json")
    args = parser.parse_args()
    family = sj.plant_family("k/(s+1)^3", k=(0.7, 1.4), points=args.members)
    ts, po = np.meshgrid(np.linspace(3.0, 8.0, args.grid), np.linspace(1.0, 10.0, args.grid))
    ts, po = ts.ravel(), po.ravel()
    robust_s, robust = _timed(lambda: sj.tune_robust_batch([family], ts, po, "PID"))
    cases = [sj.make_case(p, t, o, "PID") for p in family for t, o in zip(ts, po, strict=True)]
    single_s, single = _timed(lambda: sj.tune_cases(cases))
    report = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "date": time.strftime("%Y-%m-%d"),
        "members": len(family),
        "specs": int(ts.size),
        "robust_designs_seconds_warm": robust_s,
        "individual_member_designs_seconds_warm": single_s,
        "ratio_robust_over_individual": robust_s / single_s,
        "robust_all_stable": bool(all(r.stable for r in robust)),
        "individual_all_stable": bool(np.all(single.stable)),
    }
    print(json.dumps(report, indent=2))
    if args.json:
        with open(args.json, "w") as stream:
            json.dump(report, stream, indent=2)


if __name__ == "__main__":
    main()
