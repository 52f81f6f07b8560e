"""Tests of the per-link L1 adaptive controller (no network)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from rdlmpc.agents.base import LocalObservation
from rdlmpc.agents.l1 import L1AdaptiveController, design
from rdlmpc.agents.l1_params import L1Params
from rdlmpc.plant.discrete import zoh
from rdlmpc.plant.model import ChainSpec, true_step
from rdlmpc.plant.validate import ConfigError

SIGMA = np.array([0.3, -0.2])  # constant [matched, unmatched] disturbance
B_UM = np.array([[1.0], [0.0]])  # the chain's unmatched direction (the angle row); design() derives it


def _obs(k: int, x: np.ndarray, z: np.ndarray | None = None) -> LocalObservation:
    return LocalObservation(k=k, x_hat=np.asarray(x, dtype=float), z_hat=np.zeros(0) if z is None else z)


def _single_link(Ts: float, t_end: float, params: L1Params) -> tuple[L1AdaptiveController, np.ndarray]:
    """Link 0 of the paper's chain alone, with ``B sigma_m + B_um sigma_um`` added; exact ZOH."""
    spec = ChainSpec()
    ctrl = L1AdaptiveController(spec.system(), 0, Ts, params)
    Bbar = np.hstack([spec.B_i(0), B_UM])
    Phi, G = zoh(spec.A_ii(0), np.hstack([spec.B_i(0), Bbar]), Ts)
    x = np.array([0.1, 0.0])
    for k in range(int(round(t_end / Ts))):
        u = ctrl.step(_obs(k, x)).u
        x = Phi @ x + G @ np.concatenate([u, SIGMA])
    return ctrl, x


# -- the piecewise-constant adaptation law ---------------------------------------
@pytest.mark.parametrize("Ts", [0.1, 0.01, 0.001])
def test_adaptation_converges_to_constant_disturbance(Ts: float) -> None:
    """With a constant sigma the law is one sample late, which leaves an O(Ts) bias.

    At the equilibrium the link is at rest, so the sampled plant and the predictor agree
    exactly and the steady state is known in closed form: ``x_tilde = -Phi(Ts) Bbar sigma``
    and ``sigma_hat = Bbar^{-1} e^{A_m Ts} Bbar sigma``. We check both to 1e-9, and that the
    bias ``||sigma_hat - sigma|| / ||sigma||`` is below ``1.2 ||A_m|| Ts`` (first-order term of
    ``e^{A_m Ts} - I``, with a margin for the second-order one): about 10 % at Ts = 0.1,
    0.1 % at Ts = 0.001. ``||x_tilde|| / ||sigma||`` is likewise below ``1.1 Ts``.
    """
    ctrl, _ = _single_link(Ts, 20.0, L1Params())
    d = ctrl.design
    Bbar = np.hstack([ChainSpec().B_i(0), B_UM])
    np.testing.assert_allclose(ctrl.x_tilde, -d.Phi_Ts @ Bbar @ SIGMA, atol=1e-9)
    np.testing.assert_allclose(ctrl.sigma_hat, np.linalg.solve(Bbar, d.Phi_m @ Bbar @ SIGMA), atol=1e-9)
    rel = np.linalg.norm(ctrl.sigma_hat - SIGMA) / np.linalg.norm(SIGMA)
    assert rel <= 1.2 * np.linalg.norm(d.A_m, 2) * Ts
    assert np.linalg.norm(ctrl.x_tilde) <= 1.1 * Ts * np.linalg.norm(SIGMA)


def test_adaptation_is_exact_in_the_limit() -> None:
    """At Ts = 1 ms sigma_hat is within 0.2 % of sigma and x_tilde within 1e-3 ||sigma||."""
    ctrl, _ = _single_link(1e-3, 20.0, L1Params())
    assert np.linalg.norm(ctrl.sigma_hat - SIGMA) <= 2e-3 * np.linalg.norm(SIGMA)
    assert np.linalg.norm(ctrl.x_tilde) <= 1e-3 * np.linalg.norm(SIGMA)


