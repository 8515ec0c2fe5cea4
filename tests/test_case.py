"""sostiae_jax.case: TuneOptions and split_options, make_case's Case fields and the checks that
tests/test_failures.py's table of bad inputs does not already make, and gain_scale's scaling
symmetries (shared/DESIGN-NOTES.md). Nothing here tunes; two figures come from ``evaluate``."""

import dataclasses
import inspect
import math

import control
import numpy as np
import pytest

import sostiae_jax as sj
from sostiae_jax.api import evaluate, tune
from sostiae_jax.case import CASE_OPTIONS, MIN_SAMPLES_PER_TS, split_options

PLANT = ([1], [1, 3, 3, 1])

# --- TuneOptions, split_options -------------------------------------------------------------


def test_tune_options_defaults_and_names():
    options = sj.TuneOptions()
    assert sj.TuneOptions.names() == tuple(f.name for f in dataclasses.fields(sj.TuneOptions))
    assert options.method == "gauss-newton" and options.starts >= 1 and options.seed == 0
    assert sj.TuneOptions(starts=np.int64(8)).starts == 8  # NumPy integers are integers
    assert sj.TuneOptions(method="OPTAX").method == "optax"  # normalised to lower case


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"starts": True}, "starts=True: must be a positive integer"),  # a bool is no count
        ({"iterations": 2.0}, "iterations=2.0: must be a positive integer"),
        ({"search_steps": 0}, "search_steps=0"),
        ({"steps": -3}, "steps=-3"),
        ({"polish_iterations": -1}, "polish_iterations=-1: must be an integer >= 0"),
        ({"hops": 1.5}, "hops=1.5"),
        ({"seed": 1.0}, "seed=1.0: must be an integer"),
        ({"seed": False}, "seed=False"),
        ({"method": 3}, "method=3: choose one of gauss-newton, optax"),
        ({"optimizer": object()}, "optimizer: object is not an optax.GradientTransformation"),
    ],
)
def test_tune_options_refuse_bad_values_in_one_line(kwargs, fragment):
    with pytest.raises(ValueError) as info:
        sj.TuneOptions(**kwargs)
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_an_objective_implies_optax_and_an_optimizer_needs_it():
    optax = pytest.importorskip("optax")
    options = sj.TuneOptions(objective=lambda t, y, u, target: 0.0)
    assert options.method == "optax"
    assert sj.TuneOptions(method="optax", optimizer=optax.adam(0.05)).method == "optax"
    with pytest.raises(ValueError, match="optimizer: only used with method='optax'"):
        sj.TuneOptions(optimizer=optax.adam(0.05))


def test_split_options_builds_tune_options():
    assert split_options({}) == sj.TuneOptions()
    assert split_options({"starts": 8, "seed": 3}) == sj.TuneOptions(starts=8, seed=3)


@pytest.mark.parametrize(
    "name, suggestion",
    [
        ("chunksize", "chunk_size"),
        ("start", "starts"),
        ("polish_iteration", "polish_iterations"),
        ("critrion", "criterion"),  # a case option misspelt: suggested though not valid here
        ("sample_tme", "sample_time"),
        ("zzzz", None),  # nothing close: no suggestion
    ],
)
def test_a_misspelt_option_names_the_valid_ones_and_the_close_one(name, suggestion):
    with pytest.raises(ValueError) as info:
        split_options({name: 1}, where="search option")
    message = str(info.value)
    assert message.startswith(f"{name}: unknown search option") and "\n" not in message
    assert ("did you mean" in message) == (suggestion is not None)
    if suggestion is not None:
        assert f"(did you mean {suggestion}?)" in message
    valid = message.split("valid options: ")[1].split(", ")
    assert valid == list(sj.TuneOptions.names())


# --- CASE_OPTIONS and the Case fields ---------------------------------------------------------


def _keyword_only(function):
    return [
        name
        for name, p in inspect.signature(function).parameters.items()
        if p.kind is inspect.Parameter.KEYWORD_ONLY
    ]


def test_case_options_are_make_cases_keywords_and_reach_every_case_field():
    assert tuple(_keyword_only(sj.make_case)) == CASE_OPTIONS
    positional = {"plant", "structure", "ts", "po"}
    fields = {f.name for f in dataclasses.fields(sj.Case)}
    # every field is set from an argument (delay lives in the plant, target in ``target``)
    assert fields - positional <= set(CASE_OPTIONS)
    assert set(CASE_OPTIONS) - fields == {"delay"}


def test_every_case_option_is_documented_at_the_front_door():
    doc = inspect.getdoc(tune)
    for name in CASE_OPTIONS:
        assert name in doc, name


