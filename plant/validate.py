"""Validated values of a configuration, each refused with one :class:`ConfigError` line naming its field:
tables (:func:`check_keys`: unknown keys refused), integers (:func:`integer`, :func:`count`), numbers
(:func:`number`, :func:`positive`, :func:`nonnegative`), matrices, vectors and covariances.

Pure (numpy only), and the one home of these checks: the system, its generators, the methods'
parameters and the run config use them. Split from :mod:`~rdlmpc.plant.system` so that the modules
a system is made of (:mod:`~rdlmpc.plant.uncertainty`) can use them without importing the system.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Array",
    "ConfigError",
    "SYM_RTOL",
    "as_covariance",
    "as_matrix",
    "as_vector",
    "check_keys",
    "count",
    "frozen",
    "integer",
    "nonnegative",
    "number",
    "positive",
]

Array = NDArray[np.float64]

#: Relative tolerance of the symmetry and definiteness checks of weights and covariances.
SYM_RTOL = 1e-12


class ConfigError(ValueError):
    """A configuration value is wrong; the message names the field."""


# -- tables and scalars ----------------------------------------------------------------------
def check_keys(where: str, table: Any, known: tuple[str, ...], required: tuple[str, ...] = ()) -> dict:
    """``table`` as a dict with no key outside ``known`` and every one of ``required``; ``where`` is its
    path in the config (``""``: the file's top level)."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where or 'config'}: expected a table, got {type(table).__name__}")
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise ConfigError(f"{where + '.' if where else ''}{unknown[0]}: unknown key (known: {', '.join(known)})")
    for key in required:
        if key not in table:
            raise ConfigError(f"{where}.{key}: missing (required)")
    return table


def integer(where: str, value: Any, minimum: int | None = None, note: str = "", *, numpy: bool = False) -> int:
    """``value`` as an integer (not a bool; ``numpy``: a numpy integer too) of at least ``minimum``; the error
    says ``expected an integer >= minimum (note), got value``."""
    kinds = (int, np.integer) if numpy else int
    if isinstance(value, bool) or not isinstance(value, kinds) or (minimum is not None and value < minimum):
        bound = f" >= {minimum}" if minimum is not None else ""
        raise ConfigError(f"{where}: expected an integer{bound}{f' ({note})' if note else ''}, got {value!r}")
    return value


def count(where: str, value: Any, minimum: int, what: str, things: str = "") -> int:
    """A number of ``things`` (``"links"``), at least ``minimum`` of them: ``what`` (``"a chain"``) needs them."""
    integer(where, value)
    if value < minimum:
        raise ConfigError(f"{where}: {what} needs at least {minimum}{' ' + things if things else ''}, got {value}")
    return value


def number(where: str, value: Any) -> float:
    """A finite real number (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: must be finite, got {value!r}")
    return float(value)


def positive(where: str, value: Any, what: str) -> float:
    """A finite number > 0; ``what`` names it in the error (``"the input bound must be > 0"``)."""
    v = number(where, value)
    if not v > 0:
        raise ConfigError(f"{where}: {what} must be > 0, got {v}")
    return v


def nonnegative(where: str, value: Any, what: str) -> float:
    """A finite number >= 0; ``what`` names it in the error."""
    v = number(where, value)
    if v < 0:
        raise ConfigError(f"{where}: {what} must be >= 0, got {v}")
    return v


# -- validated matrices ---------------------------------------------------------------------
def frozen(a: Array) -> Array:
    """``a`` as a float array that cannot be written."""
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
    return frozen(a)


def as_vector(where: str, value: Any, length: int | None = None) -> Array:
    """A finite 1-D float vector; a scalar is broadcast to ``length``."""
    if isinstance(value, bool):
        raise ConfigError(f"{where}: expected numbers, got {value!r}")
    if isinstance(value, (int, float)) and length is not None:
        value = [float(value)] * length
    a = _floats(where, value, 1, "a list of numbers", "a list of numbers")
    if length is not None and a.shape[0] != length:
        raise ConfigError(f"{where}: expected {length} values, got {a.shape[0]}")
    return frozen(_finite(where, a))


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
            raise ConfigError(
                f"{where}: expected a number, {size} variances or a {size}x{size} matrix, got {_show(value)}"
            ) from None
        if a.ndim == 1 and a.shape[0] == size:
            m = np.diag(a)
        elif a.ndim == 2 and a.shape == (size, size):
            m = a
        elif a.shape == (1, 1) or a.shape == (1,):
            m = float(a.ravel()[0]) * np.eye(size)
        else:
            raise ConfigError(
                f"{where}: expected a number, {size} variances or a {size}x{size} matrix, got shape {a.shape}"
            )
    _finite(where, m)
    scale = max(1.0, float(np.abs(m).max()) if m.size else 1.0)
    if not np.allclose(m, m.T, rtol=0, atol=SYM_RTOL * scale):
        raise ConfigError(f"{where}: must be symmetric")
    lam = float(np.linalg.eigvalsh(0.5 * (m + m.T)).min()) if m.size else 1.0
    if definite and not lam > SYM_RTOL * scale:
        raise ConfigError(f"{where}: must be positive definite, smallest eigenvalue {lam:.3g}")
    if lam < -SYM_RTOL * scale:
        raise ConfigError(f"{where}: must be positive semidefinite, smallest eigenvalue {lam:.3g}")
    return frozen(0.5 * (m + m.T))


def _shape_str(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
