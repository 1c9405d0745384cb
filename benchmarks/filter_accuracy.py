"""Accuracy and honesty of the endoscope UKF against the world's truth (issue 3 "done when").

For each seed, the runs of the campaign ``endostate simulate --seed S --runs R``
would write (same world, same per-run random streams as
endostate.sim.world.simulate_campaign, simulated in memory with simulate_run), each
filtered twice: with the camera fixes and with the camera columns blanked (the
same data otherwise). Reported, pooled over all runs and seeds:

* RMSE of tip position (Euclidean, mm), tip angle (deg), force (N), slack (mm)
  for the UKF (filtered and smoothed) beside the paper's estimator, over all
  samples and over the grinding windows;
* 2-sd coverage: the fraction of samples with |estimate - truth| < 2 sd for
  force, tip x, tip y, tip angle and slack (target [0.90, 0.98]);
* NEES of the 5-vector (force, slack, tip x, tip y, tip angle) with its full
  covariance, thinned to remove time correlation: the mismatch states are
  constant within a run, so samples of one run are never independent. One
  sample per run, at a time drawn uniformly (fixed seed), gives independent
  terms: mean NEES / 5 must lie in the chi-square 95 % band for 5 x runs dof.
  Also reported: every --nees-every-s seconds within runs (dependent terms:
  the band printed beside it is for comparison only).

Outputs are derived at every --stride-th sample (the filter itself uses every
sample); the statistics pool those samples.

    python benchmarks/filter_accuracy.py [--seeds 0 1 2] [--runs 27] [--batches 3]
                                         [--stride 10] [--duration-scale 1.0]
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time

import numpy as np
from scipy.stats import chi2

import endostate  # noqa: F401  (float64)
from endostate.estimate import endoscope as E
from endostate.estimate.paper import paper_estimate
from endostate.params import Model, load_model
from endostate.sim.world import WorldConfig, batch_assignment, draw_world, simulate_run

QUANTITIES = ("force_n", "slack_mm", "tip_x_mm", "tip_y_mm", "tip_theta_deg")
METHODS = ("paper", "ukf_filtered", "ukf_smoothed")


def campaign_runs(seed: int, n_runs: int, n_batches: int, model: Model,
                  config: WorldConfig = WorldConfig()) -> list:
    """The runs simulate_campaign(seed, n_runs, n_batches) would simulate, in memory."""
    world = draw_world(seed, model, n_batches, config)
    batches = batch_assignment(n_runs, n_batches)
    return [simulate_run(np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2, i))),
                         world, int(batches[i]), config) for i in range(n_runs)]


def without_camera(log):
    nan = np.full(log.n_samples, np.nan)
    return log._replace(cam_x_mm=nan, cam_y_mm=nan, cam_theta_deg=nan)


def truth_matrix(sim) -> np.ndarray:
    """(T, 5) true force_n, slack_mm, tip_x_mm, tip_y_mm, tip_theta_deg."""
    tr = sim.truth
    return np.column_stack([tr.force_n, tr.slack_mm, tr.tip[:, 0], tr.tip[:, 1],
                            np.rad2deg(tr.tip[:, 2])])


class Tally:
    """Pooled squared errors, coverage counts and NEES terms of one method."""

    def __init__(self):
        self.sq = {k: 0.0 for k in ("pos", "ang", "force", "slack")}
        self.sq_grind = {k: 0.0 for k in ("pos", "ang", "force", "slack")}
        self.n = 0
        self.n_grind = 0
        self.inside = np.zeros(len(QUANTITIES))
        self.z2 = np.zeros(len(QUANTITIES))
        self.n_cov = 0
        self.nees_run: list[float] = []
        self.nees_time: list[float] = []

    def add_errors(self, err: np.ndarray, grind: np.ndarray):
        terms = {"pos": err[:, 2] ** 2 + err[:, 3] ** 2, "ang": err[:, 4] ** 2,
                 "force": err[:, 0] ** 2, "slack": err[:, 1] ** 2}
        for k, v in terms.items():
            self.sq[k] += float(np.sum(v))
            self.sq_grind[k] += float(np.sum(v[grind]))
        self.n += err.shape[0]
        self.n_grind += int(grind.sum())

    def add_coverage(self, err: np.ndarray, sd: np.ndarray):
        self.inside += np.sum(np.abs(err) < 2.0 * sd, axis=0)
        self.z2 += np.sum((err / sd) ** 2, axis=0)
        self.n_cov += err.shape[0]

    def rmse(self, grind: bool = False) -> dict:
        sq, n = (self.sq_grind, self.n_grind) if grind else (self.sq, self.n)
        return {k: float(np.sqrt(v / max(n, 1))) for k, v in sq.items()}

    def coverage(self) -> np.ndarray:
        return self.inside / max(self.n_cov, 1)

    def mean_z2(self) -> np.ndarray:
        """Mean of (error / sd)^2 per quantity (1 for an honest Gaussian sd)."""
        return self.z2 / max(self.n_cov, 1)


def nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """e' P^-1 e per row: err (M, d), cov (M, d, d)."""
    return np.einsum("mi,mi->m", err, np.linalg.solve(cov, err[..., None])[..., 0])


