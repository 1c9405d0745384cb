"""The report's figures, each returned as compressed PNG bytes.

Every function takes plain arrays / DataFrames and returns ``bytes`` (a PNG,
quantised to a 256-colour palette and optimised, at ``DPI``), so the pages stay
a few MB at most. Nothing here reads files or knows about campaigns. Figures
are made with matplotlib's object API (:class:`matplotlib.figure.Figure` on an
Agg canvas): no pyplot, no backend switch, no figure registry to close; the
style is applied per figure by :func:`styled`: matplotlib's rc_context, restored
on exit, under a lock, since rcParams are process-global and two threads building
figures at once would otherwise restore each other's style mid-figure.
Text from the data is shown literally (no mathtext).
"""

from __future__ import annotations

import contextlib
import io
import threading
from typing import Mapping, NamedTuple, Sequence

import matplotlib
import matplotlib.colors
import matplotlib.ticker
import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image
from scipy.stats import binom

from endostate.report.parameters import analysis_scale, is_positive, label

DPI = 85
#: Most points drawn per time series (longer series are thinned evenly).
MAX_POINTS = 1200
#: One colour a batch (matplotlib's default colour cycle, tab10).
BATCH_COLORS = [matplotlib.colors.to_hex(c) for c in matplotlib.colormaps["tab10"].colors]
_STYLE = {"font.size": 8, "axes.titlesize": 8, "axes.labelsize": 8, "legend.fontsize": 7,
          "xtick.labelsize": 7, "ytick.labelsize": 7, "axes.grid": True, "grid.alpha": 0.3}

_STYLE_LOCK = threading.RLock()


@contextlib.contextmanager
def styled(extra: Mapping[str, object] | None = None):
    """Build a figure in the report's style (``extra`` overrides some keys): one
    thread at a time, the global rcParams restored on exit."""
    with _STYLE_LOCK, matplotlib.rc_context({**_STYLE, **(extra or {})}):
        yield


def new_figure(nrows: int = 1, ncols: int = 1, figsize: tuple = (6.4, 4.8), **subplots):
    """A Figure on its own Agg canvas and its axes (as :meth:`Figure.subplots` returns
    them); no pyplot state is touched."""
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, **subplots)


def png_bytes(fig: Figure, dpi: int = DPI, tight: bool = True) -> bytes:
    """Render a figure to a palette PNG (256 colours, optimised). Rendering reads
    the global rcParams too, so it takes :func:`styled`'s lock. tight: crop to
    what is drawn (a second drawing pass); False for a figure laid out with
    fixed margins."""
    buf = io.BytesIO()
    with _STYLE_LOCK:
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight" if tight else None,
                    facecolor="white")
    buf.seek(0)
    img = Image.open(buf).convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    out = io.BytesIO()
    img.save(out, format="PNG", optimize=True)
    return out.getvalue()


def thin_index(n: int, max_points: int = MAX_POINTS) -> np.ndarray:
    """Indices that thin a series of n points evenly to at most ``max_points``."""
    return np.arange(0, n, max(1, int(np.ceil(n / max_points))))


def _plain(text: object) -> str:
    """Text shown literally by matplotlib: ``$`` escaped, so no mathtext is parsed
    (per text; the global rcParams are left alone)."""
    return str(text).replace("$", r"\$")


def _band(ax, t, mean, sd, color, label_=None, k: float = 2.0):
    ax.plot(t, mean, color=color, lw=0.9, label=label_)
    if sd is not None and np.any(np.isfinite(sd)):
        ax.fill_between(t, mean - k * sd, mean + k * sd, color=color, alpha=0.25, lw=0)


class RunTrace(NamedTuple):
    """One quantity of one run over time: mean, sd (NaN where the method has none),
    the grinding window (s) and, for a synthetic campaign, the truth (or None)."""

    run_id: str
    batch: str
    t_s: np.ndarray
    mean: np.ndarray
    sd: np.ndarray
    window: tuple
    truth: np.ndarray | None = None


#: Fixed margins of the run grids (inches): left, right, bottom, top, between
#: panels across and down. The style's 7-8 pt text fits; a fixed layout draws
#: the figure once, where tight_layout and a tight crop drew its 27 panels
#: three times (2.4 s a grid, most of the report's run section).
GRID_MARGINS_IN = (0.62, 0.08, 0.42, 0.22, 0.42, 0.28)


