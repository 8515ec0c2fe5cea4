"""One Gauss-Newton evaluation of each shape the search runs, timed alone (issue 15).

    python benchmarks/step_timing.py                       # this checkout, set (a)
    python benchmarks/step_timing.py --programs --set b    # every program, set (b)
    PYTHONPATH=/tmp/other python benchmarks/step_timing.py # another checkout's package

A first ``tune_cases`` call on set (a) of ``throughput.py`` records the arguments of every
``gauss_newton.linearise_step`` call (the objective, its forward-difference linearisation and
the step, one jitted program per shape); the script then times one call of each distinct shape
(``--calls`` times, after a warm-up) and reports the minimum and the median: the refinement's
evaluation (search grid, IRLS) and the polish's (reporting grid, Newton), each in its tiles
(``search.REFINE_TILE``). Run it for two checkouts one after the other, twice, to compare them
side by side.

``--lanes 48 96 288`` records the chunk's evaluations whole (no tiles, see
``search.REFINE_TILE``) and times each on its first N lanes per point instead, with the time per
lane: what sets the tile sizes. ``--screen 4 8 64`` times instead the objective of the screened
points of each chunk (``search.objective_values``, recorded in one call) on blocks of the first N
points, with the time for all of them in such blocks: what sets ``search.OBJECTIVE_LANES``.
``--concurrent 1 2 4 6`` times N calls of each tile shape at once, dispatched from one thread
and from ``search.TILE_THREADS`` threads: what sets ``search.TILE_THREADS``. ``--programs``
times instead one call of every program the package runs (each of its jitted programs per
distinct shape: the screen's and the ranking's objectives, the evaluations, the report's
responses), as a second call meets them.
"""

from __future__ import annotations

import argparse
import functools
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
    parser.add_argument(
        "--lanes", type=int, nargs="*", default=[], help="time on the first N lanes per point"
    )
    parser.add_argument(
        "--screen", type=int, nargs="*", default=[], help="time the screen in blocks of N points"
    )
    parser.add_argument(
        "--concurrent", type=int, nargs="*", default=[], help="time N tile calls at once"
    )
    parser.add_argument(
        "--programs", action="store_true", help="time one call of every program, per shape"
    )
    args = parser.parse_args()
    if args.programs:
        programs(args)
        return
    if args.screen:
        screen(args)
        return
    if args.concurrent:
        concurrent(args)
        return
    import sostiae_jax as sj
    import sostiae_jax.gauss_newton as gauss_newton

    original = gauss_newton.linearise_step
    recorded = record_evaluations(args.set, whole=bool(args.lanes))  # whole chunks, to slice
    print(
        f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M %Z')}; "
        f"package at {os.path.dirname(sj.__file__)}\n"
    )
    print(
        "| kernel | grid steps | points x lanes | step | ms min / median | us per lane |\n"
        "|---|---|---|---|---|---|"
    )
    for (kind, steps, shape, newton), (call_args, kwargs) in sorted(recorded.items()):
        for lanes in args.lanes or [shape[1]]:
            if lanes > shape[1]:
                continue
            sliced, sliced_kwargs = _first_lanes(call_args, kwargs, lanes)
            times = _timed(functools.partial(original, *sliced, **sliced_kwargs), args.calls)
            step = "Newton (polish)" if newton else "IRLS (refine)"
            print(
                f"| {kind} | {steps} | {shape[0]} x {lanes} | {step} | "
                f"{1e3 * min(times):.1f} / {1e3 * np.median(times):.1f} | "
                f"{1e6 * min(times) / (shape[0] * lanes):.1f} |"
            )


