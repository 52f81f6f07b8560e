"""What every controller takes and returns: one interface for RD-LMPC and the baselines.

A *link controller* (RD-LMPC, D-MPC, L1) runs inside one agent and sees only local data:
its own filtered estimate and what its neighbours sent. The *central controller* (C-MPC)
sees the whole chain's estimate. Both return a :class:`ControlDecision` whose input is
already saturated to the bound, and, for the LMI controllers, a :class:`LMICertificate`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: Solve paths for the cvxpy problems: ``fast`` (Clarabel called directly) or ``cvxpy``.
BACKENDS = ("fast", "cvxpy")

#: LMICertificate status values.
STATUS_OPTIMAL = "optimal"  #: solved, and every LMI block checked by its eigenvalues
STATUS_FALLBACK = "fallback"  #: solve failed or did not check out; last certified gains used
STATUS_NONE = "none"  #: no certified gains exist yet (first step failed): u = 0
STATUS_REUSED = "reused"  #: an earlier solution, re-checked by its eigenvalues at this step's data
#: Statuses whose gains satisfy eq. 20 at this step's data (what replay re-checks).
CERTIFIED_STATUSES = (STATUS_OPTIMAL, STATUS_REUSED)


@dataclass(frozen=True)
class LMICertificate:
    """What one LMI solve proved, checked at the returned values.

    The controller's side of a certificate; on the wire it is the
    :class:`rdlmpc.protocol.messages.Certificate` message, which adds the run, the tick, the link
    and the step's timing (built in one place, ``agents.node.certificate_message``).

    Attributes
    ----------
    gamma : float
        Upper bound ``gamma`` on the worst-case infinite-horizon cost (eq. 18), in the
        original (unnormalised) coordinates.
    Q, F, K : ndarray
        Ellipsoid matrix ``Q`` (``{x : x' Q^-1 x <= 1}``), feedback ``F = Y Q^-1`` and
        interaction feed-forward ``K`` (``u = F x + K z``, eq. 9). ``K`` is ``(m, 0)`` for C-MPC.
    alpha, beta : float
        The S-procedure multiplier and the bound on ``||z||^2`` used (eq. 20); 0 for C-MPC.
    status : str
        ``optimal``, ``reused``, ``fallback`` or ``none``.
    fallback : bool
        True when the applied gains are not this step's solution.
    solver_status : str
        What the solver said (e.g. ``optimal``, ``optimal_inaccurate``, ``infeasible``).
    lmi_min_eig : tuple of float
        Smallest eigenvalue of each LMI block evaluated with numpy at the returned values
        (normalised coordinates), in the order of :attr:`lmi_names`.
    lmi_names : tuple of str
        Names of those blocks.
    solve_time : float
        Solver-reported time in seconds (LMI plus QP when there is one).
    detail : str
        Why a fallback happened, or ``""``.
    applied : str
        Which input was applied: ``qp`` (the QP's first input, passed the check of (*)), ``law``
        (``u = F x + K z`` at the estimates) or ``none`` (no certified gains: ``u = 0``); ``""`` for C-MPC.
    margin : float
        Margin of (*) at the applied input, ``-max_l max_{||z||^2 <= beta} g_l(z)`` in units of ``V``
        (:mod:`~rdlmpc.agents.certify`); ``>= 0`` when the applied input is certified. NaN when not evaluated.
    x_hat, z_hat : ndarray
        The estimates ``x(k|k)`` and ``z(k|k)`` the certificate is about (for the offline re-check).
    chi2 : float
        The chi-square quantile of the estimation-error ellipsoids in the certificate (0: not included).
    z_radius : float
        Radius ``r_z`` of the neighbours' estimation-error ball ``||z - z_hat|| <= r_z`` (0: not included); with
        ``rd_lmpc.certify_ball = "error"`` :attr:`margin` is computed on that ball instead of the beta-ball.
    error_shape : ndarray, shape (n_x, n_x)
        ``E`` of the estimation-error set ``{x_hat + E w : ||w|| <= 1}`` the certified set contains (eq. 20's
        containment block); zeros: the estimate only. Empty ``(0, 0)``: not recorded.
    containment_multiplier : float
        The S-procedure multiplier ``lambda`` of that block at the certified solution (with ``error_shape``,
        what re-checks the containment exactly).
    ball : str
        The set of ``z`` :attr:`margin` is over: ``beta`` (every ``||z||^2 <= beta``) or ``error`` (every
        ``||z - z_hat|| <= z_radius``, ``rd_lmpc.certify_ball``); what replay re-checks the applied input on.
    """

    gamma: float
    Q: Array
    F: Array
    K: Array
    alpha: float
    beta: float
    status: str
    fallback: bool
    solver_status: str
    lmi_min_eig: tuple[float, ...]
    lmi_names: tuple[str, ...]
    solve_time: float
    detail: str = ""
    applied: str = ""
    margin: float = float("nan")
    x_hat: Array = field(default_factory=lambda: np.zeros(0))
    z_hat: Array = field(default_factory=lambda: np.zeros(0))
    chi2: float = 0.0
    z_radius: float = 0.0
    error_shape: Array = field(default_factory=lambda: np.zeros((0, 0)))
    containment_multiplier: float = 0.0
    ball: str = "beta"

    @property
    def P(self) -> Array:
        """Lyapunov matrix ``P = gamma Q^-1``."""
        return self.gamma * np.linalg.inv(self.Q)


@dataclass(frozen=True)
class LocalObservation:
    """Everything a link controller may use at tick ``k``.

    Attributes
    ----------
    k : int
        Tick.
    x_hat : ndarray, shape (n_x,)
        Own filtered estimate ``x_i(k|k)``.
    z_hat : ndarray, shape (sum of the neighbours' n_x,)
        Neighbours' filtered estimates stacked in neighbour order (eq. 5).
    neighbour_plans : tuple of ndarray
        Per neighbour ``j``, its predicted states ``x_j(k+1 .. k+H | k-1)`` from its previous step,
        shape ``(H, n_x[j])``; ``(0, n_x[j])`` when it sent none.
    neighbour_q_lmax : tuple of float
        Per neighbour, ``lambda_max(Q_j)`` of its last certificate (NaN when unknown).
    x_cov : ndarray, shape (n_x, n_x) or (0, 0)
        Covariance of the error of ``x_hat`` (the DKF's ``Sigma_i(k|k)``); ``(0, 0)``: not known (zero).
    z_cov : tuple of ndarray
        Per neighbour, the covariance of the error of its block of ``z_hat``; empty: not known (zero).
    x_set : ndarray, shape (n_x, n_x) or (0, 0)
        Shape ``Pi_i(k|k)`` of the ellipsoid ``{Pi^1/2 w : ||w|| <= 1}`` holding the model-error part of
        ``x_hat``'s error (:mod:`~rdlmpc.agents.modelerror`); ``(0, 0)`` or zeros: none.
    z_set : tuple of ndarray
        Per neighbour, the same shape ``Pi_j(k|k)`` for its block of ``z_hat``; empty: none.
    """

    k: int
    x_hat: Array
    z_hat: Array
    neighbour_plans: tuple[Array, ...] = ()
    neighbour_q_lmax: tuple[float, ...] = ()
    x_cov: Array = field(default_factory=lambda: np.zeros((0, 0)))
    z_cov: tuple[Array, ...] = ()
    x_set: Array = field(default_factory=lambda: np.zeros((0, 0)))
    z_set: tuple[Array, ...] = ()


@dataclass(frozen=True)
class ControlDecision:
    """A controller's output for one tick.

    Attributes
    ----------
    u : ndarray, shape (m,)
        Applied input, saturated to ``|u| <= u_max``.
    certificate : LMICertificate or None
        For the LMI controllers.
    plan : ndarray, shape (H, n_x)
        Own predicted states ``x(k+1 .. k+H | k)`` for the neighbours; ``(0, n_x)`` if none
        (the default, ``(0, 0)``, is read as "no plan" by every receiver).
    qp_status : str
        Status of the finite-horizon QP, or ``""`` when there is none.
    u_plan : ndarray, shape (H, m)
        Planned inputs ``u(k+1 .. k+H | k)``, saturated: what the plant applies while this
        controller's next inputs miss their deadline (packetized predictive control,
        :mod:`~rdlmpc.plant.policy`); ``(0, m)`` or the default ``(0, 0)``: none.
    """

    u: Array
    certificate: LMICertificate | None = None
    plan: Array = field(default_factory=lambda: np.zeros((0, 0)))
    qp_status: str = ""
    u_plan: Array = field(default_factory=lambda: np.zeros((0, 0)))


def law_plan(cert: LMICertificate, x_plan: Array, z_plan: Array, u_max: Array) -> Array:
    """The certified law ``u = F x + K z`` rolled out on a predicted trajectory, saturated.

    ``x_plan[n] = x(k+1+n | k)`` and ``z_plan[n] = z(k+1+n)``, ``n < H``: the input plan of a
    controller that has a certificate but no finite-horizon inputs of its own (packetized
    predictive control, :mod:`~rdlmpc.plant.policy`). Non-finite gains give a non-finite plan,
    which :func:`input_plan` drops.
    """
    H = min(len(x_plan), len(z_plan))
    F, K = np.asarray(cert.F), np.asarray(cert.K)
    u = np.asarray(x_plan[:H], dtype=float) @ F.T  # every row at once: one product, not H of them
    if K.size:
        u = u + np.asarray(z_plan[:H], dtype=float) @ K.T
    return saturate(u.reshape(H, F.shape[0]), u_max)


def input_plan(d: ControlDecision, m: int, cols: slice | None = None) -> Array:
    """``d.u_plan`` (its columns ``cols``) as an ``(H, m)`` array of finite values; ``(0, m)`` if none.

    A plan with a non-finite value or of another width is dropped whole (the plant then
    holds), never sent.
    """
    p = np.asarray(d.u_plan, dtype=float)
    if p.ndim != 2 or p.shape[0] == 0:
        return np.zeros((0, m))
    if cols is not None:
        p = p[:, cols]
    if p.shape[1] != m or not np.all(np.isfinite(p)):
        return np.zeros((0, m))
    return p


class LinkController(Protocol):
    """A controller inside one agent (RD-LMPC, D-MPC, L1 adaptive)."""

    def step(self, obs: LocalObservation) -> ControlDecision:
        """Compute the input for tick ``obs.k``."""
        ...


def saturate(u: Array, u_max: Array) -> Array:
    """Clip ``u`` to ``[-u_max, u_max]``; NaN becomes 0 so a bad solve never reaches the plant."""
    u = np.where(np.isfinite(u), u, 0.0)
    return np.minimum(np.maximum(u, -u_max), u_max)  # np.clip's values, without its dispatch cost


def predict_neighbours(obs: LocalObservation, H: int, dims: tuple[int, ...]) -> Array:
    """Neighbour states ``z(k+n)``, ``n < H``, stacked: shape ``(H, p)``, ``p = sum(dims)``.

    ``dims`` are the neighbours' ``n_x`` in neighbour order (``AgentModel.neighbour_dims``).

    ``n = 0`` is the neighbours' filtered estimate (the freshest data); after that each
    neighbour's last plan (``plan[n]`` is ``x_j(k+n | k-1)``), its last entry held past its
    end; a neighbour without a plan is held at its estimate.
    """
    z = np.empty((H, np.size(obs.z_hat)))
    z[:] = np.asarray(obs.z_hat, dtype=float)  # np.tile's values, without its reshaping layers
    at = 0
    for b, plan in enumerate(obs.neighbour_plans):
        plan = np.asarray(plan, dtype=float)
        cols = slice(at, at + dims[b])
        at += dims[b]
        if plan.ndim != 2 or plan.shape[1] != dims[b]:
            continue  # no plan (or not one of this neighbour's size): held at its estimate
        end = min(H, plan.shape[0])
        if end > 1:
            z[1:end, cols] = plan[1:end]
        if 0 < plan.shape[0] < H:
            z[plan.shape[0]:, cols] = plan[-1]
    return z
