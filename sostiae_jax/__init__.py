"""sostiae-jax: SOSTIAE PID tuning (IAE to a second-order target), batched in JAX.

Importing the package turns on JAX's 64-bit mode (``jax_enable_x64``): the reported figures are
checked to 0.1 % against python-control, which float32 cannot promise for long horizons.
"""

from __future__ import annotations

from ._setup import configure_jax

configure_jax()

from .api import (  # noqa: E402
    Case,
    TuneOptions,
    evaluate,
    evaluate_cases,
    gain_scale,
    make_case,
    tune,
    tune_batch,
    tune_cases,
)
from .expr import parse_plant_expression  # noqa: E402
from .plant import Plant, as_plant  # noqa: E402
from .result import RESULT_KEYS, BatchResult, Status, TuneResult  # noqa: E402
from .structures import STRUCTURES, controller_tf  # noqa: E402
from .target import damping_ratio, natural_frequency, target_response, target_tf  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "BatchResult",
    "Case",
    "Plant",
    "RESULT_KEYS",
    "STRUCTURES",
    "Status",
    "TuneOptions",
    "TuneResult",
    "__version__",
    "as_plant",
    "controller_tf",
    "damping_ratio",
    "evaluate",
    "evaluate_cases",
    "gain_scale",
    "make_case",
    "natural_frequency",
    "parse_plant_expression",
    "target_response",
    "target_tf",
    "tune",
    "tune_batch",
    "tune_cases",
]
