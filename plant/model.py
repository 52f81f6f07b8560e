"""The coupled uncertain link chain (paper eq. 4-6, 35-38) and its discretisation.

Link ``i`` of an ``N``-link chain (continuous time)::

    x_i' = A_ii(alpha_i) x_i + B_i u_i + sum_{j = i +- 1} A_ij x_j,      y_i = C_i x_i

    A_ii(alpha_i) = [[0, 1 + delta_i alpha_i], [-K_s/J_L, -B_L/J_L]]
    B_i = [0, 1/J_L]',   A_ij = c_i [[0, 0], [1, 0]],   C_i = [1, 0]

with ``alpha_i(t)`` in ``[-1, 1]`` (eq. 38). The paper's case (eq. 37) is ``N = 3``,
``J_L = 1``, ``K_s = 0.4``, ``B_L = 0``, ``c_i = 1`` and ``delta_i = 0.2``.

Two discrete models are built from it, at a sample time ``Ts`` (our assumption; the
paper gives none):

* the **whole chain**, zero-order hold of the ``2N``-state system at each of the
  ``2^N`` vertices ``alpha in {-1, +1}^N`` (what the centralized controller uses), and
* the **per-agent** model ``x_i+ = A_ii x_i + B_i u_i + D_i z_i``: zero-order hold of
  link ``i`` alone with the neighbour states ``z_i`` held over the sample like inputs,
  at the two vertices ``alpha_i = -1, +1``. This is what every agent's estimator and
  controller use; its certificates are for this model (see :func:`held_input_error`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import product

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

Array = NDArray[np.float64]

NX = 2  #: states per link: angle and angular rate
NU = 1  #: inputs per link: torque
NY = 1  #: outputs per link: angle

C_LINK = np.array([[1.0, 0.0]])


class ConfigError(ValueError):
    """A configuration value is wrong; the message names the field."""


def _per_link(name: str, value: float | tuple[float, ...] | list[float], n: int) -> tuple[float, ...]:
    """Broadcast a scalar to ``n`` links, or check a per-link list has ``n`` finite entries."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        values = (float(value),) * n
    elif isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ConfigError(f"{name}: expected {n} values (one per link), got {len(value)}")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            raise ConfigError(f"{name}: every entry must be a number, got {list(value)!r}")
        values = tuple(float(v) for v in value)
    else:
        raise ConfigError(f"{name}: expected a number or a list of {n} numbers, got {type(value).__name__}")
    if not all(np.isfinite(values)):
        raise ConfigError(f"{name}: values must be finite, got {list(values)}")
    return values


