"""A system in discrete time at the run's sample time ``Ts``: the per-agent models every method uses.

A system given in discrete time keeps its matrices; one given in continuous time is discretised exactly by
zero-order hold (:func:`zoh`), each agent's neighbours' states held over a sample like inputs.
:func:`discretise` gives every agent's model at the polytope's centre and at each of its vertices
(:class:`DiscreteSystem`), :func:`agent_model` one agent's at any convex weights.

Pure code: numpy and scipy only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import product

import numpy as np

from .system import System
from .validate import Array, ConfigError, frozen


def _check_sample_time(Ts: float) -> None:
    if not isinstance(Ts, (int, float)) or isinstance(Ts, bool) or not Ts > 0 or not np.isfinite(Ts):
        raise ConfigError(f"Ts: sample time must be a positive finite number, got {Ts!r}")


def zoh(A: Array, B: Array, Ts: float) -> tuple[Array, Array]:
    """Exact zero-order-hold discretisation: ``Phi = e^{A Ts}``, ``Gamma = int_0^Ts e^{A s} ds B``.

    Uses the augmented exponential ``expm([[A, B], [0, 0]] Ts)`` (Van Loan), which is exact
    also for singular ``A``.
    """
    _check_sample_time(Ts)
    from scipy.linalg import expm  # here: a discrete system's processes (most runs) never import scipy.linalg

    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * Ts)
    return E[:n, :n], E[:n, n:]


@dataclass(frozen=True)
class AgentModel:
    """Per-agent discrete model ``x+ = A x + B u + D z``, ``y = C x``, at one vertex (or the centre).

    ``D`` stacks one ``(n_x, n_x[j])`` block per neighbour ``j``, in the order of ``neighbours``.
    """

    A: Array
    B: Array
    D: Array
    C: Array
    neighbours: tuple[int, ...]
    #: ``n_x`` of each neighbour, in neighbour order: the column widths of ``D``.
    neighbour_dims: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not self.neighbour_dims and self.neighbours:
            # every neighbour as wide as this agent: the chain's case, and older callers
            n = self.A.shape[0]
            object.__setattr__(self, "neighbour_dims", tuple(n for _ in self.neighbours))

    def D_block(self, b: int) -> Array:
        """The columns of ``D`` for neighbour number ``b`` (``A_ij``)."""
        at = sum(self.neighbour_dims[:b])
        return self.D[:, at : at + self.neighbour_dims[b]]


@dataclass(frozen=True)
class DiscreteSystem:
    """Every discrete matrix of a system at sample time ``Ts``.

    Attributes
    ----------
    nominal : tuple[AgentModel, ...]
        Per-agent models at the polytope's centre (the mean of the vertices in the system's own
        time domain, then discretised): what the DKF (eq. 25) and D-MPC use.
    vertices : tuple[tuple[AgentModel, ...], ...]
        Per-agent models at each of its vertices (``L_i`` per agent).
    """

    system: System
    Ts: float
    nominal: tuple[AgentModel, ...] = field(repr=False)
    vertices: tuple[tuple[AgentModel, ...], ...] = field(repr=False)

    def whole_vertices(self) -> list[tuple[Array, Array]]:
        """The whole system's vertices ``(Phi_l, Gamma_l)``: every combination of the agents' vertices.

        Ordered as :func:`itertools.product` over each agent's vertex index (agent 0 slowest).
        In continuous time each is the exact ZOH of the whole system at that vertex.
        """
        out = []
        for v in product(*(range(a.n_vertices) for a in self.system.agents)):
            A, B = self.system.whole(vertex=v)
            out.append(zoh(A, B, self.Ts) if self.system.time == "continuous" else (A, B))
        return out

    def whole_nominal(self) -> tuple[Array, Array]:
        """Whole-system ``(Phi, Gamma)`` at the polytope's centre (the centralized filter's model)."""
        A, B = self.system.whole()
        return zoh(A, B, self.Ts) if self.system.time == "continuous" else (A, B)

    def whole_at(self, weights: Array) -> tuple[Array, Array]:
        """Whole-system ``(Phi, Gamma)`` at convex ``weights``: exact ZOH in continuous time (the true plant)."""
        A, B = self.system.whole(weights=weights)
        return zoh(A, B, self.Ts) if self.system.time == "continuous" else (A, B)


def agent_model(system: System, i: int, Ts: float, lam: Array | None = None) -> AgentModel:
    """Agent ``i``'s discrete model at weights ``lam`` (default: the centre).

    In continuous time: ZOH of ``(A_ii, [B_i, A_ij ...])``, the neighbours' states held over
    the sample like inputs. In discrete time the matrices as given.
    """
    a = system.agents[i]
    A, B, D = system.agent_matrices(i, lam)
    if system.time == "continuous":
        A, G = zoh(A, np.hstack([B, D]), Ts)
        B, D = G[:, : a.n_u], G[:, a.n_u :]
    nbrs = system.neighbours(i)
    return AgentModel(
        A=frozen(A),
        B=frozen(B),
        D=frozen(D),
        C=a.C,
        neighbours=nbrs,
        neighbour_dims=tuple(system.agents[j].n_x for j in nbrs),
    )


def discretise(system: System, Ts: float = 0.1) -> DiscreteSystem:
    """Build the per-agent nominal and vertex models of ``system`` at sample time ``Ts``."""
    if hasattr(system, "system") and not isinstance(system, System):  # a generator such as ChainSpec
        system = system.system()
    _check_sample_time(Ts)
    nominal, vertices = [], []
    for i, a in enumerate(system.agents):
        nominal.append(agent_model(system, i, Ts))
        verts = []
        for l in range(a.n_vertices):
            lam = np.zeros(a.n_vertices)
            lam[l] = 1.0
            verts.append(agent_model(system, i, Ts, lam))
        vertices.append(tuple(verts))
    return DiscreteSystem(system=system, Ts=float(Ts), nominal=tuple(nominal), vertices=tuple(vertices))
