"""L1 adaptive controller for one agent (Hovakimyan & Cao, piecewise-constant adaptation law).

The baseline of the paper's comparison (math notes, section 5), for any agent ``i`` of a
:class:`~rdlmpc.plant.system.System`. Each agent sees only its own state estimate
``x_i(k|k)``; everything else (its neighbours' states through the couplings, where its
polytope really is) is uncertainty the adaptive law must absorb. Written about the nominal
model, the polytope's centre ``A = mean_l A_ii^l``, ``B = B_i`` (``n_x`` states, ``m = n_u``
inputs), the true agent is::

    x' = A_m x + B (u_ad + sigma_m(t)) + B_um sigma_um(t),     u = -k_m x + u_ad,
    A_m = A - B k_m,   B_um = an orthonormal basis of range(B)^perp   (n_x x (n_x - m))

* ``sigma_m``  (``m`` entries, matched, along ``B``) and
* ``sigma_um`` (``n_x - m`` entries, unmatched, along ``B_um``)

are the coordinates of ``(A_ii(lambda) - A) x + sum_j A_ij x_j`` in the basis
``Bbar = [B, B_um]``, which is square and invertible, so ``sigma = [sigma_m, sigma_um]`` is
any disturbance on the agent. On the paper's chain (``B = [0, 1/J_L]'``, ``B_um = [1, 0]'``)
``sigma_m`` is the coupling, which enters the rate row, and ``sigma_um`` is
``delta_i alpha_i(t) x_2``, which enters the angle row.

What the law assumes, checked by :func:`design` (a :class:`ConfigError` names the agent):

* ``B`` is the same at every vertex: the input direction is known, only the state matrix
  and the couplings are uncertain (otherwise ``(B_i^l - B) u`` would be a disturbance that
  grows with the control itself);
* ``B`` has full column rank ``m``, so ``Bbar`` is invertible;
* the reference model ``A_m`` is stable (Hurwitz in continuous time, Schur in discrete
  time): the LQR of ``(A, B)`` with weights ``Q``, ``R`` exists, or the placed poles are;
* with the unmatched compensation on and an unmatched part (``m < n_x``), the DC gain
  ``H_m(0)`` below is square (``n_y = m``) and invertible.

The choice of ``B_um`` inside ``range(B)^perp`` does not matter: another orthonormal basis
is ``B_um Q`` with ``Q`` orthogonal, which turns ``sigma_hat_um`` into ``Q' sigma_hat_um``
and leaves the predictor and the control unchanged. The sign of each column is fixed (its
first clearly nonzero entry positive) so the design is reproducible.

**Continuous time** (``system.time == "continuous"``), at sample ``Ts`` (Hovakimyan & Cao
2010, piecewise-constant law):

* predictor  ``x_pred(k+1) = Phi_m x_pred(k) + Gamma_b (u_ad(k) + sigma_hat_m(k)) + Gamma_um sigma_hat_um(k)``
  with ``Phi_m = e^{A_m Ts}``, ``Gamma_b = Phi(Ts) B``, ``Gamma_um = Phi(Ts) B_um`` and
  ``Phi(Ts) = int_0^Ts e^{A_m s} ds`` (``= A_m^{-1}(e^{A_m Ts} - I)`` when ``A_m`` is invertible);
* adaptation ``sigma_hat(k) = -Bbar^{-1} Phi(Ts)^{-1} e^{A_m Ts} x_tilde(k)``, ``x_tilde = x_pred - x``.
  It picks the piecewise-constant estimate that would bring ``x_tilde`` to zero at the next
  sample if ``sigma`` were zero, so for a constant ``sigma`` it settles one sample late, at
  ``sigma_hat = Bbar^{-1} e^{A_m Ts} Bbar sigma`` with ``x_tilde = -Phi(Ts) Bbar sigma``: both
  ``O(Ts)`` away from exact, and exact as ``Ts -> 0``.

**Discrete time** (``system.time == "discrete"``: the matrices are already those at ``Ts``).
The agent is ``x(k+1) = A x + B u + Bbar sigma(k)`` and with ``u = -k_m x + u_ad``::

    x(k+1) = A_m x(k) + B (u_ad(k) + sigma_m(k)) + B_um sigma_um(k)

so the predictor is the same expression with ``A_m`` in place of ``e^{A_m Ts}`` and ``I`` in
place of ``Phi(Ts)``: ``x_pred(k+1) = A_m x_pred + B (u_ad + sigma_hat_m) + B_um sigma_hat_um``.
Subtracting, ``x_tilde(k+1) = A_m x_tilde(k) + Bbar (sigma_hat(k) - sigma(k))``, and the
adaptation ``sigma_hat(k) = -Bbar^{-1} A_m x_tilde(k)`` gives ``x_tilde(k+1) = -Bbar sigma(k)``:
``x_tilde`` is zeroed at the next sample when ``sigma = 0``, and for a constant ``sigma`` it
settles after one sample at ``x_tilde = -Bbar sigma``, ``sigma_hat = Bbar^{-1} A_m Bbar sigma``.
This is the continuous law's one-sample lag, but there is no ``Ts -> 0`` limit here: the
estimate's bias ``Bbar^{-1} (A_m - I) Bbar sigma`` is small only when ``A_m`` is near ``I`` (a
fast sample) and ``B`` is not much shorter than the unit columns of ``B_um``; what is exact is
the disturbance vector, ``-x_tilde = Bbar sigma``. ``k_m`` is the discrete LQR gain
``(R + B' P B)^{-1} B' P A`` with ``P`` from the discrete Riccati equation, or Ackermann's
formula for poles inside the unit circle. :class:`L1Design` stores ``Phi_m = A_m`` and
``Phi_Ts = I`` then, so both domains run the same step.

**Control** (both domains): ``u_ad = -C(z) [sigma_hat_m + H_m(0)^{-1} H_um(0) sigma_hat_um]``
with ``C(s) = omega_c / (s + omega_c)`` per input, discretised exactly (step invariant,
``a = e^{-omega_c Ts}``; in discrete time this is the filter whose pole maps the continuous
one at the run's ``Ts``) and read after its update, ``u_f(k) = a u_f(k-1) + (1 - a) eta(k)``,
so this tick's estimate acts at once (the strictly causal reading adds one sample of loop
delay and ~12 % cost on the paper's chain); ``u = sat(-k_m x + u_ad)`` per input with the
agent's ``u_max``, and the predictor is driven by the ``u_ad`` actually applied
(``u + k_m x``) so that saturation is not learnt as a disturbance.

``H_m(s) = c (sI - A_m)^{-1} B`` (``n_y x m``) and ``H_um(s) = c (sI - A_m)^{-1} B_um`` with
``c = C_i``, the agent's output (the chain's angle); their DC values are ``-c A_m^{-1} B``
in continuous time and ``c (I - A_m)^{-1} B`` (at ``z = 1``) in discrete time. The exact
unmatched compensation is the dynamic ``H_m(s)^{-1} H_um(s)``; its DC value is used
instead, which removes the unmatched part's steady-state effect on the output and leaves
only its transient. It can be switched off (``L1Params.compensate_unmatched``).

With the compensation on (or no unmatched part), a constant ``sigma`` and no saturation,
the predictor's output ``c x_pred`` settles at 0 (its DC input cancels through ``H_m(0)``),
so the output settles at ``y = -c x_tilde = c Phi(Ts) Bbar sigma`` (discrete: ``c Bbar sigma``):
one sample's worth of the disturbance, where the reference model alone would leave
``-c A_m^{-1} Bbar sigma`` (discrete: ``c (I - A_m)^{-1} Bbar sigma``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rdlmpc.agents.base import ControlDecision, LocalObservation, saturate
from rdlmpc.agents.l1_params import L1Params, is_number
from rdlmpc.plant.discrete import zoh
from rdlmpc.plant.system import System
from rdlmpc.plant.validate import ConfigError

Array = NDArray[np.float64]

#: Relative tolerance for "every vertex's B spans the centre's" (residual of a least-squares
#: projection of entries as given: float noise only).
B_VERTEX_RTOL = 1e-12
#: Largest condition number of a matrix the design inverts (``Phi(Ts) Bbar``, ``H_m(0)``).
COND_MAX = 1e12


def _lqr_gain(A: Array, B: Array, Q: Array, R: Array, discrete: bool) -> Array:
    """LQR gain ``k`` (``m x n``): ``R^{-1} B' P`` (continuous) or ``(R + B' P B)^{-1} B' P A`` (discrete)."""
    from scipy.linalg import solve_continuous_are, solve_discrete_are  # here: only L1's design needs scipy.linalg

    if discrete:
        P = solve_discrete_are(A, B, Q, R)
        return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    P = solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