@dataclass(frozen=True)
class ChainSpec:
    """A validated description of an ``N``-link chain.

    Scalars are broadcast to every link; a list gives one value per link.

    Parameters
    ----------
    n_links : int
        Number of links ``N`` (at least 2: a chain needs a neighbour).
    J_L, K_s, B_L : float or list of float
        Link inertia (> 0), spring stiffness (>= 0) and damping (>= 0), eq. 35.
    coupling : float or list of float
        Gain ``c_i`` of ``A_ij = c_i [[0, 0], [1, 0]]`` for both neighbours of link ``i``.
    uncertainty : float or list of float
        Amplitude ``delta_i`` of ``alpha_i`` on the ``A_ii[0, 1]`` entry (0.2 = 20 %).
    x0 : list of float
        Initial state of every link (length 2), or of the whole chain (length ``2N``).
    u_max : float or list of float
        Input bound ``|u_i| <= u_max_i`` (> 0), eq. 7.
    """

    n_links: int = 3
    J_L: tuple[float, ...] | float = 1.0
    K_s: tuple[float, ...] | float = 0.4
    B_L: tuple[float, ...] | float = 0.0
    coupling: tuple[float, ...] | float = 1.0
    uncertainty: tuple[float, ...] | float = 0.2
    x0: tuple[float, ...] = (0.1, 0.0)
    u_max: tuple[float, ...] | float = 4.0

    def __post_init__(self) -> None:
        n = self.n_links
        if not isinstance(n, int) or isinstance(n, bool):
            raise ConfigError(f"chain.n_links: expected an integer, got {n!r}")
        if n < 2:
            raise ConfigError(f"chain.n_links: a chain needs at least 2 links, got {n}")
        for name in ("J_L", "K_s", "B_L", "coupling", "uncertainty", "u_max"):
            object.__setattr__(self, name, _per_link(f"chain.{name}", getattr(self, name), n))
        if min(self.J_L) <= 0:
            raise ConfigError(f"chain.J_L: inertia must be > 0, got {list(self.J_L)}")
        for name in ("K_s", "B_L", "uncertainty"):
            if min(getattr(self, name)) < 0:
                raise ConfigError(f"chain.{name}: must be >= 0, got {list(getattr(self, name))}")
        if min(self.u_max) <= 0:
            raise ConfigError(f"chain.u_max: input bound must be > 0, got {list(self.u_max)}")
        x0 = tuple(self.x0) if isinstance(self.x0, (list, tuple)) else None
        if x0 is None or len(x0) not in (NX, NX * n):
            raise ConfigError(f"chain.x0: expected {NX} values (every link) or {NX * n} (whole chain), got {self.x0!r}")
        x0f = _per_link("chain.x0", list(x0), len(x0))
        object.__setattr__(self, "x0", x0f * n if len(x0f) == NX else x0f)

    def as_config(self) -> dict:
        """The config table of this chain, per-link values collapsed to one where all agree.

        So a config read back with another ``n_links`` (``rdlmpc run --agents 8``) broadcasts.
        """
        out: dict = {"n_links": self.n_links}
        for name in ("J_L", "K_s", "B_L", "coupling", "uncertainty", "u_max"):
            v = getattr(self, name)
            out[name] = v[0] if len(set(v)) == 1 else list(v)
        x0 = list(self.x0)
        out["x0"] = x0[:NX] if x0 == x0[:NX] * self.n_links else x0
        return out

    # -- structure -------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return NX * self.n_links

    def neighbours(self, i: int) -> tuple[int, ...]:
        """Neighbours of link ``i`` in the chain (``i-1`` and ``i+1`` where they exist)."""
        return tuple(j for j in (i - 1, i + 1) if 0 <= j < self.n_links)

    def x0_vector(self) -> Array:
        return np.array(self.x0, dtype=float)

    # -- continuous-time matrices ---------------------------------------------
    def A_ii(self, i: int, alpha_i: float = 0.0) -> Array:
        """Continuous ``A_ii(alpha_i)`` of eq. 37."""
        J, K, Bl, d = self.J_L[i], self.K_s[i], self.B_L[i], self.uncertainty[i]
        return np.array([[0.0, 1.0 + d * alpha_i], [-K / J, -Bl / J]])

    def B_i(self, i: int) -> Array:
        return np.array([[0.0], [1.0 / self.J_L[i]]])

    def A_ij(self, i: int, j: int) -> Array:
        """Continuous coupling block (zero unless ``j`` is a neighbour of ``i``)."""
        if j not in self.neighbours(i):
            return np.zeros((NX, NX))
        return self.coupling[i] * np.array([[0.0, 0.0], [1.0, 0.0]])

    def continuous(self, alpha: Array | None = None) -> tuple[Array, Array]:
        """Whole-chain continuous ``(A(alpha), B)``, ``2N x 2N`` and ``2N x N``."""
        n = self.n_links
        alpha = np.zeros(n) if alpha is None else np.asarray(alpha, dtype=float)
        A = np.zeros((NX * n, NX * n))
        B = np.zeros((NX * n, NU * n))
        for i in range(n):
            s = slice(NX * i, NX * i + NX)
            A[s, s] = self.A_ii(i, float(alpha[i]))
            for j in self.neighbours(i):
                A[s, NX * j : NX * j + NX] = self.A_ij(i, j)
            B[s, NU * i : NU * i + NU] = self.B_i(i)
        return A, B

    def output_matrix(self) -> Array:
        """Whole-chain ``C = blockdiag(C_i)``."""
        return np.kron(np.eye(self.n_links), C_LINK)


def zoh(A: Array, B: Array, Ts: float) -> tuple[Array, Array]:
    """Exact zero-order-hold discretisation: ``Phi = e^{A Ts}``, ``Gamma = int_0^Ts e^{A s} ds B``.

    Uses the augmented exponential ``expm([[A, B], [0, 0]] Ts)`` (Van Loan), which is exact
    also for singular ``A``.
    """
    if Ts <= 0 or not np.isfinite(Ts):
        raise ConfigError(f"Ts: sample time must be a positive finite number, got {Ts!r}")
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * Ts)
    return E[:n, :n], E[:n, n:]


@dataclass(frozen=True)
class AgentModel:
    """Per-agent discrete model ``x+ = A x + B u + D z`` at one ``alpha_i``.

    ``D`` stacks one ``2 x 2`` block per neighbour, in the order of ``neighbours``.
    """

    A: Array
    B: Array
    D: Array
    C: Array
    neighbours: tuple[int, ...]


@dataclass(frozen=True)
class DiscreteChain:
    """Every discrete matrix of a chain at sample time ``Ts``.

    Attributes
    ----------
    nominal : tuple[AgentModel, ...]
        Per-agent models at ``alpha_i = 0`` (the polytope's centre; used by the DKF, eq. 25).
    vertices : tuple[tuple[AgentModel, AgentModel], ...]
        Per-agent models at ``alpha_i = -1`` and ``+1`` (2 vertices per agent).
    """

    spec: ChainSpec
    Ts: float
    nominal: tuple[AgentModel, ...] = field(repr=False)
    vertices: tuple[tuple[AgentModel, AgentModel], ...] = field(repr=False)

    def chain_vertices(self) -> list[tuple[Array, Array]]:
        """The ``2^N`` whole-chain vertices ``(Phi_l, Gamma_l)``, ``alpha`` in ``{-1, +1}^N``.

        Ordered as :func:`itertools.product` over ``(-1, +1)`` per link.
        """
        out = []
        for alpha in product((-1.0, 1.0), repeat=self.spec.n_links):
            A, B = self.spec.continuous(np.array(alpha))
            out.append(zoh(A, B, self.Ts))
        return out

    def chain_nominal(self) -> tuple[Array, Array]:
        """Whole-chain ``(Phi, Gamma)`` at ``alpha = 0`` (used by the centralized filter)."""
        A, B = self.spec.continuous()
        return zoh(A, B, self.Ts)


