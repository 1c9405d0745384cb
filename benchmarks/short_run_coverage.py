"""Why short runs over-cover: stated sd against actual error, per state and per phase.

The runs are the coverage study's filter replications (endostate.validation.coverage,
:func:`endostate.validation.coverage.filter_replication`: replication i of study seed S
draws its world and run from the same streams), simulated at each
--scales duration scale, so the short runs (0.3) and the full-length runs
(1.0) share worlds and protocol draws and differ only in their time base.
Every run is filtered (and smoothed) with and without its camera fixes.

Printed per (duration scale, camera, filtered/smoothed):

* per protocol phase (free, ramp, grind, release, after) and output (force,
  slack, tip x, tip y, tip angle): the 2-sd coverage and mean (err/sd)^2
  over the output samples (every --stride-th);
* per state (scaled force f, slack b, creep, eps_a1, eps_g, knob force beta
  is not known in truth and left out, mean log compliance c_mean): mean
  (err/sd)^2 at the middle of the grinding window (one term per run, so
  independent) and the share of runs within 2 sd;
* per output, at the middle of the grinding window: the linearised output
  error split over the state blocks (f, eps_g, slack, c), RMS over runs of
  J_B (x_hat_B - x_B) against RMS of J_B's stated sd sqrt(J_B P_BB J_B');
  with the 2-sd coverage of each block's contribution alone.

    python benchmarks/short_run_coverage.py [--reps 40] [--scales 0.3 1.0]
                                            [--stride 10] [--seed 0] [--draws-only]
    python benchmarks/short_run_coverage.py --slack-camera 40 --reps 20 --scales 0.3

Also printed first: the RMS of the replications' mismatch draws (gains, mean
log stiffness, initial slack) against the sd of the distributions they are
drawn from, over all replications and over the study's camera (even) and
no-camera (odd) replications.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import endostate  # noqa: F401  (float64)
from endostate.estimate import endoscope as E
from endostate.params import load_model
from endostate.sim.world import WorldConfig, draw_protocol, draw_world, simulate_run

OUTPUTS = ("force_n", "slack_mm", "tip_x_mm", "tip_y_mm", "tip_theta_deg")
PHASES = ("free", "ramp", "grind", "release", "after")
STATES = ("f", "slack", "creep", "eps_a1", "eps_g", "c_mean")
BLOCKS = ("f", "eps_g", "slack", "c")


def replication_run(index: int, seed: int, scale: float, model):
    """The world and run of coverage replication ``index`` at duration ``scale``."""
    s_world, s_run = np.random.SeedSequence(int(seed), spawn_key=(1, int(index))).generate_state(2)
    wc = WorldConfig(duration_scale=scale)
    world = draw_world(int(s_world), model, 1, wc)
    return world, simulate_run(np.random.default_rng(int(s_run)), world, 0, wc)


def phase_of(t: np.ndarray, p) -> np.ndarray:
    """(T,) phase index (PHASES order) of each time."""
    return np.select([t < p.ramp_start_s, t < p.grind_start_s, t <= p.grind_end_s,
                      t <= p.release_end_s], [0, 1, 2, 3], 4)


def true_states(world, sim, model) -> np.ndarray:
    """(T, 6) true f, slack, creep, eps_a1, eps_g, mean c (STATES order)."""
    e_w, e_m = world.endoscope, model.endoscope
    eps_a1 = float(e_w.intrinsic_slope_n_per_mm) / float(e_m.intrinsic_slope_n_per_mm) - 1.0
    eps_g = float(e_w.force_gain) / float(e_m.force_gain) - 1.0
    c = -np.log(np.asarray(e_w.stiffness_nmm_per_rad) / np.asarray(e_m.stiffness_nmm_per_rad))
    T = sim.truth.t_s.shape[0]
    const = np.array([sim.protocol.creep_mm_per_n_s, eps_a1, eps_g, c.mean()])
    return np.column_stack([(1.0 + eps_g) * sim.truth.force_n, sim.truth.slack_mm,
                            np.broadcast_to(const, (T, 4))]), c


def _output_fn(delta_mm, params):
    def g(z):   # z = (f, eps_g, b, c_1..c_N)
        force = z[0] / (1.0 + z[1])
        q = E.joints_rad(force, z[2], z[3:], delta_mm, params)
        pose = E._pose(q, params)
        return jnp.stack([force, z[2], pose[0], pose[1], pose[2]])
    return g


def decomposition(mom, k: int, delta_mm: float, params, x_true_z: np.ndarray):
    """Linearised output error and sd per state block at output sample k.

    Returns (err (5, 4), sd (5, 4), J (5, 3 + N)): rows OUTPUTS, columns
    BLOCKS; J = d outputs / d (f, eps_g, slack, c)."""
    n_links = mom.state_mean.shape[1] - E.N_EXTRA
    idx = np.r_[E.I_FORCE, E.I_EPS_G, E.I_SLACK, np.arange(E.I_C, E.I_C + n_links)]
    zm = np.asarray(mom.state_mean[k])[idx]
    P = np.asarray(mom.state_cov[k])[np.ix_(idx, idx)]
    J = np.asarray(jax.jacfwd(_output_fn(jnp.asarray(delta_mm), params))(jnp.asarray(zm)))
    blocks = {"f": [0], "eps_g": [1], "slack": [2], "c": list(range(3, 3 + n_links))}
    err = np.zeros((5, 4))
    sd = np.zeros((5, 4))
    dz = zm - x_true_z
    for j, b in enumerate(BLOCKS):
        ii = blocks[b]
        Jb = J[:, ii]
        err[:, j] = Jb @ dz[ii]
        sd[:, j] = np.sqrt(np.maximum(np.einsum("oi,ij,oj->o", Jb, P[np.ix_(ii, ii)], Jb), 0))
    return err, sd, J


def prior_coverage(J: np.ndarray, sd: np.ndarray, a1_delta_over_g: float, load_n_s: float,
                   model, config: WorldConfig, draws: int, rng) -> np.ndarray:
    """Expected 2-sd coverage (5,) of a filter whose belief is its prior, at one sample.

    Without a camera the persistent states keep their prior means (b0 = 0,
    creep at its mean, c = 0, eps_g = 0, eps_a1 = 0, the load cell pinning
    a1 (1 + eps_a1) delta + G f). The linearised output error
    J (x_hat - x) is drawn ``draws`` times from the world's own distributions
    (DESIGN 6, :class:`WorldConfig`: b0 Gaussian, creep, stiffness and gains
    uniform) and compared with the stated sd (5,); load_n_s: the cable load
    integral up to the sample (N s), a1_delta_over_g: a1 delta / G there."""
    n_links = J.shape[1] - 3
    fp = model.filter
    b0 = rng.normal(0.0, config.initial_slack_sd_mm, draws)
    creep = rng.uniform(*config.creep_mm_per_n_s, draws)
    m = rng.uniform(-1, 1, draws) * config.stiffness_mean_offset_frac
    s = rng.uniform(-1, 1, (draws, n_links)) * config.stiffness_joint_spread_frac
    g = rng.uniform(-1, 1, (draws, 3)) * config.gain_offset_frac
    c_true = -np.log1p(m)[:, None] - np.log1p(s)
    dz = np.column_stack([a1_delta_over_g * g[:, 0],                     # f_hat - f
                          -g[:, 2],                                      # eps_g_hat - eps_g
                          -b0 + (float(fp.creep_mean_mm_per_n_s) - creep) * load_n_s,
                          -c_true])
    err = dz @ J.T
    return np.mean(np.abs(err) <= 2.0 * sd, axis=0)


def study(reps: int, seed: int, scale: float, stride: int, model) -> dict:
    params = E.model_params(model)
    names = E.output_names(int(model.endoscope.stiffness_nmm_per_rad.shape[0]))
    cols = [names.index(q) for q in OUTPUTS]
    acc = {}
    for camera in (True, False):
        for which in ("filtered", "smoothed"):
            acc[camera, which] = {"inside": np.zeros((5, 5)), "z2": np.zeros((5, 5)),
                                  "n": np.zeros(5), "state_z": [], "blk_err": [],
                                  "blk_sd": [], "out_z": [], "prior_cov": []}
    for i in range(reps):
        world, sim = replication_run(i, seed, scale, model)
        xs, c_true = true_states(world, sim, model)
        t = sim.truth.t_s
        truth_out = np.column_stack([sim.truth.force_n, sim.truth.slack_mm, sim.truth.tip[:, 0],
                                     sim.truth.tip[:, 1], np.rad2deg(sim.truth.tip[:, 2])])
        p = sim.protocol
        for camera in (True, False):
            log = sim.log
            if not camera:
                nan = np.full(log.n_samples, np.nan)
                log = log._replace(cam_x_mm=nan, cam_y_mm=nan, cam_theta_deg=nan)
            est = E.filter_arrays(log, model, smooth=True, full_cov=True, output_stride=stride)
            idx = est.output_index
            ph = phase_of(t[idx], p)
            kmid = int(np.argmin(np.abs(t[idx] - 0.5 * (p.grind_start_s + p.grind_end_s))))
            for which in ("filtered", "smoothed"):
                mom = getattr(est, which)
                a = acc[camera, which]
                err = np.asarray(mom.mean)[:, cols] - truth_out[idx]
                sd = np.asarray(mom.sd)[:, cols]
                z = err / sd
                for j in range(5):
                    sel = ph == j
                    a["inside"][j] += np.sum(np.abs(z[sel]) <= 2.0, axis=0)
                    a["z2"][j] += np.sum(z[sel] ** 2, axis=0)
                    a["n"][j] += sel.sum()
                a["out_z"].append(z[kmid])
                sm = np.asarray(mom.state_mean)[kmid]
                ssd = np.asarray(mom.state_sd)[kmid]
                cov = np.asarray(mom.state_cov)[kmid]
                nl = c_true.shape[0]
                cm = sm[E.I_C:].mean()
                cm_sd = np.sqrt(cov[E.I_C:, E.I_C:].sum()) / nl
                est_s = np.r_[sm[[E.I_FORCE, E.I_SLACK, E.I_CREEP, E.I_EPS_A1, E.I_EPS_G]], cm]
                sd_s = np.r_[ssd[[E.I_FORCE, E.I_SLACK, E.I_CREEP, E.I_EPS_A1, E.I_EPS_G]], cm_sd]
                a["state_z"].append((est_s - xs[idx[kmid]]) / sd_s)
                x_true_z = np.r_[xs[idx[kmid], 0], xs[idx[kmid], 4], xs[idx[kmid], 1], c_true]
                e_b, s_b, J = decomposition(mom, kmid, float(log.delta_mm[idx[kmid]]), params,
                                            x_true_z)
                a["blk_err"].append(e_b)
                a["blk_sd"].append(s_b)
                if not camera:
                    k = idx[kmid]
                    ew = world.endoscope
                    tension = (float(ew.intrinsic_slope_n_per_mm) * sim.truth.delta_mm
                               + float(ew.intrinsic_offset_n)
                               + float(ew.force_gain) * sim.truth.force_n)
                    load = float(np.sum(tension[:k]) * (t[1] - t[0]))
                    a1dg = (float(model.endoscope.intrinsic_slope_n_per_mm)
                            * float(sim.truth.delta_mm[k]) / float(model.endoscope.force_gain))
                    a["prior_cov"].append(prior_coverage(
                        J, sd[kmid], a1dg, load, model, WorldConfig(duration_scale=scale),
                        4000, np.random.default_rng(i)))
        print(f"  scale {scale} rep {i} done", file=sys.stderr, flush=True)
    return acc


def report(acc: dict, scale: float, reps: int, out=print) -> None:
    for (camera, which), a in acc.items():
        out(f"\n== duration scale {scale}, camera {'on' if camera else 'off'}, {which}, "
            f"{reps} runs")
        out("2-sd coverage / mean z^2 by phase " + " ".join(f"{q:>17s}" for q in OUTPUTS))
        for j, ph in enumerate(PHASES):
            n = max(a["n"][j], 1)
            cells = " ".join(f"{a['inside'][j, q] / n:8.3f}/{a['z2'][j, q] / n:8.3f}"
                             for q in range(5))
            out(f"  {ph:8s} (n={int(a['n'][j]):6d})        {cells}")
        n = max(a["n"].sum(), 1)
        cells = " ".join(f"{a['inside'][:, q].sum() / n:8.3f}/{a['z2'][:, q].sum() / n:8.3f}"
                         for q in range(5))
        out(f"  {'all':8s} (n={int(n):6d})        {cells}")
        oz = np.asarray(a["out_z"])
        out("  mid-grind outputs, one per run: mean z^2 "
            + " ".join(f"{q}={v:.3f}" for q, v in zip(OUTPUTS, np.mean(oz ** 2, axis=0)))
            + "; within 2 sd " + " ".join(f"{v:.2f}" for v in np.mean(np.abs(oz) <= 2, axis=0)))
        sz = np.asarray(a["state_z"])
        out("  mid-grind states: mean z^2 " + " ".join(
            f"{s}={v:.3f}" for s, v in zip(STATES, np.mean(sz ** 2, axis=0)))
            + "; within 2 sd " + " ".join(f"{v:.2f}" for v in np.mean(np.abs(sz) <= 2, axis=0)))
        if a["prior_cov"]:
            pc = np.mean(a["prior_cov"], axis=0)
            out("  mid-grind, expected 2-sd coverage of a prior-only belief over the world's "
                "distributions (4000 draws a run): "
                + " ".join(f"{q}={v:.3f}" for q, v in zip(OUTPUTS, pc)))
        be, bs = np.asarray(a["blk_err"]), np.asarray(a["blk_sd"])
        out("  mid-grind linearised output error by state block: RMS error / RMS stated sd")
        for q, name in enumerate(OUTPUTS):
            cells = "  ".join(f"{b}: {np.sqrt(np.mean(be[:, q, j] ** 2)):.4g}/"
                              f"{np.sqrt(np.mean(bs[:, q, j] ** 2)):.4g}"
                              for j, b in enumerate(BLOCKS))
            out(f"    {name:14s} {cells}")


def draw_summary(reps: int, seed: int, model, out=print) -> None:
    """RMS of the replications' mismatch draws against the sd of their distributions
    (all, even = the study's camera runs, odd = its runs without camera)."""
    wc = WorldConfig()
    rows = []
    for i in range(reps):
        s_world, s_run = np.random.SeedSequence(int(seed), spawn_key=(1, i)).generate_state(2)
        w = draw_world(int(s_world), model, 1, wc)
        p = draw_protocol(np.random.default_rng(int(s_run)), wc)
        e, em = w.endoscope, model.endoscope
        rows.append([float(e.intrinsic_slope_n_per_mm) / float(em.intrinsic_slope_n_per_mm) - 1,
                     float(e.force_gain) / float(em.force_gain) - 1,
                     float(np.mean(np.log(np.asarray(e.stiffness_nmm_per_rad)
                                          / np.asarray(em.stiffness_nmm_per_rad)))),
                     p.initial_slack_mm])
    x = np.asarray(rows)
    n_links = int(model.endoscope.stiffness_nmm_per_rad.shape[0])
    # mean over the joints of log(1 + m) + log(1 + s_i), to first order
    sd = np.array([wc.gain_offset_frac / np.sqrt(3), wc.gain_offset_frac / np.sqrt(3),
                   np.sqrt(wc.stiffness_mean_offset_frac ** 2 / 3
                           + wc.stiffness_joint_spread_frac ** 2 / 3 / n_links),
                   wc.initial_slack_sd_mm])
    out(f"mismatch draws of replications 0..{reps - 1}: RMS / sd of the world's distribution")
    for name, j in (("eps_a1", 0), ("eps_g", 1), ("mean log K", 2), ("initial slack", 3)):
        r = lambda a: np.sqrt(np.mean(a ** 2)) / sd[j]  # noqa: E731
        out(f"  {name:14s} all {r(x[:, j]):.3f}  even (camera) {r(x[0::2, j]):.3f}  "
            f"odd (no camera) {r(x[1::2, j]):.3f}")


def slack_camera_check(first: int, reps: int, seed: int, scale: float, stride: int, model,
                       out=print) -> None:
    """Slack with camera, filtered against smoothed, full fixes against the angle
    alone (x, y blanked): mean (err/sd)^2 over all output samples, 2-sd
    fraction, (err/sd)^2 at mid-run; replications first, first + 2, ... (the
    study's camera runs), ``reps`` of them."""
    res: dict = {}
    for i in range(first, first + 2 * reps, 2):
        _, sim = replication_run(i, seed, scale, model)
        for mode in ("full", "angle_only"):
            log = sim.log
            if mode == "angle_only":
                nan = np.full(log.n_samples, np.nan)
                log = log._replace(cam_x_mm=nan, cam_y_mm=nan)
            est = E.filter_arrays(log, model, smooth=True, output_stride=stride)
            idx = est.output_index
            for which in ("filtered", "smoothed"):
                m = getattr(est, which)
                z = (np.asarray(m.mean)[:, 1] - sim.truth.slack_mm[idx]) / np.asarray(m.sd)[:, 1]
                res.setdefault((mode, which), []).append(
                    (np.mean(z ** 2), np.mean(np.abs(z) <= 2), z[len(z) // 2] ** 2))
    out(f"slack with camera, replications {first}..{first + 2 * reps - 2} (every 2nd), "
        f"duration scale {scale}")
    for (mode, which), rows in res.items():
        r = np.asarray(rows)
        out(f"  {mode:10s} {which:8s} runs {len(r)}: mean z^2 (all samples) {r[:, 0].mean():.3f}, "
            f"2-sd {r[:, 1].mean():.3f}, mid-run z^2 {r[:, 2].mean():.3f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=40)
    ap.add_argument("--scales", type=float, nargs="+", default=[0.3, 1.0])
    ap.add_argument("--stride", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", default=None)
    ap.add_argument("--draws-only", action="store_true",
                    help="only the mismatch draws' summary (no filtering)")
    ap.add_argument("--slack-camera", type=int, default=None, metavar="FIRST",
                    help="only the slack-with-camera check (filtered against smoothed, full "
                         "fixes against the angle alone) on --reps camera replications from FIRST")
    args = ap.parse_args(argv)
    print("$ python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]))
    model = load_model(args.model)
    if args.slack_camera is not None:
        slack_camera_check(args.slack_camera, args.reps, args.seed, args.scales[0], args.stride,
                           model)
        return 0
    draw_summary(args.reps, args.seed, model)
    if args.draws_only:
        return 0
    for scale in args.scales:
        t0 = time.perf_counter()
        acc = study(args.reps, args.seed, scale, args.stride, model)
        print(f"\nduration scale {scale}: {args.reps} replications (coverage study seed "
              f"{args.seed}), outputs every {args.stride} samples, "
              f"{time.perf_counter() - t0:.0f} s")
        report(acc, scale, args.reps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