def _ackermann_gain(A: Array, B: Array, poles: tuple[complex, ...]) -> Array:
    """Single-input pole placement ``k = e_n' Ctrb^{-1} p(A)``; handles repeated poles.

    The same formula in both time domains (``p`` is the wanted characteristic polynomial).
    """
    n = A.shape[0]
    ctrb = np.hstack([np.linalg.matrix_power(A, j) @ B for j in range(n)])
    coeffs = np.real(np.poly(np.array(poles, dtype=complex)))
    pA = sum(c * np.linalg.matrix_power(A, n - j) for j, c in enumerate(coeffs))
    e_n = np.zeros((1, n))
    e_n[0, -1] = 1.0
    return e_n @ np.linalg.solve(ctrb, pA)


def unmatched_basis(B: Array) -> Array:
    """Orthonormal basis ``B_um`` (``n x (n - m)``) of ``range(B)^perp``, signs fixed.

    ``scipy.linalg.null_space(B')``, with each column's first entry of magnitude above
    ``1e-8`` (the columns have unit norm, so this skips only rounding noise) made positive.
    For the chain's ``B = [0, b]'`` it is ``[1, 0]'``.
    """
    from scipy.linalg import null_space

    N = null_space(B.T)
    for c in range(N.shape[1]):
        lead = np.flatnonzero(np.abs(N[:, c]) > 1e-8)[0]
        if N[lead, c] < 0:
            N[:, c] = -N[:, c]
    return N + 0.0  # no negative zeros