def record_evaluations(set_name: str, whole: bool = False) -> dict:
    """``{(kind, grid steps, theta shape, newton): (args, kwargs)}``: one call of each distinct
    shape of ``gauss_newton.linearise_step`` in a ``tune_cases`` call on set ``set_name`` of
    ``throughput.py`` (``whole``: each chunk evaluated whole, not in tiles)."""
    import throughput

    import sostiae_jax as sj
    import sostiae_jax.gauss_newton as gauss_newton
    import sostiae_jax.search as search

    recorded: dict = {}
    original = gauss_newton.linearise_step

    def recording(*call_args, **kwargs):
        arrays, theta, spec = call_args[:3]
        key = (spec.kind, spec.n_steps, tuple(theta.shape), bool(kwargs.get("newton", False)))
        if not bool(kwargs.get("values_only", False)):  # the evaluations, not the screen or
            recorded.setdefault(key, (call_args, kwargs))  # the ranking (the same programs)
        return original(*call_args, **kwargs)

    tiles = search.REFINE_TILE, search.POLISH_TILE, search.WHOLE_LANES
    search.linearise_step = recording
    if whole:
        search.REFINE_TILE = search.POLISH_TILE = search.WHOLE_LANES = 10**9
    try:
        sj.tune_cases(throughput._cases(throughput.SETS[set_name][1]()))
    finally:
        search.linearise_step = original
        search.REFINE_TILE, search.POLISH_TILE, search.WHOLE_LANES = tiles
    return recorded


def record_programs(set_name: str) -> dict:
    """``{(name, second argument's shape, keywords): (program, args, kwargs)}``: the first call
    of each of the package's programs (``_setup._Program``, called from Python, not inside a
    trace) per distinct shape in a ``tune_cases`` call on set ``set_name`` of
    ``throughput.py``."""
    import jax
    import throughput

    import sostiae_jax as sj
    from sostiae_jax import _setup

    recorded: dict = {}
    original = _setup._Program.__call__

    def recording(self, *call_args, **kwargs):
        leaves = jax.tree_util.tree_leaves((call_args, kwargs))
        if not any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):  # not inside a trace
            shapes = tuple(tuple(np.shape(leaf)) for leaf in call_args[1:2])
            key = (self._name.rsplit(".", 1)[1], shapes, repr(sorted(kwargs.items())))
            recorded.setdefault(key, (self, call_args, kwargs))
        return original(self, *call_args, **kwargs)

    _setup._Program.__call__ = recording
    try:
        sj.tune_cases(throughput._cases(throughput.SETS[set_name][1]()))
    finally:
        _setup._Program.__call__ = original
    return recorded


def programs(args) -> None:
    """One call of each of the package's programs per distinct shape, recorded in a first
    ``tune_cases`` call on the set and timed alone."""
    import sostiae_jax as sj

    recorded = record_programs(args.set)
    print(
        f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M %Z')}; "
        f"set ({args.set}); package at {os.path.dirname(sj.__file__)}\n"
    )
    print("| program | second argument's shape | keywords | ms min / median |\n|---|---|---|---|")
    for (name, shapes, keywords), (program, call_args, kwargs) in sorted(recorded.items()):
        times = _timed(functools.partial(program, *call_args, **kwargs), args.calls)
        print(
            f"| {name} | {shapes[0] if shapes else ''} | {keywords} | "
            f"{1e3 * min(times):.2f} / {1e3 * np.median(times):.2f} |"
        )


def _timed(call, calls: int) -> list[float]:
    """Wall seconds of ``calls`` runs of ``call`` (each to completion), after a warm-up."""
    import jax

    jax.block_until_ready(call())
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - start)
    return times


