"""Centered finite differences in float64, and the relative error the tests compare against."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

H = 1e-5


def numeric_grad(f: Callable[[], float], x: np.ndarray, h: float = H) -> np.ndarray:
    """d f / d x by centered differences, perturbing ``x`` in place (and restoring it)."""
    grad = np.zeros_like(x)
    it = np.nditer(x, flags=["multi_index"])
    for _ in it:
        i = it.multi_index
        old = x[i]
        x[i] = old + h
        fp = f()
        x[i] = old - h
        fm = f()
        x[i] = old
        grad[i] = (fp - fm) / (2 * h)
    return grad


def rel_error(a: np.ndarray, n: np.ndarray) -> float:
    """``max|a - n| / max(1e-8, max(|a| + |n|))``: the worst entry against the gradient's scale."""
    return float(np.max(np.abs(a - n)) / max(1e-8, float(np.max(np.abs(a) + np.abs(n)))))


def assert_close(analytic: np.ndarray, numeric: np.ndarray, tol: float, what: str) -> None:
    """Fail with the worst entry when the relative error is ``tol`` or more."""
    assert analytic.shape == numeric.shape, f"{what}: shape {analytic.shape} != {numeric.shape}"
    err = rel_error(analytic, numeric)
    if err >= tol:
        i = np.unravel_index(np.argmax(np.abs(analytic - numeric)), analytic.shape)
        raise AssertionError(
            f"{what}: relative error {err:.2e} >= {tol:.0e}; worst entry {i}: "
            f"analytic {analytic[i]!r}, numeric {numeric[i]!r}"
        )