def test_case_fields_after_make_case():
    case = sj.make_case(
        "1/(s+1)^3",
        2.5,
        1.0,
        "pidf",
        tf=0.1,
        delay=0.25,
        criterion="ITAE",
        load_weight=2,
        setpoint_weight=0.5,
        derivative_weight=0,
        ms_max=1.6,
        mt_max=1.3,
        u_max=5,
        noise_max=np.float32(20.0),
        sample_time=0.05,
        lower=[0, 0, 0],
        upper=np.array([10, 5, 3]),
    )
    assert case.structure == "PIDF" and case.tf == 0.1 and case.criterion == "itae"
    assert (case.ts, case.po, case.horizon) == (2.5, 1.0, 12.5)
    assert case.plant.delay == 0.25 and case.name == case.plant.name
    for name, value in (
        ("load_weight", 2.0),
        ("setpoint_weight", 0.5),
        ("derivative_weight", 0.0),
        ("ms_max", 1.6),
        ("mt_max", 1.3),
        ("u_max", 5.0),
        ("noise_max", 20.0),
        ("sample_time", 0.05),
    ):
        assert getattr(case, name) == value and type(getattr(case, name)) is float, name
    assert case.lower == (0.0, 0.0, 0.0) and case.upper == (10.0, 5.0, 3.0)
    plain = sj.make_case("1/(s+1)^3", 2.5, 1.0)
    assert (plain.criterion, plain.load_weight) == ("iae", 0.0)
    assert (plain.setpoint_weight, plain.derivative_weight) == (1.0, 1.0)
    assert plain.ms_max is plain.mt_max is plain.u_max is plain.noise_max is None
    assert plain.sample_time is None and plain.tf == 0.0 and plain.target is None


def test_a_target_sets_the_horizon_and_ts():
    t = np.linspace(0.0, 10.0, 201)
    case = sj.make_case(PLANT, target=(t, 1.0 - np.exp(-t)))
    assert case.horizon == 10.0 and case.ts == 2.0 and case.po == 0.0
    assert sj.make_case(PLANT, ts=4.0, target=(t, 1.0 - np.exp(-t))).ts == 4.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"u_max": 5.0, "derivative_weight": 0.0},  # ideal PID without the derivative kick
        {"u_max": 5.0, "sample_time": 0.05},  # sampled PID: no impulse
        {"u_max": 5.0, "structure": "PIDF", "tf": 0.1},
        {"noise_max": 20.0, "structure": "PIDF", "tf": 0.1},
        {"sample_time": 2.5 / MIN_SAMPLES_PER_TS},  # the coarsest sampling allowed
        {"delay": 0.3, "sample_time": 0.1},  # 3 samples, though 0.3 / 0.1 is not exactly 3.0
        {"criterion": "ISE"},
        {"setpoint_weight": 0, "derivative_weight": 1},  # the ends of [0, 1]
        {"ms_max": 1.0000001, "mt_max": 1.0000001, "u_max": 1e-9, "derivative_weight": 0},
        {"load_weight": 0},
    ],
)
def test_option_values_at_the_edges_are_accepted(kwargs):
    kwargs = {"structure": "PID", **kwargs}
    sj.make_case(PLANT, 2.5, 1.0, kwargs.pop("structure"), **kwargs)


# what tests/test_failures.py's table does not have: non-numbers, inf and NaN of each new
# option, limits exactly at their bound, the boundary of the sample time, a grid too long
BAD_CASE_OPTIONS = [
    ({"criterion": None}, "criterion=None: choose one of iae, ise, itae"),
    ({"criterion": "iae "}, "criterion='iae '"),
    ({"load_weight": "heavy"}, "load_weight='heavy': give a weight >= 0"),
    ({"load_weight": float("inf")}, "load_weight=inf"),
    ({"setpoint_weight": float("nan")}, "setpoint_weight=nan"),
    ({"setpoint_weight": None}, "setpoint_weight=None"),
    ({"derivative_weight": "x"}, "derivative_weight='x'"),
    ({"ms_max": 1.0}, "ms_max=1.0: give a limit > 1"),
    ({"ms_max": "big"}, "ms_max='big': give a number > 1"),
    ({"mt_max": float("inf")}, "mt_max=inf"),
    ({"mt_max": float("nan")}, "mt_max=nan"),
    ({"u_max": float("nan"), "derivative_weight": 0.0}, "u_max=nan"),
    ({"u_max": [5.0], "derivative_weight": 0.0}, "u_max=[5.0]"),
    ({"noise_max": 0.0, "structure": "PIDF", "tf": 0.1}, "noise_max=0.0: give a limit > 0"),
    ({"noise_max": -1.0, "structure": "PIDF", "tf": 0.1}, "noise_max=-1.0"),
    ({"noise_max": float("inf"), "structure": "PIDF", "tf": 0.1}, "noise_max=inf"),
    ({"sample_time": float("nan")}, "sample_time=nan"),
    ({"sample_time": float("inf")}, "sample_time=inf"),
    ({"sample_time": "fast"}, "sample_time='fast'"),
    ({"sample_time": 2.5 / MIN_SAMPLES_PER_TS * 1.001}, "must be well below ts=2.5"),
    ({"sample_time": 1e-5}, "sample_time=1e-05: against a 12.5 s horizon"),
    ({"delay": 0.1, "sample_time": 0.15}, "the dead time 0.1 s must be a whole number"),
]


