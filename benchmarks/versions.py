"""The default path's speed across versions, side by side on one machine (issues 11 and 15).

    git worktree add /tmp/sostiae-0.1 0aedb44          # the last commit before the redesign
    python benchmarks/versions.py /tmp/sostiae-0.1 .   # each checkout in its own fresh process

For each checkout: set (a) of throughput.py (264 cases, PID, the default options), the first
call in a fresh process (compiles included, no persistent cache) and the second (warm), and the
sum of the objectives. Uses only ``make_case`` and ``tune_cases``, which both versions have.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

CHILD = r"""
import json, os, sys, time
os.environ["SOSTIAE_JAX_CACHE_DIR"] = ""
sys.path.insert(0, sys.argv[1])
import sostiae_jax as sj
plants = [([1.0], [1.0, 1.0]), ([1.0], [1.0, 2.0, 1.0]), ([1.0], [1.0, 3.0, 3.0, 1.0])]
ts = (1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 7.0, 10.0)
po = (0.5, 1.0, 2.0, 3.0, 5.0, 7.0, 10.0, 12.0, 15.0, 20.0, 25.0)
cases = [sj.make_case(p, t, o, "PID") for p in plants for t in ts for o in po]
t0 = time.perf_counter(); sj.tune_cases(cases); first = time.perf_counter() - t0
t0 = time.perf_counter(); r = sj.tune_cases(cases); second = time.perf_counter() - t0
print(json.dumps({"checkout": sys.argv[1], "module": sj.__file__, "first_s": first,
                  "second_s": second, "sum_objective": float(sum(x.objective for x in r))}))
"""


def main() -> None:
    rows = []
    for checkout in sys.argv[1:] or ["."]:
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        run = subprocess.run(
            [sys.executable, "-c", CHILD, os.path.abspath(checkout)],
            capture_output=True,
            text=True,
            check=True,
            env=env,
            cwd="/",
        )
        rows.append(json.loads(run.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    print("\n| checkout | first call s | second call s | sum of objectives |\n|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['checkout']} | {row['first_s']:.1f} | {row['second_s']:.2f} | "
            f"{row['sum_objective']:.6f} |"
        )


if __name__ == "__main__":
    main()
