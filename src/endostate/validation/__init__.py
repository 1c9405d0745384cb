"""Simulation-based calibration and its page (DESIGN 8 ``validation/``).

- :mod:`.coverage`: :func:`~endostate.validation.coverage.run_coverage` (``endostate coverage``).
- :mod:`.page`: the coverage study's page (coverage.html, summary.md, figures/).
- :mod:`.levels`: the nominal levels and tolerances both of them use.
"""
