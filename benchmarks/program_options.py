"""Each program of a tuning run compiled with other XLA options: compile time and speed, in one
process (issue 15).

    python benchmarks/program_options.py                                    # LLVM level 3 vs 2
    python benchmarks/program_options.py --options '{}' '{"xla_backend_optimization_level": 1}'
    python benchmarks/program_options.py --set b --rounds 20

A first ``tune_cases`` call on set (a) (or ``--set b``) of ``throughput.py`` records the first
call of every program the package runs from Python, per distinct shape (as ``step_timing.py
--programs`` does: the screen's and the ranking's objectives, the refinement's and the polish's
evaluations, the report's responses). Each is then lowered once and compiled with each entry of
``--options`` (XLA options on top of the package's ``_setup.COMPILER_OPTIONS``; no persistent
cache, JAX's in-memory caches cleared before each compile), and the compiled programs are
called in turn, ``--rounds`` times each (after a warm-up): their compile time, their minimum and
median call time, and whether their outputs are bit-identical to the first entry's. One
process, the calls alternating: what an option costs a program's calls, beside what it saves
its compile, without the noise of comparing processes. Compile times are of one compile alone,
on an otherwise idle machine (a cold call compiles two programs at a time on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--set", default="a", choices=["a", "b"])
    parser.add_argument(
        "--options",
        nargs="+",
        default=["{}", '{"xla_backend_optimization_level": 2}'],
        help="JSON objects of XLA options (the first is the reference)",
    )
    parser.add_argument("--rounds", type=int, default=30, help="timed calls of each, alternating")
    args = parser.parse_args()
    variants = [json.loads(text) for text in args.options]
    os.environ["SOSTIAE_JAX_CACHE_DIR"] = ""  # no store, no persistent cache
    import jax
    from step_timing import record_programs

    import sostiae_jax as sj
    from sostiae_jax import _setup

    recorded = record_programs(args.set)
    jax.config.update("jax_enable_compilation_cache", False)
    print(
        f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M %Z')}; "
        f"set ({args.set}); package at {os.path.dirname(sj.__file__)}; "
        f"package options {_setup.COMPILER_OPTIONS}\n"
    )
    labels = [json.dumps(v) if v else "(as is)" for v in variants]
    print(
        "| program | second argument's shape | keywords | options | compile s "
        "| call ms min / median | median / reference's | outputs bit-identical |\n"
        "|---|---|---|---|---|---|---|---|"
    )
    for (name, shapes, keywords), (program, call_args, kwargs) in sorted(
        recorded.items(), key=lambda item: item[0]
    ):
        dynamic_args, dynamic_kwargs = program._key(call_args, kwargs)[1]
        compiled, seconds = [], []
        for options in variants:
            jax.clear_caches()
            lowered = program.top.lower(*call_args, **kwargs)
            start = time.perf_counter()
            compiled.append(lowered.compile(compiler_options=options or None))
            seconds.append(time.perf_counter() - start)
        outputs = [jax.block_until_ready(c(*dynamic_args, **dynamic_kwargs)) for c in compiled]
        times: list[list[float]] = [[] for _ in variants]
        for _ in range(args.rounds):
            for k, c in enumerate(compiled):
                start = time.perf_counter()
                jax.block_until_ready(c(*dynamic_args, **dynamic_kwargs))
                times[k].append(time.perf_counter() - start)
        reference = jax.tree_util.tree_leaves(outputs[0])
        medians = [float(np.median(t)) for t in times]
        for k, label in enumerate(labels):
            same = all(
                np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
                for a, b in zip(jax.tree_util.tree_leaves(outputs[k]), reference, strict=True)
            )
            print(
                f"| {name} | {shapes[0] if shapes else ''} | {keywords} | {label} | "
                f"{seconds[k]:.2f} | {1e3 * min(times[k]):.2f} / {1e3 * medians[k]:.2f} | "
                f"{medians[k] / medians[0]:.3f} | {'yes' if same else 'no'} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