def test_unmatched_compensation_removes_steady_angle() -> None:
    """The DC compensation brings the angle's steady offset from ~0.26 to ~0.02 at Ts = 0.1."""
    _, x_on = _single_link(0.1, 40.0, L1Params(compensate_unmatched=True))
    _, x_off = _single_link(0.1, 40.0, L1Params(compensate_unmatched=False))
    assert abs(x_on[0]) < 0.1 * abs(x_off[0])
    # the rate cannot be corrected: at rest x_2 = -sigma_um whatever u is
    np.testing.assert_allclose([x_on[1], x_off[1]], -SIGMA[1], atol=1e-9)


# -- design ------------------------------------------------------------------------
def test_design_matrices() -> None:
    spec, Ts = ChainSpec(), 0.1
    d = design(spec.system(), 1, Ts, L1Params())
    np.testing.assert_array_equal(d.B_um, B_UM)
    A_m = spec.A_ii(1) - spec.B_i(1) @ d.k_m
    np.testing.assert_allclose(d.A_m, A_m)
    # the augmented exponential agrees with the closed form when A_m is invertible
    np.testing.assert_allclose(d.Phi_Ts, np.linalg.solve(A_m, d.Phi_m - np.eye(2)), atol=1e-12)
    # LQR with the paper's weights M = I, R = 1
    np.testing.assert_allclose(d.k_m, [[0.677033, 1.534297]], atol=1e-6)
    assert d.filter_pole == pytest.approx(np.exp(-10.0 * Ts))
    # static unmatched compensation H_m(0)^{-1} H_um(0), H(0) = -c A_m^{-1} b
    H = lambda b: float(-(np.array([[1.0, 0.0]]) @ np.linalg.solve(A_m, b))[0, 0])  # noqa: E731
    assert d.um_gain.shape == (1, 1)
    assert d.um_gain.item() == pytest.approx(H(B_UM) / H(spec.B_i(1)))
    assert np.all(design(spec, 1, Ts, L1Params(compensate_unmatched=False)).um_gain == 0.0)
    # a ChainSpec is still accepted, and gives the same design
    np.testing.assert_array_equal(design(spec, 1, Ts, L1Params()).adapt_gain, d.adapt_gain)


def test_pole_placement() -> None:
    d = design(ChainSpec(), 0, 0.1, L1Params(poles=(-1.0 + 0.5j, -1.0 - 0.5j)))
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(d.A_m)), [-1 - 0.5j, -1 + 0.5j], atol=1e-12)
    d = design(ChainSpec(), 0, 0.1, L1Params(poles=(-2.0, -2.0)))  # repeated poles are fine
    np.testing.assert_allclose(np.linalg.eigvals(d.A_m), [-2.0, -2.0], atol=1e-6)


def test_reset_and_saturation() -> None:
    spec = ChainSpec(u_max=0.05)
    ctrl = L1AdaptiveController(spec.system(), 0, 0.1, L1Params())
    xs = [np.array([0.1, 0.0]), np.array([0.3, -0.4]), np.array([0.2, 0.1])]
    first = [ctrl.step(_obs(k, x)).u.copy() for k, x in enumerate(xs)]
    ctrl.reset()
    again = [ctrl.step(_obs(k, x)).u.copy() for k, x in enumerate(xs)]
    np.testing.assert_array_equal(first, again)
    assert max(abs(u[0]) for u in first) <= 0.05
    dec = ctrl.step(_obs(3, xs[0]))
    assert dec.certificate is None and dec.plan.shape == (0, 2)


# -- closed loop on the paper's chain -----------------------------------------------
ALPHAS = {
    "minus1": lambda t: -np.ones(3),
    "zero": lambda t: np.zeros(3),
    "plus1": lambda t: np.ones(3),
    "sinusoid": lambda t: np.sin(0.5 * t + 2.1 * np.arange(3)),
}


