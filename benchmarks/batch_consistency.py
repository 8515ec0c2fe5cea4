"""How far a case's result depends on the batch it is tuned in (issue 15's search settings).

    python benchmarks/batch_consistency.py              # every 23rd case of set (a)
    python benchmarks/batch_consistency.py --step 11 --set b
    python benchmarks/batch_consistency.py --step 11 --nelder-mead

Tunes set (a) (or b) of ``throughput.py`` in one call, then every ``--step``-th case of it
alone (a batch of one), and reports per sampled case the relative differences of Kp, Ki, Kd and
the objective between the two, and which of the two objectives is lower. The search is the
same computation either way, but the batch's programs have other shapes (tiles of the whole
batch against one lane), so their floating-point results differ in the last bits; where the
objective is flat along a direction of the gains (a PI controller's valley, the L1 objective's
kinks), the local search ends at another point of it. The spread this prints is how precisely
the default search determines the gains and the objective, whatever a setting changes.

``--nelder-mead``: an independent local check of both results: SciPy's Nelder-Mead from each
(gains clipped at 0, at most 400 evaluations of ``sostiae_jax.evaluate_cases``, the package's
own objective of given gains) and by how much it ends lower (relative), per case and at worst.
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
    parser.add_argument("--set", default="a", choices=["a", "b", "c"])
    parser.add_argument("--step", type=int, default=23, help="sample every N-th case")
    parser.add_argument(
        "--nelder-mead", action="store_true", help="check both results by SciPy's Nelder-Mead"
    )
    args = parser.parse_args()
    if args.step < 1:
        parser.error("--step must be at least 1")
    import throughput

    import sostiae_jax as sj

    rows = throughput.SETS[args.set][1]()
    cases = throughput._cases(rows)
    together = sj.tune_cases(cases)
    picked = list(range(0, len(cases), args.step))
    alone = [sj.tune_cases([cases[i]])[0] for i in picked]
    print(
        f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M %Z')}; "
        f"set ({args.set}), {len(picked)} of {len(cases)} cases alone against the whole batch\n"
    )
    extra = " Nelder-Mead lower: alone / batch |" if args.nelder_mead else ""
    print("| case | plant | Ts | PO | Kp | Ki | Kd | objective | lower |" + extra)
    print("|---|---|---|---|---|---|---|---|---|" + ("---|" if extra else ""))
    gaps: list[float] = []
    worst = {"kp": 0.0, "ki": 0.0, "kd": 0.0, "objective": 0.0}
    for index, one in zip(picked, alone, strict=True):
        batch = together[index]
        cells = []
        for key in worst:
            a, b = getattr(one, key), getattr(batch, key)
            rel = abs(a - b) / abs(b) if b else abs(a - b)
            worst[key] = max(worst[key], rel)
            cells.append(f"{rel:.1e}")
        if one.objective == batch.objective:
            lower = "equal"
        else:
            lower = "alone" if one.objective < batch.objective else "batch"
        row = rows[index]
        plant = row.get("name") or _polynomial(row["num"]) + " / " + _polynomial(row["den"])
        if args.nelder_mead:
            pair = [_nelder_mead_gap(sj, cases[index], result) for result in (one, batch)]
            gaps += pair
            cells.append(f"{lower} | {pair[0]:.1e} / {pair[1]:.1e}")
        else:
            cells.append(lower)
        print(
            f"| {index} | {plant} | {row['ts']:.4g} | {row['po']:g} | " + " | ".join(cells) + " |"
        )
    print("\nworst relative difference: " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))
    if gaps:
        print(
            f"Nelder-Mead ends lower by (relative) median {np.median(gaps):.1e}, "
            f"at most {max(gaps):.1e}"
        )


def _polynomial(coefficients) -> str:
    return "[" + " ".join(f"{float(c):g}" for c in coefficients) + "]"


def _nelder_mead_gap(sj, case, result) -> float:
    """How much lower (relative) SciPy's Nelder-Mead from ``result``'s gains ends."""
    import scipy.optimize

    def objective(gains: np.ndarray) -> float:
        return sj.evaluate_cases([case], [tuple(np.maximum(gains, 0.0))])[0].objective

    start = np.array([result.kp, result.ki, result.kd])
    found = scipy.optimize.minimize(
        objective,
        start,
        method="Nelder-Mead",
        options={"xatol": 1e-8, "fatol": 1e-13, "maxfev": 400},
    )
    return max(0.0, result.objective / min(found.fun, result.objective) - 1.0)


if __name__ == "__main__":
    main()
