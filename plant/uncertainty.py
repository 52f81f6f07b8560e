"""Uncertainty signals ``alpha_i(t)`` and the process / measurement noise, all seeded.

The paper gives no ``alpha(t)`` and no noise (math notes, section 1): these are our
assumptions, each a configuration value. A whole run's realisation is drawn up front from
one seed, so every method compared on that seed sees the same ``alpha(t)``, ``w`` and ``v``,
whatever its controller does and however its processes are scheduled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import NX, NY, Array, ConfigError

ALPHA_KINDS = ("constant", "random", "sinusoid", "switching")


@dataclass(frozen=True)
class AlphaSignal:
    """A family of ``alpha_i(t)`` signals in ``[-1, 1]``.

    Parameters
    ----------
    kind : str
        ``constant``: ``alpha_i = value``.
        ``random``: seeded piecewise-constant, uniform in ``[-1, 1]``, redrawn every ``hold`` ticks.
        ``sinusoid``: ``amplitude * sin(2 pi t / period + phase_i)``, phases seeded.
        ``switching``: vertex switching, ``alpha_i in {-1, +1}``, a seeded sign redrawn every
        ``hold`` ticks (``hold = 1`` switches at random every sample: the worst case for a
        controller that assumes a slowly varying parameter).
    value : float
        For ``constant``.
    hold : int
        Ticks between redraws for ``random`` and ``switching``.
    period, amplitude : float
        For ``sinusoid`` (period in seconds).
    """

    kind: str = "random"
    value: float = 0.0
    hold: int = 20
    period: float = 10.0
    amplitude: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in ALPHA_KINDS:
            raise ConfigError(f"uncertainty.kind: expected one of {list(ALPHA_KINDS)}, got {self.kind!r}")
        if not -1.0 <= self.value <= 1.0:
            raise ConfigError(f"uncertainty.value: alpha must lie in [-1, 1], got {self.value}")
        if not isinstance(self.hold, int) or self.hold < 1:
            raise ConfigError(f"uncertainty.hold: expected an integer >= 1, got {self.hold!r}")
        if not self.period > 0:
            raise ConfigError(f"uncertainty.period: must be > 0 s, got {self.period}")
        if not 0.0 <= self.amplitude <= 1.0:
            raise ConfigError(f"uncertainty.amplitude: must lie in [0, 1], got {self.amplitude}")

    def realise(self, n_links: int, n_ticks: int, Ts: float, rng: np.random.Generator) -> Array:
        """Draw ``alpha`` for ``n_ticks`` samples, shape ``(n_ticks, n_links)``."""
        if self.kind == "constant":
            return np.full((n_ticks, n_links), self.value)
        if self.kind == "sinusoid":
            phase = rng.uniform(0.0, 2.0 * np.pi, size=n_links)
            t = np.arange(n_ticks)[:, None] * Ts
            return self.amplitude * np.sin(2.0 * np.pi * t / self.period + phase[None, :])
        n_draws = -(-n_ticks // self.hold)
        if self.kind == "random":
            draws = rng.uniform(-1.0, 1.0, size=(n_draws, n_links))
        else:
            draws = rng.choice(np.array([-1.0, 1.0]), size=(n_draws, n_links))
        return np.repeat(draws, self.hold, axis=0)[:n_ticks]


def _psd(name: str, m: Array, size: int) -> Array:
    m = np.atleast_2d(np.asarray(m, dtype=float))
    if m.shape == (1, 1) and size > 1:
        m = m[0, 0] * np.eye(size)
    if m.shape == (1, size):
        m = np.diag(m[0])
    if m.shape != (size, size):
        raise ConfigError(f"{name}: expected a scalar, {size} variances or a {size}x{size} matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ConfigError(f"{name}: entries must be finite")
    if not np.allclose(m, m.T, rtol=0, atol=1e-12 * max(1.0, np.abs(m).max())):
        raise ConfigError(f"{name}: covariance must be symmetric")
    if np.linalg.eigvalsh(m).min() < 0:
        raise ConfigError(f"{name}: covariance must be positive semidefinite, smallest eigenvalue {np.linalg.eigvalsh(m).min():.3g}")
    return m


@dataclass(frozen=True)
class NoiseSpec:
    """Process and measurement noise of every link (white, Gaussian, seeded).

    Parameters
    ----------
    process : float, list or 2x2 list
        ``Q_w`` of eq. 26 (``E_i = I``): a variance for both states, two variances, or a matrix.
    measurement : float
        ``R_v`` of eq. 27, the variance of the angle measurement.
    """

    process: float | tuple = 1e-6
    measurement: float | tuple = 1e-6

    def __post_init__(self) -> None:
        _psd("noise.process", self.process, NX)
        _psd("noise.measurement", self.measurement, NY)

    @property
    def Q_w(self) -> Array:
        return _psd("noise.process", self.process, NX)

    @property
    def R_v(self) -> Array:
        return _psd("noise.measurement", self.measurement, NY)


@dataclass(frozen=True)
class Disturbances:
    """One run's realisation: ``alpha`` ``(T, N)``, ``w`` ``(T, 2N)``, ``v`` ``(T + 1, N)``."""

    alpha: Array
    w: Array
    v: Array


def realise(
    signal: AlphaSignal, noise: NoiseSpec, n_links: int, n_ticks: int, Ts: float, seed: int
) -> Disturbances:
    """Draw a whole run from ``seed``; independent streams for ``alpha``, ``w`` and ``v``."""
    ss = np.random.SeedSequence(int(seed))
    ra, rw, rv = (np.random.default_rng(s) for s in ss.spawn(3))
    alpha = signal.realise(n_links, n_ticks, Ts, ra)
    # A symmetric square root, since a semidefinite Q_w (e.g. noise on the rate only) has no Cholesky factor.
    lam, vec = np.linalg.eigh(noise.Q_w)
    Lw = vec * np.sqrt(np.clip(lam, 0.0, None))
    w = (rw.standard_normal((n_ticks, n_links, NX)) @ Lw.T).reshape(n_ticks, NX * n_links)
    v = rv.standard_normal((n_ticks + 1, n_links)) * np.sqrt(noise.R_v[0, 0])
    return Disturbances(alpha=alpha, w=w, v=v)
