"""The coverage study's nominal levels and tolerances, shared by the study and its page.

A module of its own so that :mod:`endostate.validation.coverage` (which runs
the study and writes the page) and :mod:`endostate.validation.page` (which
draws it) both import them without importing each other.
"""

from __future__ import annotations

#: Central posterior intervals the removal-model replications check (probabilities).
LEVELS = (0.5, 0.8, 0.9, 0.95)
#: Filter outputs whose 2-sd coverage and NEES the filter replications check.
FILTER_QUANTITIES = ("force_n", "tip_x_mm", "tip_y_mm", "tip_theta_deg", "slack_mm")
#: The accepted range of the filter's 2-sd coverage (a Gaussian's is 0.954).
FILTER_2SD_BAND = (0.90, 0.98)
