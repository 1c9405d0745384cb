"""Per-run inputs of the removal calibration (DESIGN 5), computed once and cached.

For each run of a campaign, from the (smoothed) filter output of its log and the
raw load cell, :func:`run_features` reduces the histories to the few numbers the
hierarchical model needs (a row of :data:`FEATURE_COLUMNS`):

- ``e_tot_j``: E_tot = int_W mu(gamma) F v dt from the filtered means (J), with
  the model file's c_mu, gamma_mu and the run's tool diameter; the spindle
  speed in v is the fundamental located in the load-cell spectrum
  (``spindle_rpm_used``; the spindle runs within 1 % of the nominal rpm of
  runs.csv, which is used instead when the load cell shows no fundamental).
- Its uncertainty from the filter, as two fully correlated components:
  ``e_tot_force_sd_j`` = int_W |mu| v sd_F dt (the force error taken as one
  common shift over the window) and, for a common tip-angle offset of
  ``theta_sd_deg`` (the window mean of tip_theta_deg_sd), the slope
  ``e_tot_dtheta_j_per_deg`` = int_W dP/dtheta dt. Assumption: the filter's
  errors are fully correlated in time within the window (force and angle
  errors come from slow states, slack and force offset, and treating them as
  one shift is conservative: it gives the largest sd the per-sample sds allow);
  force and angle errors are taken as independent of each other.
  ``e_tot_sd_j`` combines both (reported only; the model uses the components).
- What E_t needs of the angle history: ``theta_q{k}_deg``, k < K, the
  time-weighted quantiles of the filtered tip angle over W at probabilities
  (k + 0.5)/K, and the window length ``duration_s``. Then
  E_t(alpha, beta) ~= duration/K sum_k P_t(theta_k) for any alpha, beta; the
  model shifts all theta_k by the common angle offset above.
- The chatter band powers ``band_power{h}_n2`` (N^2, h = 1..H) of the detrended
  raw F_cell over W (:func:`endostate.physics.removal.chatter_band_powers`),
  their standard errors ``band_power{h}_se_n2`` (from the broadband noise under
  each band), the located fundamental.
- The paper's deterministic prediction with the model file's (Table 3)
  removal numbers, ``paper_mass_mg`` (and its E_t, P_cell), as a baseline.

:func:`campaign_features` does this for every run and caches each run's row in
its own file, ``CAMPAIGN/.endostate_cache/features/RUN_ID.METHOD.HASH.parquet``
(:func:`run_cache_path`), HASH from the run's key: the log file's sha256, the
model fingerprint, the filter method, the run's window, rpm and diameter, and
:data:`FEATURE_VERSION`; a changed log or model recomputes that run only. A
file is written atomically as soon as its run is done, so an interrupted job
resumes with the runs still missing, and concurrent writers (workers of a
cluster, two commands on one campaign) cannot corrupt the cache: each file is
one run's, written by a rename, and two writers of a run write the same row.
Each cached row carries ``values_sha256``, a content hash of its values
(:func:`endostate.io.row_digest`); a row whose values no longer match it (an
edited or damaged cache) is recomputed, never used. The hash guards against
accidents, not against someone who rewrites the hash too.

:func:`fleet_features` computes the missing runs of several campaigns as
independent tasks, in this process or on a Dask cluster
(:func:`endostate.parallel.run_tasks`); :func:`fill_feature_caches` is
``endostate features``.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import time
import warnings
from pathlib import Path
from typing import Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from endostate.errors import EndostateInputError
from endostate.estimate import run as est
from endostate.io import (Campaign, SensorLog, read_campaign, read_digested_rows, read_log,
                          row_digest, write_table)
from endostate.parallel import is_failure, raise_failure, run_tasks
from endostate.params import Model, load_model
from endostate.physics import removal as rm

#: Bump when a feature's definition changes (invalidates every cache).
FEATURE_VERSION = 4
#: Number of time-weighted tip-angle quantiles kept per run.
N_THETA_POINTS = 32
CACHE_DIR = ".endostate_cache"
#: Folder of the per-run cache files, in CACHE_DIR.
CACHE_RUNS = "features"
CACHE_SUFFIX = ".parquet"
DIGEST_COLUMN = "values_sha256"
#: Relative deviation of a time step from the median above which the log is
#: resampled onto a uniform grid before the spectrum.
UNIFORM_TOLERANCE = 1e-3
#: Most points per sample of the uniform grid a log with gaps is resampled on.
MAX_GRID_PER_SAMPLE = 2

KEY_COLUMNS = ("run_id", "log_sha256", "model_fingerprint", "method", "feature_version",
               "grind_start_s", "grind_end_s", "spindle_rpm", "tool_diameter_mm")


def theta_columns(n_points: int = N_THETA_POINTS) -> list[str]:
    return [f"theta_q{k:02d}_deg" for k in range(n_points)]


def band_columns(n_harmonics: int) -> tuple[list[str], list[str]]:
    return ([f"band_power{h + 1}_n2" for h in range(n_harmonics)],
            [f"band_power{h + 1}_se_n2" for h in range(n_harmonics)])


def feature_columns(n_harmonics: int, n_points: int = N_THETA_POINTS) -> list[str]:
    """The cached feature columns, in order (keys first)."""
    bands, ses = band_columns(n_harmonics)
    return (list(KEY_COLUMNS) + ["batch", "duration_s", "e_tot_j", "e_tot_force_sd_j",
                                 "e_tot_dtheta_j_per_deg", "theta_sd_deg", "e_tot_sd_j",
                                 "theta_mean_deg", "force_mean_n"]
            + theta_columns(n_points) + bands + ses
            + ["fundamental_hz", "spindle_rpm_used", "n_segments", "resampled", "paper_e_t_j",
               "paper_p_cell", "paper_mass_mg"])


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def window_weights(t_s: np.ndarray, start_s: float, end_s: float) -> np.ndarray:
    """Per-sample weights w with sum(w * v) = window_integral(t, v, start, end) (s)."""
    t = jnp.asarray(t_s)
    grad = jax.grad(lambda v: rm.window_integral(t, v, start_s, end_s))
    return np.asarray(grad(jnp.zeros_like(t)))


def weighted_quantiles(values: np.ndarray, weights: np.ndarray, n_points: int) -> np.ndarray:
    """Quantiles of ``values`` under ``weights`` at probabilities (k + 0.5)/n_points."""
    keep = weights > 0
    v, w = values[keep], weights[keep]
    order = np.argsort(v)
    v, w = v[order], w[order]
    cdf = (np.cumsum(w) - 0.5 * w) / np.sum(w)
    probs = (np.arange(n_points) + 0.5) / n_points
    return np.interp(probs, cdf, v)


def _uniform(t_s: np.ndarray, x: np.ndarray, where: str = "log"
             ) -> tuple[np.ndarray, np.ndarray, bool]:
    """x resampled on a uniform grid at the median step (unless already
    uniform). The grid is capped at MAX_GRID_PER_SAMPLE points per sample, so
    its memory follows the samples, not the time span."""
    dt = np.diff(t_s)
    med = float(np.median(dt))
    if np.max(np.abs(dt / med - 1.0)) <= UNIFORM_TOLERANCE:
        return t_s, x, False
    points = int(np.floor((t_s[-1] - t_s[0]) / med)) + 1
    if points > MAX_GRID_PER_SAMPLE * t_s.shape[0]:
        raise EndostateInputError(where, f"the log's gaps would need a uniform grid of {points} "
                                         f"points for its {t_s.shape[0]} samples (more than "
                                         f"{MAX_GRID_PER_SAMPLE} per sample): cannot take the "
                                         "chatter spectrum")
    grid = t_s[0] + med * np.arange(points)
    return grid, np.interp(grid, t_s, x), True


def filter_table(log: SensorLog, model: Model, method: str = "ukf") -> tuple[pd.DataFrame, str]:
    """Filter output for features: smoothed where the method has a smoother, a row
    every CAMPAIGN_STRIDE-th sample (:data:`endostate.estimate.run.CAMPAIGN_STRIDE`).

    Returns (table, method). ``method`` must be one of
    :data:`endostate.estimate.run.METHODS` (one line otherwise).
    """
    est.check_method(method)
    return est.filter_log(log, model, method=method, smooth=method != "paper",
                          output_stride=est.CAMPAIGN_STRIDE).table, method


class WindowFeatures(NamedTuple):
    """The window integrals of one run (:func:`window_features`); J, s, rad as named."""

    e_tot_j: jax.Array  #: int_W mu F v dt
    e_tot_force_sd_j: jax.Array  #: int_W |mu| v sd_F dt
    e_tot_dtheta_j_per_rad: jax.Array  #: int_W dmu/dgamma F v dt
    theta_sd_int: jax.Array  #: int_W sd_theta dt (deg s)
    theta_int: jax.Array  #: int_W theta dt (deg s)
    force_int: jax.Array  #: int_W F dt (N s)
    e_t_j: jax.Array  #: int_W P_t(theta) dt, the paper's transmission energy
    weights: jax.Array  #: (T,) per-sample weights of the window integral (s)
    p_cell: jax.Array  #: the paper's chatter fraction
    mass_mg: jax.Array  #: the paper's removed mass


@jax.jit
def window_features(t_s, theta_deg, force_n, force_sd_n, theta_sd_deg, start_s, end_s,
                    spindle_rpm, tool_diameter_mm, mu_amplitude, mu_phase_rad,
                    transmission_alpha_w, transmission_beta_deg, band_powers_n2,
                    chatter_lambda, kappa_mg_per_j) -> WindowFeatures:
    """What :func:`run_features` integrates over the window, as one compiled
    program (compiled once per table length: the window, speeds and model
    numbers are traced, so a campaign of equal-length logs compiles it once;
    evaluated op by op, as before, it was some 56 small kernels compiled per
    length and as many host round trips). Arguments: the table's t_s,
    tip_theta_deg, force_n and their sds (NaN sds as 0), the window, the
    spindle rpm used, the tool diameter, the model's removal numbers, the
    run's band powers. Every formula is the eager one's, in the same order
    (tests/test_calibrate.py compares the two bit for bit)."""
    th = jnp.deg2rad(theta_deg)
    v = rm.surface_speed_m_per_s(spindle_rpm, tool_diameter_mm)
    gamma = rm.grinding_angle_rad(th)
    mu = rm.force_ratio(gamma, mu_amplitude, mu_phase_rad)
    dmu = -mu_amplitude * jnp.sin(gamma - mu_phase_rad)

    def integ(vals):
        return rm.window_integral(t_s, vals, start_s, end_s)

    e_tot = integ(mu * force_n * v)
    e_t = integ(rm.transmission_power_w(th, transmission_alpha_w, transmission_beta_deg))
    p_cell = rm.chatter_fraction(band_powers_n2, chatter_lambda)
    e_s = rm.useful_energy_j(e_tot, e_t, p_cell)
    weights = jax.grad(lambda vals: integ(vals))(jnp.zeros_like(t_s))
    return WindowFeatures(
        e_tot_j=e_tot, e_tot_force_sd_j=integ(jnp.abs(mu) * v * force_sd_n),
        e_tot_dtheta_j_per_rad=integ(dmu * force_n * v), theta_sd_int=integ(theta_sd_deg),
        theta_int=integ(theta_deg), force_int=integ(force_n), e_t_j=e_t, weights=weights,
        p_cell=p_cell, mass_mg=rm.removed_mass_mg(kappa_mg_per_j, e_s))


def run_features(log: SensorLog, table: pd.DataFrame, run: Mapping, model: Model,
                 where: str = "runs.csv", n_points: int = N_THETA_POINTS) -> dict:
    """Features of one run (a dict of :func:`feature_columns` values, keys excepted).

    log: the raw sensor log; table: its DESIGN 7 filter output (same samples);
    run: a runs.csv row (grind_start_s, grind_end_s, spindle_rpm,
    tool_diameter_mm). ``where`` names the row in error messages.
    """
    p = model.removal
    t = np.asarray(table["t_s"], float)
    a, b = float(run["grind_start_s"]), float(run["grind_end_s"])
    if a < t[0] or b > t[-1]:
        raise EndostateInputError(where, f"grinding window [{a:g}, {b:g}] s lies outside "
                                         f"the log's time range [{t[0]:g}, {t[-1]:g}] s")
    rpm, dia = float(run["spindle_rpm"]), float(run["tool_diameter_mm"])
    tl, fl, resampled = _uniform(np.asarray(log.t_s, float), np.asarray(log.fcell_n, float),
                                 where)
    fs = 1.0 / float(np.median(np.diff(tl)))
    nperseg = rm.welch_nperseg(fs)
    if b - a < nperseg / fs or tl.shape[0] < nperseg:
        raise EndostateInputError(where, f"grinding window of {b - a:g} s is shorter than one "
                                         f"spectrum segment ({nperseg / fs:g} s)")
    bands = rm.chatter_band_powers(jnp.asarray(tl), jnp.asarray(fl), a, b, rpm,
                                   p.band_halfwidth_hz, nperseg, p.n_harmonics)
    if int(bands.n_segments) < 1:
        raise EndostateInputError(where, f"grinding window [{a:g}, {b:g}] s holds no whole "
                                         f"spectrum segment of {nperseg / fs:g} s")
    # the spindle speed: the located fundamental where the load cell rings at it
    # (it runs within 1 % of nominal), else the nominal rpm of runs.csv
    rpm_used = 60.0 * float(bands.fundamental_hz) if float(bands.band_powers_n2[0]) > 0 else rpm
    theta_deg = np.asarray(table["tip_theta_deg"], float)
    force = np.asarray(table["force_n"], float)
    sd_f = np.nan_to_num(np.asarray(table["force_n_sd"], float), nan=0.0)
    sd_th = np.nan_to_num(np.asarray(table["tip_theta_deg_sd"], float), nan=0.0)
    core = jax.device_get(window_features(
        t, theta_deg, force, sd_f, sd_th, a, b, rpm_used, dia, p.mu_amplitude,
        p.mu_phase_rad, p.transmission_alpha_w, p.transmission_beta_deg,
        bands.band_powers_n2, p.chatter_lambda, p.kappa_mg_per_j))
    duration = b - a
    e_tot, e_f = float(core.e_tot_j), float(core.e_tot_force_sd_j)
    de_dth = float(core.e_tot_dtheta_j_per_rad) * np.pi / 180.0
    th_sd = float(core.theta_sd_int) / duration
    q = weighted_quantiles(theta_deg, np.asarray(core.weights), n_points)
    e_t, p_cell = float(core.e_t_j), float(core.p_cell)
    out = {
        "duration_s": duration, "e_tot_j": e_tot, "e_tot_force_sd_j": e_f,
        "e_tot_dtheta_j_per_deg": de_dth, "theta_sd_deg": th_sd,
        "e_tot_sd_j": float(np.hypot(e_f, th_sd * de_dth)),
        "theta_mean_deg": float(core.theta_int) / duration,
        "force_mean_n": float(core.force_int) / duration,
    }
    out.update(dict(zip(theta_columns(n_points), q.tolist())))
    names, ses = band_columns(p.n_harmonics)
    out.update(dict(zip(names, np.asarray(bands.band_powers_n2).tolist())))
    out.update(dict(zip(ses, np.asarray(bands.band_powers_se_n2).tolist())))
    out.update({"fundamental_hz": float(bands.fundamental_hz), "spindle_rpm_used": rpm_used,
                "n_segments": int(bands.n_segments), "resampled": bool(resampled),
                "paper_e_t_j": e_t, "paper_p_cell": p_cell,
                "paper_mass_mg": float(core.mass_mg)})
    return out


def cache_folder(root: str | Path) -> Path:
    """The per-run feature cache of the campaign in ``root``: one file a run and method."""
    return Path(root) / CACHE_DIR / CACHE_RUNS


def run_cache_path(root: str | Path, key: tuple) -> Path:
    """The cache file of one run's features under ``key`` (:data:`KEY_COLUMNS` values):
    ``RUN_ID.METHOD.HASH.parquet``, HASH from the whole key (so a changed log,
    model, window or version is another file)."""
    return cache_folder(root) / f"{key[0]}.{key[3]}.{row_digest(key)[:24]}{CACHE_SUFFIX}"


def _digested(cols: list[str]) -> list[str]:
    # the batch is taken from runs.csv on every read, never from the cache
    return [c for c in cols if c != "batch"]


def read_cached_run(path: Path, key: tuple, cols: list[str]) -> tuple[dict | None, bool]:
    """The cached features of one run: (row or None, whether a file was there and refused).

    A row is used only if its content hash holds and its key is ``key``; a
    damaged, edited or foreign file is refused (and recomputed by the caller).
    """
    if not path.is_file():
        return None, False
    rows, refused = read_digested_rows(path, cols, DIGEST_COLUMN, _digested(cols))
    if len(rows) == 1 and tuple(rows[0][c] for c in KEY_COLUMNS) == key:
        return rows[0], False
    return None, True


def write_cached_run(path: Path, rec: Mapping, cols: list[str]) -> Path:
    """Write one run's row (``cols`` and its content hash) to its cache file, atomically:
    a reader sees the old file or the new one, never part of one, and writers of
    the same run write the same bytes."""
    df = pd.DataFrame([{c: rec[c] for c in cols}], columns=cols)
    df[DIGEST_COLUMN] = [row_digest([rec[c] for c in _digested(cols)])]
    return write_table(df, path)


def _prune(root: Path, current: Mapping[str, str], method: str) -> None:
    """Remove cache files of runs no longer in runs.csv, and this method's files of a
    run other than its current one (``current``: run_id -> file name)."""
    try:
        entries = [e.name for e in os.scandir(cache_folder(root))
                   if e.name.endswith(CACHE_SUFFIX) and not e.name.startswith(".")]
    except OSError:
        return
    for name in entries:
        parts = name[:-len(CACHE_SUFFIX)].rsplit(".", 2)
        if len(parts) != 3:
            continue
        run_id, meth, _ = parts
        if run_id not in current or (meth == method and name != current[run_id]):
            with contextlib.suppress(OSError):
                (cache_folder(root) / name).unlink()


def _key(run: Mapping, sha: str, model: Model, method: str) -> tuple:
    return (str(run["run_id"]), sha, model.fingerprint, method, FEATURE_VERSION,
            float(run["grind_start_s"]), float(run["grind_end_s"]),
            float(run["spindle_rpm"]), float(run["tool_diameter_mm"]))


def compute_run_features(log: SensorLog, run: Mapping, model: Model, method: str,
                         where: str = "runs.csv") -> dict:
    """One run's features from its raw log (:func:`filter_table`, then
    :func:`run_features`): the task a worker runs. ``method`` must be one of
    :data:`endostate.estimate.run.METHODS`."""
    table, _ = filter_table(log, model, method)
    return run_features(log, table, run, model, where=where)


class FleetResult(NamedTuple):
    """What :func:`fleet_features` did: a features table per campaign (as
    :func:`campaign_features` gives it), runs computed now and taken from the
    cache, the filter method used, wall seconds."""

    tables: list
    computed: int
    reused: int
    method: str
    seconds: float

    def format(self) -> str:
        """One line: ``runs=N computed=C cached=R method=M seconds=S``."""
        n = sum(len(t) for t in self.tables)
        return (f"runs={n} computed={self.computed} cached={self.reused} "
                f"method={self.method} seconds={self.seconds:.1f}")


def fleet_features(campaigns: Sequence[Campaign], model: Model, method: str = "ukf",
                   cache: bool = True, progress: bool = False,
                   scheduler: str | None = "synchronous", n_workers: int = 2) -> FleetResult:
    """Features of every run of several campaigns, the runs not in their caches
    computed as independent tasks (:func:`endostate.parallel.run_tasks`).

    scheduler: "synchronous" (this process, one run after the other), "threads"
    (``n_workers`` threads of this process), None or "local" (a LocalCluster of ``n_workers`` single-thread processes, started
    only if a run is missing), or a Dask scheduler address. This process reads
    each log when its task is submitted and ships it to a worker (workers need
    endostate, not the campaign folders); each result is written to its run's
    cache file as soon as it comes back (:func:`write_cached_run`), so an
    interrupted job resumes with the runs not yet written. A run whose worker
    dies is rerun by Dask and written once. The rows are what the same run
    gives in one process: the same computation on the same inputs (the tests
    compare them bit for bit).
    """
    t0 = time.perf_counter()
    used = est.check_method(method)
    cols = feature_columns(model.removal.n_harmonics)
    rows: dict[tuple[int, int], dict] = {}
    todo: list[tuple[int, int, tuple, Path]] = []
    current: list[dict[str, str]] = [dict() for _ in campaigns]
    refused = [False] * len(campaigns)
    for c, camp in enumerate(campaigns):
        for i in range(len(camp.runs)):
            run = camp.runs.iloc[i]
            log_path = camp.log_path(str(run["run_id"]))
            if not log_path.is_file():
                raise EndostateInputError(camp.root / "runs.csv",
                                          f"row {i + 1}, run '{run['run_id']}': log file "
                                          f"'{run['log']}' not found")
            key = _key(run, file_sha256(log_path), model, used)
            path = run_cache_path(camp.root, key)
            current[c][key[0]] = path.name
            rec, bad = read_cached_run(path, key, cols) if cache else (None, False)
            refused[c] |= bad
            if rec is None:
                todo.append((c, i, key, log_path))
            else:
                rows[c, i] = rec

    def tasks():
        for c, i, key, log_path in todo:
            camp = campaigns[c]
            run = camp.runs.iloc[i]
            spec = {k: float(run[k]) for k in ("grind_start_s", "grind_end_s", "spindle_rpm",
                                               "tool_diameter_mm")}
            where = f"{camp.root / 'runs.csv'}: row {i + 1}, run '{run['run_id']}'"
            yield f"{c}:{i}", compute_run_features, (read_log(log_path), spec, model, used,
                                                      where)

    keys = {(c, i): key for c, i, key, _ in todo}
    unwritable: set[int] = set()

    def on_result(name: str, result) -> None:
        if is_failure(result):
            raise_failure(result)
        c, i = (int(x) for x in name.split(":"))
        rec = dict(zip(KEY_COLUMNS, keys[c, i]))
        rec.update(result)
        rec["batch"] = str(campaigns[c].runs.iloc[i]["batch"])
        rows[c, i] = rec
        if cache and c not in unwritable:
            path = run_cache_path(campaigns[c].root, keys[c, i])
            try:
                write_cached_run(path, rec, cols)
            except OSError as exc:  # a read-only campaign: features still returned
                unwritable.add(c)
                warnings.warn(f"{path.parent}: cannot write the features cache "
                              f"({exc.strerror})", stacklevel=3)

    run_tasks(tasks(), on_result, scheduler=scheduler, n_workers=n_workers, progress=progress,
              total=len(todo), desc="run features", unit="run")
    tables = []
    for c, camp in enumerate(campaigns):
        runs = camp.runs
        recs = []
        for i in range(len(runs)):
            rec = dict(rows[c, i])
            rec["batch"] = str(runs.iloc[i]["batch"])
            recs.append(rec)
        df = pd.DataFrame(recs, columns=cols)
        df["mass_obs_mg"] = ((runs["mass_before_g"] - runs["mass_after_g"]) * 1000.0).to_numpy()
        tables.append(df)
        if cache and c not in unwritable and (refused[c] or any(k[0] == c for k in keys)):
            _prune(camp.root, current[c], used)
    return FleetResult(tables=tables, computed=len(todo), reused=sum(len(t) for t in tables)
                       - len(todo), method=used, seconds=time.perf_counter() - t0)


def campaign_features(campaign: Campaign, model: Model, method: str = "ukf",
                      cache: bool = True, progress: bool = False,
                      scheduler: str | None = "synchronous", n_workers: int = 2) -> pd.DataFrame:
    """Features of every run of a campaign, in runs.csv order, plus ``mass_obs_mg``.

    mass_obs_mg = (mass_before_g - mass_after_g) * 1000 (NaN for runs to predict).
    Cached runs are reused when their key (log sha256, model fingerprint, method,
    window, rpm, diameter, feature version) matches; the others are computed
    (in this process by default; scheduler, n_workers: see
    :func:`fleet_features`) and each written to its cache file at once.
    """
    return fleet_features([campaign], model, method=method, cache=cache, progress=progress,
                          scheduler=scheduler, n_workers=n_workers).tables[0]


def fill_feature_caches(campaigns: Sequence[str | Path | Campaign],
                        model_path: str | Path | None = None, method: str = "ukf",
                        scheduler: str | None = None, n_workers: int = 2,
                        progress: bool = True, logs_outside: bool = False) -> FleetResult:
    """Compute and cache the run features of campaigns (``endostate features``).

    campaigns: folders (or :class:`~endostate.io.Campaign`); scheduler: None (a
    LocalCluster of ``n_workers`` single-thread processes), a Dask scheduler
    address, "threads" or "synchronous" (this process); see :func:`fleet_features`.
    """
    camps = [c if isinstance(c, Campaign) else read_campaign(c, logs_outside=logs_outside)
             for c in campaigns]
    roots = [c.root.resolve() for c in camps]
    if len(set(roots)) != len(roots):
        dup = next(r for r in roots if roots.count(r) > 1)
        raise EndostateInputError(dup, "campaign given twice")
    return fleet_features(camps, load_model(model_path), method=method, progress=progress,
                          scheduler=scheduler, n_workers=n_workers)