@pytest.mark.parametrize("kwargs, fragment", BAD_CASE_OPTIONS)
def test_bad_case_options_are_one_line_value_errors(kwargs, fragment):
    kwargs = {"structure": "PID", **kwargs}
    with pytest.raises(ValueError) as info:
        sj.make_case(PLANT, 2.5, 1.0, kwargs.pop("structure"), **kwargs)
    message = str(info.value)
    assert fragment in message and "\n" not in message


def test_the_new_options_reach_evaluate_and_are_refused_when_misspelt():
    with pytest.raises(ValueError, match="critrion: not an argument of evaluate; valid:"):
        evaluate(PLANT, 1.0, 1.0, ts=2.5, po=1.0, critrion="ise")
    with pytest.raises(ValueError, match="criterion='x'"):
        evaluate(PLANT, 1.0, 1.0, ts=2.5, po=1.0, criterion="x")
    with pytest.raises(ValueError, match="load_weight=-1"):
        sj.tune_batch([PLANT], ts=2.5, po=1.0, load_weight=-1)


# --- gain_scale --------------------------------------------------------------------------------


def _kappa(num, den, delay, ts):
    """1/|G(j/Ts)| by python-control, the delay's magnitude being 1."""
    return 1.0 / abs(control.tf(num, den)(1j / ts))


@pytest.mark.parametrize(
    "num, den, delay, ts",
    [
        ([1], [1, 3, 3, 1], 0.0, 2.5),
        ([2], [10, 1], 0.0, 20.0),
        ([1], [1, 2, 1], 0.5, 6.0),
        ([-0.5, 1], [1, 3, 3, 1], 0.0, 8.0),
        ([1], [1, 1, 0], 0.0, 6.0),  # integrator
    ],
)
def test_gain_scale_is_kappa_kappa_over_ts_kappa_ts(num, den, delay, ts):
    scale = sj.gain_scale(sj.as_plant((num, den), delay=delay), ts)
    kappa = _kappa(num, den, delay, ts)
    np.testing.assert_allclose(scale, [kappa, kappa / ts, kappa * ts], rtol=1e-12)


@pytest.mark.parametrize("a", [0.5, 2.0, 10.0])
def test_gain_scale_follows_time_scaling(a):
    # G(a s) with Ts a and dead time L a: Kp's scale unchanged, Ki's divided, Kd's multiplied
    plant = sj.as_plant(([1], [1, 2, 1]), delay=0.5)
    scaled = sj.as_plant(([1], [a * a, 2 * a, 1]), delay=0.5 * a)
    np.testing.assert_allclose(
        sj.gain_scale(scaled, 6.0 * a), sj.gain_scale(plant, 6.0) * [1, 1 / a, a], rtol=1e-12
    )


@pytest.mark.parametrize("k", [0.01, 3.0, 250.0])
def test_gain_scale_follows_gain_scaling(k):
    plant = sj.as_plant(([1], [1, 3, 3, 1]))
    scaled = sj.as_plant(([k], [1, 3, 3, 1]))
    np.testing.assert_allclose(sj.gain_scale(scaled, 2.5), sj.gain_scale(plant, 2.5) / k)


@pytest.mark.filterwarnings("ignore:Badly conditioned filter coefficients")
def test_gain_scale_of_a_degenerate_magnitude_is_one():
    # |G(j/Ts)| of 1e-320 would give an infinite kappa: the scale falls back to 1
    plant = sj.as_plant(([1e-320], [1, 1]))
    np.testing.assert_array_equal(sj.gain_scale(plant, 2.0), [1.0, 0.5, 2.0])


def test_the_scaling_symmetries_of_the_objective():
    # what gain_scale builds on (DESIGN-NOTES): time scaled by a, the gains (Kp, Ki/a, Kd a)
    # give the same response in scaled time, so the objective is a times larger; the plant's
    # gain scaled by k and the gains by 1/k leave every figure unchanged
    gains = np.array([2.8653, 1.1718, 2.6221])
    base = evaluate(PLANT, *gains, ts=2.5, po=1.0, criterion="iae")
    a = 2.0
    slow = evaluate(([1], [a**3, 3 * a**2, 3 * a, 1]), *(gains * [1, 1 / a, a]), ts=2.5 * a, po=1.0)
    assert slow.objective == pytest.approx(a * base.objective, rel=1e-4)
    assert slow.iae == pytest.approx(a * base.iae, rel=1e-4)
    assert slow.load_iae == pytest.approx(a * base.load_iae, rel=1e-4)
    k = 4.0
    strong = evaluate(([k], [1, 3, 3, 1]), *(gains / k), ts=2.5, po=1.0)
    assert strong.objective == pytest.approx(base.objective, rel=1e-9)
    assert strong.load_iae == pytest.approx(base.load_iae * k, rel=1e-9)  # the load is on u
    assert math.isinf(base.noise_gain) and strong.mt == pytest.approx(base.mt, rel=1e-9)
