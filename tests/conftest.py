"""Shared test setup."""

import os

import pytest

import a2cer  # noqa: F401  (imported first: it sets the BLAS threads before NumPy loads)
import runs


@pytest.fixture(autouse=True, scope="session")
def scratch_working_folder(tmp_path_factory):
    """Run every test in a scratch folder, so that what a library writes into the current folder (MuJoCo's
    MUJOCO_LOG.TXT, a default runs/ folder) never lands in the repository."""
    before = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("cwd"))
    yield
    os.chdir(before)


@pytest.fixture(autouse=True)
def blas_threads_restored():
    """A run sets the process's BLAS threads (``a2cer.build``: two for Atari); the next test has again those
    that a2cer set as it loaded, in OpenBLAS and in OPENBLAS_NUM_THREADS (which a subprocess inherits)."""
    threads = os.environ["OPENBLAS_NUM_THREADS"]
    yield
    runs.use_blas_threads(threads)
