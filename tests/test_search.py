"""The search strategy: optimality against an independent SciPy global search, on loops whose
fast dynamics a coarse grid cannot see (issue: a lightly damped pair with a short dead time, an
unstable FOPDT, integrating and delay-dominant plants), and behaviour that must not regress."""

import numpy as np
import pytest
from reference import scipy_minimum, search_objective

import sostiae_jax as sj
from sostiae_jax.search import start_points

# (plant, Ts, PO, structure, Tf): one of each kind the issue names
STRESS = [
    ("exp(-0.1*s)/(s^2+0.1*s+1)", 12.0, 2.0, "PIDF", 0.1),  # zeta 0.05, short dead time
    ("exp(-0.2*s)/(s^2+0.4*s+1)", 8.0, 2.0, "PID", None),  # zeta 0.2
    ("exp(-0.2*s)/(s-1)", 4.0, 10.0, "PIDF", 0.05),  # unstable FOPDT, L = T/5
    ("exp(-0.5*s)/(s*(s+1))", 10.0, 5.0, "PIDF", 0.1),  # integrating with dead time
    ("exp(-5*s)/(s+1)", 30.0, 2.0, "PI", None),  # delay-dominant, L/T = 5
]


@pytest.fixture(scope="module")
def stress():
    cases = [sj.make_case(p, ts, po, s, tf=tf) for p, ts, po, s, tf in STRESS]
    return cases, sj.tune_cases(cases)


@pytest.mark.parametrize("index", range(len(STRESS)), ids=[s[0] for s in STRESS])
def test_stress_family_reaches_the_scipy_optimum(stress, index):
    cases, results = stress
    case, result = cases[index], results[index]
    reference, _ = scipy_minimum(case)
    evaluate, _, _ = search_objective(case)
    ours = evaluate(np.array([[result.kp, result.ki, result.kd]]))[0]
    assert result.stable and result.status == sj.Status.SUCCESSFUL
    assert ours == pytest.approx(result.objective, rel=1e-9)  # no penalty here: the same value
    assert ours <= 1.02 * reference, f"{ours:.5f} vs SciPy {reference:.5f}"


def test_two_dof_pid_reaches_the_gain_cap_it_runs_off_to():
    # with b < 1 and c = 0 the optimum runs off to large gains (DESIGN-NOTES): the search must
    # follow it to the cap and say so, not stop 5 % short in a basin that looks "successful"
    case = sj.make_case("1/(s+1)^3", 2.5, 1.0, "PID", setpoint_weight=0.5, derivative_weight=0.0)
    result = sj.tune_cases([case])[0]
    reference, _ = scipy_minimum(case)
    assert result.objective <= 1.02 * reference
    assert result.status == sj.Status.GAIN_AT_UPPER_BOUND


def test_more_starts_do_not_make_it_worse(stress):
    cases, results = stress
    case = cases[0]  # the resonant pair: more starts used to lose the optimum
    wider = sj.tune_cases([case], sj.TuneOptions(starts=128, refine=8))[0]
    assert wider.objective <= results[0].objective * (1.0 + 1e-4)


def test_starts_are_seeded_and_nested():
    options = sj.TuneOptions(starts=8, seed=3)
    first = start_points(options)
    assert np.all(first[0] == 0.0)  # the paper's zero start
    np.testing.assert_array_equal(start_points(options), first)
    more = start_points(sj.TuneOptions(starts=16, seed=3))
    np.testing.assert_array_equal(more[:8], first)  # more starts add points, keep these


def test_ms_limit_is_enforced_on_astroms_benchmark(paper_numbers):
    # unconstrained, Ts = 8.12 s and PO = 8.8 % give Astrom's published PI gains (Ms 1.69);
    # with ms_max = 1.6 the tuner trades a little IAE for Ms <= 1.6 (within 1 %)
    astrom = paper_numbers["astrom_comparison_pi_on_1_over_(s+1)^3"]["rows"][0]
    free = sj.tune("1/(s+1)^3", 8.12, 8.8, "PI")
    assert free.kp == pytest.approx(astrom["kp"], rel=0.01)
    assert free.ki == pytest.approx(astrom["ki"], rel=0.01)
    assert free.ms > 1.6
    limited = sj.tune("1/(s+1)^3", 8.12, 8.8, "PI", ms_max=1.6)
    assert limited.ms <= 1.6 * 1.01 and limited.status == sj.Status.SUCCESSFUL
    assert limited.iae < 1.05 * free.iae
    w = np.logspace(-3, 3, 100001)
    s = 1j * w
    loop = (limited.kp + limited.ki / s) / (s + 1) ** 3
    assert np.max(np.abs(1 / (1 + loop))) <= 1.6 * 1.01


def test_the_compaction_ladder_halves_at_least_at_each_level():
    from sostiae_jax.search import compaction_ladder

    assert compaction_ladder(320) == [160, 80]  # not on to 64 (a compile for a fifth)
    assert compaction_ladder(288) == [144, 72]  # the 264-case grid's polish
    assert compaction_ladder(960) == [480, 240, 64]
    assert compaction_ladder(4096) == [2048, 1024, 256, 64]
    assert compaction_ladder(128) == [64] and compaction_ladder(100) == []
    for total in range(1, 5000, 7):
        ladder = compaction_ladder(total)
        assert all(size >= 64 for size in ladder)
        assert all(2 * b <= a for a, b in zip([total, *ladder][:-1], ladder, strict=True))


def test_compacting_converged_lanes_changes_no_result(monkeypatch):
    # the refine/polish loop evaluates only active lanes once they fit half of the batch;
    # lanes are independent, so the gains must be those of evaluating every lane every time
    import sostiae_jax.search as search

    plants = [([1], [1, 1]), ([1], [1, 2, 1]), ([1], [1, 3, 3, 1])]
    monkeypatch.setattr(search, "COMPACTION", ())  # never compact
    full = sj.tune_batch(plants, ts=2.5, po=1.0)
    monkeypatch.setattr(search, "MIN_COMPACT", 8)  # down to 8 of 256 refine lanes
    compacted = sj.tune_batch(plants, ts=2.5, po=1.0)
    for key in ("kp", "ki", "kd"):
        np.testing.assert_allclose(
            getattr(compacted, key), getattr(full, key), rtol=1e-9, atol=1e-12
        )
    np.testing.assert_allclose(compacted.objective, full.objective, rtol=1e-12)
