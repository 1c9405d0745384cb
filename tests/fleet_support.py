"""A task for the cluster tests of test_fleet.py that the workers import by name (the
cluster fixture puts this folder on their PYTHONPATH)."""

from __future__ import annotations

import time

from endostate.calibrate.features import compute_run_features

#: Seconds each run's task waits before it computes: long beside a scheduler round trip,
#: so a worker still holds tasks when the first result comes back.
TASK_DELAY_S = 1.0


def slow_run_features(*args):
    """:func:`~endostate.calibrate.features.compute_run_features` after TASK_DELAY_S."""
    time.sleep(TASK_DELAY_S)
    return compute_run_features(*args)