def evaluate(sims: list, model: Model, camera: bool, stride: int = 10,
             nees_every_s: float = 5.0, rng_seed: int = 12345,
             spindle_rpm: float | None = None, smooth: bool = True) -> dict:
    """Filter every run (camera on or off) and tally paper / UKF errors against truth.

    Returns {"tally": {method: Tally}, "fixes_used", "fixes_rejected",
    "outliers", "seconds", "health": {name: samples}}. smooth=False: no
    smoother (the ukf_smoothed tally stays empty).
    """
    rng = np.random.default_rng(rng_seed)
    tallies = {m: Tally() for m in METHODS}
    used = rejected = outliers = outliers_used = 0
    health: dict[str, int] = {}
    start = time.perf_counter()
    for sim in sims:
        log = sim.log if camera else without_camera(sim.log)
        truth = truth_matrix(sim)
        p = sim.protocol
        t = log.t_s
        grind = (t >= p.grind_start_s) & (t <= p.grind_end_s)
        pe = paper_estimate(log.delta_mm, log.fcell_n, model.endoscope)
        paper = np.column_stack([np.asarray(pe.force_n), np.zeros(log.n_samples),
                                 np.asarray(pe.tip[:, 0]), np.asarray(pe.tip[:, 1]),
                                 np.rad2deg(np.asarray(pe.tip[:, 2]))])
        tallies["paper"].add_errors(paper - truth, grind)
        est = E.filter_arrays(log, model, smooth=smooth, full_cov=True, output_stride=stride,
                              spindle_rpm=spindle_rpm)
        idx = est.output_index
        used += est.fixes_used
        rejected += est.fixes_rejected
        if camera:
            outliers += int(np.sum(sim.truth.camera_outlier))
            outliers_used += int(np.sum(sim.truth.camera_outlier & (est.camera_status == 1)))
        for name, c in est.health_counts().items():
            health[name] = health.get(name, 0) + c
        # one uniformly drawn sample per run (independent across runs), and a time grid
        pick = int(rng.integers(idx.shape[0]))
        grid = np.flatnonzero(np.isclose(np.mod(t[idx] - t[0] + 1e-9, nees_every_s), 0.0,
                                         atol=0.5 * stride * np.median(np.diff(t))))
        for name, mom in (("ukf_filtered", est.filtered), ("ukf_smoothed", est.smoothed)):
            if mom is None:
                continue
            err = mom.mean[:, :5] - truth[idx]
            tallies[name].add_errors(err, grind[idx])
            tallies[name].add_coverage(err, mom.sd[:, :5])
            cov5 = mom.cov[:, :5, :5]
            tallies[name].nees_run.append(float(nees(err[pick:pick + 1], cov5[pick:pick + 1])[0]))
            tallies[name].nees_time.extend(nees(err[grid], cov5[grid]).tolist())
    return {"tally": tallies, "fixes_used": used, "fixes_rejected": rejected,
            "outliers": outliers, "outliers_used": outliers_used, "seconds": time.perf_counter() - start, "health": health}


