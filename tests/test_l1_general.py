"""The L1 adaptive controller on general agents of a System (no network).

Every tolerance is stated where it is used, with the reason for its size.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm, solve_continuous_are, solve_discrete_are

from rdlmpc.agents.base import LocalObservation
from rdlmpc.agents.l1 import L1AdaptiveController, design, unmatched_basis
from rdlmpc.agents.l1_params import L1Params
from rdlmpc.plant.discrete import zoh
from rdlmpc.plant.model import ChainSpec
from rdlmpc.plant.system import Agent, System
from rdlmpc.plant.validate import ConfigError

N_X, N_U = 4, 2
SIGMA4 = np.array([0.3, -0.2, 0.1, 0.4])  # constant [matched (2), unmatched (2)] disturbance


def _obs(k: int, x: np.ndarray) -> LocalObservation:
    return LocalObservation(k=k, x_hat=np.asarray(x, dtype=float), z_hat=np.zeros(0))


def _random_matrices(seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A (4x4, open-loop unstable for seed 1), a vertex offset dA, B (4x2) and C (2x4)."""
    rng = np.random.default_rng(seed)
    A = 0.5 * rng.normal(size=(N_X, N_X))
    dA = 0.1 * rng.normal(size=(N_X, N_X))
    B = rng.normal(size=(N_X, N_U))
    C = rng.normal(size=(N_U, N_X))
    return A, dA, B, C


def _system(time: str = "continuous", *, A=None, B=None, C=None, vertices: bool = True, **agent_kw) -> System:
    """One agent ``a0``; by default the seeded random 4-state 2-input agent with 2 vertices."""
    A0, dA, B0, C0 = _random_matrices()
    A = A0 if A is None else np.asarray(A, dtype=float)
    B = B0 if B is None else B
    C = C0 if C is None else C
    n = A.shape[0]
    Av = [A - dA[:n, :n], A + dA[:n, :n]] if vertices else [A]
    kw = dict(name="a0", A=Av, B=B, C=C, u_max=1e6, x0=np.zeros(n))  # u_max: never saturates
    kw.update(agent_kw)
    return System(agents=(Agent(**kw),), couplings=(), time=time)


def _discrete_system() -> System:
    """The random agent sampled at 0.1 s (a genuinely discrete system: its A is a ZOH)."""
    A, _, B, C = _random_matrices()
    Ad, Bd = zoh(A, B, 0.1)
    return _system("discrete", A=Ad, B=Bd, C=C, vertices=False)


def _run(system: System, Ts: float, sigma, steps: int, x0: np.ndarray, params: L1Params | None = None):
    """Agent 0 alone at its centre with ``Bbar sigma(k)`` added; exact ZOH in continuous time.

    Returns the controller and the lists of ``x(k)`` and ``x_tilde(k)`` (after step k).
    """
    ctrl = L1AdaptiveController(system, 0, Ts, L1Params() if params is None else params)
    A, B, _ = system.agent_matrices(0)
    Bbar = ctrl.design.Bbar
    if system.time == "continuous":
        Phi, G = zoh(A, np.hstack([B, Bbar]), Ts)
    else:
        Phi, G = A, np.hstack([B, Bbar])
    x = np.array(x0, dtype=float)
    xs, xts = [], []
    for k in range(steps):
        u = ctrl.step(_obs(k, x)).u
        xs.append(x.copy())
        xts.append(ctrl.x_tilde.copy())
        s = sigma(k) if callable(sigma) else sigma
        x = Phi @ x + G @ np.concatenate([u, s])
    return ctrl, xs, xts