def agent_model(spec: ChainSpec, i: int, alpha_i: float, Ts: float) -> AgentModel:
    """ZOH of link ``i`` with ``u_i`` and the neighbour states held over the sample."""
    nbrs = spec.neighbours(i)
    inputs = np.hstack([spec.B_i(i)] + [spec.A_ij(i, j) for j in nbrs])
    Phi, G = zoh(spec.A_ii(i, alpha_i), inputs, Ts)
    return AgentModel(A=Phi, B=G[:, :NU], D=G[:, NU:], C=C_LINK.copy(), neighbours=nbrs)


def discretise(spec: ChainSpec, Ts: float = 0.1) -> DiscreteChain:
    """Build the per-agent nominal and vertex models of ``spec`` at sample time ``Ts``."""
    n = spec.n_links
    nominal = tuple(agent_model(spec, i, 0.0, Ts) for i in range(n))
    vertices = tuple((agent_model(spec, i, -1.0, Ts), agent_model(spec, i, 1.0, Ts)) for i in range(n))
    return DiscreteChain(spec=spec, Ts=float(Ts), nominal=nominal, vertices=vertices)


def true_step(spec: ChainSpec, x: Array, u: Array, alpha: Array, Ts: float) -> Array:
    """Integrate the continuous chain exactly over one sample with ``alpha`` and ``u`` held.

    This is the true plant (not the vertex approximation): ``x+ = e^{A(alpha) Ts} x + Gamma(alpha) u``.
    """
    A, B = spec.continuous(alpha)
    Phi, Gam = zoh(A, B, Ts)
    return Phi @ x + Gam @ u


# -- how good is the polytope? -------------------------------------------------
def _segment_distance(p: Array, a: Array, b: Array) -> float:
    """Frobenius distance from matrix ``p`` to the segment ``[a, b]``."""
    d = (b - a).ravel()
    t = float(np.clip(np.dot((p - a).ravel(), d) / max(np.dot(d, d), 1e-300), 0.0, 1.0))
    return float(np.linalg.norm((p - a - t * (b - a)).ravel()))


def hull_error(spec: ChainSpec, Ts: float, samples: int = 41) -> dict[str, float]:
    """Error of taking the hull of the discretised vertices as the discretised hull.

    For every link and ``samples`` values of ``alpha_i`` in ``[-1, 1]``, the distance of the
    exact per-agent ``[A B D](alpha_i)`` from the segment between its two vertex matrices,
    in Frobenius norm, absolute and relative to ``||[A B D](alpha_i)||``.

    Returns
    -------
    dict
        ``{"max_abs": ..., "max_rel": ..., "worst_alpha": ...}``.
    """
    worst = (0.0, 0.0, 0.0)
    for i in range(spec.n_links):
        lo, hi = agent_model(spec, i, -1.0, Ts), agent_model(spec, i, 1.0, Ts)
        va, vb = np.hstack([lo.A, lo.B, lo.D]), np.hstack([hi.A, hi.B, hi.D])
        for a in np.linspace(-1.0, 1.0, samples):
            m = agent_model(spec, i, float(a), Ts)
            p = np.hstack([m.A, m.B, m.D])
            err = _segment_distance(p, va, vb)
            if err > worst[0]:
                worst = (err, err / np.linalg.norm(p), float(a))
    return {"max_abs": worst[0], "max_rel": worst[1], "worst_alpha": worst[2]}


def held_input_error(spec: ChainSpec, Ts: float) -> float:
    """Largest entry of (exact chain ZOH) minus (per-agent held-neighbour ZOH), nominal ``alpha``.

    The per-agent model ignores the neighbours' motion within a sample; this measures it.
    """
    dc = discretise(spec, Ts)
    Phi, Gam = dc.chain_nominal()
    approx_phi = np.zeros_like(Phi)
    approx_gam = np.zeros_like(Gam)
    for i, m in enumerate(dc.nominal):
        s = slice(NX * i, NX * i + NX)
        approx_phi[s, s] = m.A
        approx_gam[s, NU * i : NU * i + NU] = m.B
        for b, j in enumerate(m.neighbours):
            approx_phi[s, NX * j : NX * j + NX] = m.D[:, NX * b : NX * b + NX]
    return float(max(np.abs(Phi - approx_phi).max(), np.abs(Gam - approx_gam).max()))
