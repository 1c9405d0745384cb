"""Shared pieces of the trust tests (test_trust.py, test_fuzz.py): a tiny cached
campaign, a posterior made without NUTS, and the "one line or success" checks."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from endostate.calibrate.features import FEATURE_VERSION, N_THETA_POINTS
from endostate.calibrate.fit import POSTERIOR_FORMAT
from endostate.calibrate.model import ModelConfig
from endostate.cli import main
from endostate.io import TEMP_MARK
from endostate.params import load_model
from endostate.sim.world import WorldConfig, simulate_campaign

TINY = WorldConfig(duration_scale=0.1)


def make_tiny_campaign(root: Path) -> Path:
    """4 short simulated runs in 2 batches; r04 left unweighed."""
    simulate_campaign(root, n_runs=4, n_batches=2, seed=5, config=TINY, progress=False)
    runs = pd.read_csv(root / "runs.csv")
    runs.loc[3, ["mass_before_g", "mass_after_g"]] = np.nan
    runs.to_csv(root / "runs.csv", index=False)
    return root


def posterior_dataset(batch_names=("b1", "b2"), n_harmonics: int | None = None,
                      chains: int = 2, draws: int = 50, seed: int = 0,
                      kappa_mg_per_j: float = 0.15):
    """Posterior draws of the removal model (the seven sampled variables) around
    plausible values, as an InferenceData with the attributes
    :func:`endostate.calibrate.predict.read_posterior` checks (method "paper")."""
    import arviz as az

    model = load_model()
    h = n_harmonics or model.removal.n_harmonics
    rng = np.random.default_rng(seed)
    nb = len(batch_names)
    shape = (chains, draws)
    kappa = kappa_mg_per_j * np.exp(0.05 * rng.standard_normal(shape))
    lam = np.concatenate([np.ones(shape + (1,)),
                          1.0 + 0.1 * rng.random(shape + (h - 1,))], axis=-1)
    post = {
        "kappa_pop_mg_per_j": kappa,
        "batch_sd_log_kappa": 0.1 + 0.01 * rng.random(shape),
        "log_kappa_batch": np.log(kappa)[..., None] + 0.05 * rng.standard_normal(shape + (nb,)),
        "chatter_lambda": lam,
        "transmission_alpha_w": np.stack([0.01 + 0.001 * rng.random(shape),
                                          np.zeros(shape)], axis=-1),
        "transmission_beta_deg": np.stack([90.0 + rng.random(shape),
                                           90.0 * np.ones(shape)], axis=-1),
        "sigma_run": 0.1 + 0.01 * rng.random(shape),
    }
    stats = {"diverging": np.zeros(shape, bool), "energy": rng.standard_normal(shape)}
    dims = {"log_kappa_batch": ["batch"], "chatter_lambda": ["harmonic"],
            "transmission_alpha_w": ["term"], "transmission_beta_deg": ["term"]}
    coords = {"batch": list(batch_names), "harmonic": list(range(1, h + 1)), "term": [1, 2]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata = az.from_dict(posterior=post, sample_stats=stats, coords=coords, dims=dims)
    config = ModelConfig(n_batches=nb, n_harmonics=h, energy_uncertainty=False,
                         band_uncertainty=False)
    idata.posterior.attrs.update({
        "posterior_format": POSTERIOR_FORMAT, "model_fingerprint": model.fingerprint,
        "model_name": model.name, "feature_version": FEATURE_VERSION,
        "n_theta_points": N_THETA_POINTS, "batch_names": json.dumps(list(batch_names)),
        "config": json.dumps(config._asdict()), "method": "paper"})
    return idata


def write_posterior(idata, path: Path) -> Path:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata.to_netcdf(str(path), engine="h5netcdf")
    return path


def copy_campaign(src: Path, dst: Path, cache: bool = True) -> Path:
    ignore = None if cache else shutil.ignore_patterns(".endostate_cache")
    shutil.copytree(src, dst, ignore=ignore)
    return dst


def run_cli(argv, capsys) -> tuple[int, str, str]:
    """main(argv) in-process: (exit status, stdout, stderr)."""
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(rc: int, err: str, *fragments: str) -> None:
    """Exit 2 and exactly one line on stderr, no traceback, holding every fragment."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (rc, err)
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for f in fragments:
        assert f in lines[0], (f, lines[0])


def no_temporaries(*folders: Path) -> None:
    """No endostate temporary file or staging folder left under the folders."""
    for folder in folders:
        if not Path(folder).exists():
            continue
        left = [p for p in Path(folder).rglob("*") if p.name.startswith(TEMP_MARK)]
        assert not left, left
