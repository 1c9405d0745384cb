"""Removal calibration (DESIGN 5): run features, the hierarchical NumPyro model, fit, predict.

- :mod:`.features`: per-run inputs from the filter output and raw log, cached.
- :mod:`.model`: the hierarchical model, its priors, and the predictive.
- :mod:`.fit`: :func:`calibrate_campaign` (``endostate calibrate``).
- :mod:`.predict`: :func:`predict_campaign` (``endostate predict``).
"""

from endostate.calibrate.fit import CalibrationResult, calibrate_campaign
from endostate.calibrate.predict import predict_campaign

__all__ = ["CalibrationResult", "calibrate_campaign", "predict_campaign"]
