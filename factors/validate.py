"""Input checks shared by every model: bad input raises naming the argument, never a silent NaN."""
from __future__ import annotations

import numpy as np

WEIGHT_SUM_TOL = 1e-6


def as_finite(name: str, x, *, nonnegative: bool = False, positive: bool = False,
              nonempty: bool = False, ndim: int | None = None) -> np.ndarray:
    """Return ``x`` as a float array; raise ValueError naming ``name`` if it holds NaN/inf,
    negative (``nonnegative``) or non-positive (``positive``) values, is empty, or has the wrong ndim."""
    a = np.asarray(x, dtype=float)
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name}: expected a {ndim}-D array, got shape {a.shape}")
    if nonempty and a.size == 0:
        raise ValueError(f"{name}: is empty")
    bad = ~np.isfinite(a)
    if bad.any():
        i = int(np.flatnonzero(bad.ravel())[0])
        raise ValueError(f"{name}: non-finite value {a.ravel()[i]} at index {i}")
    if nonnegative and (a < 0).any():
        i = int(np.flatnonzero((a < 0).ravel())[0])
        raise ValueError(f"{name}: negative value {a.ravel()[i]} at index {i}")
    if positive and (a <= 0).any():
        i = int(np.flatnonzero((a <= 0).ravel())[0])
        raise ValueError(f"{name}: must be > 0, got {a.ravel()[i]} at index {i}")
    return a


def positive_scalar(name: str, x) -> float:
    """A finite scalar > 0, else ValueError naming ``name``."""
    v = float(x)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: must be a finite number > 0, got {x!r}")
    return v


def same_length(**arrays) -> int:
    """Raise ValueError if the named arrays differ in length; return the common length.
    A list / tuple counts its items (a list of scans of different sizes is valid)."""
    lengths = {k: len(v) if isinstance(v, (list, tuple)) else len(np.atleast_1d(v)) for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError("mismatched lengths: " + ", ".join(f"{k}={n}" for k, n in lengths.items()))
    return next(iter(lengths.values()))


def mixture_weights(names: tuple[str, ...], values) -> np.ndarray:
    """Mixture weights: each in [0, 1], summing to 1 within 1e-6, else ValueError naming them."""
    w = np.asarray(values, dtype=float)
    for n, v in zip(names, w):
        if not np.isfinite(v) or v < 0 or v > 1:
            raise ValueError(f"{n}: mixture weight must be in [0, 1], got {v}")
    s = float(w.sum())
    if abs(s - 1.0) > WEIGHT_SUM_TOL:
        raise ValueError(f"mixture weights {', '.join(names)} must sum to 1, got {s:.9g}")
    return w
