"""A synthetic scope calibrated as a user calibrates a real one, before its runs.

The calibration session of a synthetic world (``endostate simulate OUT
--calibration-session --seed S [--mismatch NAME]``: 86 s of presses against a
reference load cell, with the camera, and 10 s of the camera fixing a target
of known pose) goes through ``endostate calibrate-sensors --camera-target``
(the cable-tension gains, the force walk, the camera's calibration, and the
pose calibration's ``[scope]`` where the session's camera fixes allow it). The
model file it writes is the one the world's runs are filtered with. Used by
the coverage study (``endostate coverage --calibrate``) and the mismatch
benchmark (``benchmarks/filter_mismatch.py --calibrate``).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from endostate.estimate.sensors import SensorCalibration, calibrate_sensors
from endostate.params import Model, load_model
from endostate.sim.world import REFERENCE_COLUMN, WorldConfig, simulate_calibration_sessions


def calibrate_world(seed: int, model: Model, config: WorldConfig, folder: str | Path,
                    camera_target: bool = True) -> SensorCalibration:
    """What ``endostate calibrate-sensors`` finds on the calibration session of the
    world ``draw_world(seed, model, 1, config)`` draws (config's mismatch included).

    seed: the world's seed (as ``endostate simulate --seed``); model: the base
    model file; folder: where the session's files and the written model file go
    (a new or empty folder); camera_target: with the session's camera target
    log (``--camera-target``), else without it. Raises EndostateInputError where
    the calibration refuses the session (one line).
    """
    folder = Path(folder)
    sess = simulate_calibration_sessions(folder / "session", seed=int(seed), model_path=model,
                                         config=config)
    targets = [Path(sess.outdir) / t for t in sess.targets] if camera_target else []
    return calibrate_sensors([Path(sess.outdir) / sess.logs[0]], REFERENCE_COLUMN,
                             model_path=model.path, out=folder / "scope.toml",
                             camera_targets=targets)


def calibrated_world_model(seed: int, model: Model, config: WorldConfig,
                           camera_target: bool = True) -> tuple[Model, SensorCalibration]:
    """The model file :func:`calibrate_world` writes, loaded (its files in a
    temporary folder, removed before return), and the calibration itself."""
    with tempfile.TemporaryDirectory(prefix="endostate-bench-") as tmp:
        res = calibrate_world(seed, model, config, tmp, camera_target)
        return load_model(res.out), res


def has_scope(calibration: SensorCalibration) -> bool:
    """Whether the calibration wrote a pose ``[scope]`` (the session's camera fixes
    passed the pose checks)."""
    return calibration.pose is not None and calibration.pose.prior is not None