def run_grid_figure(traces: Sequence[RunTrace], ylabel: str, ncols: int = 6) -> bytes:
    """Small multiples: one panel a run, the mean with its 2-sd band, the window shaded."""
    n = len(traces)
    ncols = min(ncols, n)
    nrows = int(np.ceil(n / ncols))
    left, right, bottom, top, across, down = GRID_MARGINS_IN
    panel_w, panel_h = 1.9 - across * (ncols - 1) / ncols, 1.35 - down * (nrows - 1) / nrows
    width = left + right + ncols * panel_w + (ncols - 1) * across
    height = bottom + top + nrows * panel_h + (nrows - 1) * down
    with styled():
        fig, axes = new_figure(nrows, ncols, figsize=(width, height), sharex=True,
                               squeeze=False,
                               gridspec_kw=dict(left=left / width, right=1 - right / width,
                                                bottom=bottom / height, top=1 - top / height,
                                                wspace=across / panel_w, hspace=down / panel_h))
        for ax, tr in zip(axes.flat, traces):
            i = thin_index(len(tr.t_s))
            ax.axvspan(*tr.window, color="0.9", lw=0)
            if tr.truth is not None:
                ax.plot(tr.t_s[i], tr.truth[i], color="k", lw=0.6, ls="--")
            _band(ax, tr.t_s[i], tr.mean[i], tr.sd[i], "C0")
            # a fixed title position: matplotlib's automatic one measures the axis again
            ax.set_title(_plain(f"{tr.run_id} ({tr.batch})"), pad=2, y=1.0)
        for ax in axes.flat[n:]:
            ax.set_visible(False)
        for ax in axes[-1]:
            ax.set_xlabel("t (s)")
        for ax in axes[:, 0]:
            ax.set_ylabel(ylabel)
    return png_bytes(fig, tight=False)


def run_detail_figure(run_id: str, table: pd.DataFrame, camera_t_s: np.ndarray,
                      camera: np.ndarray, camera_status: np.ndarray | None, window: tuple,
                      truth: pd.DataFrame | None = None) -> bytes:
    """One run in detail: tip x, y, angle, force and slack with 2-sd bands; camera
    fixes marked accepted (dots) or rejected (red crosses), or plain if the method
    does not report it; truth dashed when known.

    table: t_s and each quantity with its _sd; camera_t_s (K,), camera (K, 3):
    the fixes (x mm, y mm, theta deg); camera_status: (K,) > 0 accepted, < 0
    rejected (or None: not reported).
    """
    rows = [("tip_x_mm", "tip x (mm)", 0), ("tip_y_mm", "tip y (mm)", 1),
            ("tip_theta_deg", "tip angle (deg)", 2), ("force_n", "tip force (N)", None),
            ("slack_mm", "cable slack (mm)", None)]
    t = table["t_s"].to_numpy(float)
    i = thin_index(len(t))
    with styled():
        fig, axes = new_figure(len(rows), 1, figsize=(8.5, 1.35 * len(rows)), sharex=True)
        for ax, (col, ylab, cam_col) in zip(axes, rows):
            ax.axvspan(*window, color="0.92", lw=0)
            if truth is not None and col in truth:
                ax.plot(truth["t_s"].to_numpy(), truth[col].to_numpy(), color="k",
                        lw=0.7, ls="--", label="truth (synthetic)")
            _band(ax, t[i], table[col].to_numpy(float)[i], table[f"{col}_sd"].to_numpy(float)[i],
                  "C0", "estimate, 2-sd band")
            if cam_col is not None and len(camera_t_s):
                if camera_status is None:
                    ax.plot(camera_t_s, camera[:, cam_col], ".", ms=2, color="C2",
                            label="camera fix")
                else:
                    acc, rej = camera_status > 0, camera_status < 0
                    ax.plot(camera_t_s[acc], camera[acc, cam_col], ".", ms=2, color="C2",
                            label="camera fix, accepted")
                    ax.plot(camera_t_s[rej], camera[rej, cam_col], "x", ms=4, color="C3",
                            label="camera fix, rejected")
                est = table[col].to_numpy(float)
                sd = np.nan_to_num(table[f"{col}_sd"].to_numpy(float), nan=0.0)
                span = [est - 2 * sd, est + 2 * sd]
                if truth is not None and col in truth:
                    span.append(truth[col].to_numpy(float))
                lo, hi = np.nanmin(np.concatenate(span)), np.nanmax(np.concatenate(span))
                pad = max(0.5, 0.15 * (hi - lo))
                ax.set_ylim(lo - pad, hi + pad)  # gross camera outliers may lie off the plot
            ax.set_ylabel(ylab)
        axes[0].set_title(_plain(f"run {run_id}: filtered state with 2-sd bands "
                                 "(grey: grinding window)"))
        axes[-1].set_xlabel("t (s)")
        handles = {}
        for ax in axes:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                handles.setdefault(lab, h)
        fig.legend(list(handles.values()), list(handles), loc="lower center",
                   ncol=len(handles), frameon=False, bbox_to_anchor=(0.5, -0.02))
        fig.tight_layout(rect=(0, 0.03, 1, 1), pad=0.4)
    return png_bytes(fig)


