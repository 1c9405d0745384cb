"""Why the intervals of runs of an unseen batch under-covered in the 10-campaign evaluation (issue 14).

No MCMC: a Monte-Carlo / quadrature model of the removal predictive for a batch the
calibration never saw, which isolates the one thing that differs from a seen batch:
the new batch's kappa. In log mass, for run j of an unseen batch b,

    truth       log M = log kappa_c + s (z_b - zbar_c) + log E_s + sigma u_j
    predictive  log M ~ centre + N(0, sigma^2 (1 + 1/n) + tau^2 (1 + 1/C)),  tau ~ its prior

with C calibration batches of n runs each (zbar_c the mean of their z; the
predictive centre log kappa_c is known to sd sigma / sqrt(C n), the weighing
noise of the calibration runs), s the true batch spread of log kappa, sigma
the run scatter (taken as known), and the tau posterior equal to its prior
(exact with C = 1: one batch says nothing of the spread; near it with C = 2).
Left out on purpose: the energies' and band powers' uncertainty and the
kappa/alpha/lambda ridge: they are the same for seen and unseen batches, and
seen batches are calibrated (issue 14: 0.49 / 0.90, flat PIT), so they cannot
make the unseen-batch deficit. The tau prior's mixture over tau is integrated by
quadrature on TAU_NODES prior quantiles (deterministic).

Parts (each prints a table):

A. the world campaigns of the evaluation (seeds --seed0 .. --seed0 + --campaigns - 1,
   the removal truth of endostate.sim.world.draw_world's removal stream): s, sigma,
   each unseen batch's true log-kappa offset from the calibration batch(es), its PIT
   under the new-batch predictive of log kappa, and the coverage per level that this
   model expects for these campaigns' runs given their drawn kappas;
B. population coverage per level when s is drawn from the tau prior (must be
   nominal: checks the approximation), uniformly on DESIGN 6's 0.02-0.2 (the world),
   log-uniformly on it (another reading of a range), and at its ends; for the
   default prior and an alternative (--alt-prior MEDIAN LOG_SD);
C. how far a 10-campaign evaluation's pooled coverage moves by chance: the 2.5-97.5 %
   range over simulated 10-campaign studies (3 batches of 9 runs, paper protocol), and
   the chance of a 50 % coverage at or below --observed50;
D. with --rows (eval_removal.py's --out CSV): the evaluation's coverage per
   protocol and level with its Clopper-Pearson interval counting unseen batches
   (k = coverage x batches, n = batches), and the PIT of each batch's first run.

    python benchmarks/bias_unseen_batch.py [--campaigns 10] [--seed0 100] [--studies 2000]
        [--alt-prior 0.1 0.5] [--observed50 0.317] [--rows eval_rows.csv]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pandas as pd
from scipy import stats

import endostate  # noqa: F401  (float64)
from endostate.calibrate.model import Priors
from endostate.sim.world import WorldConfig, draw_removal_truth
from endostate.validation.coverage import clopper_pearson
from endostate.validation.levels import LEVELS

TAU_NODES = 200
RUNS = 9


def removal_stream(seed: int) -> np.random.SeedSequence:
    """The world's removal stream of a campaign seed (endostate.sim.world.draw_world:
    child (1,) of the seed)."""
    return np.random.SeedSequence(int(seed), spawn_key=(1,))


def tau_nodes(median: float, log_sd: float, k: int = TAU_NODES) -> np.ndarray:
    """k equal-probability quantiles of LogNormal(log median, log_sd)."""
    return median * np.exp(log_sd * stats.norm.ppf((np.arange(k) + 0.5) / k))


def pit(r: np.ndarray, sigma: np.ndarray, tau: np.ndarray, n_cal: int,
        n: int = RUNS) -> np.ndarray:
    """PIT of log-mass residuals r (N,) with run scatter sigma (N,) under the mixture."""
    sd = np.sqrt(sigma[:, None] ** 2 * (1 + 1 / (n * n_cal)) + tau[None, :] ** 2 * (1 + 1 / n_cal))
    return stats.norm.cdf(r[:, None] / sd).mean(1)


def interval(sigma: float, tau: np.ndarray, n_cal: int, n: int = RUNS) -> tuple:
    """Central intervals (lo, hi) per level of the mixture predictive of a residual."""
    sd = np.sqrt(sigma ** 2 * (1 + 1 / (n * n_cal)) + tau ** 2 * (1 + 1 / n_cal))
    grid = np.linspace(-2, 2, 8001)
    cdf = stats.norm.cdf(grid[:, None] / sd[None, :]).mean(1)
    lv = np.asarray(LEVELS)
    return np.interp((1 - lv) / 2, cdf, grid), np.interp((1 + lv) / 2, cdf, grid)


def residuals(rng, s: np.ndarray, sigma: np.ndarray, n_cal: int, n: int = RUNS) -> np.ndarray:
    zc = rng.standard_normal((s.size, n_cal)).mean(1)
    return (s * (rng.standard_normal(s.size) - zc)
            - rng.standard_normal(s.size) * sigma / np.sqrt(n * n_cal)
            + sigma * rng.standard_normal(s.size))


def coverage_of(p: np.ndarray) -> list[float]:
    return [float(np.mean(np.abs(p - 0.5) <= c / 2)) for c in LEVELS]


def part_a(seeds, tau) -> None:
    print("A. the evaluation's world campaigns: offsets of the unseen batches' log kappa")
    rows, exp_cov = [], {1: [], 2: []}
    for seed in seeds:
        t = draw_removal_truth(np.random.default_rng(removal_stream(seed)), 3)
        lk = np.log(t.kappa_batch_mg_per_j)
        sig = t.sigma_run
        for protocol, n_cal, pairs in (("paper", 1, [(b, [0]) for b in (1, 2)]),
                                       ("lobo", 2, [(b, [c for c in range(3) if c != b])
                                                    for b in range(3)])):
            lo, hi = interval(sig, tau, n_cal)
            for b, cal in pairs:
                d = float(lk[b] - lk[cal].mean())
                kp = float(np.mean(stats.norm.cdf(d / (tau * np.sqrt(1 + 1 / n_cal)))))
                rsd = sig * np.sqrt(1 + 1 / (RUNS * n_cal))
                cov = stats.norm.cdf((hi - d) / rsd) - stats.norm.cdf((lo - d) / rsd)
                exp_cov[n_cal].append(cov)
                rows.append({"seed": seed, "protocol": protocol, "batch": f"b{b + 1}",
                             "s_true": t.log_kappa_batch_sd, "sigma_true": sig,
                             "offset_log_kappa": d, "kappa_pit": kp})
    df = pd.DataFrame(rows)
    print(df.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    for protocol, n_cal in (("paper", 1), ("lobo", 2)):
        k = df.loc[df["protocol"] == protocol, "kappa_pit"].to_numpy()
        print(f"  {protocol}: {k.size} unseen batches, kappa PIT < 0.2: {np.sum(k < 0.2)}, "
              f"> 0.8: {np.sum(k > 0.8)} (expected {0.2 * k.size:.1f} each); mean s of the "
              f"campaigns {df['s_true'].unique().mean():.3f} (world's mean 0.110)")
        print(f"  {protocol}: coverage this model expects for these campaigns' runs, given "
              "their drawn kappas: " + " ".join(
                  f"{c:g}: {v:.3f}" for c, v in zip(LEVELS, np.mean(exp_cov[n_cal], 0))))


def part_b(rng, priors: dict, n: int) -> None:
    print(f"\nB. population coverage per level ({n} draws each; levels {LEVELS})")
    lo, hi = WorldConfig().log_kappa_batch_sd
    truths = {"s ~ tau prior (calibrated)": None,
              "s ~ U(0.02, 0.2) (world)": lambda: rng.uniform(lo, hi, n),
              "s ~ logU(0.02, 0.2)": lambda: np.exp(rng.uniform(np.log(lo), np.log(hi), n)),
              "s = 0.02": lambda: np.full(n, lo), "s = 0.2": lambda: np.full(n, hi)}
    rows = []
    for pname, (med, lsd) in priors.items():
        tau = tau_nodes(med, lsd)
        for tname, draw in truths.items():
            for protocol, n_cal in (("paper", 1), ("lobo", 2)):
                s = med * np.exp(lsd * rng.standard_normal(n)) if draw is None else draw()
                sig = rng.uniform(*WorldConfig().sigma_run, n)
                p = pit(residuals(rng, s, sig, n_cal), sig, tau, n_cal)
                rows.append({"prior": pname, "truth": tname, "protocol": protocol,
                             **{f"cov_{c:g}": v for c, v in zip(LEVELS, coverage_of(p))},
                             "pit_low_decile": float(np.mean(p < 0.1)),
                             "pit_high_decile": float(np.mean(p > 0.9))})
    print(pd.DataFrame(rows).to_string(index=False, float_format=lambda x: f"{x:.3f}"))


def part_c(rng, prior: tuple, studies: int, observed50: float, campaigns: int = 10) -> None:
    print(f"\nC. pooled coverage of {campaigns}-campaign evaluations (paper protocol, 2 unseen "
          f"batches x {RUNS} runs a campaign), {studies} simulated evaluations")
    med, lsd = prior
    tau = tau_nodes(med, lsd)
    lo_s, hi_s = WorldConfig().log_kappa_batch_sd
    for name, world in (("s ~ tau prior", False), ("s ~ U(0.02, 0.2)", True)):
        covs = np.empty((studies, len(LEVELS)))
        for k in range(studies):
            s = (rng.uniform(lo_s, hi_s, campaigns) if world
                 else med * np.exp(lsd * rng.standard_normal(campaigns)))
            sig = rng.uniform(*WorldConfig().sigma_run, campaigns)
            z = rng.standard_normal((campaigns, 3))
            e = rng.standard_normal(campaigns) * sig / np.sqrt(RUNS)
            r = (s[:, None, None] * (z[:, 1:, None] - z[:, :1, None]) - e[:, None, None]
                 + sig[:, None, None] * rng.standard_normal((campaigns, 2, RUNS)))
            sig_r = np.broadcast_to(sig[:, None, None], r.shape).ravel()
            covs[k] = coverage_of(pit(r.ravel(), sig_r, tau, 1))
        q = np.quantile(covs, [0.025, 0.975], axis=0)
        print(f"  {name:18s} " + "  ".join(f"{c:g}: [{a:.3f}, {b:.3f}]"
                                          for c, a, b in zip(LEVELS, *q))
              + f"   P(50 % coverage <= {observed50}) = {np.mean(covs[:, 0] <= observed50):.4f}")


def part_d(path: str) -> None:
    rows = pd.read_csv(path)
    print(f"\nD. the evaluation's rows ({path}): coverage with n_eff = unseen batches")
    for protocol, g in rows.groupby("protocol"):
        batches = g.groupby(["seed", "batch"])
        nb = batches.ngroups
        line = [f"  {protocol}: {len(g)} runs in {nb} unseen batches of "
                f"{g['seed'].nunique()} campaigns;"]
        for c in (0.5, 0.9):
            col = f"in{int(c * 100)}"
            if col in g:
                cov = float(g[col].mean())
                lo, hi = clopper_pearson(cov * nb, nb)
                line.append(f"{c:g}: {cov:.3f} [{lo:.3f}, {hi:.3f}]")
        print(" ".join(line))
        first = batches["pit"].first().to_numpy()
        counts = np.histogram(first, bins=5, range=(0, 1))[0]
        stat, p = stats.chisquare(counts)
        print(f"    PIT of each batch's first run, 5 bins: {' '.join(map(str, counts))} "
              f"(chi-square p = {p:.3f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--campaigns", type=int, default=10)
    ap.add_argument("--seed0", type=int, default=100)
    ap.add_argument("--studies", type=int, default=2000)
    ap.add_argument("--draws", type=int, default=40000, help="draws per row of part B")
    ap.add_argument("--alt-prior", type=float, nargs=2, default=(0.1, 0.5))
    ap.add_argument("--observed50", type=float, default=0.317)
    ap.add_argument("--rows", default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    t0 = time.perf_counter()
    p = Priors()
    default = (p.batch_sd_median, p.batch_sd_log_sd)
    rng = np.random.default_rng(args.seed)
    part_a(range(args.seed0, args.seed0 + args.campaigns), tau_nodes(*default))
    part_b(rng, {f"LN({default[0]:g}, {default[1]:g}) default": default,
                 f"LN({args.alt_prior[0]:g}, {args.alt_prior[1]:g})": tuple(args.alt_prior)},
           args.draws)
    part_c(rng, default, args.studies, args.observed50, args.campaigns)
    if args.rows:
        part_d(args.rows)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
