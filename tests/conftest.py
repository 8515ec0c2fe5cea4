import json
import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent))

PAPER_NUMBERS = (
    pathlib.Path(__file__).resolve().parents[1]
    / ".."
    / "shared"
    / "reference"
    / "paper-numbers.json"
)


@pytest.fixture(scope="session")
def paper_numbers():
    if not PAPER_NUMBERS.exists():
        pytest.skip(
            f"reference numbers not found at {PAPER_NUMBERS} (shared/ is not beside the repo)"
        )
    return json.loads(PAPER_NUMBERS.read_text())


@pytest.fixture(scope="session")
def paper_batch():
    """The paper's three plants at Ts = 2.5, PO = 1, tuned in one batched call (shared)."""
    import sostiae_jax as sj

    plants = [([1], [1, 1]), ([1], [1, 2, 1]), ([1], [1, 3, 3, 1])]
    return sj.tune_batch(plants, ts=2.5, po=1.0)


#: The environment of the session's Dask workers (test_cluster checks that it arrived).
DASK_WORKER_ENV = {"SOSTIAE_JAX_TEST_CLUSTER": "session", "JAX_PLATFORMS": "cpu"}


@pytest.fixture(scope="session")
def dask_client():
    """A client of one ``distributed.LocalCluster`` for the whole session, started on first use:
    2 spawned worker processes with 1 thread each, no dashboard, :data:`DASK_WORKER_ENV`."""
    distributed = pytest.importorskip(
        "distributed",
        reason="distributed is not installed: pip install 'sostiae-jax[dask]' (it is in the "
        "test extra, so CI must not skip this)",
    )
    import logging

    import dask

    settings = {
        "distributed.worker.multiprocessing-method": "spawn",  # the default; never fork JAX
        "distributed.scheduler.allowed-failures": 3,
    }
    with (
        dask.config.set(settings),
        distributed.LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            env=DASK_WORKER_ENV,
            silence_logs=logging.ERROR,
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        client.wait_for_workers(2, timeout=60)
        yield client
