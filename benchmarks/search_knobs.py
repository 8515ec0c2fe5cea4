"""Search settings side by side in one process, alternating (issue 15).

    python benchmarks/search_knobs.py \\
        '{"search.POLISH_TILE": 64, "search.POLISH_PATIENCE": 4}' '{}' --repeat 5
    python benchmarks/search_knobs.py '{}' '{"batching.EXACT_ORDER": 0}' --set b

Each argument is one configuration: a JSON object mapping ``module.NAME`` (a module of the
package) to the value the constant takes for that configuration's runs (lists become tuples);
``{}`` is the code as it stands; a key ``options.NAME`` sets a :class:`sostiae_jax.TuneOptions`
field instead (``{"options.iterations": 20}``). The configurations run one after another,
``--repeat`` rounds after a first (compiling) one, all in this process, so the VM's drift hits
them alike; the script reports per configuration the minimum and median wall time and process
CPU time of the second and later calls of ``tune_cases`` on set (a), (b) or (c) of
``throughput.py``, the refinement's and the polish's evaluations (calls and lane-evaluations),
how its objectives compare with the first configuration's, and in how many cases the gains and
the objective are bit-identical to the first's, and on set (a) the gains of the paper's Table 1
cases (Ts 2.5 s, PO 1 %) to the four decimals the paper gives. Only constants that the package
reads at call time take effect (those of :mod:`sostiae_jax.search` and
:mod:`sostiae_jax.batching` do). A constant read only while a program is traced
(``gauss_newton.MODEL_ALPHAS``, the kernels' block sizes) does *not* take effect: the programs
compiled for the first configuration are reused, whatever the constant's value; compare those
with ``versions.py`` on patched checkouts.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))


def _apply(config: dict) -> dict:
    """Set the constants of ``config``; returns the previous values."""
    previous = {}
    for name, value in config.items():
        if name.startswith("options."):
            continue  # a tuning option: see _options
        module_name, _, attribute = name.rpartition(".")
        if not module_name or not attribute:
            raise SystemExit(
                f"configuration key {name!r}: use module.NAME, e.g. search.POLISH_TILE"
            )
        try:
            module = importlib.import_module(f"sostiae_jax.{module_name}")
        except ModuleNotFoundError:
            raise SystemExit(
                f"configuration key {name!r}: no module sostiae_jax.{module_name}"
            ) from None
        if not hasattr(module, attribute):
            raise SystemExit(
                f"configuration key {name!r}: sostiae_jax.{module_name} has no {attribute}"
            )
        previous[name] = getattr(module, attribute)
        setattr(module, attribute, tuple(value) if isinstance(value, list) else value)
    return previous


def _options(config: dict):
    """The :class:`sostiae_jax.TuneOptions` of ``config``'s ``options.NAME`` keys."""
    import sostiae_jax as sj

    fields = {k.removeprefix("options."): v for k, v in config.items() if k.startswith("options.")}
    try:
        return sj.TuneOptions(**fields)
    except (TypeError, ValueError) as error:
        raise SystemExit(f"configuration {json.dumps(config)}: {error}") from None


def _count_evaluations(counts: dict) -> None:
    """Count the refinement's and the polish's evaluations into ``counts``."""
    import sostiae_jax.search as search

    original = search.projected_gauss_newton

    def counted(evaluate, theta, lower, upper, iterations, tolerance=1e-10, **kwargs):
        role = "polish" if tolerance == search.POLISH_TOLERANCE else "refine"

        def wrapped(flat, active):
            calls, lanes = counts.get(role, (0, 0))
            counts[role] = (calls + 1, lanes + int(np.sum(active)))
            return evaluate(flat, active)

        return original(wrapped, theta, lower, upper, iterations, tolerance=tolerance, **kwargs)

    search.projected_gauss_newton = counted


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("configs", nargs="+", help="JSON objects of module.NAME: value")
    parser.add_argument("--set", default="a", choices=["a", "b", "c"])
    parser.add_argument("--repeat", type=int, default=3, help="timed rounds (default 3)")
    args = parser.parse_args()
    configs = []
    for text in args.configs:
        try:
            config = json.loads(text)
        except json.JSONDecodeError:
            config = None
        if not isinstance(config, dict):
            parser.error(f"configuration {text!r}: pass a JSON object such as '{{}}'")
        configs.append(config)
    for config in configs:  # every key checked before the first run
        _apply(_apply(config))
        _options(config)
    import throughput

    import sostiae_jax as sj

    cases = throughput._cases(throughput.SETS[args.set][1]())
    counts: dict = {}
    _count_evaluations(counts)
    wall: dict[int, list[float]] = {i: [] for i in range(len(configs))}
    cpu: dict[int, list[float]] = {i: [] for i in range(len(configs))}
    objectives, gains, evaluations = {}, {}, {}
    for round_ in range(args.repeat + 1):
        for i, config in enumerate(configs):
            previous = _apply(config)
            counts.clear()
            start, start_cpu = time.perf_counter(), time.process_time()
            results = sj.tune_cases(cases, _options(config))
            if round_:
                wall[i].append(time.perf_counter() - start)
                cpu[i].append(time.process_time() - start_cpu)
            _apply(previous)
            objectives[i] = np.array([r.objective for r in results])
            gains[i] = np.array([[r.kp, r.ki, r.kd] for r in results])
            evaluations[i] = dict(counts)
    print(
        f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M %Z')}; "
        f"set ({args.set}), {len(cases)} cases, {args.repeat} timed rounds\n"
    )
    print(
        "| configuration | wall s min / median | CPU s min / median | refine calls / lanes "
        "| polish calls / lanes | objectives vs the first: higher (>1e-6), worst; lower, best "
        "| bit-identical to the first (gains and objective) | sum |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for i, config in enumerate(configs):
        rel = objectives[i] / objectives[0] - 1.0
        refine = evaluations[i].get("refine", (0, 0))
        polish = evaluations[i].get("polish", (0, 0))
        same = np.all(gains[i] == gains[0], axis=1) & (objectives[i] == objectives[0])
        print(
            f"| `{json.dumps(config)}` | {min(wall[i]):.2f} / {np.median(wall[i]):.2f} | "
            f"{min(cpu[i]):.2f} / {np.median(cpu[i]):.2f} | {refine[0]} / {refine[1]} | "
            f"{polish[0]} / {polish[1]} | {(rel > 1e-6).sum()}, {rel.max():+.1e}; "
            f"{(rel < -1e-6).sum()}, {rel.min():+.1e} | {same.sum()} of {same.size} | "
            f"{objectives[i].sum():.6f} |"
        )
    if args.set == "a":  # the paper's Table 1 cases, whose gains it gives to 4 decimals
        rows = throughput.rows_a()
        table = [k for k, r in enumerate(rows) if r["ts"] == 2.5 and r["po"] == 1.0]
        print(
            "\nTable 1's cases (Ts 2.5 s, PO 1 %; the paper: 0.8218 / 1.3517 / 0, "
            "2.2108 / 1.1993 / 0.5475, 2.8653 / 1.1718 / 2.6221)\n\n"
            "| configuration | 1/(s+1) | 1/(s+1)^2 | 1/(s+1)^3 |\n|---|---|---|---|"
        )
        for i, config in enumerate(configs):
            cells = [" / ".join(f"{g:.4f}" for g in gains[i][k]) for k in table]
            print(f"| `{json.dumps(config)}` | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
