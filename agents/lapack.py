"""``np.linalg``'s symmetric eigenvalue, Cholesky and spectral-norm calls without their Python wrappers.

The control step makes a handful of these every tick on matrices of size 2 to 11, where the
wrappers' argument checks and ``errstate`` context cost as much as LAPACK itself
(``docs/performance.md``, "The control step"). These call the same gufuncs with the same signatures as
``np.linalg`` does for a float64 array, so the results are the same bits. ``np.linalg`` turns a
LAPACK failure (non-convergence, or a matrix that is not positive definite) into a
``LinAlgError`` through its ``errstate``; here a failure shows as a NaN in the result, and the
call is then made again through ``np.linalg``, which raises exactly as before (after numpy's
"invalid value" warning for the first call: no ``errstate`` is entered here, as that alone costs
half of what is saved). :func:`norm` is ``np.linalg.norm`` of a vector, the same ``sqrt(x . x)``.

:func:`row_sum` is ``np.add.reduce`` of a short row on Python floats, for the scalar paths of the step
(``agents/certify.py``, ``agents/horizon_qp.py``) that do on lists what their array versions do on arrays of
four numbers.
"""

from __future__ import annotations

import math

import numpy as np

from .base import all_finite

try:  # numpy's own gufuncs; private, so the public functions are the fallback
    from numpy.linalg import _umath_linalg as _gu

    _EIGVALSH, _EIGH, _CHOLESKY, _SVDVALS = _gu.eigvalsh_lo, _gu.eigh_lo, _gu.cholesky_lo, _gu.svd
except (ImportError, AttributeError):  # pragma: no cover - another numpy layout
    _EIGVALSH = _EIGH = _CHOLESKY = _SVDVALS = None

_FLOAT = np.dtype(np.float64)


def norm(x: np.ndarray) -> float:
    """``float(np.linalg.norm(x))``: for a vector what it computes, ``sqrt(x.dot(x))``, without its layers."""
    x = np.asarray(x, dtype=float)
    if x.ndim != 1:
        return float(np.linalg.norm(x))
    return math.sqrt(float(x.dot(x)))


def _direct(a: np.ndarray) -> bool:
    return type(a) is np.ndarray and a.dtype == _FLOAT and a.ndim >= 2 and a.shape[-1] == a.shape[-2]


def eigvalsh(a: np.ndarray) -> np.ndarray:
    """``np.linalg.eigvalsh(a)`` (lower triangle), ascending, for a float64 array of stacked square matrices."""
    if _EIGVALSH is None or not _direct(a):
        return np.linalg.eigvalsh(a)
    w = _EIGVALSH(a, signature="d->d")
    if not all_finite(w):  # a failure (or a non-finite input): np.linalg raises or returns as before
        return np.linalg.eigvalsh(a)
    return w


def eigh(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.linalg.eigh(a)`` (lower triangle) as ``(eigenvalues, eigenvectors)``."""
    if _EIGH is None or not _direct(a):
        return tuple(np.linalg.eigh(a))
    w, v = _EIGH(a, signature="d->dd")
    if not all_finite(w):
        return tuple(np.linalg.eigh(a))
    return w, v


def norm2(a: np.ndarray) -> float:
    """``np.linalg.norm(a, 2)`` of one matrix: its largest singular value."""
    if _SVDVALS is None or type(a) is not np.ndarray or a.dtype != _FLOAT or a.ndim != 2:
        return float(np.linalg.norm(a, 2))
    sv = _SVDVALS(a, signature="d->d")
    if not all_finite(sv):
        return float(np.linalg.norm(a, 2))
    return float(np.maximum.reduce(sv, axis=-1, initial=0))


def cholesky(a: np.ndarray) -> np.ndarray:
    """``np.linalg.cholesky(a)``, the lower factor."""
    if _CHOLESKY is None or not _direct(a):
        return np.linalg.cholesky(a)
    r = _CHOLESKY(a, signature="d->d")
    if not all_finite(r):  # not positive definite: np.linalg raises LinAlgError
        return np.linalg.cholesky(a)
    return r


def sqrtm_psd(M: np.ndarray) -> np.ndarray:
    """Symmetric square root of a positive semidefinite matrix (weights ``M^1/2``, ``R^1/2``), by :func:`eigh`
    with the eigenvalues clipped at 0."""
    lam, vec = eigh(np.atleast_2d(np.asarray(M, dtype=float)))
    return (vec * np.sqrt(np.clip(lam, 0.0, None))) @ vec.T


#: :func:`row_sum` repeats numpy's order for rows of at most this many floats: ``np.add.reduce`` sums a row shorter
#: than 8 (its pairwise sum's unrolled case) left to right; longer rows are summed in blocks, which it does not.
ROW_SUM_MAX = 7


def row_sum(row: list[float]) -> float:
    """``np.add.reduce`` of one row (a list) of at most :data:`ROW_SUM_MAX` Python floats, 0.0 when empty: the same
    additions in numpy's order, so the same bits (``tests/test_certify.py`` compares the scalar paths built on
    it with their array versions)."""
    if not row:
        return 0.0
    r = row[0]
    for v in row[1:]:
        r += v
    return r
