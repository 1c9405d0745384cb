"""Shared fixtures. Importing endostate turns float64 on for every test.

The persistent JAX compilation cache that calibration turns on
(``endostate.parallel.enable_compilation_cache``, ~/.cache/endostate/jax)
stays off in tests, for this process and the CLI subprocesses it starts: a
test must not read executables that other processes wrote (docs/decisions.md).
Set ENDOSTATE_NO_JAX_CACHE=0 to use it anyway.
"""

import os

os.environ.setdefault("ENDOSTATE_NO_JAX_CACHE", "1")

import endostate  # noqa: F401,E402
import pytest

from endostate.params import load_model


@pytest.fixture(scope="session")
def model():
    return load_model()


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop jax's compiled programs after each test module, so one pytest process
    does not hold every program the suite compiles (docs/decisions.md)."""
    yield
    import jax

    jax.clear_caches()


@pytest.fixture
def compile_log(caplog):
    """run(fn, name) -> (fn(), the messages jax logs about compiling the program
    ``name`` while fn runs): for tests that a program compiled ahead is not
    compiled again."""
    import logging

    import jax

    def run(fn, name):
        caplog.clear()
        with caplog.at_level(logging.DEBUG), jax.log_compiles(True):
            out = fn()
        return out, [r.getMessage() for r in caplog.records
                     if name in r.getMessage() and "compil" in r.getMessage().lower()]

    return run


# Hypothesis profiles of the fuzz tests (tests/test_fuzz.py): "ci" (default) runs
# each test's stated number of examples in a fixed order (derandomize: the same
# cases on every run, no example database); "fuzz-long" runs 10 times as many,
# e.g. pytest tests/test_fuzz.py --hypothesis-profile=fuzz-long (BENCHMARKS.md).
from hypothesis import HealthCheck, settings  # noqa: E402

_FUZZ = dict(derandomize=True, database=None, deadline=None, print_blob=True,
             suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                    HealthCheck.function_scoped_fixture])
settings.register_profile("ci", max_examples=100, **_FUZZ)
settings.register_profile("fuzz-long", max_examples=1000, **_FUZZ)
settings.load_profile("ci")


@pytest.fixture(scope="session")
def trust_base(tmp_path_factory):
    """A tiny simulated campaign with its paper-method features cached, a posterior
    for it made without NUTS, and its prediction table (test_trust, test_fuzz)."""
    import numpy as np

    from endostate.calibrate.predict import predict_campaign
    from trust_support import make_tiny_campaign, posterior_dataset, write_posterior

    top = tmp_path_factory.mktemp("trust")
    root = make_tiny_campaign(top / "camp")
    post = write_posterior(posterior_dataset(), top / "posterior.nc")
    table = predict_campaign(root, post, out=top / "pred.csv")
    assert np.isfinite(table.drop(columns=["run_id", "flag"]).to_numpy(float)).all()
    return root, post, table
