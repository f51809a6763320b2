"""Shared fixtures: the reference checkpoints and vectors from the published ITPS code.

Importing the tabletop package first sets its CPU XLA flag (a scan over a vmapped contact-rich
MJX step can hang under XLA's concurrency-optimised CPU scheduler) before any test starts a JAX
backend: XLA reads the flags once, at the first computation of the session.

The suite is bound by compiling, not running: tests compile with XLA's CPU backend at LLVM
optimisation level 0 (``--xla_backend_optimization_level=0``, as the benchmarks' ``--tiny`` runs
do), which the CLI tests' subprocesses inherit (the whole suite: 533 s on the 2-core CPU, AMD
EPYC). A level already in ``XLA_FLAGS`` is kept. Benchmarks and the library are untouched.

Many tests compile the same program again (the same tiny policies in the same steering program,
built by different callers): a compilation cache for the run, in a fresh temporary folder
removed at the end, serves those from the first compile. The pytest-xdist workers the suite runs
on (``-n 2`` in ``pyproject.toml``; ``-n 0`` for one process) share the controller's folder, so a
program one worker compiled serves the other. ``ITPS_TEST_COMPILE_CACHE=0`` turns it off; it never
outlives the run, so every run starts cold.
"""

import os
import shutil
import tempfile
from pathlib import Path

_OPT_FLAG = "--xla_backend_optimization_level"
if _OPT_FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" {_OPT_FLAG}=0").strip()

import envs.tabletop  # noqa: E402,F401  (XLA_FLAGS before JAX initialises)

import numpy as np
import pytest

REF = Path(__file__).parent / "data" / "reference"
_CACHE_DIR = None


def pytest_configure(config):
    global _CACHE_DIR
    if os.environ.get("ITPS_TEST_COMPILE_CACHE", "1") == "0":
        return
    import jax

    cache = os.environ.get("ITPS_TEST_CACHE_DIR")  # set: a pytest-xdist worker, in the controller's folder
    if not cache:  # the controller (or -n 0) makes the folder, and removes it at the end
        _CACHE_DIR = cache = tempfile.mkdtemp(prefix="itps_jax_test_xla_")
        os.environ["ITPS_TEST_CACHE_DIR"] = cache
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_unconfigure(config):
    if _CACHE_DIR is not None:
        shutil.rmtree(_CACHE_DIR, ignore_errors=True)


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
