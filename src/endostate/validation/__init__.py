"""Simulation-based calibration and its page (DESIGN 8 ``validation/``).

- :mod:`.coverage`: :func:`~endostate.validation.coverage.run_coverage` (``endostate coverage``).
- :mod:`.batches`: the batch-level study, whole batches held out
  (:func:`~endostate.validation.batches.run_batch_coverage`, ``endostate coverage --batches``).
- :mod:`.page`: the coverage study's page (coverage.html, summary.md, figures/).
- :mod:`.levels`: the nominal levels and tolerances both of them use.
- :mod:`.bench`: a synthetic scope calibrated from its own bench session, as a user
  calibrates a real one (``endostate coverage --calibrate``, the mismatch benchmark).
"""
