"""sostiae-jax: SOSTIAE PID tuning (IAE to a second-order target), batched in JAX.

Importing the package turns on JAX's 64-bit mode (``jax_enable_x64``): the reported figures are
checked to 0.1 % against python-control, which float32 cannot promise for long horizons.
"""

from __future__ import annotations

from ._setup import configure_jax

configure_jax()

from .api import evaluate, evaluate_cases, tune, tune_batch, tune_cases  # noqa: E402
from .case import CRITERIA, Case, TuneOptions, gain_scale, make_case  # noqa: E402
from .controller import STRUCTURES, controller_tf, reference_tf  # noqa: E402
from .expr import PlantExpression, parse_expression, parse_plant_expression  # noqa: E402
from .plant import Plant, as_plant  # noqa: E402
from .result import RESULT_KEYS, BatchResult, RobustResult, Status, TuneResult  # noqa: E402
from .robust import RobustBatch, plant_family, tune_robust, tune_robust_batch  # noqa: E402
from .target import damping_ratio, natural_frequency, target_response, target_tf  # noqa: E402

__version__ = "0.2.0"

__all__ = [
    "BatchResult",
    "CRITERIA",
    "Case",
    "Plant",
    "PlantExpression",
    "RESULT_KEYS",
    "RobustBatch",
    "RobustResult",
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
    "parse_expression",
    "parse_plant_expression",
    "plant_family",
    "reference_tf",
    "target_response",
    "target_tf",
    "tune",
    "tune_batch",
    "tune_cases",
    "tune_robust",
    "tune_robust_batch",
]