# -- the chain link: the generalised design is the old one -------------------------------------
@pytest.mark.parametrize("i", [0, 1, 2])
@pytest.mark.parametrize("Ts", [0.1, 0.01])
@pytest.mark.parametrize("compensate", [True, False])
def test_chain_link_design_is_the_old_design(i: int, Ts: float, compensate: bool) -> None:
    """The old per-link design, recomputed here from its formulas, to 1e-12.

    Old formulas: nominal ``A = A_ii(0)``, ``B = B_i``, ``B_um = [1, 0]'``, ``c = [1, 0]``;
    ``k_m = R^{-1} B' P`` (CARE, ``Q = I``, ``R = 1``); ``Phi(Ts) = A_m^{-1}(e^{A_m Ts} - I)``
    (closed form here, Van Loan in the module); ``adapt_gain = -(Phi(Ts) Bbar)^{-1} e^{A_m Ts}``;
    ``um_gain = H_um(0) / H_m(0)``, ``H(0) = -c A_m^{-1} b``. 1e-12: the two routes differ only
    by rounding (the polytope centre ``(A(-1) + A(1)) / 2`` is ``A(0)`` to one ulp, and the
    closed-form and augmented exponentials agree to ~1e-15 on these O(1), well-conditioned
    2x2 matrices; ``adapt_gain`` is O(1/Ts) = O(100), so it gets 1e-12 relative).
    """
    spec = ChainSpec()
    A, B = spec.A_ii(i, 0.0), spec.B_i(i)
    B_um = np.array([[1.0], [0.0]])
    c = np.array([[1.0, 0.0]])
    P = solve_continuous_are(A, B, np.eye(2), np.array([[1.0]]))
    k = B.T @ P
    A_m = A - B @ k
    Phi_m = expm(A_m * Ts)
    Phi_Ts = np.linalg.solve(A_m, Phi_m - np.eye(2))
    Bbar = np.hstack([B, B_um])
    adapt = -np.linalg.solve(Phi_Ts @ Bbar, Phi_m)
    H = lambda b: float(-(c @ np.linalg.solve(A_m, b))[0, 0])  # noqa: E731
    um = H(B_um) / H(B) if compensate else 0.0

    d = design(spec.system(), i, Ts, L1Params(compensate_unmatched=compensate))
    tol = dict(rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(d.B_um, B_um, **tol)  # the sign convention gives +[1, 0]'
    np.testing.assert_allclose(d.k_m, k, **tol)
    np.testing.assert_allclose(d.A_m, A_m, **tol)
    np.testing.assert_allclose(d.Phi_m, Phi_m, **tol)
    np.testing.assert_allclose(d.Phi_Ts, Phi_Ts, **tol)
    np.testing.assert_allclose(d.Gamma_b, Phi_Ts @ B, **tol)
    np.testing.assert_allclose(d.Gamma_um, Phi_Ts @ B_um, **tol)
    np.testing.assert_allclose(d.adapt_gain, adapt, **tol)
    np.testing.assert_allclose(d.um_gain, [[um]], **tol)
    assert d.filter_pole == np.exp(-10.0 * Ts)
    # the paper's numbers (4 significant digits, as the docstring quotes them)
    np.testing.assert_allclose(d.k_m, [[0.677033, 1.534297]], atol=1e-6)
    # the ChainSpec itself is still accepted and gives the identical design
    np.testing.assert_array_equal(
        design(spec, i, Ts, L1Params(compensate_unmatched=compensate)).adapt_gain, d.adapt_gain
    )


def test_default_weights_are_the_agents() -> None:
    """``q_weights = r_weight = None`` use the agent's M, R; explicit diagonals equal them exactly."""
    M = np.diag([1.0, 2.0, 0.5, 3.0])
    sysm = _system(M=M, R=2.0)
    d_def = design(sysm, 0, 0.01, L1Params())
    d_set = design(sysm, 0, 0.01, L1Params(q_weights=(1.0, 2.0, 0.5, 3.0), r_weight=2.0))
    np.testing.assert_array_equal(d_def.k_m, d_set.k_m)  # the same arrays go into the same CARE
    A, B, _ = sysm.agent_matrices(0)
    P = solve_continuous_are(A, B, M, 2.0 * np.eye(2))
    np.testing.assert_allclose(d_def.k_m, B.T @ P / 2.0, rtol=1e-12, atol=1e-12)


def test_unmatched_basis() -> None:
    """``Bbar = [B, B_um]`` is square and invertible, ``B_um`` orthonormal and orthogonal to ``B``.

    1e-12: these are SVD outputs of an O(1) matrix, exact up to rounding (~1e-15).
    """
    _, _, B, _ = _random_matrices()
    N = unmatched_basis(B)
    assert N.shape == (N_X, N_X - N_U)
    np.testing.assert_allclose(N.T @ N, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(B.T @ N, 0.0, atol=1e-12)
    assert np.linalg.matrix_rank(np.hstack([B, N])) == N_X
    for col in N.T:  # the sign convention: first clearly nonzero entry positive
        assert col[np.flatnonzero(np.abs(col) > 1e-8)[0]] > 0
    assert unmatched_basis(np.array([[0.0], [2.5]])).tolist() == [[1.0], [0.0]]


# -- the adaptation law on a random continuous agent -----------------------------------------
@pytest.mark.parametrize("Ts", [0.01, 0.05])
def test_continuous_adaptation_settles_as_stated(Ts: float) -> None:
    """Constant sigma on the random 4-state, 2-input agent: the closed forms of the docstring.

    The loop (plant, predictor, filter; linear, never saturated) converges; its slowest mode
    is A_m's, -0.48 rad/s (the output's distance to its rest value falls by 1e-4 every 20 s,
    measured), so after 80 s the transient is e^{-0.48 * 80} ~ 2e-17 of its O(0.1) start:
    the steady state to rounding. At rest the sampled plant and the predictor agree exactly, so:

    * ``x_tilde = -Phi(Ts) Bbar sigma`` to 1e-10 (entries are O(Ts));
    * ``sigma_hat = Bbar^{-1} e^{A_m Ts} Bbar sigma`` to ``1e-10 ||adapt_gain||``: sigma_hat is
      ``adapt_gain @ x_tilde`` and ``||adapt_gain|| ~ ||Bbar^{-1}|| / Ts`` amplifies x_tilde's error;
    * the bias obeys the rigorous bound ``||sigma_hat - sigma|| <= cond(Bbar) (e^{||A_m|| Ts} - 1)
      ||sigma||`` (from ``sigma_hat - sigma = Bbar^{-1} (e^{A_m Ts} - I) Bbar sigma``);
    * with the unmatched compensation, the output settles at ``y = C Phi(Ts) Bbar sigma``
      (``c x_pred -> 0``), to 1e-10 as x_tilde.
    """
    sysm = _system()
    ctrl, xs, _ = _run(sysm, Ts, SIGMA4, int(round(80.0 / Ts)), np.array([0.1, 0.0, 0.0, 0.0]))
    d = ctrl.design
    Bbar = d.Bbar
    np.testing.assert_allclose(ctrl.x_tilde, -d.Phi_Ts @ Bbar @ SIGMA4, rtol=0, atol=1e-10)
    np.testing.assert_allclose(
        ctrl.sigma_hat,
        np.linalg.solve(Bbar, d.Phi_m @ Bbar @ SIGMA4),
        rtol=0,
        atol=1e-10 * np.linalg.norm(d.adapt_gain, 2),
    )
    bound = np.linalg.cond(Bbar) * (np.exp(np.linalg.norm(d.A_m, 2) * Ts) - 1.0)
    assert np.linalg.norm(ctrl.sigma_hat - SIGMA4) <= bound * np.linalg.norm(SIGMA4)
    C = sysm.agents[0].C
    np.testing.assert_allclose(C @ xs[-1], C @ d.Phi_Ts @ Bbar @ SIGMA4, rtol=0, atol=1e-10)
    # and that is far below what the reference model alone leaves (-C A_m^{-1} Bbar sigma)
    assert np.linalg.norm(C @ xs[-1]) < 0.2 * np.linalg.norm(C @ np.linalg.solve(d.A_m, Bbar @ SIGMA4))


def test_continuous_design_shapes_and_controller() -> None:
    """Shapes of the general design; inputs saturate per input with the agent's u_max vector."""
    sysm = _system(u_max=[0.01, 0.02])
    d = design(sysm, 0, 0.01, L1Params())
    assert d.k_m.shape == (2, 4) and d.B_um.shape == (4, 2) and d.adapt_gain.shape == (4, 4)
    assert d.Gamma_b.shape == (4, 2) and d.Gamma_um.shape == (4, 2) and d.um_gain.shape == (2, 2)
    assert np.max(np.linalg.eigvals(d.A_m).real) < 0
    ctrl = L1AdaptiveController(sysm, 0, 0.01, L1Params())
    dec = ctrl.step(_obs(0, np.ones(4)))
    assert dec.u.shape == (2,) and dec.plan.shape == (0, 4) and dec.certificate is None
    assert np.all(np.abs(dec.u) <= [0.01, 0.02])
    assert ctrl.sigma_hat.shape == (4,) and ctrl.u_filt.shape == (2,)


def test_fully_actuated_agent_has_no_unmatched_part() -> None:
    """``n_u = n_x``: ``B_um`` is empty, nothing to compensate (any C), the law still runs."""
    sysm = _system(A=[[0.0, 1.0], [-1.0, 0.5]], B=np.eye(2), C=[[1.0, 0.0]], vertices=False)
    d = design(sysm, 0, 0.1, L1Params())
    assert d.B_um.shape == (2, 0) and d.um_gain.shape == (2, 0)
    ctrl, _, _ = _run(sysm, 0.1, np.array([0.2, -0.1]), 300, np.array([0.1, 0.0]))
    # at rest x_tilde = -Phi(Ts) sigma (as above; 1e-10 for O(Ts) entries after 30 s of a loop
    # whose reference model is the LQR of a fully actuated plant, poles -1.05 +- 0.98j rad/s)
    np.testing.assert_allclose(ctrl.x_tilde, -d.Phi_Ts @ np.array([0.2, -0.1]), rtol=0, atol=1e-10)


# -- the discrete analogue --------------------------------------------------------------------
def test_discrete_design() -> None:
    """DLQR reference model (Schur), ``Phi_m = A_m``, ``Phi_Ts = I``, DC gains at z = 1.

    1e-12: the same formulas evaluated by another route on O(1) matrices.
    """
    sysm = _discrete_system()
    d = design(sysm, 0, 0.1, L1Params())
    A, B, _ = sysm.agent_matrices(0)
    P = solve_discrete_are(A, B, np.eye(4), np.eye(2))
    k = np.linalg.solve(np.eye(2) + B.T @ P @ B, B.T @ P @ A)
    tol = dict(rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(d.k_m, k, **tol)
    assert d.time == "discrete"
    assert np.max(np.abs(np.linalg.eigvals(d.A_m))) < 1
    np.testing.assert_array_equal(d.Phi_m, d.A_m)
    np.testing.assert_array_equal(d.Phi_Ts, np.eye(4))
    np.testing.assert_allclose(d.adapt_gain, -np.linalg.solve(d.Bbar, d.A_m), **tol)
    C = sysm.agents[0].C
    H = lambda b: C @ np.linalg.solve(np.eye(4) - d.A_m, b)  # noqa: E731
    np.testing.assert_allclose(d.um_gain, np.linalg.solve(H(d.B), H(d.B_um)), **tol)
    assert d.filter_pole == np.exp(-10.0 * 0.1)


def test_discrete_error_zeroed_one_sample_after_adaptation() -> None:
    """sigma = 0 and x_pred != x (an impulse sigma at k = 0 only): x_tilde(2) = 0 exactly.

    1e-12: x_tilde(2) is a difference of two O(0.1)-O(1) vectors computed with ~10 flops each
    (cond(Bbar) ~ 11), so rounding is ~1e-15; nothing else is left by the law.
    """
    sysm = _discrete_system()
    impulse = np.array([0.5, -0.3, 0.2, 0.1])
    _, _, xts = _run(sysm, 0.1, lambda k: impulse if k == 0 else np.zeros(4), 10, np.array([0.1, 0.2, -0.1, 0.0]))
    assert np.linalg.norm(xts[1]) > 0.1  # the predictor was wrong at k = 1 ...
    for k in range(2, 10):  # ... and right from the next sample on
        np.testing.assert_allclose(xts[k], 0.0, rtol=0, atol=1e-12)


def test_discrete_error_is_minus_last_disturbance() -> None:
    """For any sigma(k): x_tilde(k+1) = -Bbar sigma(k), with saturation active (to 1e-12, as above).

    The predictor is driven by the applied input, so clipping does not enter x_tilde.
    """
    sysm = _discrete_system()
    sysm = System(
        agents=(
            Agent(
                name="a0",
                A=sysm.agents[0].A,
                B=sysm.agents[0].B,
                C=sysm.agents[0].C,
                u_max=[0.05, 0.05],
                x0=np.zeros(4),
            ),
        ),
        time="discrete",
    )
    rng = np.random.default_rng(7)
    sig = rng.normal(size=(60, 4))
    ctrl, _, xts = _run(sysm, 0.1, lambda k: sig[k], 60, np.array([1.0, -1.0, 0.5, 0.0]))
    for k in range(59):
        np.testing.assert_allclose(xts[k + 1], -ctrl.design.Bbar @ sig[k], rtol=0, atol=1e-12)


def test_discrete_constant_disturbance_settles_as_stated() -> None:
    """Constant sigma: ``x_tilde = -Bbar sigma`` from the second sample on, and at rest
    ``sigma_hat = Bbar^{-1} A_m Bbar sigma`` and ``y = C Bbar sigma``.

    x_tilde is exact after one sample (1e-12, as above). The loop converges (2000 samples,
    slowest A_m eigenvalue 0.953, 0.953^2000 ~ 1e-42), so y is at its rest value to rounding
    (1e-12 on O(1) entries).
    """
    sysm = _discrete_system()
    ctrl, xs, xts = _run(sysm, 0.1, SIGMA4, 2000, np.array([0.1, 0.0, 0.0, 0.0]))
    d = ctrl.design
    for xt in xts[1:]:
        np.testing.assert_allclose(xt, -d.Bbar @ SIGMA4, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ctrl.sigma_hat, np.linalg.solve(d.Bbar, d.A_m @ d.Bbar @ SIGMA4), rtol=0, atol=1e-12)
    C = sysm.agents[0].C
    np.testing.assert_allclose(C @ xs[-1], C @ d.Bbar @ SIGMA4, rtol=0, atol=1e-12)


# -- assumptions that fail ------------------------------------------------------------------------
def _message(excinfo: pytest.ExceptionInfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg  # one line
    return msg


def test_b_direction_differs_between_vertices() -> None:
    """An uncertain input gain (B and 1.1 B: the same span) is matched uncertainty and accepted; an input
    direction that differs between vertices is refused."""
    _, _, B, _ = _random_matrices()
    design(_system(B=[B, 1.1 * B]), 0, 0.01, L1Params())
    turned = B + 0.3 * np.random.default_rng(5).normal(size=B.shape)
    with pytest.raises(ConfigError) as exc:
        design(_system(B=[B, turned]), 0, 0.01, L1Params())
    assert _message(exc) == (
        "l1: agent 'a0': the input directions of B differ between vertices (L1 needs a known "
        "input direction; an uncertain gain along it is fine)"
    )


def test_b_rank_deficient() -> None:
    _, _, B, _ = _random_matrices()
    sysm = _system(B=np.hstack([B[:, :1], 2.0 * B[:, :1]]))
    with pytest.raises(ConfigError, match=r"^l1: agent 'a0': B has rank 1 < n_u = 2 ") as exc:
        L1AdaptiveController(sysm, 0, 0.01, L1Params())
    _message(exc)


def test_poles_need_a_single_input() -> None:
    with pytest.raises(ConfigError, match=r"^l1\.poles: agent 'a0' has n_u = 2 inputs; pole placement") as exc:
        design(_system(), 0, 0.01, L1Params(poles=(-1.0, -2.0, -3.0, -4.0)))
    _message(exc)


def test_poles_in_the_right_domain() -> None:
    """Discrete poles must lie in the unit circle; continuous ones in the left half plane."""
    A, B = [[1.0, 0.1], [0.0, 1.0]], [[0.005], [0.1]]
    disc = _system("discrete", A=A, B=B, C=[[1.0, 0.0]], vertices=False)
    d = design(disc, 0, 0.1, L1Params(poles=(0.5, 0.6)))
    # 1e-12: Ackermann on a 2x2 with a well-conditioned controllability matrix (cond ~ 20)
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(d.A_m).real), [0.5, 0.6], atol=1e-12)
    with pytest.raises(ConfigError, match=r"^l1\.poles: agent 'a0' is discrete-time; poles must lie inside"):
        design(disc, 0, 0.1, L1Params(poles=(-0.5, -2.0)))
    with pytest.raises(ConfigError, match=r"^l1\.poles: poles must be finite with negative real parts"):
        design(ChainSpec().system(), 0, 0.1, L1Params(poles=(0.5, 0.6)))


def test_q_weights_length() -> None:
    with pytest.raises(ConfigError) as exc:
        design(_system(name="r0"), 0, 0.01, L1Params(q_weights=(1.0, 1.0)))
    assert _message(exc) == "l1.q_weights: expected n_x = 4 values for agent 'r0', got 2"


def test_compensation_needs_square_dc_gain() -> None:
    """n_y = 4 outputs, n_u = 2 inputs: H_m(0) is 4x2; off, the design goes through."""
    sysm = _system(C=np.eye(4))
    with pytest.raises(ConfigError) as exc:
        design(sysm, 0, 0.01, L1Params())
    msg = _message(exc)
    assert msg.startswith(
        "l1: agent 'a0': unmatched compensation needs a square DC gain H_m(0), but n_y = 4 outputs != n_u = 2 inputs"
    )
    assert msg.endswith("set l1.compensate_unmatched = false")
    d = design(sysm, 0, 0.01, L1Params(compensate_unmatched=False))
    assert np.all(d.um_gain == 0.0) and d.um_gain.shape == (2, 2)


def test_compensation_needs_invertible_dc_gain() -> None:
    """n_y = n_u = 2 but H_m(0) = -C A_m^{-1} B of rank 1: its second row of C sees none of it."""
    base = _system()
    A_m = design(base, 0, 0.01, L1Params(compensate_unmatched=False)).A_m  # C does not enter A_m
    G = np.linalg.solve(A_m, base.agents[0].B[0])  # 4x2; rows of C orthogonal to both columns kill H_m(0)
    perp = unmatched_basis(G)  # 4x2, orthogonal to G's columns
    C = np.vstack([base.agents[0].C[0], perp[:, 0]])
    with pytest.raises(
        ConfigError,
        match=r"^l1: agent 'a0': unmatched compensation needs an invertible DC "
        r"gain H_m\(0\), but it is singular .*set l1\.compensate_unmatched = false$",
    ):
        design(_system(C=C), 0, 0.01, L1Params())


def test_bad_arguments() -> None:
    with pytest.raises(ConfigError, match=r"^i: agent index must be an integer in \[0, 1\)"):
        design(_system(), 1, 0.01, L1Params())
    with pytest.raises(ConfigError, match=r"^system: expected a System"):
        design(object(), 0, 0.01, L1Params())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^obs\.x_hat: expected shape \(4,\)"):
        L1AdaptiveController(_system(), 0, 0.01, L1Params()).step(_obs(0, np.zeros(2)))
    with pytest.raises(ConfigError, match=r"^l1\.q_weights:"):
        L1Params(q_weights=[1.0, -1.0, 1.0, 1.0])  # type: ignore[arg-type]
