"""Closed-loop runs of the four methods on the paper's preset (one process, reference loop).

Noise: NoiseSpec(0, 0) is accepted by the config but breaks the Kalman filters (see
test_dkf.py::test_noise_free_filter_stays_finite), so the "noise-free" runs use a tiny noise,
1e-12 variances (standard deviation 1e-6, four orders below the ~1e-2 scale of the transient).
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import pytest

from rdlmpc.agents.reference import simulate
from rdlmpc.plant.plant import Scenario
from rdlmpc.plant.uncertainty import NoiseSpec

DURATION = {"rd-lmpc": 20.0, "d-mpc": 20.0, "l1": 20.0, "c-mpc": 10.0}  # c-mpc is ~0.13 s per step
_RUNS: dict[str, tuple] = {}


def _run(method: str):
    if method not in _RUNS:
        sc = Scenario(noise=NoiseSpec(process=1e-12, measurement=1e-12), duration=DURATION[method], seed=0)
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tr = simulate(sc, method)
        _RUNS[method] = (tr, time.perf_counter() - t0)
    return _RUNS[method]


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("method", ["rd-lmpc", "c-mpc", "d-mpc", "l1"])
def test_method_stabilises_chain(method: str, capsys) -> None:
    """||x(T)|| <= 1e-2 ||x(0)|| and |u| <= 4, from the (open-loop unstable) paper initial state.

    Bound from measured runs (seed 0): final ratio 5.1e-4 (rd-lmpc, limited by the LMI fallback at small
    ||x||, see test_lmi.py), 6.7e-4 (c-mpc at 10 s), 3.0e-5 (d-mpc), 2.9e-5 (l1) -- so 1e-2 has margin
    while an unstable or merely bounded loop (open loop grows as e^{1.007 t}) fails it by far.
    The cost J = sum_k (x'x + u'u) on the true state is printed.
    """
    tr, wall = _run(method)
    x0, xT = np.linalg.norm(tr.x[0]), np.linalg.norm(tr.x[-1])
    cost = tr.cost()
    cost10 = float(tr.stage_costs()[:100].sum())  # first 10 s, comparable across methods
    with capsys.disabled():
        print(
            f"\n[{method}] T={DURATION[method]:.0f}s cost={cost:.6f} cost(0-10s)={cost10:.6f} "
            f"||x(T)||/||x(0)||={xT / x0:.3e} max|u|={np.abs(tr.u).max():.4f} wall={wall:.1f}s"
        )
    assert np.all(np.isfinite(tr.x))
    assert xT <= 1e-2 * x0
    assert np.abs(tr.u).max() <= 4.0
    # it converged, it did not just pass near zero: the last 2 s stay small too
    assert np.linalg.norm(tr.x[-20:], axis=1).max() <= 3e-2 * x0
    if tr.certificates[0][0] is not None:
        assert all(c.status != "none" for row in tr.certificates for c in row)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_cost_ordering(capsys) -> None:
    """Over the first 10 s, RD-LMPC's cost is within 10 % of centralized KBM (the paper: 1.0065;
    measured 1.017), printed with D-MPC's and L1's ratios."""
    c = {m: float(_run(m)[0].stage_costs()[:100].sum()) for m in DURATION}
    with capsys.disabled():
        print("\ncost ratios to c-mpc (0-10 s): " + ", ".join(f"{m}={c[m] / c['c-mpc']:.4f}" for m in c))
    assert c["rd-lmpc"] <= 1.10 * c["c-mpc"]


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_rdlmpc_certified_throughout() -> None:
    tr, _ = _run("rd-lmpc")
    statuses = [c.status for row in tr.certificates for c in row]
    # Clarabel now and then reports optimal_inaccurate (2 of 600 solves on this seed); each is a typed
    # fallback to the last certified gains. Certified throughout means: never without gains, and
    # fallbacks rare (<= 1 %), not the stale-gains-forever of a broken normalisation.
    assert statuses.count("none") == 0
    assert statuses.count("fallback") <= 0.01 * len(statuses), f"{statuses.count('fallback')} of {len(statuses)}"