@dataclass(frozen=True)
class L1Design:
    """The matrices of one agent's L1 controller (all derived from ``L1Params``).

    ``n = n_x`` states, ``m = n_u`` inputs; ``sigma_hat`` has ``m`` matched entries, then
    ``n - m`` unmatched ones.

    Attributes
    ----------
    k_m : ndarray, shape (m, n)
        State feedback, ``u = -k_m x + u_ad``.
    A_m : ndarray, shape (n, n)
        Reference model ``A - B k_m`` (in the system's time domain).
    B, B_um : ndarray, shape (n, m) and (n, n - m)
        Matched direction and the orthonormal basis of its complement (:func:`unmatched_basis`).
    Phi_m, Phi_Ts : ndarray, shape (n, n)
        ``e^{A_m Ts}`` and ``int_0^Ts e^{A_m s} ds`` (continuous); ``A_m`` and ``I`` (discrete).
    Gamma_b, Gamma_um : ndarray, shape (n, m) and (n, n - m)
        ``Phi_Ts B`` and ``Phi_Ts B_um``.
    adapt_gain : ndarray, shape (n, n)
        ``-Bbar^{-1} Phi_Ts^{-1} Phi_m``, so ``sigma_hat = adapt_gain @ x_tilde``.
    um_gain : ndarray, shape (m, n - m)
        ``H_m(0)^{-1} H_um(0)`` (zeros when the unmatched part is not compensated).
    filter_pole : float
        ``e^{-omega_c Ts}``, the exact discretisation of ``C(s)``.
    time : str
        ``continuous`` or ``discrete``: the system's time domain.
    """

    k_m: Array
    A_m: Array
    B: Array
    B_um: Array
    Phi_m: Array
    Phi_Ts: Array
    Gamma_b: Array
    Gamma_um: Array
    adapt_gain: Array
    um_gain: Array
    filter_pole: float
    time: str

    @property
    def Bbar(self) -> Array:
        """``[B, B_um]``, square and invertible."""
        return np.hstack([self.B, self.B_um])


def _as_system(system: object) -> System:
    """A :class:`System`, or a generator of one (``ChainSpec``: anything with ``.system()``)."""
    if not isinstance(system, System) and hasattr(system, "system"):
        system = system.system()  # type: ignore[union-attr]
    if not isinstance(system, System):
        raise ConfigError(f"system: expected a System (or a ChainSpec), got {type(system).__name__}")
    return system


