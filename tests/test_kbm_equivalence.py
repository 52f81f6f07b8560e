"""N = 1: RD-LMPC's eq. 20 is KBM's LMI (issue 24), and what the estimation error adds to it.

Kothare, Balakrishnan & Morari (1996), Example 1 (the ``kbm`` preset). Without neighbours the input LMI has no
Young factor (``docs/modelling.md``, "The input bound without sqrt2"), so with the estimate exact RD-LMPC's
``gamma(0)`` is KBM's; on the preset (theta measured only) the containment of the estimation-error ellipsoid is
all that differs (``docs/modelling.md``, same section). Every solution is checked here by eigenvalues of KBM's
blocks rebuilt from the returned ``Q, Y, gamma``, not by the solver's status.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from rdlmpc.agents.cmpc import CentralizedMPC
from rdlmpc.agents.cmpc_params import CMPCParams
from rdlmpc.agents.lmi import AgentLMI
from rdlmpc.launch.api import load_config, simulate
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.system import System

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_system import _kbm_reference  # noqa: E402  (the independent transcription of KBM's LMIs)

PRESET = Path(__file__).resolve().parent.parent / "protocol" / "presets" / "kbm.toml"
#: KBM's gamma(0) on their Example 1 at x0 = (0.05, 0) (issue 24's figure, C-MPC and the transcription agree).
KBM_GAMMA0 = 0.009716
#: The issue's target: RD-LMPC's gamma(0) within 0.1 % of KBM's.
TARGET_REL = 1e-3
#: RD-LMPC's and C-MPC's LMIs impose every block >= 1e-7 I on data normalised by ||x|| (entries of order one,
#: gamma / ||x||^2 ~ 4 here); the transcription imposes >= 0 unnormalised. That margin moves the optimum by a
#: first-order amount margin x (dual multipliers): measured 1.1e-6 relative; 1e-5 leaves room for Clarabel's
#: 1e-8 gap and feasibility tolerances.
REF_REL = 1e-5
#: RD-LMPC against C-MPC: the same margin on the same normalised problem, up to the containment multiplier
#: (a free variable at E = 0) and the order of the blocks; measured 1.3e-7 relative, so ten times the margin.
CMPC_REL = 1e-6
#: A block counts as PSD at the returned values when its smallest eigenvalue is >= -1e-7 max(1, max|entry|),
#: the controller's acceptance (cert_tol), here on KBM's blocks rebuilt in original coordinates.
EIG_TOL = 1e-7


def _kbm_model():
    s = System.from_toml(PRESET)
    d = discretise(s, 0.1)
    return s.agents[0], d


def _kbm_blocks_psd(vertices, M, R, u_max, x, Q, Y, gamma) -> None:
    """KBM's Theorem 1 blocks and their input bound (F Q F')_hh <= u_max_h^2, rebuilt here, at the returned values."""
    n, m = Y.shape[1], Y.shape[0]
    lam, vec = np.linalg.eigh(M)
    Mh = (vec * np.sqrt(np.clip(lam, 0, None))) @ vec.T
    Rh = np.sqrt(R) if np.ndim(R) == 0 else np.linalg.cholesky(R).T
    Z = np.zeros
    blocks = [np.block([[np.ones((1, 1)), x[None, :]], [x[:, None], Q]])]
    for v in vertices:
        V = v.A @ Q + v.B @ Y
        blocks.append(
            np.block(
                [
                    [Q, V.T, Q @ Mh, Y.T @ Rh.T],
                    [V, Q, Z((n, n)), Z((n, m))],
                    [Mh @ Q, Z((n, n)), gamma * np.eye(n), Z((n, m))],
                    [Rh @ Y, Z((m, n)), Z((m, n)), gamma * np.eye(m)],
                ]
            )
        )
    for b in blocks:
        b = 0.5 * (b + b.T) / max(1.0, float(np.abs(b).max()))  # relative, as the controller accepts
        assert np.linalg.eigvalsh(b).min() >= -EIG_TOL
    F = np.linalg.solve(Q.T, Y.T).T
    assert np.all(np.diag(F @ Q @ F.T) <= u_max**2 * (1 + EIG_TOL))


def _full_state_config(tmp_path: Path):
    """The preset with the full state measured (C = I) and negligible noise (variances 1e-14: the error
    ellipsoid is then ~3e-7 against ||x0|| = 0.05, a 1e-5 effect on gamma, below the tolerance asked)."""
    txt = PRESET.read_text()
    for old, new in (
        ("C = [[1.0, 0.0]]", "C = [[1.0, 0.0], [0.0, 1.0]]"),
        ('output_units = ["rad"]', 'output_units = ["rad", "rad/s"]'),  # y = x: the state's units
        ('method = "c-mpc"', 'method = "rd-lmpc"'),
        ("process = 1e-10", "process = 1e-14"),
        ("measurement = 1e-10", "measurement = 1e-14"),
    ):
        assert old in txt
        txt = txt.replace(old, new)
    path = tmp_path / "kbm_full_state.toml"
    path.write_text(txt)
    return load_config(str(path)).replace(run={"duration": 0.1})


@pytest.mark.timeout(120)
def test_n1_full_state_gamma0_is_kbm(tmp_path) -> None:
    """RD-LMPC's certificate at tick 0 (the reference loop, C = I, negligible noise) is KBM's gamma(0)."""
    a, d = _kbm_model()
    x0 = np.asarray(a.x0, dtype=float)
    ref = _kbm_reference(d.whole_vertices(), a.M, a.R, a.u_max, x0)
    assert ref == pytest.approx(KBM_GAMMA0, rel=TARGET_REL)  # the transcription reproduces the figure
    cert = simulate(_full_state_config(tmp_path)).certificates[0][0]
    assert cert.gamma == pytest.approx(KBM_GAMMA0, rel=TARGET_REL)
    # the estimation error left is ~3e-7: its share of gamma ~ 2 ||E|| / ||x|| ~ 1.2e-5 (see _full_state_config)
    assert cert.gamma == pytest.approx(ref, rel=REF_REL + 3e-5)
    _kbm_blocks_psd(
        d.vertices[0],
        a.M,
        a.R,
        a.u_max,
        np.asarray(cert.x_hat),
        np.array(cert.Q),
        np.array(cert.F) @ np.array(cert.Q),
        cert.gamma,
    )


@pytest.mark.timeout(120)
def test_n1_lmi_at_zero_error_is_kbm_to_solver_accuracy() -> None:
    """Eq. 20 at the exact estimate (E = 0): KBM's gamma to the solver's accuracy, against the transcription and
    C-MPC."""
    a, d = _kbm_model()
    x0 = np.asarray(a.x0, dtype=float)
    sol = AgentLMI(d.vertices[0], a.M, a.R, a.u_max).solve(x0, 0.15, 1.0)  # no neighbours: kappa and beta unused
    assert sol.ok
    _kbm_blocks_psd(d.vertices[0], a.M, a.R, a.u_max, x0, sol.Q, sol.Y, sol.gamma)
    assert sol.gamma == pytest.approx(_kbm_reference(d.whole_vertices(), a.M, a.R, a.u_max, x0), rel=REF_REL)
    cmpc = CentralizedMPC(d, CMPCParams()).step(0, x0).certificate
    assert min(cmpc.lmi_min_eig) >= -EIG_TOL
    assert sol.gamma == pytest.approx(cmpc.gamma, rel=CMPC_REL)


@pytest.mark.timeout(180)
def test_kbm_preset_difference_is_the_estimation_error() -> None:
    """gamma(E) for the error ellipsoid {x + E w : ||w|| <= 1}: non-decreasing in E's size, KBM's at E = 0 and
    tending to it as E -> 0, and above the bound max_w gamma_KBM(x + E w) (docs/modelling.md, "The input bound
    without sqrt2": the containment makes every point of the ellipsoid a KBM initial state at once)."""
    a, d = _kbm_model()
    x0 = np.asarray(a.x0, dtype=float)
    lmi = AgentLMI(d.vertices[0], a.M, a.R, a.u_max)
    # an error shape like the preset's: the angle measured (small error), the rate not (larger), correlated
    E0 = np.array([[2e-3, 0.0], [6e-3, 2e-2]])
    g0 = _kbm_reference(d.whole_vertices(), a.M, a.R, a.u_max, x0)
    last = None
    for t in (0.0, 1e-3, 1e-2, 0.1, 0.3, 1.0):
        E = t * E0
        sol = lmi.solve(x0, 0.0, 1.0, E)
        assert sol.ok
        _kbm_blocks_psd(d.vertices[0], a.M, a.R, a.u_max, x0, sol.Q, sol.Y, sol.gamma)
        # the containment at the returned (Q, lam), by eigenvalues
        blk = np.block(
            [
                [np.full((1, 1), 1.0 - sol.containment_multiplier), np.zeros((1, 2)), x0[None, :]],
                [np.zeros((2, 1)), sol.containment_multiplier * np.eye(2), E.T],
                [x0[:, None], E, sol.Q],
            ]
        )
        assert np.linalg.eigvalsh(blk).min() >= -EIG_TOL
        # a larger ellipsoid is a smaller feasible set: gamma non-decreasing (up to the solver's 1e-6, CMPC_REL)
        if last is not None:
            assert sol.gamma >= last * (1 - CMPC_REL)
        last = sol.gamma
        if t == 0.0:
            assert sol.gamma == pytest.approx(g0, rel=REF_REL)
        if t == 1e-3:
            # E -> 0: gamma(E) -> gamma(0); the excess is first order in ||E|| / ||x||, here ~4e-4
            assert abs(sol.gamma / g0 - 1) <= 2 * np.linalg.norm(E, 2) / np.linalg.norm(x0) + REF_REL
        # the lower bound: KBM's gamma at points of the ellipsoid (w along E's columns' directions, both signs)
        for w in (np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), np.array([0.0, -1.0])):
            lb = _kbm_reference(d.whole_vertices(), a.M, a.R, a.u_max, x0 + E @ w)
            assert sol.gamma >= lb * (1 - REF_REL)
    assert last > g0 * 1.05  # at the preset's size the error ellipsoid costs something: the test can fail


