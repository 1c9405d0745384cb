"""endostate: Bayesian state estimation and uncertainty for endoscopic grinding.

Importing the package (or any module of it) switches JAX to float64 for the
whole process: ``jax.config.update("jax_enable_x64", True)``, the one
global setting endostate makes on purpose (library calls leave global
configuration alone). Every estimate in endostate is computed in double
precision. Why at import and not in the entry points: docs/decisions.md,
"float64: switched on at import".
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
