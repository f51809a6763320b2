"""Shared fixtures: the reference checkpoints and vectors from the published ITPS code.

Importing the tabletop package first sets its CPU XLA flag (a scan over a vmapped contact-rich
MJX step can hang under XLA's concurrency-optimised CPU scheduler) before any test starts a JAX
backend: XLA reads the flags once, at the first computation of the session.
"""

from pathlib import Path

import envs.tabletop  # noqa: F401  (XLA_FLAGS before JAX initialises)

import numpy as np
import pytest

REF = Path(__file__).parent / "data" / "reference"


@pytest.fixture(scope="session")
def ref_dir() -> Path:
    return REF


@pytest.fixture(scope="session")
def dp_vectors():
    return dict(np.load(REF / "dp_small_vectors.npz"))


@pytest.fixture(scope="session")
def act_vectors():
    return dict(np.load(REF / "act_small_vectors.npz"))


@pytest.fixture(scope="session")
def dp_policy():
    from itps_jax import load_pretrained

    return load_pretrained(REF / "dp_small")


@pytest.fixture(scope="session")
def act_policy():
    from itps_jax import load_pretrained

    return load_pretrained(REF / "act_small")


def rel_err(out, ref) -> float:
    out, ref = np.asarray(out, np.float64), np.asarray(ref, np.float64)
    return float(np.linalg.norm(out - ref) / np.linalg.norm(ref))


@pytest.fixture
def app_page(request, tmp_path):
    """``(url, server log, Chromium driver)``: ``python -m itps_jax.app --scene APP_SCENE`` (the
    test module's) served on a free port, and a headless Chromium (``tests/app_browser.py``)."""
    from app_browser import chromium, serve_app

    for url, log in serve_app(request.module.APP_SCENE, tmp_path):
        for driver in chromium():
            yield url, log, driver
