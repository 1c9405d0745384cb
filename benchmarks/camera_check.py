"""The bench camera's chi-square per world (issue 9; sensors.camera_test).

For each seed S, the calibration session ``endostate simulate --calibration-session
--seed S --mismatch NAME`` would write goes through ``endostate calibrate-sensors``
(as ``filter_mismatch.py --calibrate`` does: with the session's camera target log
unless --no-camera-target), and one line reports the chi-square
of the bench camera's calibration k against an exact camera (4 dof), whether k
was written (past the ``sensors.CAMERA_CALIBRATION_LEVEL`` quantile) and, where
no [scope] was written, why. A summary line counts the worlds past the level.

    python benchmarks/camera_check.py [--scenario camera_calibration] [--seeds 100 ... 199]
                                      [--no-camera-target]
"""

from __future__ import annotations

import argparse
import shlex
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import endostate  # noqa: F401,E402  (float64)
from endostate.estimate.sensors import CAMERA_CALIBRATION_LEVEL  # noqa: E402
from endostate.params import load_model  # noqa: E402
from endostate.sim.world import WorldConfig, with_mismatch  # noqa: E402
from endostate.validation.bench import calibrate_world  # noqa: E402


def _line(row) -> str:
    seed, stat, written, reason = row
    return f"{seed} chi2 {stat:.1f} {'written' if written else 'exact'} {reason}".rstrip()


def camera_chi2(seeds, config: WorldConfig, model, log=lambda line: None,
                camera_target: bool = True) -> list[tuple[int, float, bool, str]]:
    """[(seed, chi-square, k written, reason)] per world of config; chi-square NaN
    where no pose calibration was made (reason says why). log: called with each
    world's line as it is done; camera_target: with the session's target log."""
    rows = []
    for seed in seeds:
        with tempfile.TemporaryDirectory() as tmp:
            pose = calibrate_world(seed, model, config, tmp, camera_target).pose
        if pose is None:
            rows.append((seed, float("nan"), False, "no pose calibration"))
        else:
            rows.append((seed, float(pose.camera_chi2), bool(pose.camera), pose.reason))
        log(_line(rows[-1]))
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="camera_calibration")
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(100, 110)))
    p.add_argument("--model", default=None, help="model file (default: the shipped one)")
    p.add_argument("--no-camera-target", action="store_true",
                   help="without the session's camera target log")
    args = p.parse_args(argv)
    print("$ python camera_check.py " + " ".join(shlex.quote(a) for a in
                                                 (argv if argv is not None else sys.argv[1:])))
    rows = camera_chi2(args.seeds, with_mismatch(WorldConfig(), args.scenario),
                       load_model(args.model), log=lambda line: print(line, flush=True),
                       camera_target=not args.no_camera_target)
    stats = np.array([r[1] for r in rows])
    past = int(sum(r[2] for r in rows))
    print(f"{args.scenario}: {past} of {len(rows)} worlds past the {CAMERA_CALIBRATION_LEVEL} "
          f"quantile; chi-square sorted: {np.array2string(np.sort(stats), precision=1)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
