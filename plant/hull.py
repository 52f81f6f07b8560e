"""How good is the polytope? The error of taking the hull of the discretised vertices as the
discretised set (continuous-time systems; zero in discrete time), and of holding the input
over a sample. Recorded with every run (``launch/recorder.py``), derived in ``docs/modelling.md``.
"""

from __future__ import annotations

import numpy as np

from .discrete import agent_model, discretise
from .system import System
from .validate import Array


def _hull_distance(p: Array, verts: list[Array]) -> float:
    """Frobenius distance from ``p`` to the convex hull of ``verts`` (a small NNLS with sum one)."""
    if len(verts) == 1:
        return float(np.linalg.norm(p - verts[0]))
    from scipy.optimize import nnls

    V = np.stack([v.ravel() for v in verts], axis=1)
    w = 1e3 * max(1.0, float(np.abs(V).max()))  # heavy row: sum(lambda) = 1 to ~1e-12
    lam, _ = nnls(np.vstack([V, w * np.ones((1, V.shape[1]))]), np.concatenate([p.ravel(), [w]]))
    lam = lam / lam.sum()
    return float(np.linalg.norm(p.ravel() - V @ lam))


def hull_error(system: System, Ts: float, samples: int = 41, seed: int = 0) -> dict[str, float]:
    """Error of taking the hull of the discretised vertices as the discretised hull.

    For every agent, the exact discretised ``[A B D](lambda)`` at ``samples`` convex weights
    (the segments between every pair of vertices, and as many seeded random points) is
    compared with the hull of its discretised vertex matrices: the Frobenius distance, absolute
    and relative to ``||[A B D](lambda)||``. Zero in discrete time (the polytope is given).

    Returns ``{"max_abs": ..., "max_rel": ..., "worst_agent": ...}``.
    """
    if hasattr(system, "system") and not isinstance(system, System):
        system = system.system()
    worst = (0.0, 0.0, -1)
    if system.time == "discrete":
        return {"max_abs": 0.0, "max_rel": 0.0, "worst_agent": -1}
    rng = np.random.default_rng(seed)
    for i, a in enumerate(system.agents):
        L = a.n_vertices
        if L == 1:
            continue
        verts = []
        for l in range(L):
            m = agent_model(system, i, Ts, np.eye(L)[l])
            verts.append(np.hstack([m.A, m.B, m.D]))
        points = []
        for l1 in range(L):
            for l2 in range(l1 + 1, L):
                for t in np.linspace(0.0, 1.0, samples):
                    points.append((1 - t) * np.eye(L)[l1] + t * np.eye(L)[l2])
        points += list(rng.dirichlet(np.ones(L), size=samples)) if L > 2 else []
        for lam in points:
            m = agent_model(system, i, Ts, lam)
            p = np.hstack([m.A, m.B, m.D])
            err = _hull_distance(p, verts)
            if err > worst[0]:
                worst = (err, err / np.linalg.norm(p), i)
    return {"max_abs": worst[0], "max_rel": worst[1], "worst_agent": worst[2]}


def held_input_error(system: System, Ts: float) -> float:
    """Largest entry of (exact whole ZOH) minus (per-agent held-neighbour ZOH), at the centre.

    The per-agent model ignores the neighbours' motion within a sample; this measures it. Zero
    in discrete time.
    """
    if hasattr(system, "system") and not isinstance(system, System):
        system = system.system()
    dc = discretise(system, Ts)
    Phi, Gam = dc.whole_nominal()
    approx_phi = np.zeros_like(Phi)
    approx_gam = np.zeros_like(Gam)
    for i, m in enumerate(dc.nominal):
        s = system.state_slices[i]
        approx_phi[s, s] = m.A
        approx_gam[s, system.input_slices[i]] = m.B
        for b, j in enumerate(m.neighbours):
            approx_phi[s, system.state_slices[j]] = m.D_block(b)
    return float(max(np.abs(Phi - approx_phi).max(), np.abs(Gam - approx_gam).max()))


__all__ = ["held_input_error", "hull_error"]
