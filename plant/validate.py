"""Validated numbers for system descriptions: matrices, vectors, covariances, and their error.

Pure (numpy only). Split from :mod:`~rdlmpc.plant.system` so that the modules a system is made
of (:mod:`~rdlmpc.plant.uncertainty`) can use them without importing the system: no cycle.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["Array", "ConfigError", "SYM_RTOL", "as_covariance", "as_matrix", "as_vector"]

Array = NDArray[np.float64]

#: Relative tolerance of the symmetry and definiteness checks of weights and covariances.
SYM_RTOL = 1e-12


class ConfigError(ValueError):
    """A configuration value is wrong; the message names the field."""


# -- validated matrices ---------------------------------------------------------------------
def _frozen(a: Array) -> Array:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _floats(where: str, value: Any, ndim: int, what: str, what_ndim: str) -> Array:
    """``value`` as a float array of ``ndim`` dimensions; the errors say ``what`` was expected
    (``what_ndim`` when it has the wrong number of dimensions)."""
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: expected {what}, got {_show(value)}") from None
    if a.ndim != ndim:
        raise ConfigError(f"{where}: expected {what_ndim}, got an array of {a.ndim} dimension(s)")
    return a


def _finite(where: str, a: Array) -> Array:
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{where}: entries must be finite")
    return a


def as_matrix(where: str, value: Any, shape: tuple[int | None, int | None] | None = None) -> Array:
    """A finite 2-D float matrix from nested lists, checked against ``shape`` (None: any length)."""
    a = _finite(where, _floats(where, value, 2, "a matrix (a list of rows of numbers)", "a matrix (a list of rows)"))
    if shape is not None:
        for axis, (want, got) in enumerate(zip(shape, a.shape)):
            if want is not None and want != got:
                raise ConfigError(f"{where}: expected shape {_shape_str(shape)}, got {a.shape}")
    return _frozen(a)


def as_vector(where: str, value: Any, length: int | None = None) -> Array:
    """A finite 1-D float vector; a scalar is broadcast to ``length``."""
    if isinstance(value, bool):
        raise ConfigError(f"{where}: expected numbers, got {value!r}")
    if isinstance(value, (int, float)) and length is not None:
        value = [float(value)] * length
    a = _floats(where, value, 1, "a list of numbers", "a list of numbers")
    if length is not None and a.shape[0] != length:
        raise ConfigError(f"{where}: expected {length} values, got {a.shape[0]}")
    return _frozen(_finite(where, a))


def as_covariance(where: str, value: Any, size: int, *, definite: bool = False) -> Array:
    """A symmetric PSD (PD with ``definite``) ``size x size`` matrix.

    Given as a scalar (times ``I``), ``size`` variances (a diagonal) or the matrix itself.
    """
    if isinstance(value, bool):
        raise ConfigError(f"{where}: expected a number or a matrix, got {value!r}")
    if isinstance(value, (int, float, np.floating, np.integer)):
        m = float(value) * np.eye(size)
    else:
        try:
            a = np.array(value, dtype=float)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, {size} variances or a {size}x{size} matrix, "
                              f"got {_show(value)}") from None
        if a.ndim == 1 and a.shape[0] == size:
            m = np.diag(a)
        elif a.ndim == 2 and a.shape == (size, size):
            m = a
        elif a.shape == (1, 1) or a.shape == (1,):
            m = float(a.ravel()[0]) * np.eye(size)
        else:
            raise ConfigError(f"{where}: expected a number, {size} variances or a {size}x{size} matrix, "
                              f"got shape {a.shape}")
    _finite(where, m)
    scale = max(1.0, float(np.abs(m).max()) if m.size else 1.0)
    if not np.allclose(m, m.T, rtol=0, atol=SYM_RTOL * scale):
        raise ConfigError(f"{where}: must be symmetric")
    lam = float(np.linalg.eigvalsh(0.5 * (m + m.T)).min()) if m.size else 1.0
    if definite and not lam > SYM_RTOL * scale:
        raise ConfigError(f"{where}: must be positive definite, smallest eigenvalue {lam:.3g}")
    if lam < -SYM_RTOL * scale:
        raise ConfigError(f"{where}: must be positive semidefinite, smallest eigenvalue {lam:.3g}")
    return _frozen(0.5 * (m + m.T))


def _shape_str(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
