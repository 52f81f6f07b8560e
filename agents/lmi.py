"""The per-agent robust LMI of eq. 20, in the sound form of the math notes (section 2).

For agent ``i`` with vertices ``[A_l B_l D_l]`` (``l = 1, 2``), the law ``u = F x + K z`` and
``V(x) = x' P x``, ``P = gamma Q^-1``, ask for every ``x``, ``z`` and vertex::

    V(x+) - V(x) <= -(x' M x + u' R u) + alpha (gamma ||z||^2 - beta V(x))          (*)

With ``Y = F Q``, a congruence by ``diag(Q, I)``, a division by ``gamma`` and Schur
complements, (*) is the 5x5 block LMI below (``V_l = A_l Q + B_l Y``, ``N_l = D_l + B_l K``)::

    [ (1-ab)Q   0      V_l'    (R^.5 Y)'  (M^.5 Q)' ]
    [ 0         a I    N_l'    (R^.5 K)'  0         ]
    [ V_l       N_l    Q       0          0         ]  >= 0
    [ R^.5 Y    R^.5 K 0       gamma I    0         ]
    [ M^.5 Q    0      0       0          gamma I   ]

plus ``[[1, x'], [x, Q]] >= 0`` (the estimate inside ``{x : x' Q^-1 x <= 1}``) and the input
LMI. The paper's is ``[[rho, sqrt2 Y, sqrt2 K], [sqrt2 Y', Q, 0], [sqrt2 K', 0, beta^-1 I]] >= 0`` (it
prints ``beta^-1/2``; with ``beta`` bounding ``||z||^2`` it must be ``beta^-1``); the sqrt2 is Young's
inequality at ``theta = 1``. Here each input row ``h`` has its own ``theta_h`` (``sqrt(1 + theta_h)`` on
``Y``'s row, ``sqrt(1 + 1/theta_h)`` on ``K``'s), chosen by the controller, and without a ``K z`` term
(no neighbours, or no feed-forward) the block is KBM's ``[[X, D Y], [Y' D, Q]] >= 0``, ``X_hh <= 1``, with
``D = diag(1/u_max)`` (the congruence ``diag(rho^-1/2, I, I)``; ``X = I`` when ``m = 1``). It is
*checked* in its exact, ``theta``-free form ``sqrt(F_h Q F_h') + sqrt(beta) ||K_h|| <= u_max_h``
(:func:`_input_slack`; ``docs/modelling.md``, "The input bound without sqrt2").

**Scaling.** The problem is solved on ``x / s`` with ``s = max(||x||, ||E||_2)`` (and ``E / s``,
``beta / s^2``, ``u_max / s``, ``alpha s^2``; :func:`_scale`). (*) is a quadratic form in ``(x, z)``, so this is exact:
``Q, Y, gamma`` scale by ``s^2``, ``F`` and ``K`` do not, ``alpha beta`` is invariant. It keeps
Clarabel accurate when ``||x|| < 1e-3`` (math notes, section 6).

The cvxpy problem (:func:`~rdlmpc.agents.lmiproblem.lmi_problem`) is the one formulation. Everything in it is a
Parameter: ``x / s``, ``alpha``, ``1 - alpha beta``, ``beta^-1``, ``1 / u_max``, and also the
vertex models and the weights, so one DPP problem serves every agent with the same
``(n, m, p)``. It is re-solved with Clarabel: with ``backend="fast"`` (default) from its compiled
form (:mod:`~rdlmpc.agents.compiled`; no cvxpy at run time), with ``backend="cvxpy"`` through
``problem.solve``.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..plant.discrete import AgentModel
from ..plant.validate import Array
from . import lapack
from .base import BACKENDS, STATUS_NONE, STATUS_OPTIMAL, STATUS_REUSED, LMICertificate, any_nonzero, certificate
from .compiled import ProblemCache, problem_key
from .lapack import sqrtm_psd
from .lmiproblem import lmi_problem
from .parametric import ParametricSolver

#: :meth:`AgentLMI._scale` skips the SVD of ``E`` when ``||x_hat|| > FROBENIUS_SLACK ||E||_F``: ``||E||_2 <= ||E||_F``,
#: and the slack covers the rounding of both computed norms (a few ulps; LAPACK's singular values are within
#: ``O(n eps) ||E||_2`` of the exact ones), so the SVD's value would be below ``||x_hat||`` too.
FROBENIUS_SLACK = 1.0 + 1e-9


class AgentLMI:
    """Eq. 20 for one agent, built once and re-solved.

    Parameters
    ----------
    vertices : sequence of AgentModel
        The agent's vertex models (both share neighbours and shapes).
    M, R : ndarray
        State and input weights of eq. 14 (``M_i``, ``R_i``).
    u_max : ndarray
        Input bound per input.
    tie_break : float
        Weight of ``||K||_F^2`` added to ``gamma``: the min-``gamma`` optimum is not unique
        (math notes, section 6), so a small regulariser makes the controller reproducible.
    margin : float
        Each LMI is imposed as ``>= margin I`` so the numpy eigenvalue check passes with room
        left for solver tolerance.
    cert_tol : float
        A block counts as satisfied when its smallest eigenvalue is ``>= -cert_tol`` times
        ``max(1, max |entry|)`` (:func:`certified`).
    backend : str
        ``fast`` (the compiled problem, Clarabel called directly) or ``cvxpy``
        (``problem.solve``); same formulation, same solver and settings.
    cache : ProblemCache, optional
        Where the compiled problem is found or put (shared by agents of the same shape).
    """

    def __init__(
        self,
        vertices: tuple[AgentModel, ...],
        M: Array,
        R: Array,
        u_max: Array,
        *,
        tie_break: float = 1e-4,
        margin: float = 1e-7,
        cert_tol: float = 1e-7,
        backend: str = "fast",
        cache: ProblemCache | None = None,
        feedforward: bool = True,
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"AgentLMI.backend: expected one of {list(BACKENDS)}, got {backend!r}")
        n, m = vertices[0].B.shape
        p = vertices[0].D.shape[1]
        self.n, self.m, self.p = n, m, p
        self.u_max = np.asarray(u_max, dtype=float)
        self.cert_tol = cert_tol
        self.vertices = vertices
        self.M_half = sqrtm_psd(M)
        self.R_half = sqrtm_psd(R)
        decrease = tuple(f"decrease_vertex_{l}" for l in range(len(vertices)))
        self.names = ("x_in_ellipsoid", *decrease, "input_bound")
        structure = {
            "n": n,
            "m": m,
            "p": p,
            "n_vertices": len(vertices),
            "tie_break": tie_break,
            "margin": margin,
            "feedforward": bool(feedforward),
        }
        #: the input LMI carries Young's theta (a K z term in the input); else it is KBM's
        self.young = bool(p) and bool(feedforward)
        self.solver = ParametricSolver(
            problem_key("lmi", structure, lmi_problem), lambda: lmi_problem(**structure), backend, cache
        )
        self.backend = backend
        # The data that do not change between steps.
        self._ABD = stack_vertices(vertices)
        self._tpl_key: tuple | None = None
        self._tpl: tuple[Array, tuple[Array, Array, bool]] = (np.zeros(0), (np.zeros(0), np.zeros(0), False))
        self._tpl_q: list[tuple[float, float]] = []  # the template's Q entries paired for the (x, x) block's fill
        # recheck's congruence t = s**e of each block group: the exponents of s per row (module
        # docstring's scaling), and where the decrease block holds alpha I.
        ones = lambda k, e: np.full(k, float(e))  # noqa: E731
        self._scaling = (
            (np.arange(n, n + p), np.concatenate((ones(n, -1), ones(p, 1), ones(2 * n + m, -1)))),
            np.concatenate((ones(1 + n, 0), ones(n, -1))),
        )
        self._layout = _RecheckLayout(n, p, len(vertices), self._scaling[1], self._scaling[0][1])
        self._enorm_key: bytes | None = None
        self._enorm = 0.0
        self._fixed: dict[str, Array] = {"M_half": self.M_half, "R_half": self.R_half}
        for l, v in enumerate(vertices):
            self._fixed.update({f"A_{l}": v.A, f"B_{l}": v.B, f"D_{l}": v.D})

    def solve(
        self, x_hat: Array, alpha_beta: float, beta: float, E: Array | None = None, theta: Array | None = None
    ) -> LMICertificate:
        """Solve eq. 20 at estimate ``x_hat`` with ``alpha beta = alpha_beta`` and bound ``beta``.

        ``beta`` is in original coordinates (a bound on ``||z||^2``); ``alpha = alpha_beta / beta``.
        ``E`` (original coordinates, default 0): the certified set must contain ``{x_hat + E w : ||w|| <= 1}``.
        An agent without neighbours has no ``z``: ``alpha beta`` is 0 there (no interaction to trade
        the contraction against), and eq. 20 is KBM's LMI for the agent alone.
        ``theta`` (m, default 1): Young's weight per input row of the input LMI (:func:`young_theta`); unused
        without neighbours or without feed-forward, where the input LMI has no ``K`` term.
        """
        if self.p == 0:
            alpha_beta = 0.0
        s = self._scale(x_hat, E)
        th = np.ones(self.m) if theta is None else np.asarray(theta, dtype=float)
        beta_n = beta / s**2
        x_n = np.asarray(x_hat, dtype=float) / s
        E_n = (np.zeros((self.n, self.n)) if E is None else np.asarray(E, dtype=float)) / s
        alpha_n = alpha_beta / beta_n
        res = self.solver.solve(
            {
                **self._fixed,
                "x_normalised": x_n,
                "error_shape": E_n,
                "alpha": alpha_n,
                "one_minus_alpha_beta": 1.0 - alpha_beta,
                "beta_inv": 1.0 / beta_n,
                "inverse_input_bound_y": (np.sqrt(1.0 + th) if self.young else 1.0) * s / self.u_max,
                "inverse_input_bound_k": np.sqrt(1.0 + 1.0 / th) * s / self.u_max,
            }
        )
        status, t, val = res.status, res.solve_time, res.values
        if res.failed or val is None:
            nan = np.full((self.n, self.n), np.nan)
            return self._result(
                False,
                status,
                np.nan,
                nan,
                np.full((self.m, self.n), np.nan),
                np.full((self.m, self.p), np.nan),
                np.nan,
                beta,
                (),
                t,
                0.0,
            )
        Qn, Yn, gn = val["Q"], val["Y"], float(val["gamma"])
        lam = max(float(val["containment_multiplier"]), 0.0)
        Kn = np.asarray(val["K"]) if "K" in val else np.zeros((self.m, self.p))
        eig, size = _min_eigs(
            _block_groups(
                self._ABD,
                self.M_half,
                self.R_half,
                Qn,
                Yn,
                Kn,
                gn,
                x_n,
                alpha_n,
                alpha_beta,
                beta_n,
                (self.u_max / s) ** 2,
                E_n,
                lam,
            )
        )
        # the eigenvalues at the returned values certify, not the status: an inaccurate solve that passes counts
        ok = status in ("optimal", "optimal_inaccurate") and _certified(size, eig, self.cert_tol)
        return self._result(
            ok, status, gn * s**2, 0.5 * (Qn + Qn.T) * s**2, Yn * s**2, Kn.copy(), alpha_beta / beta, beta, eig, t, lam
        )

    def _result(
        self,
        ok: bool,
        solver_status: str,
        gamma: float,
        Q: Array,
        Y: Array,
        K: Array,
        alpha: float,
        beta: float,
        eig: tuple[float, ...],
        solve_time: float,
        lam: float,
        F: Array | None = None,
        reused: bool = False,
    ) -> LMICertificate:
        """A solve's (or re-check's) certificate, in original coordinates: status ``optimal`` (``reused``) when its
        eigenvalues certify, else ``none``; ``F = Y Q^-1`` (eq. 9) unless given."""
        if F is None:
            try:
                F = np.linalg.solve(Q.T, Y.T).T
            except np.linalg.LinAlgError:  # a singular Q (an uncertified answer): no gain
                F = np.full(Y.shape, np.nan)
        status = (STATUS_REUSED if reused else STATUS_OPTIMAL) if ok else STATUS_NONE
        return certificate(
            gamma=gamma,
            Q=Q,
            F=F,
            K=K,
            alpha=alpha,
            beta=beta,
            status=status,
            fallback=False,
            solver_status=solver_status,
            lmi_min_eig=eig,
            lmi_names=self.names,
            solve_time=solve_time,
            containment_multiplier=lam,
            Y=Y,
        )

    def solve_with_headroom(
        self,
        x_hat: Array,
        alpha_beta: float,
        beta: float,
        rho: float,
        E: Array | None = None,
        theta: Array | None = None,
    ) -> LMICertificate:
        """Eq. 20 solved at ``(rho x_hat, rho^2 beta)``, certified at ``(x_hat, beta)``.

        A solution at the inflated data holds at the actual data: ``[1 x'; x Q] >= 0`` at
        ``rho x`` implies it at ``x`` (``x' Q^-1 x <= rho^-2``), and with ``alpha beta`` fixed
        a smaller ``beta`` only enlarges the ``alpha I`` and ``I / beta`` diagonal blocks. It then
        keeps certifying while the estimate stays in its ellipsoid and ``beta`` grows by less
        than ``rho^2``: what :meth:`recheck` finds at later steps (``lmi_reuse``). The returned
        eigenvalues are those of the check at the actual data, the same acceptance as
        :meth:`solve`; when the inflated problem has no certified solution (e.g. the input
        bound over the larger ellipsoid) it is solved at the actual data instead.
        """
        if rho == 1.0:
            return self.solve(x_hat, alpha_beta, beta, E, theta)
        # the error ellipsoid scaled with the estimate: rho (x + E ball) inside implies x + E ball inside
        wide = self.solve(
            rho * np.asarray(x_hat, dtype=float),
            alpha_beta,
            rho**2 * beta,
            None if E is None else rho * np.asarray(E, dtype=float),
            theta,
        )
        if wide.ok:
            here = self.recheck(wide, x_hat, alpha_beta, beta, E)
            if here.ok:
                return replace(wide, alpha=here.alpha, beta=here.beta, lmi_min_eig=here.lmi_min_eig)
        tight = self.solve(x_hat, alpha_beta, beta, E, theta)
        return replace(tight, solve_time=wide.solve_time + tight.solve_time)

    def recheck(
        self, sol: LMICertificate, x_hat: Array, alpha_beta: float, beta: float, E: Array | None = None
    ) -> LMICertificate:
        """``sol`` re-checked at new data ``(x_hat, alpha_beta, beta)``, by eigenvalues, without solving.

        The blocks are evaluated in the normalised coordinates of :meth:`solve` at this data
        (``Q, Y, gamma`` divided by ``s^2``). The result has ``ok`` True when every block is
        certified (the same acceptance as a fresh solve), ``solver_status = "reused"`` and the
        new ``alpha``, ``beta``. A certified result satisfies eq. 20 at this step exactly as a
        fresh solution would; it is only not the smallest ``gamma``.

        **How, cheaply.** The normalised blocks are congruences of the blocks in original
        coordinates by diagonal scalings (``B_s = T B T``; decrease block ``T = diag(I/s, s I,
        I/s, I/s, I/s)`` over its ``(x, z, x+, u, x)`` groups, input block ``diag(I, I/s, s I)``,
        ellipsoid block ``diag(1, I/s)``), and in original coordinates only the ``alpha I`` and the
        ``x`` entries change from step to step. So the blocks of a solution are built once
        (:meth:`_template`) and each re-check fills two groups of entries and multiplies by ``t t'``;
        the input bound is the exact closed form of :func:`_input_slack`, a ratio in which ``s`` cancels,
        from the two terms the template keeps: a dozen numpy calls instead of some forty. The values equal
        :func:`lmi_blocks` at the normalised data up to rounding (a test bounds the difference).
        """
        if self.p == 0:
            alpha_beta = 0.0
        s = self._scale(x_hat, E)
        buf0, (a, k, k_any) = self._template(sol)
        lay = self._layout
        # the entries that change, in the layout's order: x (row and column), E and E' (if any), then per vertex
        # the (x, x) block's (1 - alpha beta) Q symmetrised as _block_groups symmetrises it, and alpha I
        xs = np.asarray(x_hat, dtype=float).tolist()
        c = 1 - alpha_beta
        vertex = [0.5 * (c * qij + c * qji) for qij, qji in self._tpl_q]
        vertex += [alpha_beta / beta] * self.p  # alpha in original coordinates
        if E is not None:
            e = np.asarray(E, dtype=float).ravel().tolist()
            idx, vals = lay.fill_xe, xs + xs + e + e + vertex * lay.L
        else:
            idx, vals = lay.fill_x, xs + xs + vertex * lay.L
        buf = buf0.copy()
        buf[idx] = vals
        t = s**lay.exponents  # every group's s**e at once; entry (i, j) of a block times t_i t_j (the congruence)
        buf *= t[lay.rows] * t[lay.cols]
        if self.m == 1 and beta >= 0.0:  # _input_slack on Python floats, its operations in its order
            b = math.sqrt(beta) * float(k[0]) if k_any else 0.0
            inp = np.array([1.0 - (float(a[0]) + b) / float(self.u_max[0])])
        else:
            inp = _input_slack(a, k, beta, self.u_max, k_any)  # scale-free: a ratio of bounds on |u_h|
        eig, ok = lay.certify(buf, inp, self.cert_tol)
        return self._result(
            ok,
            "reused",
            sol.gamma,
            sol.Q,
            sol.Y,
            sol.K,
            alpha_beta / beta,
            beta,
            eig,
            0.0,
            sol.containment_multiplier,
            F=sol.F,
            reused=True,
        )

    def _scale(self, x_hat: Array, E: Array | None) -> float:
        """:func:`_scale`, with ``||E||_2`` (an SVD, the costliest call of a re-check) kept for the last ``E``, and
        not computed when ``||x_hat||`` exceeds a bound on it (then the maximum is ``||x_hat||``'s whatever the SVD
        would give: the same value). With model error ``E`` follows the estimates, so it changes every step."""
        if E is None:
            return _scale(x_hat, None)
        E = np.asarray(E, dtype=float)
        nx = lapack.norm(x_hat)
        key = E.tobytes()
        if key != self._enorm_key:
            if nx > FROBENIUS_SLACK * lapack.norm(E.ravel()):  # ||E||_2 <= ||E||_F < ||x_hat||: (NaN: no)
                return max(nx, 1e-12)
            self._enorm_key, self._enorm = key, lapack.norm2(E)
        return max(nx, self._enorm, 1e-12)

    def _template(self, sol: LMICertificate) -> tuple[Array, tuple[Array, Array, bool]]:
        """The blocks of ``sol`` in original coordinates with the entries :meth:`recheck` fills left at
        zero (the decrease blocks' ``(1 - alpha beta) Q`` too: a reused solution's ``alpha beta`` is the last
        re-check's ``alpha`` times its ``beta``, which moves in its last bits from step to step), and the input
        bound's two terms with whether ``K`` has a non-zero entry; kept for the last solution seen (keyed by its
        bits: a reused solution is re-checked every step)."""
        lam = sol.containment_multiplier
        key = (float(sol.gamma), float(lam), sol.Q.tobytes(), sol.Y.tobytes(), sol.K.tobytes())
        if self._tpl_key != key:
            # alpha = 0, beta = inf, x = 0, alpha beta = 1: the entries recheck fills are zero in the template.
            e0, dec, _ = _block_groups(
                self._ABD,
                self.M_half,
                self.R_half,
                sol.Q,
                sol.Y,
                sol.K,
                sol.gamma,
                np.zeros(self.n),
                0.0,
                1.0,
                np.inf,
                self.u_max**2,
                None,
                lam,
            )
            a, k = _input_terms(sol.Q, sol.Y, sol.K)
            buf = np.concatenate((e0.ravel(), dec.ravel()))  # _RecheckLayout's flat layout
            self._tpl_key, self._tpl = key, (buf, (a, k, any_nonzero(k)))
            q, n = sol.Q.tolist(), self.n
            self._tpl_q = [(q[i][j], q[j][i]) for i in range(n) for j in range(n)]  # (Q_ij, Q_ji), row by row
        return self._tpl

    def check(
        self,
        Q: Array,
        Y: Array,
        K: Array,
        gamma: float,
        x: Array,
        alpha: float,
        alpha_beta: float,
        beta: float,
        rho: Array,
        E: Array | None = None,
        lam: float = 0.0,
    ) -> tuple[float, ...]:
        """Smallest eigenvalue of each LMI block, evaluated with numpy at the given values.

        All arguments are in the coordinates the blocks are written in (normalised when called
        from :meth:`solve`; any consistent scaling when re-checking a recorded certificate).
        """
        return _min_eigs(
            _block_groups(self._ABD, self.M_half, self.R_half, Q, Y, K, gamma, x, alpha, alpha_beta, beta, rho, E, lam)
        )[0]


class _RecheckLayout:
    """Where :meth:`AgentLMI.recheck`'s blocks sit in one flat array: the containment block ``(1 + 2n)^2`` row by
    row, then the ``L`` decrease blocks ``(L, d, d)``, ``d = 3n + p + m``. One copy, one assignment of the entries
    that change (:attr:`fill_x`, :attr:`fill_xe`), one product for the congruence (entry ``f`` times
    ``t[rows[f]] t[cols[f]]``, ``t = s**exponents``) and one ``abs`` instead of a dozen numpy calls per block on
    arrays of 25 to 81 numbers: the same operations on the same operands, so the same bits."""

    def __init__(self, n: int, p: int, L: int, t_e0: Array, t_dec: Array) -> None:
        self.L = L
        k, d = 1 + 2 * n, len(t_dec)
        self.k, self.d, self.split = k, d, k * k
        self.exponents = np.concatenate((t_e0, t_dec))
        r0, c0 = np.divmod(np.arange(k * k), k)
        rl, cl = np.divmod(np.arange(d * d), d)
        self.rows = np.concatenate((r0, np.tile(k + rl, L)))
        self.cols = np.concatenate((c0, np.tile(k + cl, L)))
        xs = [1 + n + i for i in range(n)]
        fill_x = xs + [i * k for i in xs]  # row 0 (x'), then column 0 (x)
        fill_e = [i * k + 1 + j for i in xs for j in range(n)]  # rows x of the E columns: E
        fill_e += [(1 + j) * k + i for i in xs for j in range(n)]  # the same entries transposed: E'
        vertex = [i * d + j for i in range(n) for j in range(n)] + [(n + q) * (d + 1) for q in range(p)]
        per = [k * k + l * d * d + v for l in range(L) for v in vertex]
        self.fill_x = np.array(fill_x + per, dtype=np.intp)
        self.fill_xe = np.array(fill_x + fill_e + per, dtype=np.intp)

    def certify(self, buf: Array, inp: Array, tol: float) -> tuple[tuple[float, ...], bool]:
        """``(eig, ok)``: :func:`_min_eigs`' eigenvalues of the blocks in ``buf`` and the input slacks ``inp``, and
        :func:`_certified`'s verdict on them. Every block's tolerance ``-tol max(1, max |entry|)`` is ``<= 0``, so
        when every eigenvalue is finite and ``>= 0`` the verdict is yes whatever the sizes, which are then not
        computed (the re-check of a certifying solution, nearly every step); otherwise it is :func:`_certified`'s."""
        k, d, at = self.k, self.d, self.split
        e0, dec = buf[:at].reshape(k, k), buf[at:].reshape(self.L, d, d)
        eig = (float(_min(lapack.eigvalsh(e0))), *_min(lapack.eigvalsh(dec), axis=1).tolist(), float(_min(inp)))
        if tol >= 0.0 and all(0.0 <= e < math.inf for e in eig):
            return eig, True
        return eig, _certified(self.sizes(buf, inp), eig, tol)

    def sizes(self, buf: Array, inp: Array) -> tuple[float, ...]:
        """Each block's largest ``|entry|`` (the input bound's: its slacks'), in :func:`_min_eigs`' order."""
        d, at = self.d, self.split
        ab = np.abs(buf)
        return (
            float(_max(ab[:at])),
            *_max(ab[at:].reshape(self.L, d * d), axis=1).tolist(),
            float(_max(np.abs(inp))),
        )


def _scale(x_hat: Array, E: Array | None) -> float:
    """The normalisation ``s`` of the module docstring: ``max(||x_hat||, ||E||_2)``.

    Q must hold the estimate and its error ellipsoid, so its size is set by the larger of the two. With
    ``||x_hat||`` alone, a state ten times smaller than its error ellipsoid (the noise floor) gave
    normalised blocks with entries ~1e5, where the relative acceptance admitted eigenvalues of -1e-5 that
    the offline re-check rejected (7 of 600 certificates, paper preset seed 0).
    """
    s = lapack.norm(x_hat)  # np.linalg.norm's values (the same gufuncs), without its Python layers
    if E is not None:
        s = max(s, lapack.norm2(np.asarray(E, dtype=float)))
    return max(s, 1e-12)


def lmi_blocks(
    vertices: tuple[AgentModel, ...],
    M_half: Array,
    R_half: Array,
    Q: Array,
    Y: Array,
    K: Array,
    gamma: float,
    x: Array,
    alpha: float,
    alpha_beta: float,
    beta: float,
    rho: Array,
    E: Array | None = None,
    lam: float = 0.0,
) -> list[Array]:
    """The numeric LMI blocks of eq. 20 (same order as :attr:`AgentLMI.names`), symmetrised; the input bound as
    the diagonal matrix of its exact per-row slacks (:func:`_input_slack`), ``>= 0`` iff the bound holds."""
    e0, dec, inp = _block_groups(
        stack_vertices(vertices), M_half, R_half, Q, Y, K, gamma, x, alpha, alpha_beta, beta, rho, E, lam
    )
    return [e0, *dec, np.diag(inp)]


def stack_vertices(vertices: tuple[AgentModel, ...]) -> tuple[Array, Array, Array]:
    """The vertices' ``A, B, D`` as arrays ``(L, n, n)``, ``(L, n, m)``, ``(L, n, p)``."""
    return (np.stack([v.A for v in vertices]), np.stack([v.B for v in vertices]), np.stack([v.D for v in vertices]))


def _block_groups(
    ABD: tuple[Array, Array, Array],
    M_half: Array,
    R_half: Array,
    Q: Array,
    Y: Array,
    K: Array,
    gamma: float,
    x: Array,
    alpha: float,
    alpha_beta: float,
    beta: float,
    rho: Array,
    E: Array | None = None,
    lam: float = 0.0,
) -> tuple[Array, Array, Array]:
    """:func:`lmi_blocks` grouped by size: the ellipsoid block, the ``L`` decrease blocks stacked
    ``(L, d, d)``, the input bound's per-row slacks ``(m,)`` (:func:`_input_slack`).

    Every vertex's block is filled at once into one stacked array (the same values as one block
    at a time, with fewer numpy calls), and the stack goes to ``eigvalsh`` in one call: this runs
    every step, twice with ``lmi_reuse``.
    """
    As, Bs, Ds = ABD
    L = As.shape[0]
    n, m, p = Q.shape[0], Y.shape[0], K.shape[1]
    # the containment block [[1 - lam, 0, x'], [0, lam I, E'], [x, E, Q]]
    e0 = np.zeros((1 + 2 * n, 1 + 2 * n))
    e0[0, 0] = 1.0 - lam
    idx_l = np.arange(1, 1 + n)
    e0[idx_l, idx_l] = lam
    e0[0, 1 + n :], e0[1 + n :, 0], e0[1 + n :, 1 + n :] = x, x, Q
    if E is not None:
        e0[1 + n :, 1 : 1 + n], e0[1 : 1 + n, 1 + n :] = E, np.asarray(E).T
    RY, RK, MQ = R_half @ Y, R_half @ K, M_half @ Q
    # offsets of the row/column groups (x, z, x+, u, x) of the decrease block
    o1, o2, o3, o4 = n, n + p, 2 * n + p, 2 * n + p + m
    d = 3 * n + p + m
    V = As @ Q + Bs @ Y  # (L, n, n): A_l Q + B_l Y
    N = Ds + Bs @ K  # (L, n, p): D_l + B_l K
    blk = np.zeros((L, d, d))
    blk[:, :o1, :o1] = (1 - alpha_beta) * Q
    idx_z = np.arange(o1, o2)
    blk[:, idx_z, idx_z] = alpha
    blk[:, o2:o3, :o1], blk[:, :o1, o2:o3] = V, V.transpose(0, 2, 1)
    blk[:, o2:o3, o1:o2], blk[:, o1:o2, o2:o3] = N, N.transpose(0, 2, 1)
    blk[:, o2:o3, o2:o3] = Q
    blk[:, o3:o4, :o1], blk[:, :o1, o3:o4] = RY, RY.T
    blk[:, o3:o4, o1:o2], blk[:, o1:o2, o3:o4] = RK, RK.T
    idx_g = np.arange(o3, d)
    blk[:, idx_g, idx_g] = gamma
    blk[:, o4:, :o1], blk[:, :o1, o4:] = MQ, MQ.T
    a, k = _input_terms(Q, Y, K)
    return 0.5 * (e0 + e0.T), 0.5 * (blk + blk.transpose(0, 2, 1)), _input_slack(a, k, beta, np.sqrt(rho))


def _input_terms(Q: Array, Y: Array, K: Array) -> tuple[Array, Array]:
    """``(sqrt(F_h Q F_h'), ||K_h||)`` per input row ``h`` (``F = Y Q^-1``, so ``F Q F' = Y Q^-1 Y'``); NaN where
    ``Q`` is singular or the quadratic form negative (``Q`` not positive definite: nothing is certified)."""
    m = Y.shape[0]
    try:
        W = np.linalg.solve(Q, Y.T)
    except np.linalg.LinAlgError:
        return np.full(m, np.nan), np.full(m, np.nan)
    a2 = np.einsum("ij,ji->i", Y, W)
    with np.errstate(invalid="ignore"):
        a = np.where(a2 >= 0.0, np.sqrt(np.abs(a2)), np.nan)
    return a, np.sqrt(np.einsum("ij,ij->i", K, K))


def _input_slack(a: Array, k: Array, beta: float, u_max: Array, k_any: bool | None = None) -> Array:
    """``1 - (sqrt(F_h Q F_h') + sqrt(beta) ||K_h||) / u_max_h`` per row: ``>= 0`` iff ``|F_h x + K_h z| <= u_max_h``
    for every ``x`` of the ellipsoid and every ``||z||^2 <= beta``, the exact worst case (the maximum of a sum
    of two independent linear forms is the sum of their maxima). Every Young block of the input LMI, whatever
    its ``theta``, implies it, so checking it needs no ``theta`` (``docs/modelling.md``, "The input bound
    without sqrt2"). ``k_any``: whether ``k`` has a non-zero entry, when the caller knows it."""
    if k_any is None:
        k_any = any_nonzero(k)
    b = (
        (math.sqrt(beta) if beta >= 0.0 else np.sqrt(beta)) * k if k_any else np.zeros_like(k)
    )  # K = 0: no z term (also at beta = inf)
    return 1.0 - (a + b) / u_max


def young_theta(sol: LMICertificate, beta: float, lo: float, hi: float) -> Array:
    """Young's weight per input row that makes ``sol``'s input bound exact at ``beta``:
    ``theta_h = sqrt(beta) ||K_h|| / sqrt(F_h Q F_h')``, clipped to ``[lo, hi]`` (1 where it is undefined).

    At this ``theta`` the Young block ``(1 + theta) a^2 + (1 + 1/theta) b^2 <= u^2`` is ``(a + b)^2 <= u^2``
    (``a = sqrt(F_h Q F_h')``, ``b = sqrt(beta) ||K_h||``), so a solve at it can keep the last solution's
    worst-case input with no Young loss (``docs/modelling.md``, "The input bound without sqrt2").
    """
    a, k = _input_terms(sol.Q, sol.Y, sol.K)
    with np.errstate(divide="ignore", invalid="ignore"):
        th = np.sqrt(beta) * k / a
    return np.clip(np.where(np.isfinite(th), th, 1.0), lo, hi)


def _min_eigs(groups: tuple[Array, Array, Array]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Each block's smallest eigenvalue and largest ``|entry|``, in :attr:`AgentLMI.names` order (the input bound
    given as its per-row slacks, the eigenvalues of its diagonal block)."""
    e0, dec, inp = groups
    # the reductions called directly: ndarray.min and .max are them behind a Python layer
    eig = (float(_min(lapack.eigvalsh(e0))), *_min(lapack.eigvalsh(dec), axis=1).tolist(), float(_min(inp)))
    size = (float(_max(np.abs(e0), axis=None)), *_max(np.abs(dec), axis=(1, 2)).tolist(), float(_max(np.abs(inp))))
    return eig, size


def certified(blocks: list[Array], min_eig: tuple[float, ...], tol: float) -> bool:
    """Every block PSD up to ``tol`` relative to its size: ``lambda_min >= -tol * max(1, max|B_ij|)``.

    Relative, because a block carrying ``gamma I`` with ``gamma ~ 1e2`` has round-off of that order
    times machine epsilon times the solver's tolerance; an absolute 1e-7 would reject sound solutions.
    """
    return _certified([float(np.abs(b).max()) for b in blocks], min_eig, tol)


_min, _max = np.minimum.reduce, np.maximum.reduce


def _certified(sizes: list[float] | tuple[float, ...], min_eig: tuple[float, ...], tol: float) -> bool:
    """:func:`certified` from each block's largest ``|entry|``."""
    return all(math.isfinite(e) and e >= -tol * max(1.0, s) for s, e in zip(sizes, min_eig))
