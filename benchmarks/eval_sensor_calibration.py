"""Sensor-gain calibration: does a short bench session cut the force error? (issue 9, item 8)

Per world (seed s: the scope ``endostate simulate --seed s`` draws):

1. a calibration session (``endostate simulate --calibration-session --seed
   s``: stream (3, 0), 12 presses, 86 s, reference column ref_force_n, and the
   camera's target log) is written to a temporary folder and fitted with
   :func:`endostate.estimate.sensors.calibrate_sensors` (the file path the
   CLI takes; :func:`endostate.validation.bench.calibrated_world_model`, with
   the target unless --no-camera-target), giving a calibrated model file;
2. later grinding runs of the same world (the runs of ``endostate simulate
   --seed s``: streams (2, i), full length) are filtered three times: with
   the default model file, with the calibrated one, and with an "oracle"
   model holding the world's true a1, a0, G (priors eps_a1, eps_g at the
   calibrated file's floor). The oracle's force RMSE is the noise floor: the
   error left when the gains are known.

Reported, pooled over worlds and runs, camera on and off (the same runs with
the camera columns blanked): force RMSE (N), as % of the RMS true force, and
2-sd force coverage, with the largest per-world RMSE %; the done-when test
RMSE_calibrated <= 1 % of the RMS force + RMSE_oracle. Gain intervals: the
share of worlds whose 2-sd interval of a1, a0, G covers the true value, with
--gain-worlds extra sessions (fit only) for a tighter binomial interval, and
the mean of z^2 (1 if the stated sds are right).

    python benchmarks/eval_sensor_calibration.py [--worlds 10] [--runs 2] [--gain-worlds 100]
                                                 [--stride 10] [--duration-scale 1.0]
                                                 [--force-walk-rel X] [--no-camera-target]
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time

import jax.numpy as jnp
import numpy as np
from scipy import stats

import endostate  # noqa: F401  (float64)
from endostate.estimate import endoscope as E
from endostate.estimate.sensors import PRIOR_REL_SD_FLOOR
from endostate.params import load_model
from endostate.sim.world import WorldConfig, draw_world, simulate_run
from endostate.validation.bench import calibrated_world_model

MODELS = ("default", "calibrated", "oracle")


def true_gains(world) -> np.ndarray:
    e = world.endoscope
    return np.array([float(e.intrinsic_slope_n_per_mm), float(e.intrinsic_offset_n),
                     float(e.force_gain)])


def oracle_model(model, world):
    """The model file's scope with the world's true a1, a0, G (priors at the floor)."""
    a1, a0, g = true_gains(world)
    endo = model.endoscope._replace(intrinsic_slope_n_per_mm=jnp.asarray(a1),
                                    intrinsic_offset_n=jnp.asarray(a0), force_gain=jnp.asarray(g))
    filt = model.filter._replace(intrinsic_slope_rel_sd=jnp.asarray(PRIOR_REL_SD_FLOOR),
                                 force_gain_rel_sd=jnp.asarray(PRIOR_REL_SD_FLOOR))
    return model._replace(endoscope=endo, filter=filt)


def without_camera(log):
    nan = np.full(log.n_samples, np.nan)
    return log._replace(cam_x_mm=nan, cam_y_mm=nan, cam_theta_deg=nan)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=10)
    ap.add_argument("--runs", type=int, default=2, help="grinding runs per world")
    ap.add_argument("--gain-worlds", type=int, default=100,
                    help="extra worlds (sessions and fits only) for the gain-interval coverage")
    ap.add_argument("--stride", type=int, default=10)
    ap.add_argument("--duration-scale", type=float, default=1.0)
    ap.add_argument("--force-walk-rel", type=float, default=None,
                    help="sensitivity: force_walk_rel_per_sqrt_s of all three filters (default: "
                         "the model file's)")
    ap.add_argument("--no-camera-target", action="store_true",
                    help="calibrate without the session's camera target log")
    args = ap.parse_args(argv)
    print("$ python benchmarks/eval_sensor_calibration.py " + shlex.join(sys.argv[1:]
                                                                           if argv is None
                                                                           else argv))
    start = time.perf_counter()
    model = load_model()
    config = WorldConfig(duration_scale=args.duration_scale)
    base = np.array([float(model.endoscope.intrinsic_slope_n_per_mm),
                     float(model.endoscope.intrinsic_offset_n), float(model.endoscope.force_gain)])
    # tallies[camera][model] = [sum err^2, sum F^2, inside 2 sd, n, sum sd^2]
    tallies = {cam: {m: np.zeros(5) for m in MODELS} for cam in (True, False)}
    per_world = {cam: {m: [] for m in MODELS} for cam in (True, False)}
    z_all, gain_err = [], []
    t_filter = 0.0
    for w in range(args.worlds + args.gain_worlds):
        world = draw_world(w, model, 1, config)
        calibrated, cal = calibrated_world_model(w, model, WorldConfig(),
                                                 not args.no_camera_target)
        fit = cal.fit
        truth = true_gains(world)
        z_all.append((fit.mean - truth) / fit.sd)
        gain_err.append(np.abs(truth / base - 1))
        if w >= args.worlds:
            continue
        models = {"default": model, "calibrated": calibrated,
                  "oracle": oracle_model(model, world)}
        if args.force_walk_rel is not None:
            walk = jnp.asarray(args.force_walk_rel)
            models = {k: v._replace(filter=v.filter._replace(force_walk_rel_per_sqrt_s=walk))
                      for k, v in models.items()}
        world_t = {cam: {m: np.zeros(5) for m in MODELS} for cam in (True, False)}
        for i in range(args.runs):
            sim = simulate_run(np.random.default_rng(np.random.SeedSequence(w, spawn_key=(2, i))),
                               world, 0, config)
            for cam in (True, False):
                log = sim.log if cam else without_camera(sim.log)
                for name, mdl in models.items():
                    t0 = time.perf_counter()
                    est = E.filter_arrays(log, mdl, output_stride=args.stride)
                    t_filter += time.perf_counter() - t0
                    idx = est.output_index
                    f = np.asarray(est.filtered.mean[:, 0])
                    sd = np.asarray(est.filtered.sd[:, 0])
                    ft = sim.truth.force_n[idx]
                    err = f - ft
                    row = np.array([np.sum(err ** 2), np.sum(ft ** 2),
                                    np.sum(np.abs(err) < 2 * sd), err.shape[0],
                                    np.sum(sd ** 2)])
                    tallies[cam][name] += row
                    world_t[cam][name] += row
        for cam in (True, False):
            for name in MODELS:
                t = world_t[cam][name]
                per_world[cam][name].append(100 * np.sqrt(t[0] / t[1]))
        print(f"world {w}: gain errors a1 {100 * (truth[0] / base[0] - 1):+.2f} %, "
              f"G {100 * (truth[2] / base[2] - 1):+.2f} %; force RMSE % (camera on) "
              + ", ".join(f"{m} {per_world[True][m][-1]:.2f}" for m in MODELS)
              + f"; {time.perf_counter() - start:.0f} s", flush=True)

    print(f"\n{args.worlds} worlds x {args.runs} runs (duration scale {args.duration_scale}), "
          f"outputs every {args.stride} samples; filter {t_filter:.0f} s, all "
          f"{time.perf_counter() - start:.0f} s")
    ok_all = True
    for cam in ((True, False) if args.worlds else ()):
        print(f"\n== camera {'on' if cam else 'off'}")
        print(f"{'model':<11} {'force_rmse_n':>12} {'rms_force_n':>11} {'rmse_%':>7} "
              f"{'worst_world_%':>13} {'rms_sd_n':>9} {'2sd_cover':>9}")
        for name in MODELS:
            s2, f2, inside, n, v = tallies[cam][name]
            print(f"{name:<11} {np.sqrt(s2 / n):12.4f} {np.sqrt(f2 / n):11.4f} "
                  f"{100 * np.sqrt(s2 / f2):7.2f} {max(per_world[cam][name]):13.2f} "
                  f"{np.sqrt(v / n):9.4f} {inside / n:9.4f}")
        s2c, f2, inside_c, n, _ = tallies[cam]["calibrated"]
        rmse_c, rms_f = np.sqrt(s2c / n), np.sqrt(f2 / n)
        floor = np.sqrt(tallies[cam]["oracle"][0] / n)
        target = 0.01 * rms_f + floor
        cov_ok = 0.90 <= inside_c / n <= 0.98
        ok = rmse_c <= target and cov_ok
        ok_all &= ok
        print(f"done-when: calibrated RMSE {rmse_c:.4f} N <= 1 % of RMS force + floor "
              f"= {0.01 * rms_f:.4f} + {floor:.4f} = {target:.4f} N: {rmse_c <= target}; "
              f"2-sd coverage {inside_c / n:.4f} in [0.90, 0.98]: {cov_ok}")

    z = np.array(z_all)
    k = z.shape[0]
    inside = np.sum(np.abs(z) < 2, axis=0)
    lo, hi = stats.binom.ppf([0.005, 0.995], k, 0.9545)
    chi_lo, chi_hi = stats.chi2.ppf([0.005, 0.995], k) / k
    print(f"\n== fitted gains: {k} worlds ({args.worlds} above + {args.gain_worlds} sessions "
          f"only); true gains off the model by up to "
          f"{100 * np.max(np.array(gain_err), axis=0).round(4)} % (a1, a0, G)")
    print(f"{'':<26} {'a1':>7} {'a0':>7} {'G':>7}")
    print(f"{'2-sd interval covers':<26} " + " ".join(f"{c / k:7.3f}" for c in inside)
          + f"   (nominal 0.954; 99 % binomial range {lo / k:.3f}-{hi / k:.3f})")
    print(f"{'mean z^2':<26} " + " ".join(f"{v:7.3f}" for v in np.mean(z ** 2, axis=0))
          + f"   (1 if the sds are right; 99 % chi-square range {chi_lo:.3f}-{chi_hi:.3f})")
    first = z[:args.worlds]
    print(f"{'first ' + str(args.worlds) + ' worlds: covers':<26} "
          + " ".join(f"{c / max(first.shape[0], 1):7.3f}"
                     for c in np.sum(np.abs(first) < 2, axis=0)))
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