def nees_band(n_terms: int, dim: int = 5, level: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square band for the mean of n_terms independent NEES of dim dof,
    divided by dim (so the nominal value is 1)."""
    k = n_terms * dim
    a = (1.0 - level) / 2.0
    return float(chi2.ppf(a, k) / k), float(chi2.ppf(1.0 - a, k) / k)


def report(results: dict, out=print) -> None:
    for camera in (True, False):
        r = results[camera]
        tal = r["tally"]
        out(f"\n== camera {'on' if camera else 'off'}: {tal['paper'].n} samples "
            f"(UKF outputs at {tal['ukf_filtered'].n}), fixes used {r['fixes_used']}, "
            f"rejected {r['fixes_rejected']} (gross outliers in the data: {r['outliers']}, of "
            f"them used: {r['outliers_used']}), "
            f"filter {r['seconds']:.0f} s, health {r['health']}")
        out(f"{'method':14s} {'samples':8s} {'pos_mm':>8s} {'ang_deg':>8s} {'force_n':>8s} "
            f"{'slack_mm':>8s}")
        for m in METHODS:
            for g in (False, True):
                e = tal[m].rmse(g)
                out(f"{m:14s} {'grinding' if g else 'all':8s} {e['pos']:8.4f} {e['ang']:8.4f} "
                    f"{e['force']:8.4f} {e['slack']:8.4f}")
        out("2-sd coverage   " + " ".join(f"{q:>13s}" for q in QUANTITIES))
        for m in METHODS[1:]:
            out(f"{m:15s} " + " ".join(f"{c:13.4f}" for c in tal[m].coverage()))
        out("mean (err/sd)^2 " + " ".join(f"{q:>13s}" for q in QUANTITIES))
        for m in METHODS[1:]:
            out(f"{m:15s} " + " ".join(f"{c:13.4f}" for c in tal[m].mean_z2()))
        for m in METHODS[1:]:
            nr, nt = np.asarray(tal[m].nees_run), np.asarray(tal[m].nees_time)
            lo, hi = nees_band(nr.size)
            lo2, hi2 = nees_band(nt.size)
            out(f"NEES/5 {m}: one sample per run {nr.mean() / 5:.3f} (n={nr.size}, "
                f"95 % band [{lo:.3f}, {hi:.3f}]); every grid time {nt.mean() / 5:.3f} "
                f"(n={nt.size}, band if independent [{lo2:.3f}, {hi2:.3f}])")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--runs", type=int, default=27)
    p.add_argument("--batches", type=int, default=3)
    p.add_argument("--stride", type=int, default=10)
    p.add_argument("--duration-scale", type=float, default=1.0)
    p.add_argument("--nees-every-s", type=float, default=5.0)
    p.add_argument("--model", default=None)
    args = p.parse_args(argv)
    print("$ python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]))
    model = load_model(args.model)
    config = WorldConfig(duration_scale=args.duration_scale)
    t0 = time.perf_counter()
    merged = {True: None, False: None}
    for seed in args.seeds:
        ts = time.perf_counter()
        sims = campaign_runs(seed, args.runs, args.batches, model, config)
        sim_s = time.perf_counter() - ts
        for camera in (True, False):
            r = evaluate(sims, model, camera, args.stride, args.nees_every_s,
                         rng_seed=1000 + seed)
            print(f"seed {seed} camera {'on ' if camera else 'off'}: simulate {sim_s:.0f} s, "
                  f"filter {r['seconds']:.0f} s; UKF smoothed rmse "
                  + ", ".join(f"{k} {v:.3f}" for k, v in r["tally"]["ukf_smoothed"].rmse().items())
                  + "; coverage " + " ".join(f"{c:.3f}" for c in
                                             r["tally"]["ukf_smoothed"].coverage()), flush=True)
            merged[camera] = r if merged[camera] is None else _merge(merged[camera], r)
    print(f"\npooled over seeds {args.seeds}, {args.runs} runs each, duration scale "
          f"{args.duration_scale}, outputs every {args.stride} samples; "
          f"{time.perf_counter() - t0:.0f} s in all")
    report(merged)
    return 0


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k in ("fixes_used", "fixes_rejected", "outliers", "outliers_used", "seconds"):
        out[k] = a[k] + b[k]
    out["health"] = {k: a["health"].get(k, 0) + b["health"].get(k, 0)
                     for k in set(a["health"]) | set(b["health"])}
    tal = {}
    for m in METHODS:
        x, y = a["tally"][m], b["tally"][m]
        t = Tally()
        for d in ("sq", "sq_grind"):
            setattr(t, d, {k: getattr(x, d)[k] + getattr(y, d)[k] for k in getattr(x, d)})
        t.n, t.n_grind = x.n + y.n, x.n_grind + y.n_grind
        t.inside, t.n_cov = x.inside + y.inside, x.n_cov + y.n_cov
        t.z2 = x.z2 + y.z2
        t.nees_run, t.nees_time = x.nees_run + y.nees_run, x.nees_time + y.nees_time
        tal[m] = t
    out["tally"] = tal
    return out


if __name__ == "__main__":
    sys.exit(main())