def design(system: System, i: int, Ts: float, params: L1Params) -> L1Design:
    """Compute the L1 matrices of agent ``i`` of ``system`` at sample time ``Ts``.

    Long, as the design is one derivation (predictor, adaptation, filter, their checks) read in
    order against ``docs/modelling.md``; its pieces share most of their intermediate matrices.

    ``system`` may also be a generator such as ``ChainSpec`` (anything with ``.system()``).

    Raises
    ------
    ConfigError
        If ``i`` or ``Ts`` is bad, a parameter does not fit the agent, or one of the
        assumptions of the module docstring fails (the message names the agent).
    """
    system = _as_system(system)
    n_agents = system.n_agents
    if not isinstance(i, (int, np.integer)) or isinstance(i, bool) or not 0 <= i < n_agents:
        raise ConfigError(f"i: agent index must be an integer in [0, {n_agents}), got {i!r}")
    if not is_number(Ts) or isinstance(Ts, complex) or not np.isfinite(Ts) or Ts <= 0:
        raise ConfigError(f"Ts: sample time must be a positive finite number, got {Ts!r}")
    if not isinstance(params, L1Params):
        raise ConfigError(f"params: expected L1Params, got {type(params).__name__}")
    i, Ts = int(i), float(Ts)
    agent = system.agents[i]
    who = f"agent {agent.name!r}"
    n, m = agent.n_x, agent.n_u
    discrete = system.time == "discrete"

    # -- assumptions on the input direction --------------------------------------------------
    A, B, _ = system.agent_matrices(i)  # the polytope's centre; the couplings are disturbance
    rank = int(np.linalg.matrix_rank(B))
    if rank < m:
        raise ConfigError(f"l1: {who}: B has rank {rank} < n_u = {m} (L1 needs linearly independent input directions)")
    # An uncertain input *gain* is matched uncertainty: (B_l - B) u lies in range(B) and the adaptive
    # law absorbs it into sigma_m. An uncertain input *direction* is not: every vertex's B must span
    # the same space as the centre's.
    scale = max(1.0, max(float(np.abs(b).max()) for b in agent.B))
    for b in agent.B:
        resid = b - B @ np.linalg.lstsq(B, b, rcond=None)[0]
        if float(np.abs(resid).max()) > B_VERTEX_RTOL * scale:
            raise ConfigError(
                f"l1: {who}: the input directions of B differ between vertices (L1 needs a known "
                "input direction; an uncertain gain along it is fine)"
            )
    B_um = unmatched_basis(B)
    Bbar = np.hstack([B, B_um])

    # -- reference model ----------------------------------------------------------------------
    if params.q_weights is not None and len(params.q_weights) != n:
        raise ConfigError(f"l1.q_weights: expected n_x = {n} values for {who}, got {len(params.q_weights)}")
    if params.poles is None:
        Q = agent.M if params.q_weights is None else np.diag(params.q_weights)
        R = agent.R if params.r_weight is None else params.r_weight * np.eye(m)
        try:
            k = _lqr_gain(A, B, Q, R, discrete)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ConfigError(
                f"l1: {who}: no LQR reference model (is (A, B) stabilisable and (A, Q) "
                f"detectable?): {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
            ) from None
        which = "l1.q_weights" if params.q_weights is not None else "l1"
    else:
        if m != 1:
            raise ConfigError(
                f"l1.poles: {who} has n_u = {m} inputs; pole placement (Ackermann) needs "
                f"a single input (leave l1.poles unset to use the LQR)"
            )
        if len(params.poles) != n:
            raise ConfigError(f"l1.poles: expected n_x = {n} poles for {who}, got {len(params.poles)}")
        pc = np.array(params.poles, dtype=complex)
        if discrete and np.max(np.abs(pc)) >= 1:
            raise ConfigError(
                f"l1.poles: {who} is discrete-time; poles must lie inside the unit circle, got {list(params.poles)}"
            )
        if not discrete and np.max(pc.real) >= 0:
            raise ConfigError(f"l1.poles: poles must be finite with negative real parts, got {list(params.poles)}")
        ctrb = np.hstack([np.linalg.matrix_power(A, j) @ B for j in range(n)])
        if np.linalg.cond(ctrb) > COND_MAX:
            raise ConfigError(f"l1.poles: {who}: (A, B) is not controllable, so its poles cannot be placed")
        k = _ackermann_gain(A, B, params.poles)
        which = "l1.poles"
    A_m = A - B @ k
    eig = np.linalg.eigvals(A_m)
    if discrete and np.max(np.abs(eig)) >= 1:
        raise ConfigError(f"{which}: {who}: the reference model A_m is not Schur (eigenvalues {eig})")
    if not discrete and np.max(eig.real) >= 0:
        raise ConfigError(f"{which}: {who}: the reference model A_m is not Hurwitz (eigenvalues {eig})")

    # -- predictor and adaptation ---------------------------------------------------------------
    if discrete:
        Phi_m, Phi_Ts = A_m.copy(), np.eye(n)
    else:
        # Van Loan's augmented exponential gives e^{A_m Ts} and its integral exactly, singular A_m or not
        Phi_m, Phi_Ts = zoh(A_m, np.eye(n), Ts)
    # Phi(Ts) is singular only if A_m has eigenvalues at 2 pi j n / Ts; check before inverting
    if np.linalg.cond(Phi_Ts @ Bbar) > COND_MAX:
        raise ConfigError(f"Ts: {who}: Phi(Ts) Bbar is singular at Ts = {Ts} (a pathological sample time for A_m)")
    adapt_gain = -np.linalg.solve(Phi_Ts @ Bbar, Phi_m)

    # -- unmatched DC compensation -------------------------------------------------------------
    um_gain = np.zeros((m, n - m))
    if params.compensate_unmatched and n > m:
        c = agent.C
        # DC gains H(0) = c (0 I - A_m)^{-1} b, or c (I - A_m)^{-1} b at z = 1; A_m is stable, so invertible
        Adc = np.eye(n) - A_m if discrete else -A_m
        H_m0 = c @ np.linalg.solve(Adc, B)
        H_um0 = c @ np.linalg.solve(Adc, B_um)
        if H_m0.shape[0] != m:
            raise ConfigError(
                f"l1: {who}: unmatched compensation needs a square DC gain H_m(0), but n_y = "
                f"{H_m0.shape[0]} outputs != n_u = {m} inputs; set l1.compensate_unmatched = false"
            )
        if np.linalg.cond(H_m0) > COND_MAX:
            raise ConfigError(
                f"l1: {who}: unmatched compensation needs an invertible DC gain H_m(0), but it is "
                f"singular (cond {np.linalg.cond(H_m0):.3g}); set l1.compensate_unmatched = false"
            )
        um_gain = np.linalg.solve(H_m0, H_um0)

    return L1Design(
        k_m=k,
        A_m=A_m,
        B=B,
        B_um=B_um,
        Phi_m=Phi_m,
        Phi_Ts=Phi_Ts,
        Gamma_b=Phi_Ts @ B,
        Gamma_um=Phi_Ts @ B_um,
        adapt_gain=adapt_gain,
        um_gain=um_gain,
        filter_pole=float(np.exp(-params.omega_c * Ts)),
        time=system.time,
    )