def energy_figure(run_ids: Sequence[str], parts: Mapping[str, np.ndarray],
                  total_interval: np.ndarray, useful_interval: np.ndarray) -> bytes:
    """Energy breakdown per run (the paper's Fig. 15, with uncertainty).

    parts: name -> (R,) mean energy (J), stacked bottom to top in the given
    order (useful, chatter loss, transmission loss: they add up to E_tot);
    total_interval, useful_interval: (2, R) 90 % intervals of E_tot and E_s.
    """
    r = len(run_ids)
    x = np.arange(r)
    colors = ["C2", "C1", "C7"]
    with styled():
        fig, ax = new_figure(figsize=(max(6.0, 0.3 * r + 2), 3.0))
        bottom = np.zeros(r)
        for (name, vals), c in zip(parts.items(), colors):
            ax.bar(x, vals, bottom=bottom, color=c, width=0.75, label=name)
            bottom = bottom + vals
        tot_mid = bottom
        ax.errorbar(x, tot_mid, yerr=np.abs(total_interval - tot_mid), fmt="none", ecolor="k",
                    elinewidth=0.8, capsize=2, label="E_tot, 90 % interval")
        use = np.asarray(next(iter(parts.values())))
        ax.errorbar(x + 0.18, use, yerr=np.abs(useful_interval - use), fmt="none",
                    ecolor="darkgreen", elinewidth=0.8, capsize=2,
                    label="useful E_s, 90 % interval")
        ax.set_xticks(x, [_plain(r) for r in run_ids], rotation=90)
        ax.set_ylabel("energy over the grinding window (J)")
        ax.legend(ncol=5, loc="upper center", bbox_to_anchor=(0.5, 1.18), frameon=False)
        fig.tight_layout(pad=0.4)
    return png_bytes(fig)


def mass_figure(df: pd.DataFrame) -> bytes:
    """Predicted against measured removed mass (the paper's Fig. 14, with intervals).

    df columns: measured_mg, mass_q05_mg, mass_q50_mg, mass_q95_mg, batch,
    in_calibration (bool), and optionally paper_mass_mg.
    """
    d = df.loc[np.isfinite(df["measured_mg"])]
    batches = list(dict.fromkeys(d["batch"].astype(str)))
    with styled():
        fig, ax = new_figure(figsize=(4.6, 4.2))
        top = float(np.nanmax(np.r_[d["measured_mg"], d["mass_q95_mg"], 1e-9])) * 1.08
        ax.plot([0, top], [0, top], color="0.5", lw=0.8, label="predicted = measured")
        for k, b in enumerate(batches):
            s = d.loc[d["batch"].astype(str) == b]
            c = BATCH_COLORS[k % len(BATCH_COLORS)]
            for cal, marker_face in ((True, c), (False, "white")):
                ss = s.loc[s["in_calibration"] == cal]
                if ss.empty:
                    continue
                yerr = np.vstack([ss["mass_q50_mg"] - ss["mass_q05_mg"],
                                  ss["mass_q95_mg"] - ss["mass_q50_mg"]])
                ax.errorbar(ss["measured_mg"], ss["mass_q50_mg"], yerr=yerr, fmt="o", ms=4,
                            color=c, mfc=marker_face, elinewidth=0.8, capsize=2,
                            label=_plain(f"{b}, {'in calibration' if cal else 'held out'}"))
        if "paper_mass_mg" in d:
            ax.plot(d["measured_mg"], d["paper_mass_mg"], "x", color="0.35", ms=4,
                    label="paper's model (Table 3)")
        ax.set_xlim(0, top)
        ax.set_ylim(0, max(top, float(np.nanmax(np.r_[d.get("paper_mass_mg", [0]), 0])) * 1.05))
        ax.set_xlabel("measured removed mass (mg)")
        ax.set_ylabel("predicted (median, 90 % interval) (mg)")
        ax.legend(loc="upper left", frameon=False)
        fig.tight_layout(pad=0.4)
    return png_bytes(fig)