def run_chain(alpha, steps: int, Ts: float = 0.1, params: L1Params | None = None):
    """Three L1 controllers on the true chain, fed the true state; returns states and inputs."""
    spec = ChainSpec()
    params = L1Params() if params is None else params
    system = spec.system()
    ctrls = [L1AdaptiveController(system, i, Ts, params) for i in range(spec.n_links)]
    x = spec.x0_vector()
    X, U = [x], []
    for k in range(steps):
        u = np.empty(spec.n_links)
        for i, c in enumerate(ctrls):
            z = np.concatenate([x[2 * j : 2 * j + 2] for j in spec.neighbours(i)])
            u[i] = c.step(_obs(k, x[2 * i : 2 * i + 2], z)).u[0]
        x = true_step(spec, x, u, alpha(k * Ts), Ts)
        X.append(x)
        U.append(u)
    return np.array(X), np.array(U)


@pytest.mark.parametrize("name", list(ALPHAS))
def test_closed_loop_chain(name: str) -> None:
    X, U = run_chain(ALPHAS[name], 600)  # 60 s
    norms = np.linalg.norm(X, axis=1)
    assert norms[-1] < 1e-3 * norms[0]
    assert np.all(norms[-50:] < 1e-3 * norms[0])  # and it stays there
    assert np.abs(U).max() <= 4.0


def test_closed_loop_cost_alpha0() -> None:
    """Cost and smoothness over 20 s at alpha = 0 (figures quoted for the RD-LMPC comparison)."""
    X, U = run_chain(ALPHAS["zero"], 200)
    cost = float(np.sum(X[:-1] ** 2) + np.sum(U**2))
    tv = float(np.sum(np.abs(np.diff(U[:, 0]))))
    assert cost == pytest.approx(1.2408, abs=1e-3)
    assert tv == pytest.approx(0.2560, abs=1e-3)


# -- bad parameters -------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"omega_c": 0.0}, "l1.omega_c"),
        ({"omega_c": -5.0}, "l1.omega_c"),
        ({"omega_c": float("nan")}, "l1.omega_c"),
        ({"omega_c": "10"}, "l1.omega_c"),
        ({"r_weight": 0.0}, "l1.r_weight"),
        ({"q_weights": (-1.0, 1.0)}, "l1.q_weights"),
        ({"q_weights": (0.0, 0.0)}, "l1.q_weights"),
        ({"q_weights": ()}, "l1.q_weights"),
        ({"q_weights": (1.0, 1j)}, "l1.q_weights"),
        ({"poles": (-1.0 + 1j, -1.0 + 2j)}, "l1.poles"),
        ({"poles": (float("nan"), -1.0)}, "l1.poles"),
        ({"compensate_unmatched": "yes"}, "l1.compensate_unmatched"),
    ],
)
def test_bad_params(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match="^" + re.escape(field) + ":"):
        L1Params(**kwargs)


@pytest.mark.parametrize(
    "kwargs",
    [{"q_weights": (1.0,)}, {"q_weights": (1.0, 1.0, 1.0)}, {"poles": (1.0, -1.0)}, {"poles": (-1.0,)}],
)
def test_params_that_do_not_fit_the_link(kwargs: dict) -> None:
    """Lengths (n_x) and pole stability depend on the agent, so design() checks them."""
    field = "l1." + next(iter(kwargs))
    with pytest.raises(ConfigError, match="^" + re.escape(field) + ":"):
        design(ChainSpec().system(), 0, 0.1, L1Params(**kwargs))


@pytest.mark.parametrize(
    ("args", "field"),
    [((3, 0.1), "i"), ((-1, 0.1), "i"), ((0, 0.0), "Ts"), ((0, float("inf")), "Ts")],
)
def test_bad_controller_args(args: tuple, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"^{field}:"):
        L1AdaptiveController(ChainSpec(), args[0], args[1], L1Params())
    with pytest.raises(ConfigError, match=r"^params:"):
        L1AdaptiveController(ChainSpec(), 0, 0.1, {"omega_c": 1.0})  # type: ignore[arg-type]