@pytest.mark.timeout(120)
def test_cmpc_reuses_its_last_certificate_while_the_state_is_inside_its_ellipsoid(monkeypatch) -> None:
    """A failed KBM solve: the last certificate re-checked at the new state (its decrease and input blocks do not
    depend on the state), certified while the state lies in its ellipsoid, the fallback outside it. The reused
    certificate is checked here by KBM's blocks rebuilt at the new state, not by its status."""
    import rdlmpc.agents.fastsolve as fastsolve

    a, d = _kbm_model()
    c = CentralizedMPC(d, CMPCParams())
    x0 = np.asarray(a.x0, dtype=float)
    good = c.step(0, x0).certificate
    assert good.status == "optimal"
    monkeypatch.setattr(fastsolve, "solve_with", lambda *args, **kw: ("infeasible", True, 0.0))
    Q, F = np.array(good.Q), np.array(good.F)
    depth = float(x0 @ np.linalg.solve(Q, x0))  # <= 1: x0 is in its certificate's ellipsoid
    inside = 0.5 * x0
    d1 = c.step(1, inside)
    cert = d1.certificate
    assert cert.status == "reused" and not cert.fallback and "re-checked" in cert.detail, cert.detail
    assert cert.gamma == good.gamma
    np.testing.assert_array_equal(cert.F, good.F)
    np.testing.assert_array_equal(d1.u, np.clip(F @ inside, -a.u_max, a.u_max))
    assert min(cert.lmi_min_eig) >= -EIG_TOL
    _kbm_blocks_psd(d.vertices[0], a.M, a.R, a.u_max, inside, Q, F @ Q, good.gamma)
    outside = 1.5 * x0 / np.sqrt(depth)  # x'Q^-1x = 2.25: not in the ellipsoid
    cert = c.step(2, outside).certificate
    assert cert.status == "fallback" and cert.fallback