def marginals_figure(post: Mapping[str, np.ndarray], prior: Mapping[str, np.ndarray],
                     ncols: int = 4) -> bytes:
    """Prior (grey) against posterior (blue) marginal of each parameter (log x for
    positive parameters)."""
    names = list(post)
    nrows = int(np.ceil(len(names) / ncols))
    with styled():
        fig, axes = new_figure(nrows, ncols, figsize=(2.4 * ncols, 1.7 * nrows), squeeze=False)
        for ax, name in zip(axes.flat, names):
            p = np.asarray(post[name], float)
            q = np.asarray(prior.get(name, np.array([])), float)
            both = np.r_[p, q]
            if is_positive(name):
                both = both[both > 0]
                lo, hi = np.quantile(both, [0.005, 0.995])
                bins = np.geomspace(max(lo, 1e-12), hi, 40)
                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            else:
                lo, hi = np.quantile(both, [0.005, 0.995])
                bins = np.linspace(lo, hi, 40)
            # stepfilled: one polygon a histogram, not a patch a bin (about 10x faster to
            # lay out and draw, and the same picture: the bars have no edges)
            if q.size:
                ax.hist(q, bins=bins, density=True, color="0.7", alpha=0.8, label="prior",
                        histtype="stepfilled")
            ax.hist(p, bins=bins, density=True, color="C0", alpha=0.7, label="posterior",
                    histtype="stepfilled")
            ax.set_title(_plain(label(name)), pad=2)
            ax.set_yticks([])
        for ax in axes.flat[len(names):]:
            ax.set_visible(False)
        axes.flat[0].legend(frameon=False)
        fig.tight_layout(pad=0.4)
    return png_bytes(fig)


def pairs_figure(post: Mapping[str, np.ndarray], max_points: int = 800) -> bytes:
    """Pair plot: scatter below the diagonal, correlation r above (log of positive
    parameters), marginal histograms on it."""
    names = list(post)
    k = len(names)
    vals = {n: analysis_scale(n, post[n]) for n in names}
    s = len(next(iter(vals.values())))
    idx = np.linspace(0, s - 1, min(s, max_points)).astype(int)
    with styled({"axes.grid": False}):
        fig, axes = new_figure(k, k, figsize=(1.15 * k, 1.15 * k))
        for i, a in enumerate(names):
            for j, b in enumerate(names):
                ax = axes[i, j]
                ax.set_xticks([])
                ax.set_yticks([])
                if i == j:
                    ax.hist(vals[a], bins=30, color="C0", histtype="stepfilled")
                elif i > j:
                    ax.plot(vals[b][idx], vals[a][idx], ".", ms=1, color="C0", alpha=0.5)
                else:
                    r = np.corrcoef(vals[a], vals[b])[0, 1]
                    ax.text(0.5, 0.5, f"{r:+.2f}", ha="center", va="center",
                            fontsize=8 + 4 * abs(r),
                            color="C3" if abs(r) > 0.8 else "k", transform=ax.transAxes)
                if j == 0:
                    ax.set_ylabel(_plain(_short(a)), rotation=0, ha="right", va="center")
                if i == k - 1:
                    ax.set_xlabel(_plain(_short(b)), rotation=45, ha="right")
        fig.subplots_adjust(wspace=0.05, hspace=0.05)
    return png_bytes(fig)


