"""Honest uncertainty of the endoscope UKF at CI size (issue 3), on short synthetic runs.

Each run draws its own world (stiffness, gains, creep, slack: the DESIGN 6
mismatch), so runs are independent; within a run the errors are not (the
mismatch is constant), so each run contributes ONE sample, at a time drawn
uniformly after the first 0.2 s (fixed seeds: deterministic). The full study,
every sample of full-length runs, is benchmarks/filter_accuracy.py.

Checks, with and without camera fixes, over R = 14 runs:

* NEES of the 5-vector (force, slack, tip x, tip y, tip angle) with its full
  output covariance: the sum over runs is chi-square with 5R dof if the stated
  covariance is right. Tolerance: its central 99 % interval (a false alarm
  rate of 1 % for a correct filter; the seeds are fixed, so the outcome is
  deterministic).
* 2-sd coverage per quantity: the count inside 2 sd is Binomial(R, 0.9545)
  for a correct filter; it must be at least the binomial 0.5 % quantile (the
  upper side is not tested per quantity: R is too small for a bound below R).
* The UKF's force error is below the paper's estimator's on the same runs.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.stats import binom, chi2

import endostate  # noqa: F401  (float64)
from endostate.estimate import endoscope as E
from endostate.estimate.paper import paper_estimate
from endostate.sim.world import WorldConfig, draw_world, simulate_run

# one worker runs this module, so tests that filter logs of one length with the same
# options share the compiled filter (each compile is about 10 s; pyproject: --dist
# loadgroup)
pytestmark = pytest.mark.xdist_group("filter_accuracy")

RUNS = 14
SCALE = 0.1
QUANTITIES = ("force_n", "slack_mm", "tip_x_mm", "tip_y_mm", "tip_theta_deg")


def _truth(sim):
    tr = sim.truth
    return np.stack([tr.force_n, tr.slack_mm, tr.tip[:, 0], tr.tip[:, 1],
                     np.rad2deg(tr.tip[:, 2])], axis=1)


@functools.lru_cache(maxsize=None)
def _study(camera: bool):
    from endostate.params import load_model

    model = load_model()
    cfg = WorldConfig(duration_scale=SCALE)
    pick = np.random.default_rng(20261213)
    nees, inside, err_ukf, err_paper = [], [], [], []
    for r in range(RUNS):
        world = draw_world(1000 + r, model, 1, cfg)
        sim = simulate_run(np.random.default_rng(2000 + r), world, 0, cfg)
        log = sim.log
        if not camera:
            nan = np.full(log.n_samples, np.nan)
            log = log._replace(cam_x_mm=nan, cam_y_mm=nan, cam_theta_deg=nan)
        est = E.filter_arrays(log, model, full_cov=True)
        truth = _truth(sim)
        names = E.output_names(est.n_links)
        cols = [names.index(q) for q in QUANTITIES]
        mean, cov = est.filtered.mean[:, cols], est.filtered.cov[:, cols][:, :, cols]
        t = np.asarray(log.t_s)
        k = int(pick.choice(np.flatnonzero(t >= t[0] + 0.2)))
        e = mean[k] - truth[k]
        nees.append(float(e @ np.linalg.solve(cov[k], e)))
        inside.append(np.abs(e) <= 2.0 * np.sqrt(np.diag(cov[k])))
        err_ukf.append(mean[:, 0] - truth[:, 0])
        paper = paper_estimate(log.delta_mm, log.fcell_n, model.endoscope)
        err_paper.append(np.asarray(paper.force_n) - truth[:, 0])
    rmse = lambda errs: float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))  # noqa: E731
    return np.array(nees), np.array(inside), rmse(err_ukf), rmse(err_paper)


@pytest.mark.parametrize("camera", [True, False], ids=["camera", "no_camera"])
def test_nees_inside_chi_square_99_band(camera):
    nees, _, _, _ = _study(camera)
    lo, hi = chi2.ppf([0.005, 0.995], 5 * RUNS)
    assert lo <= nees.sum() <= hi, (nees.sum(), lo, hi, np.round(nees, 2))


@pytest.mark.parametrize("camera", [True, False], ids=["camera", "no_camera"])
def test_two_sd_coverage_not_below_binomial_bound(camera):
    _, inside, _, _ = _study(camera)
    floor = binom.ppf(0.005, RUNS, 0.9545)
    counts = inside.sum(axis=0)
    assert np.all(counts >= floor), dict(zip(QUANTITIES, counts.tolist()))


@pytest.mark.parametrize("camera", [True, False], ids=["camera", "no_camera"])
def test_force_better_than_paper(camera):
    _, _, ukf, paper = _study(camera)
    assert ukf < paper, (ukf, paper)
