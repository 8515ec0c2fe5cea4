"""tune_cases(workers=N): chunks tuned in parallel processes give the same results."""

import numpy as np
import pytest

import sostiae_jax as sj

CASES = [
    sj.make_case(([1], [1, 1]), 2.5, 1.0, "PI"),
    sj.make_case(([1], [1, 2, 1]), 3.0, 5.0),
    sj.make_case(([1], [1, 3, 3, 1]), 4.0, 2.0),
    sj.make_case(([1], [1, 3, 3, 1]), 6.0, 8.0),
]
OPTIONS = sj.TuneOptions(starts=8)


def test_two_workers_give_the_results_of_one_process():
    seen = []
    one = sj.tune_cases(CASES, OPTIONS)
    two = sj.tune_cases(
        CASES,
        OPTIONS,
        workers=2,
        worker_env=[{"SOSTIAE_TEST_WORKER": "a"}, {"SOSTIAE_TEST_WORKER": "b"}],
        on_chunk=lambda indices, results: seen.append(sorted(indices)),
    )
    assert sorted(i for chunk in seen for i in chunk) == [0, 1, 2, 3]
    assert len(seen) == 2  # the 4 cases were split so that both workers had a chunk
    # chunks of another size pad the grids differently (so the Gauss-Newton model samples
    # differ); the optimum found is the same to the optimiser's tolerance
    np.testing.assert_allclose(two.objective, one.objective, rtol=1e-4)
    np.testing.assert_allclose(two.kp, one.kp, rtol=1e-2)
    assert [r.po for r in two] == [c.po for c in CASES]  # order of the cases kept


@pytest.mark.parametrize(
    "kwargs, fragment",
    [({"workers": 0}, "workers="), ({"workers": 2, "worker_env": [{}]}, "worker_env:")],
)
def test_bad_worker_arguments(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        sj.tune_cases(CASES, OPTIONS, **kwargs)
