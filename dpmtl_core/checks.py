"""Checks of arguments that several core modules share.

Each returns the value converted, or raises a ``ValueError`` whose message names the argument.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def finite_vector(name: str, value: ArrayLike, n: int | None = None, *,
                  broadcast: bool = False) -> NDArray[np.float64]:
    """``value`` as a new finite float vector of shape (n,) (any length when n is None).

    With ``broadcast``, a single number stands for n equal entries (per-agent parameters)."""
    arr = np.asarray(value, dtype=float)
    if broadcast and arr.ndim == 0 and n is not None:
        arr = np.full(n, float(arr))
    if arr.ndim != 1 or (n is not None and arr.shape[0] != n):
        want = f"({n},)" if n is not None else "(n,)"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr.copy()
