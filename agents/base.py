"""What every controller takes and returns: one interface for RD-LMPC and the baselines.

A *link controller* (RD-LMPC, D-MPC, L1) runs inside one agent and sees only local data:
its own filtered estimate and what its neighbours sent. The *central controller* (C-MPC)
sees the whole chain's estimate. Both return a :class:`ControlDecision` whose input is
already saturated to the bound, and, for the LMI controllers, a :class:`LMICertificate`.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields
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


#: :class:`LMICertificate`'s two rates: the fields that change only when eq. 20 is solved again (the wire
#: ``Certificate``, published when they change) and those of each decision (on the tick's ``Control``); and
#: the solver's own field, never sent.
RATE_SOLVE, RATE_TICK, RATE_SOLVER = "solve", "tick", "solver"


def _doc(text: str, rate: str = RATE_TICK, **default) -> object:
    """A certificate field, its one line of documentation (the wire messages' JSON Schemas use it too) and its
    rate (which wire message carries it)."""
    return field(metadata={"doc": text, "rate": rate}, **default)


@dataclass(frozen=True)
class LMICertificate:
    """What one LMI solve proved, checked at the returned values, and the input it certifies.

    The one type of a certificate, from the solver to the wire, the recorder and replay: a solve or
    re-check of eq. 20 returns it (:class:`~rdlmpc.agents.lmi.AgentLMI`; status ``optimal`` or
    ``reused`` when its eigenvalues certify, else ``none``), the controller returns it with the tick's
    input check, and the wire messages are its fields by rate (named, documented and ordered as here):
    those of rate ``solve`` are the :class:`rdlmpc.protocol.messages.Certificate`, sent when they
    change, those of rate ``tick`` ride on each tick's :class:`~rdlmpc.protocol.messages.Control`
    (``Certificate.joined(control)`` gives it back). Each field's meaning is its ``doc`` metadata
    (``dataclasses.fields``), shown in the messages' JSON Schemas. ``gamma``, ``Q``, ``F``, ``K``,
    ``alpha`` and ``beta`` are in the original (unnormalised) coordinates; NaN only with status
    ``none``.
    """

    gamma: float = _doc(
        "LMI objective gamma: an upper bound on the worst-case infinite-horizon cost (eq. 18)", RATE_SOLVE
    )
    Q: Array = _doc("Q of the certified set {x : x' Q^-1 x <= 1}, shape (n, n)", RATE_SOLVE)
    F: Array = _doc("feedback gain F = Y Q^-1 of u = F x + K z (eq. 9), shape (m, n)", RATE_SOLVE)
    K: Array = _doc("interaction feed-forward gain K, shape (m, p); (m, 0) for C-MPC", RATE_SOLVE)
    alpha: float = _doc("S-procedure multiplier alpha of eq. 20 (0 for C-MPC; NaN: no solution, status 'none')")
    beta: float = _doc("bound beta on ||z||^2 used in eq. 20 (0 for C-MPC; NaN: no solution, status 'none')")
    status: str = _doc(
        "certificate status: 'optimal', 'reused' (re-checked at this step's data), 'fallback' "
        "(last certified gains) or 'none' (no certificate: u = 0)"
    )
    fallback: bool = _doc("the applied gains are not this step's solution")
    solver_status: str = _doc("what the solver said, e.g. 'optimal', 'optimal_inaccurate', 'infeasible'")
    lmi_min_eig: tuple[float, ...] = _doc(
        "smallest eigenvalue of each LMI block at the returned values (normalised coordinates), in the order of "
        "lmi_names (NaN: not solved)"
    )
    lmi_names: tuple[str, ...] = _doc("name of each LMI block", RATE_SOLVE)
    solve_time: float = _doc("solver time [s] (the LMI plus the QP when there is one)")
    detail: str = _doc("why a fallback happened, or free text; '' if nothing to say", default="")
    applied: str = _doc(
        "input applied: 'qp' (the QP's first input, passed the check of (*)), 'law' "
        "(u = F x + K z), 'none' (u = 0); '' for C-MPC",
        default="",
    )
    margin: float = _doc(
        "margin of inequality (*) at the applied input, worst vertex and every z of the ball "
        "`ball` (units of V = x'Px, agents/certify.py; >= 0: certified; NaN: not evaluated)",
        default=float("nan"),
    )
    x_hat: Array = _doc(
        "estimate x(k|k) the certificate is about, shape (n,) (NaN: not known)", default_factory=lambda: np.zeros(0)
    )
    z_hat: Array = _doc("neighbours' estimates z(k|k) used, stacked, shape (p,)", default_factory=lambda: np.zeros(0))
    chi2: float = _doc(
        "chi-square quantile of the own estimation-error ellipsoid inside the certified set (0: the estimate only)",
        default=0.0,
    )
    error_shape: Array = _doc(
        "E of the estimation-error set {x_hat + E w : ||w|| <= 1} the certified set contains (eq. 20's containment "
        "block; noise and model error, docs/modelling.md), shape (n, n); zeros: the estimate only; NaN: not recorded",
        default_factory=lambda: np.zeros((0, 0)),
    )
    containment_multiplier: float = _doc(
        "S-procedure multiplier lambda of the containment block of eq. 20 at the "
        "certified solution (NaN: not recorded)",
        RATE_SOLVE,
        default=0.0,
    )
    z_radius: float = _doc(
        "radius r_z of the neighbours' estimation-error ball ||z - z_hat|| <= r_z (0: not included)", default=0.0
    )
    ball: str = _doc(
        "the set of z the margin of (*) is over: 'beta' (||z||^2 <= beta) or 'error' "
        "(||z - z_hat|| <= z_radius, rd_lmpc.certify_ball)",
        default="beta",
    )
    #: The solver's variable ``Y = F Q`` (original coordinates), kept for the controller's re-checks of its own
    #: solution (:meth:`~rdlmpc.agents.lmi.AgentLMI.recheck`, whose blocks are written in ``Y``). Not sent: the
    #: certificate is ``F``; a certificate read from a recording has none.
    Y: Array = field(
        default_factory=lambda: np.zeros((0, 0)), metadata={"doc": "Y = F Q (not sent)", "rate": RATE_SOLVER}
    )

    @property
    def ok(self) -> bool:
        """Whether these gains satisfy eq. 20 at the data they were checked at (status ``optimal`` or ``reused``):
        what a solve or re-check of :class:`~rdlmpc.agents.lmi.AgentLMI` proved by its eigenvalues."""
        return self.status in CERTIFIED_STATUSES

    @property
    def P(self) -> Array:
        """Lyapunov matrix ``P = gamma Q^-1``."""
        return self.gamma * np.linalg.inv(self.Q)

    def uncertified(self, why: str) -> LMICertificate:
        """This certificate as status ``none``: NaN gains, nothing certified, the same shapes, names and
        ball, and ``why`` as its detail (for a certificate whose values cannot go on the wire)."""
        n, m, p = self.Q.shape[0], self.F.shape[0], self.K.shape[1]
        nan = float("nan")
        return LMICertificate(
            gamma=nan,
            Q=np.full((n, n), nan),
            F=np.full((m, n), nan),
            K=np.full((m, p), nan),
            alpha=nan,
            beta=nan,
            status=STATUS_NONE,
            fallback=True,
            solver_status=str(self.solver_status),
            lmi_min_eig=(nan,) * len(self.lmi_names),
            lmi_names=tuple(self.lmi_names),
            solve_time=_time(self.solve_time),
            detail=why,
            applied=self.applied,
            margin=nan,
            x_hat=np.full(n, nan),
            z_hat=np.zeros(p),
            chi2=_time(self.chi2),
            error_shape=np.full((n, n), nan),
            containment_multiplier=nan,
            ball=self.ball,
            Y=np.full((m, n), nan),
        )


def frozen_maker(cls: type) -> object:
    """``cls(**values)`` for a frozen dataclass without ``__post_init__``: the same object, made without the
    dataclass's ``__init__``, which sets each field through ``object.__setattr__`` (the step makes a certificate,
    an observation and decisions per step; ``docs/performance.md``). The same fields are required and the same
    are rejected (anything else goes to the constructor, which raises what it raises). The defaults are each
    optional field's default, the default factories' zero-size arrays made once (they hold no entry, so sharing
    them shares nothing)."""
    fs = fields(cls)
    if hasattr(cls, "__post_init__") or not cls.__dataclass_params__.frozen:  # its __init__ does more than set
        raise TypeError(f"frozen_maker: {cls.__name__} is not a frozen dataclass without __post_init__")
    if any(f.default_factory is not MISSING and np.size(f.default_factory()) for f in fs):
        raise TypeError(f"frozen_maker: {cls.__name__} has a default factory whose value holds entries")
    defaults = {
        f.name: f.default if f.default is not MISSING else f.default_factory()
        for f in fs
        if f.default is not MISSING or f.default_factory is not MISSING
    }
    names = frozenset(f.name for f in fs)
    required = names - defaults.keys()
    new = object.__new__

    def make(**values):
        keys = values.keys()
        if not (required <= keys <= names):
            return cls(**values)  # raises what the constructor raises
        obj = new(cls)
        d = obj.__dict__
        d.update(defaults)
        d.update(values)
        return obj

    make.__doc__ = f"``{cls.__name__}(**values)`` without its ``__init__`` (:func:`frozen_maker`)."
    return make


certificate = frozen_maker(LMICertificate)


def _time(v: float) -> float:
    """``v`` if it is a finite number >= 0 (a time, a quantile), else 0."""
    return float(v) if np.isfinite(v) and v >= 0 else 0.0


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
    solve_budget : float or None
        Seconds of solver time (as the solver reports it) the controller may spend beyond its first solve of the
        tick, on solves that only may help (RD-LMPC: eq. 20's alpha grid and its K = 0 re-solve); None: no limit
        (lockstep, the reference loop). In real time the node sets it from the tick's deadline, so that a tick
        whose data leave eq. 20 infeasible falls back to the certified gains in force in time, instead of
        trying every grid point for seconds.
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
    solve_budget: float | None = None


local_observation = frozen_maker(LocalObservation)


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


control_decision = frozen_maker(ControlDecision)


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


_isfinite = np.isfinite
try:  # np.count_nonzero without its Python layer (numeric.py calls this one when axis is None)
    from numpy._core.multiarray import count_nonzero as _count
except ImportError:  # pragma: no cover - another numpy layout
    _count = np.count_nonzero


def all_finite(a: np.ndarray) -> bool:
    """``np.all(np.isfinite(a))`` of an array, without ``np.all``'s and ``ndarray.all``'s Python layers (the step
    asks it of arrays of 2 to 40 numbers, where those layers cost more than the test)."""
    return _count(_isfinite(a)) == a.size


def any_nonzero(a: np.ndarray) -> bool:
    """``bool(np.any(a))`` of an array (NaN counts, as there), without its Python layers."""
    return _count(a) > 0


def saturate(u: Array, u_max: Array) -> Array:
    """Clip ``u`` to ``[-u_max, u_max]``; NaN becomes 0 so a bad solve never reaches the plant."""
    u = np.asarray(u, dtype=float)
    if not all_finite(u):  # np.where's copy only when there is something to replace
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
            z[plan.shape[0] :, cols] = plan[-1]
    return z