class L1AdaptiveController:
    """L1 adaptive controller of agent ``i`` (a :class:`~rdlmpc.agents.base.LinkController`).

    Uses only ``obs.x_hat``; the neighbours' states are never read.

    Parameters
    ----------
    system : System
        The system (for agent ``i``'s nominal model, output, weights and ``u_max``); a
        ``ChainSpec`` (anything with ``.system()``) is converted.
    i : int
        Agent index.
    Ts : float
        Sample time (s); also the adaptation sample.
    params : L1Params
        Design parameters.
    """

    def __init__(self, system: System, i: int, Ts: float, params: L1Params) -> None:
        if not isinstance(params, L1Params):
            raise ConfigError(f"params: expected L1Params, got {type(params).__name__}")
        self.system = _as_system(system)
        self.design = design(self.system, i, Ts, params)  # validates i and Ts
        self.i = int(i)
        self.Ts = float(Ts)
        self.params = params
        agent = self.system.agents[self.i]
        self.n_x, self.n_u = agent.n_x, agent.n_u
        self.u_max = np.array(agent.u_max, dtype=float)
        self.reset()

    def reset(self) -> None:
        """Forget the predictor, the estimate and the filter state."""
        self.x_pred: Array | None = None  # set to the first estimate, so x_tilde(0) = 0
        self.sigma_hat = np.zeros(self.n_x)  # [sigma_m (n_u), sigma_um (n_x - n_u)]
        self.x_tilde = np.zeros(self.n_x)
        self.u_filt = np.zeros(self.n_u)  # output of C(z), one per input

    def step(self, obs: LocalObservation) -> ControlDecision:
        """Adapt, filter and return the saturated input for tick ``obs.k``."""
        d, m = self.design, self.n_u
        x = np.asarray(obs.x_hat, dtype=float).reshape(-1)
        if x.shape != (self.n_x,):
            raise ValueError(f"obs.x_hat: expected shape ({self.n_x},), got {np.shape(obs.x_hat)}")
        if self.x_pred is None:
            self.x_pred = x.copy()
        self.x_tilde = self.x_pred - x
        self.sigma_hat = d.adapt_gain @ self.x_tilde
        sigma_m, sigma_um = self.sigma_hat[:m], self.sigma_hat[m:]
        eta = sigma_m + d.um_gain @ sigma_um
        # exact discretisation of C(s) with eta held over the sample; the output is taken
        # after the update so that this tick's estimate already acts (no extra delay)
        self.u_filt = d.filter_pole * self.u_filt + (1.0 - d.filter_pole) * eta
        kx = d.k_m @ x
        u = saturate(-kx - self.u_filt, self.u_max)
        # the predictor must see the input actually applied, or saturation would be learnt as sigma
        u_ad = u + kx
        self.x_pred = d.Phi_m @ self.x_pred + d.Gamma_b @ (u_ad + sigma_m) + d.Gamma_um @ sigma_um
        return ControlDecision(u=u, certificate=None, plan=np.zeros((0, self.n_x)))
