"""Shared test setup."""

import a2cer  # noqa: F401  (imported first: it limits BLAS to one thread before NumPy loads)
