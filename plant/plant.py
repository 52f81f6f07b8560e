"""The true plant: state, ``alpha(t)``, noise, and exact integration of the coupled chain.

Pure code; the plant node wraps it. Its contract per tick ``k``: :meth:`ChainPlant.measure`
returns ``y(k) = C x(k) + v(k)``, then :meth:`ChainPlant.apply` takes the inputs, saturates them
to the bound (the plant never applies an input outside it), integrates the continuous
dynamics with ``alpha(k)`` held over the sample (:func:`~rdlmpc.plant.model.true_step`),
adds the process noise ``w(k)`` and moves to ``k + 1``.
"""

from __future__ import annotations

import numpy as np

from .model import Array, ChainSpec, true_step, zoh
from .uncertainty import AlphaSignal, Disturbances, NoiseSpec, realise


class ChainPlant:
    """The true ``N``-link chain over ``n_ticks`` samples, realised from ``seed``."""

    def __init__(self, spec: ChainSpec, Ts: float, signal: AlphaSignal, noise: NoiseSpec, n_ticks: int, seed: int) -> None:
        self.spec, self.Ts = spec, Ts
        self.disturbances: Disturbances = realise(signal, noise, spec.n_links, n_ticks, Ts, seed)
        self.n_ticks = n_ticks
        self.k = 0
        self.x = spec.x0_vector()
        self.C = spec.output_matrix()
        self.u_max = np.array(spec.u_max)
        self._xs = [self.x.copy()]
        self._cache: dict[bytes, tuple[Array, Array]] = {}

    @property
    def done(self) -> bool:
        return self.k >= self.n_ticks

    def alpha(self) -> Array:
        return self.disturbances.alpha[min(self.k, self.n_ticks - 1)]

    def measure(self) -> Array:
        """``y(k)``, shape ``(N,)``."""
        return self.C @ self.x + self.disturbances.v[self.k]

    def apply(self, u: Array) -> Array:
        """Saturate ``u(k)``, integrate to ``k + 1``; returns the input actually applied."""
        if self.done:
            raise RuntimeError(f"ChainPlant.apply: the run has {self.n_ticks} ticks; tick {self.k} is past its end")
        u = np.clip(np.where(np.isfinite(u), u, 0.0), -self.u_max, self.u_max)
        a = self.disturbances.alpha[self.k]
        key = a.tobytes()
        if key not in self._cache:  # alpha is piecewise constant: reuse the exponential
            if len(self._cache) > 256:
                self._cache.clear()
            A, B = self.spec.continuous(a)
            self._cache[key] = zoh(A, B, self.Ts)
        Phi, Gam = self._cache[key]
        self.x = Phi @ self.x + Gam @ u + self.disturbances.w[self.k]
        self.k += 1
        self._xs.append(self.x.copy())
        return u

    def history(self) -> Array:
        """True states ``x(0 .. k)``, shape ``(k + 1, 2N)``."""
        return np.array(self._xs)


__all__ = ["ChainPlant", "true_step"]
