"""Could the refinement drop its losing candidates early? Its trajectories say (issue 15).

    python benchmarks/refine_trajectories.py              # set (a) of throughput.py
    python benchmarks/refine_trajectories.py --set b --at 4 8 15 --ratio 1.2 2 4

The search refines ``refine`` candidates per case (the zero start and the best screened
points) for up to ``iterations`` Gauss-Newton iterations on the search grid, then ranks them on
the reporting grid and keeps the best stable one (``sostiae_jax.search``). Most of a warm call
is that refinement, so a rule that stopped refining a candidate once it is far behind its
case's best would save work. This script runs one ``tune_cases`` call, records every
refinement evaluation's objective per lane (a frozen lane keeps its last value) and which
candidate each case finally picked, and reports for each rule "after iteration ``k``, drop the
candidates whose objective exceeds ``R`` times their case's best": how many candidates it
drops, how many lane-evaluations that saves, in how many cases it drops the candidate that the
search went on to pick, and in how many of those the best candidate it keeps is worse on the
reporting grid (the ranking's objective) by more than 1e-6, and by how much at worst
(candidates that end in the same basin differ by less: a rule is safe if that count is 0).
Prints markdown.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))


def record(cases) -> list[tuple[np.ndarray, ...]]:
    """One ``tune_cases`` call on ``cases`` (chunks one after another). Per chunk, its first
    refinement on the search grid: each lane's objective at its iterate after every
    evaluation ``(evaluations, points, problems)`` (a trial counts only where the solver
    keeps it: finite and lower), whether each lane was evaluated (same shape), the candidate
    each problem picked (``(problems,)``, -1 where the pick was none of them), and the
    refined candidates' objectives on the reporting grid, by which they were ranked, with
    ``inf`` where a candidate's loop is unstable or its objective not finite (``(problems,
    points)``, as :func:`sostiae_jax.search._select` ranks them)."""
    import sostiae_jax as sj
    from sostiae_jax import search

    found: list[list] = []  # [chunk, values, active, pick, ranked] (the chunk kept alive)
    refine, select, solver = search.refine, search._select, search.projected_gauss_newton

    def entry_of(chunk):
        return next((entry for entry in found if entry[0] is chunk), None)

    def recording_refine(chunk, role, theta, iterations, *args, **kwargs):
        if role != "search" or entry_of(chunk) is not None:  # the polish, basin hopping
            return refine(chunk, role, theta, iterations, *args, **kwargs)
        values: list[np.ndarray] = []
        active: list[np.ndarray] = []

        def solve(evaluate, *solver_args, **solver_kwargs):
            def evaluated(flat, lanes):
                f, step = evaluate(flat, lanes)
                if values:  # a trial replaces the iterate only where the solver keeps it
                    last = values[-1]
                    with np.errstate(invalid="ignore"):
                        kept = lanes & np.isfinite(f) & ~(f >= last)
                    values.append(np.where(kept, f, last))
                else:  # the starts
                    values.append(np.where(lanes, f, np.nan))
                active.append(np.asarray(lanes, dtype=bool).copy())
                return f, step

            return solver(evaluated, *solver_args, **solver_kwargs)

        search.projected_gauss_newton = solve
        try:
            out = refine(chunk, role, theta, iterations, *args, **kwargs)
        finally:
            search.projected_gauss_newton = solver
        shape = (len(values),) + theta.shape[:2]
        real = len(chunk.items)  # the chunk's padding problems (copies of its first) left out
        values_, active_ = (np.reshape(x, shape)[..., :real] for x in (values, active))
        found.append([chunk, values_, active_, None, None])
        return out

    def recording_select(chunk, candidates, losses):
        chosen, any_stable, value = select(chunk, candidates, losses)
        entry = entry_of(chunk)
        if entry is not None and entry[3] is None:  # the ranking of the refined candidates
            real = entry[1].shape[2]
            match = np.all(candidates == chosen[:, None, :], axis=2)
            entry[3] = np.where(match.any(axis=1), match.argmax(axis=1), -1)[:real]
            stable = search.stable_candidates(chunk, candidates)
            ranked = np.where(stable & np.isfinite(losses), losses, np.inf)
            entry[4] = ranked[:real]
        return chosen, any_stable, value

    search.refine, search._select = recording_refine, recording_select
    try:
        sj.tune_cases(cases, threads=1)
    finally:
        search.refine, search._select = refine, select
    return [tuple(entry[1:]) for entry in found]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--set", default="a", choices=["a", "b"])
    parser.add_argument("--at", type=int, nargs="+", default=[2, 4, 8, 12, 15])
    parser.add_argument("--ratio", type=float, nargs="+", default=[1.1, 1.5, 2.0])
    args = parser.parse_args()
    import throughput

    cases = throughput._cases(throughput.SETS[args.set][1]())
    chunks = record(cases)
    print(
        f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M %Z')}; "
        f"set ({args.set}), {len(cases)} cases, {len(chunks)} chunk(s)\n"
    )
    picks = np.concatenate([chunk[2][chunk[2] >= 0] for chunk in chunks])
    spent = sum(int(chunk[1].sum()) for chunk in chunks)
    print(f"refinement lane-evaluations: {spent}; picked candidate (0 = the zero start): ", end="")
    print(f"{np.bincount(picks).tolist()}\n")
    print(
        "| after iteration | ratio | candidates dropped | lane-evaluations saved | picks dropped "
        "| of those, cases where the best kept candidate is worse by > 1e-6 (reporting grid) "
        "| worst |"
    )
    print("|---|---|---|---|---|---|---|")
    for k in args.at:
        for ratio in args.ratio:
            dropped = saved = lost = worse = 0
            worst = 0.0
            for values, active, pick, losses in chunks:
                if k >= values.shape[0]:
                    continue
                with np.errstate(invalid="ignore"):
                    best = np.nanmin(values[k], axis=0)
                    drop = values[k] > ratio * best[None, :]  # (points, problems)
                saved += int((active[k + 1 :] & drop[None]).sum())
                dropped += int(drop.sum())
                # the problems whose pick is a stable refined candidate
                rows = np.arange(pick.size)
                real = np.nonzero((pick >= 0) & np.isfinite(losses[rows, np.maximum(pick, 0)]))[0]
                gone = drop[pick[real], real]
                lost += int(gone.sum())
                # the ranking among the candidates kept (refined to the end, as now): how much
                # higher the best stable one of them is than the pick (dropped ones keep their
                # iterate of iteration k, worse than their final one, and are left out here)
                # (inf where no kept candidate is stable: the search would fall back)
                kept = np.where(drop.T[real], np.inf, losses[real])
                with np.errstate(invalid="ignore"):
                    regret = np.min(kept, axis=1) / losses[real, pick[real]] - 1.0
                regret = np.where(gone, np.nan_to_num(regret, nan=np.inf), 0.0)
                worse += int((regret > 1e-6).sum())
                worst = max(worst, float(np.max(regret, initial=0.0)))
            print(f"| {k} | {ratio:g} | {dropped} | {saved} | {lost} | {worse} | {worst:+.1e} |")


if __name__ == "__main__":
    main()
