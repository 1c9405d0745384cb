"""endostate: Bayesian state estimation and uncertainty for endoscopic grinding.

Importing the package switches JAX to float64 (every estimate in endostate is
computed in double precision).
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from endostate.errors import EndostateInputError  # noqa: E402
from endostate.params import (  # noqa: E402
    EndoscopeParams,
    FilterParams,
    Model,
    RemovalParams,
    default_model_path,
    load_model,
)

__version__ = "0.1.0"

__all__ = [
    "EndostateInputError",
    "EndoscopeParams",
    "FilterParams",
    "Model",
    "RemovalParams",
    "default_model_path",
    "load_model",
    "__version__",
]
