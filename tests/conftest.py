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
