"""The synthetic worlds (DESIGN 6, 8 ``sim/``): above everything they test, imported by nothing below.

- :mod:`.world`: the full synthetic world: scopes, logs at 1 kHz, weighed removal, mismatch scenarios,
  sensor-calibration sessions (``endostate simulate``).
- :mod:`.features`: feature-level campaigns from the removal model's own generative process (the fast
  stand-in for the world when only the calibration is tested).
"""
