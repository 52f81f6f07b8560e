"""Every method on every preset, in one process: stabilises, keeps its bounds, certificates by eigenvalues.

The presets are the chain (``paper``), the ``platoon``, the ``grid``, the ``ring`` and KBM's
single system (``kbm``). C-MPC runs where its polytope is small enough to take well under a
second per step (the chain and KBM); on the others its refusal, or its size, is checked instead.
"""

from __future__ import annotations

import numpy as np
import pytest

from rdlmpc.agents.base import CERTIFIED_STATUSES
from rdlmpc.agents.cmpc import CentralizedMPC
from rdlmpc.agents.cmpc_params import CMPCParams
from rdlmpc.agents.reference import simulate
from rdlmpc.launch.replay import RECHECK_TOL, recheck
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol.config import preset

#: Simulated seconds per run, and how much the state norm must have shrunk by then: each preset's
#: centralised LQR settles within its duration (tests/test_cases.py), and every method here is
#: stabilising with margin, so half the initial norm at this time is a loose floor, not a tuned one.
DURATION = {"paper": 10.0, "platoon": 10.0, "grid": 8.0, "ring": 8.0, "kbm": 3.0}
SHRINK = 0.5
#: C-MPC on the chain is tests/test_closed_loop.py's run (the same checks, and its cost ratios), not repeated here
RUNS = [(p, m) for p in DURATION for m in ("rd-lmpc", "d-mpc", "l1")] + [("kbm", "c-mpc")]


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("name, method", RUNS)
def test_method_on_preset(name: str, method: str) -> None:
    cfg = preset(name).replace(run={"duration": DURATION[name], "method": method})
    system = cfg.system_spec
    tr = simulate(cfg.scenario, method, cfg.method_params)
    assert np.all(np.abs(tr.u) <= system.u_max_vector() + 1e-12), "input bound"
    assert np.all(np.isfinite(tr.x))
    assert np.linalg.norm(tr.x[-1]) < SHRINK * np.linalg.norm(tr.x[0]), "did not stabilise"
    if method not in ("rd-lmpc", "c-mpc"):
        return
    d = discretise(system, cfg.run.Ts)
    checked = 0
    for row in tr.certificates:
        for i, c in enumerate(row):
            assert c is not None and c.status in CERTIFIED_STATUSES + ("fallback",)
            if c.status not in CERTIFIED_STATUSES or method == "c-mpc":
                continue  # C-MPC's blocks are checked in test_lmi / test_system
            a = system.agents[i]
            # eq. 20's decrease and input blocks rebuilt from the certificate's gamma, Q, F, K, alpha, beta
            # (replay's offline check, relative smallest eigenvalue >= -RECHECK_TOL)
            assert recheck(c, d.vertices[i], a.M, a.R, a.u_max) >= -RECHECK_TOL
            checked += 1
    if method == "rd-lmpc":
        assert checked >= 0.95 * tr.u.shape[0] * system.n_agents


@pytest.mark.parametrize("name, vertices", [("grid", 512)])
def test_cmpc_refuses_the_grid_with_its_vertex_count(name: str, vertices: int) -> None:
    cfg = preset(name)
    assert cfg.system_spec.n_whole_vertices == vertices
    with pytest.raises(ConfigError, match=rf"^c_mpc\.max_vertices: the whole system has {vertices} vertices"):
        CentralizedMPC(discretise(cfg.system_spec, cfg.run.Ts), CMPCParams())
    with pytest.raises(ConfigError, match=r"^c_mpc\.max_vertices"):
        cfg.replace(run={"method": "c-mpc"})