def _short(name: str) -> str:
    pre = "log " if is_positive(name) else ""
    name = "tau" if name == "batch_sd_log_kappa" else name
    return pre + name.replace("_mg_per_j", "").replace("_w_per_deg", "").replace("_deg", "")


def rank_histograms_figure(ranks: Mapping[str, np.ndarray], n_draws: int, bins: int = 10,
                           pit: Mapping[str, np.ndarray] | None = None, ncols: int = 4) -> bytes:
    """SBC rank histograms (ranks 0..n_draws in ``bins`` bins) with the 99 % band of a
    bin count under uniformity; ``pit`` adds histograms of values in [0, 1]."""
    items = [(n, np.asarray(r, float) / (n_draws + 1)) for n, r in ranks.items()]
    items += [(n, np.asarray(v, float)) for n, v in (pit or {}).items()]
    nrows = int(np.ceil(len(items) / ncols))
    with styled():
        fig, axes = new_figure(nrows, ncols, figsize=(2.4 * ncols, 1.6 * nrows), squeeze=False)
        for ax, (name, u) in zip(axes.flat, items):
            m = len(u)
            lo, hi = binom.ppf([0.005, 0.995], m, 1.0 / bins)
            ax.axhspan(lo, hi, color="0.85", lw=0)
            ax.axhline(m / bins, color="0.5", lw=0.7)
            ax.hist(np.clip(u, 0, 1 - 1e-12), bins=np.linspace(0, 1, bins + 1), color="C0",
                    alpha=0.85)
            ax.set_title(_plain(label(name)), pad=2)
            ax.set_xticks([0, 0.5, 1])
        for ax in axes.flat[len(items):]:
            ax.set_visible(False)
        fig.tight_layout(pad=0.4)
    return png_bytes(fig)


def coverage_figure(levels: pd.DataFrame) -> bytes:
    """Empirical against nominal coverage with 95 % binomial intervals, per quantity."""
    with styled():
        fig, ax = new_figure(figsize=(4.6, 3.8))
        ax.plot([0.45, 1.0], [0.45, 1.0], color="0.5", lw=0.8, label="nominal")
        for k, (q, g) in enumerate(levels.groupby("quantity", sort=False)):
            off = (k - 1) * 0.006
            ax.errorbar(g["level"] + off, g["coverage"],
                        yerr=np.vstack([g["coverage"] - g["ci_low"], g["ci_high"] - g["coverage"]]),
                        fmt="o", ms=3.5, capsize=2, elinewidth=0.8, label=q)
        ax.set_xlabel("nominal level of the central interval")
        ax.set_ylabel("empirical coverage (95 % binomial interval)")
        ax.set_xlim(0.45, 1.0)
        ax.set_ylim(0.3, 1.02)
        ax.legend(frameon=False, loc="upper left")
        fig.tight_layout(pad=0.4)
    return png_bytes(fig)


def filter_coverage_figure(filt: pd.DataFrame, band: tuple = (0.90, 0.98)) -> bytes:
    """Fraction of samples within 2 sd of the truth per quantity, with and without camera."""
    quantities = list(dict.fromkeys(filt["quantity"]))
    cams = list(dict.fromkeys(filt["camera"]))
    x = np.arange(len(quantities))
    w = 0.8 / max(len(cams), 1)
    with styled():
        fig, ax = new_figure(figsize=(5.5, 2.8))
        ax.axhspan(*band, color="0.88", lw=0, label=f"target {band[0]:.2f}-{band[1]:.2f}")
        ax.axhline(0.9545, color="0.4", lw=0.8, ls="--", label="Gaussian 2 sd (0.954)")
        for k, cam in enumerate(cams):
            g = filt.loc[filt["camera"] == cam].set_index("quantity").reindex(quantities)
            ax.bar(x + (k - (len(cams) - 1) / 2) * w, g["within_2sd"], width=w,
                   label=f"{cam} camera")
        ax.set_xticks(x, quantities)
        ax.set_ylim(0.5, 1.0)
        ax.set_ylabel("fraction within 2 sd")
        ax.legend(frameon=False, fontsize=6, ncol=2, loc="lower right")
        fig.tight_layout(pad=0.4)
    return png_bytes(fig)
