"""RD-LMPC's tuning, :class:`RDLMPCParams`: the ``[rd_lmpc]`` table of the configuration.

Owned by the controller (:mod:`~rdlmpc.agents.rdlmpc`, whose module docstring the fields' "module
docstring" means), kept apart from it so that the configuration reads and checks these values
without importing the controller and its solvers. Only the dataclass and its checks live here.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..plant.validate import ConfigError, integer
from .base import BACKENDS

BETA_RULES = ("predicted", "ellipsoid")
#: ``certify_input`` values (RDLMPCParams).
CERTIFY_MODES = ("constraint", "sdp", "check", "off")
#: ``certify_ball`` values (RDLMPCParams): the set of ``z`` the applied input is certified for.
CERTIFY_BALLS = ("beta", "error")
#: The default ``alpha_search``: ``kappa = alpha beta`` candidates, about a factor 2 apart, spanning where the
#: smallest certified ``gamma`` sat on every preset and the issue's systems at ``x0`` (``docs/modelling.md``,
#: "Choosing kappa"); eq. 20 is infeasible at every kappa >= 1 and above 0.15 on the platoon and the grid.
KAPPA_GRID = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.4)


@dataclass(frozen=True)
class RDLMPCParams:
    """Tuning of RD-LMPC (every field a documented configuration value).

    The cost weights ``M_i``, ``R_i`` belong to the system (each agent's, eq. 14), not here.

    Parameters
    ----------
    S : float
        Lasso weight [1/input], ``S = S I`` in ``||S u||_1`` (eq. 12), for agents without their own ``S``
        in the system. 0 switches the l1 term off.
    horizon : int
        QP horizon ``H``; 0 applies the pure LMI law of eq. 9.
    alpha_beta : float
        ``alpha beta`` [-] in ``(0, 1)``, fixed, when ``alpha_search`` is empty.
    alpha_search : tuple of float
        Grid of ``alpha beta`` values [-], increasing (default :data:`KAPPA_GRID`); each solve of eq. 20 tries the
        grid value nearest the last certified one, and the whole grid at the first solve or when that one does
        not certify, keeping the largest ``alpha beta`` whose certified ``gamma`` is within a factor 2 of the
        smallest (module docstring, "kappa and theta").
    beta_rule : str
        ``predicted`` or ``ellipsoid`` (module docstring).
    beta_margin : float
        Factor ``>= 1`` on the predicted ``||z||^2`` [-].
    epsilon : float
        Floor of ``beta`` relative to ``||x(k|k)||^2`` [-] (the paper's ``epsilon = 0.01``).
    tie_break : float
        Weight of ``||K||_F^2`` in the LMI objective [-] (reproducibility).
    terminal_set : bool
        Include the (soft) terminal set in the QP.
    cert_tol : float
        Smallest eigenvalue accepted for a block [-] (normalised units, order-one blocks).
    backend : str
        How the LMI and the QP are solved: ``fast`` (Clarabel called directly on the
        canonicalised cvxpy data; the QP by DAQP where its structure allows, agents/denseqp.py) or ``cvxpy``
        (``problem.solve``, Clarabel). Same maths; the QP's answers differ within Clarabel's tolerance.
    lmi_reuse : bool
        Keep the last certified LMI solution while it still certifies at this step's data,
        instead of solving eq. 20 every step (module docstring, "Reuse"). False: the paper.
    lmi_max_age : int
        With ``lmi_reuse``: solve eq. 20 afresh at least every ``lmi_max_age`` steps; 0 (default)
        sets no limit. A fresh minimum-``gamma`` solution is tight at ``x(k|k)`` (the estimate on
        the ellipsoid's boundary), so the next check often fails: forcing refreshes makes
        re-solves cascade (many more steps solved than with no limit).
    lmi_headroom : float
        With ``lmi_reuse``: ``rho >= 1`` [-]; eq. 20 is solved at ``(rho x, rho^2 beta)`` and certified
        at the actual data, so the solution keeps certifying while the data grow (module
        docstring, "Headroom"). 1 (default): the tight solution.
    confidence : float
        Probability [-], in ``[0, 1)``, with which the certified set contains the *true*
        state and ``beta`` bounds the *true* ``||z||^2``: the estimation-error ellipsoids
        ``{e : e' Sigma^-1 e <= chi2_n(confidence)}`` of the own and the neighbours' estimates enter
        the LMI and ``beta`` (``docs/modelling.md``, "Estimation error inside the certificate").
        0 leaves the estimation error out (the certificate is about the estimate).
    feedforward : bool
        The LMI law is ``u = F x + K z`` (true) or ``u = F x`` (false, ``K = 0``). Without
        feed-forward the law's input does not depend on ``z``, so it satisfies (*) for every
        ``||z||^2 <= beta``: the fallback of the applied-input check is then certified by construction.
    iterations : int
        Cooperative plan iterations per sample [-], ``>= 1``: after the first plan the agents exchange
        plans ``iterations - 1`` more times, each re-solving the QP on its neighbourhood's cost and
        moving by a convex-combination step (:mod:`~rdlmpc.agents.cooperation`); 1 is one plan per
        sample on the neighbours' previous plans (Jacobi).
    certify_input : str
        How the applied input is certified by (*) for every vertex and every ``||z||^2 <= beta``:
        ``constraint``, ``sdp``, ``check``, or ``off`` (the QP's input unchecked, for comparison only).
        ``constraint``: (*) at ``u_0`` a second-order-cone constraint of the QP at the multipliers that are
        exact at the LMI law's input, then checked exactly; ``sdp``: (*) at ``u_0`` with its multipliers as
        variables (the exact certified set, as small semidefinite blocks); ``check``: the
        plain QP's input checked exactly (:mod:`~rdlmpc.agents.certify`); either way the LMI law is
        applied when the check fails. ``off`` is the behaviour before the certificate (the paper's as
        published). Measurements in ``docs/modelling.md``.
    certify_ball : str
        The set of neighbours' states ``z`` for which (*) must hold at the applied input: ``error`` (default),
        every ``z`` of the neighbours' estimation-error ball ``||z - z_hat|| <= r_z`` at ``confidence`` (the
        true ``z(k)`` is in it with that probability), the same S-lemma on a shifted ball; ``beta``, every
        ``||z||^2 <= beta`` (a stronger statement than the one-step decrease needs: ``docs/modelling.md``,
        "Certifying on the estimation-error ball"). The error ball needs a radius and a form built for it:
        with ``confidence = 0`` or ``certify_input`` ``sdp`` or ``off`` the beta-ball is used
        (:attr:`error_ball`), and each certificate records which (``ball``). The LMI (eq. 20) and ``beta``
        are the same either way.
    """

    S: float = 0.01
    horizon: int = 20
    alpha_beta: float = 0.15
    alpha_search: tuple[float, ...] = KAPPA_GRID
    beta_rule: str = "predicted"
    beta_margin: float = 1.0
    epsilon: float = 0.01
    tie_break: float = 1e-4
    terminal_set: bool = True
    cert_tol: float = 1e-7
    backend: str = "fast"
    lmi_reuse: bool = False
    lmi_max_age: int = 0
    lmi_headroom: float = 1.0
    confidence: float = 0.99
    feedforward: bool = True
    certify_input: str = "constraint"
    iterations: int = 1
    certify_ball: str = "error"

    def __post_init__(self) -> None:
        p = "rd_lmpc"
        if not self.S >= 0:
            raise ConfigError(f"{p}.S: Lasso weight must be >= 0, got {self.S}")
        integer(f"{p}.horizon", self.horizon, 0)
        for v in (self.alpha_beta, *self.alpha_search):
            if not 0.0 < v < 1.0:
                raise ConfigError(f"{p}.alpha_beta: alpha*beta must lie in (0, 1), got {v}")
        if list(self.alpha_search) != sorted(set(self.alpha_search)):
            raise ConfigError(
                f"{p}.alpha_search: expected increasing values (a grid searched from its last "
                f"point), got {list(self.alpha_search)}"
            )
        if self.beta_rule not in BETA_RULES:
            raise ConfigError(f"{p}.beta_rule: expected one of {list(BETA_RULES)}, got {self.beta_rule!r}")
        if not self.beta_margin >= 1.0:
            raise ConfigError(f"{p}.beta_margin: must be >= 1, got {self.beta_margin}")
        if not self.epsilon > 0:
            raise ConfigError(f"{p}.epsilon: must be > 0, got {self.epsilon}")
        if self.backend not in BACKENDS:
            raise ConfigError(f"{p}.backend: expected one of {list(BACKENDS)}, got {self.backend!r}")
        if not isinstance(self.lmi_reuse, bool):
            raise ConfigError(f"{p}.lmi_reuse: expected true or false, got {self.lmi_reuse!r}")
        integer(f"{p}.lmi_max_age", self.lmi_max_age, 0, "0: no limit")
        if (
            isinstance(self.lmi_headroom, bool)
            or not isinstance(self.lmi_headroom, (int, float))
            or not 1.0 <= self.lmi_headroom <= 10.0
        ):
            raise ConfigError(f"{p}.lmi_headroom: expected a number in [1, 10], got {self.lmi_headroom!r}")
        if (
            isinstance(self.confidence, bool)
            or not isinstance(self.confidence, (int, float))
            or not 0.0 <= self.confidence < 1.0
        ):
            raise ConfigError(
                f"{p}.confidence: expected a probability in [0, 1) (0: estimation error left out), "
                f"got {self.confidence!r}"
            )
        integer(f"{p}.iterations", self.iterations, 1, "1: one plan per sample")
        if self.certify_input not in CERTIFY_MODES:
            raise ConfigError(f"{p}.certify_input: expected one of {list(CERTIFY_MODES)}, got {self.certify_input!r}")
        if self.certify_ball not in CERTIFY_BALLS:
            raise ConfigError(f"{p}.certify_ball: expected one of {list(CERTIFY_BALLS)}, got {self.certify_ball!r}")
        if not isinstance(self.feedforward, bool):
            raise ConfigError(f"{p}.feedforward: expected true or false, got {self.feedforward!r}")
        if self.lmi_headroom != 1.0 and not self.lmi_reuse:
            raise ConfigError(
                f"{p}.lmi_headroom: {self.lmi_headroom} needs lmi_reuse = true (without reuse every "
                "step solves eq. 20 at its own data, as the paper does)"
            )

    @property
    def error_ball(self) -> bool:
        """Whether the applied input is certified on the estimation-error ball: ``certify_ball = "error"`` with a
        radius (``confidence > 0``) and a form built for a shifted ball (``constraint`` or ``check``)."""
        return self.certify_ball == "error" and self.confidence > 0.0 and self.certify_input in ("constraint", "check")