def concurrent(args) -> None:
    """``args.concurrent`` calls of each recorded tile shape at once: dispatched from this
    thread (read after all are sent) and spread over ``search.TILE_THREADS`` threads."""
    from concurrent.futures import ThreadPoolExecutor

    import jax

    import sostiae_jax.gauss_newton as gauss_newton
    import sostiae_jax.search as search

    recorded = record_evaluations(args.set)
    threads = search.TILE_THREADS
    print(f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M %Z')}\n")
    print(
        f"| kernel | grid steps | points x lanes | step | calls | ms one thread | ms {threads} "
        "threads |\n|---|---|---|---|---|---|---|"
    )
    with ThreadPoolExecutor(threads) as pool:
        for (kind, steps, shape, newton), (call_args, kwargs) in sorted(recorded.items()):
            call = functools.partial(gauss_newton.linearise_step, *call_args, **kwargs)
            for count in args.concurrent:

                def sent(count=count, call=call):
                    jax.block_until_ready([call() for _ in range(count)])

                def spread(count=count, call=call):
                    waits = [
                        pool.submit(lambda: jax.block_until_ready(call())) for _ in range(count)
                    ]
                    for wait in waits:
                        wait.result()

                one, many = _timed(sent, args.calls), _timed(spread, args.calls)
                step = "Newton (polish)" if newton else "IRLS (refine)"
                print(
                    f"| {kind} | {steps} | {shape[0]} x {shape[1]} | {step} | {count} | "
                    f"{1e3 * min(one):.1f} / {1e3 * np.median(one):.1f} | "
                    f"{1e3 * min(many):.1f} / {1e3 * np.median(many):.1f} |"
                )


def screen(args) -> None:
    """The objective of each chunk's screened points in blocks of ``args.screen`` points."""
    import throughput

    import sostiae_jax as sj
    import sostiae_jax.search as search

    recorded: dict = {}
    original = search.objective

    def recording(arrays, theta, spec):
        recorded.setdefault((spec.kind, spec.n_steps, tuple(theta.shape)), (arrays, theta, spec))
        return original(arrays, theta, spec)

    search.objective = recording
    search.OBJECTIVE_LANES = 10**9  # every chunk's points in one call, to cut
    screen_values = getattr(search, "search_values", None)
    if screen_values is not None:  # every chunk by the objective's program, as small ones are
        search.search_values = lambda chunk, options, points: search.objective_values(
            chunk, "search", points
        )  # (a tiled chunk is screened by the refinement's program since 9f0a865)
    sj.tune_cases(throughput._cases(throughput.SETS[args.set][1]()))
    search.objective = original
    if screen_values is not None:
        search.search_values = screen_values
    print(f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M %Z')}\n")
    print("| kernel | grid steps | points x lanes | block | ms min / median | all points |")
    print("|---|---|---|---|---|---|")
    for (kind, steps, shape), (arrays, theta, spec) in sorted(recorded.items()):
        points = shape[0]
        if points < max(args.screen):
            continue  # not a screen
        for block in args.screen:
            part = theta[:block]
            times = _timed(functools.partial(original, arrays, part, spec), args.calls)
            print(
                f"| {kind} | {steps} | {points} x {shape[1]} | {block} | "
                f"{1e3 * min(times):.2f} / {1e3 * np.median(times):.2f} | "
                f"{1e3 * min(times) * -(-points // block):.0f} ms |"
            )


def _first_lanes(call_args: tuple, kwargs: dict, lanes: int) -> tuple[tuple, dict]:
    """``linearise_step``'s arguments and keywords for the first ``lanes`` lanes of each
    point (the search grid's ``shifted`` points too)."""
    import jax

    arrays, theta, spec, weights, quadratic, lower, upper = call_args
    points, total = theta.shape[:2]
    if lanes == total:
        return call_args, kwargs
    index = np.concatenate([np.arange(lanes) + point * total for point in range(points)])
    if kwargs.get("shifted") is not None:
        kwargs = {**kwargs, "shifted": kwargs["shifted"][:, :, :lanes]}
    return (
        jax.tree_util.tree_map(lambda leaf: leaf[:lanes], arrays),
        theta[:, :lanes],
        spec,
        weights[:, index],
        None if quadratic is None else quadratic[:, index],
        lower[index],
        upper[index],
    ), kwargs


if __name__ == "__main__":
    main()
