"""This project's Lasso QPs (``agents/horizon_qp.py``) through Clarabel and the dense QP solvers on PyPI.

Run::

    python benchmarks/qp_solvers.py                       # fast and paper presets, N = 3, 10 s each
    python benchmarks/qp_solvers.py --ab OLD_TREE         # the dense path of another source tree against this one's
    pip install piqp proxsuite                            # the optional candidates (skipped when absent)

The QPs are captured from the reference loop (``benchmarks/control_step.py``'s ``_Loop``, the dense path off,
so every QP reaches Clarabel as ``HorizonQP`` builds it), then each is solved by every candidate in turn, the
order reversed at every QP (so a change of load hits all alike). Timed: the thread's CPU of one solve with its
Python set-up, from the QP's data (``||L U + c||^2``, the Lasso weight, the bounds, ``u_0``'s certified
interval, the terminal set).

- ``clarabel``: the compiled cone program, as ``HorizonQP`` solved it before the dense path;
- ``daqp``: the dense path as ``HorizonQP`` takes it (``agents/denseqp.py``: the QP without its terminal cone,
  positive-definite sign split, DAQP's workspace set up once per certificate, each solve from a cold working set,
  then the cone checked);
- ``piqp``, ``proxsuite``, ``osqp``: the same split QP, set up and solved per call (dense interfaces where the
  solver has one), tolerances 1e-9.

Printed per candidate: median and p99 (us), the largest objective excess over the best answer of that QP
(normalised units; Clarabel's gap tolerance is 1e-8 (1 + |J|)), and how often the terminal set cut the
relaxation's minimiser off (then the dense path hands the QP to Clarabel).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from control_step import WARM_TICKS, _alias_tree, _Loop, _modules  # noqa: E402

from rdlmpc.agents.denseqp import DenseLassoQP  # noqa: E402


def capture(preset: str, n_links: int, duration: float) -> list[tuple[object, dict]]:
    """``(the agent's HorizonQP, its QP's values)`` of every QP solved after the warm-up."""
    got: list[tuple[object, dict]] = []
    loop = _Loop(_modules("rdlmpc"), n_links, duration, preset, dense=False)
    for a in loop.agents:
        qp = a.controller.qp
        solve = qp.solver.solve

        def spy(values, qp=qp, solve=solve):
            if loop_k[0] >= WARM_TICKS:
                got.append((qp, {k: (v.copy() if hasattr(v, "copy") else v) for k, v in values.items()}))
            return solve(values)

        qp.solver.solve = spy
    loop_k = [0]
    for k in range(loop.n_ticks):
        loop_k[0] = k
        loop.tick(k)
    return got


def _split(v: dict) -> tuple:
    L, c = v["cost_factor"], v["cost_offset"]
    n = len(c)
    Hq = 2.0 * L.T @ L
    f = 2.0 * L.T @ c
    w = float(abs(v["lasso_weight"][0, 0]))
    A = np.zeros((1, 2 * n))
    A[0, 0], A[0, n] = 1.0, -1.0
    ub = np.full(2 * n, float(v["u_max"][0]))
    lo, hi = float(v.get("cert_lo", -1e20)), float(v.get("cert_hi", 1e20))
    return n, np.block([[Hq, -Hq], [-Hq, Hq]]), np.concatenate([f + w, w - f]), A, ub, lo, hi


def s_clarabel(qp, v):
    r = qp.solver.compiled.solve(v)
    return np.asarray(r.values["U"]) if r.values else None


def s_daqp(qp, v, dense: dict = {}):  # noqa: B006  (one DenseLassoQP per agent, as HorizonQP keeps it)
    d = dense.get(id(qp))
    if d is None:
        weights = np.abs(np.diag(np.atleast_2d(qp._S_value)))
        floor = float(np.linalg.eigvalsh(qp._R_half.T @ qp._R_half)[0])  # HorizonQP's floor on H_k
        d = dense[id(qp)] = DenseLassoQP(qp.H, qp.m, weights, interval="cert_lo" in v, floor=floor)
    lw = float(np.abs(v["lasso_weight"]).max())
    s = float(np.abs(qp._S_value).max()) / lw if lw else 1.0  # the scale: lasso_weight is S / s
    status, U, _ = d.solve(
        v["cost_factor"], v["cost_offset"], s, v["u_max"], v.get("cert_lo", -np.inf), v.get("cert_hi", np.inf)
    )
    if U is None:
        return None
    r = v["terminal_set_map"] @ U + v["terminal_set_offset"]
    return U if float(r @ r) <= 1.0 else s_clarabel(qp, v)


def s_piqp(qp, v):
    import piqp

    n, H2, f2, A, ub, lo, hi = _split(v)
    s = piqp.DenseSolver()
    s.settings.verbose = False
    s.setup(H2, f2, None, None, A, np.array([lo]), np.array([hi]), np.zeros(2 * n), ub)
    s.solve()
    return s.result.x[:n] - s.result.x[n:]


def s_proxsuite(qp, v):
    import proxsuite

    n, H2, f2, A, ub, lo, hi = _split(v)
    p = proxsuite.proxqp.dense.QP(2 * n, 0, 1, True)
    p.settings.eps_abs = 1e-9
    p.init(H2, f2, None, None, A, np.array([lo]), np.array([hi]), np.zeros(2 * n), ub)
    p.solve()
    return p.results.x[:n] - p.results.x[n:]


def s_osqp(qp, v):
    import osqp
    import scipy.sparse as sp

    n, H2, f2, A, ub, lo, hi = _split(v)
    m = osqp.OSQP()
    m.setup(
        sp.csc_matrix(np.triu(H2)),
        f2,
        sp.csc_matrix(np.vstack([np.eye(2 * n), A])),
        np.concatenate([np.zeros(2 * n), [lo]]),
        np.concatenate([ub, [hi]]),
        verbose=False,
        eps_abs=1e-9,
        eps_rel=1e-9,
        polishing=True,
        max_iter=20000,
    )
    r = m.solve()
    return r.x[:n] - r.x[n:]


CANDIDATES = {
    "clarabel": (s_clarabel, None),
    "daqp": (s_daqp, "daqp"),
    "piqp": (s_piqp, "piqp"),
    "proxsuite": (s_proxsuite, "proxsuite"),
    "osqp": (s_osqp, "osqp"),
}


def objective(v: dict, U: np.ndarray) -> float:
    """The QP's normalised objective at ``U`` (the terminal slack as the penalty of its excess)."""
    L, c = v["cost_factor"], v["cost_offset"]
    lasso = float(np.abs(v["lasso_weight"]).max()) * float(np.abs(U).sum())
    r = v["terminal_set_map"] @ U + v["terminal_set_offset"]
    return float(np.sum((L @ U + c) ** 2)) + lasso + 1e4 * max(0.0, float(np.sqrt(r @ r)) - 1.0)


def dense_ab(old_tree: Path, presets: list[str], n_links: int, duration: float) -> None:
    """``DenseLassoQP`` of ``old_tree`` against this tree's on the same captured QPs, one instance of each per agent
    (as ``HorizonQP`` keeps it), alternated QP by QP (which goes first alternates): thread CPU of a solve with its
    Python set-up, and the largest difference of the answers (normalised units)."""
    import importlib
    import tempfile

    _alias_tree(old_tree, Path(tempfile.mkdtemp()), "rdlmpc_old")
    old_cls = importlib.import_module("rdlmpc_old.agents.denseqp").DenseLassoQP
    for preset in presets:
        qps = capture(preset, n_links, duration)
        inst: dict[int, dict] = {}
        t: dict[str, list[float]] = {"old": [], "new": []}
        diff = 0.0
        for i, (qp, v) in enumerate(qps):
            if id(qp) not in inst:
                w = np.abs(np.diag(np.atleast_2d(qp._S_value)))
                floor = float(np.linalg.eigvalsh(qp._R_half.T @ qp._R_half)[0])
                iv = "cert_lo" in v
                inst[id(qp)] = {
                    "old": old_cls(qp.H, qp.m, w, interval=iv),
                    "new": DenseLassoQP(qp.H, qp.m, w, iv, floor),
                }
            lw = float(np.abs(v["lasso_weight"]).max())
            s = float(np.abs(qp._S_value).max()) / lw if lw else 1.0
            args = (
                v["cost_factor"],
                v["cost_offset"],
                s,
                v["u_max"],
                v.get("cert_lo", -np.inf),
                v.get("cert_hi", np.inf),
            )
            out = {}
            for k in ("old", "new") if i % 2 == 0 else ("new", "old"):
                c0 = time.thread_time()
                out[k] = inst[id(qp)][k].solve(*args)[1]
                t[k].append(time.thread_time() - c0)
            if out["old"] is not None and out["new"] is not None:
                diff = max(diff, float(np.abs(out["old"] - out["new"]).max()))
        med = {k: 1e6 * float(np.median(x)) for k, x in t.items()}
        p99 = {k: 1e6 * float(np.percentile(x, 99)) for k, x in t.items()}
        print(
            f"{preset}: {len(qps)} QPs; old median {med['old']:.1f} p99 {p99['old']:.1f} us, new median "
            f"{med['new']:.1f} p99 {p99['new']:.1f} us (new/old {med['new'] / med['old']:.2f} and "
            f"{p99['new'] / p99['old']:.2f}); largest |U_new - U_old| {diff:.2e}; load average {os.getloadavg()[0]:.1f}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="*", default=["fast", "paper"])
    ap.add_argument("--n", type=int, default=3, help="links")
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds per preset")
    ap.add_argument(
        "--only",
        nargs="*",
        choices=list(CANDIDATES),
        help="these candidates alone (default: all "
        "installed; one alone is timed without the others' cache traffic in between)",
    )
    ap.add_argument("--ab", type=Path, metavar="OLD_TREE", help="only the dense path: OLD_TREE's against this one's")
    args = ap.parse_args()
    if args.ab:
        dense_ab(args.ab, args.presets, args.n, args.duration)
        return
    names = [
        k
        for k, (_, mod) in CANDIDATES.items()
        if (mod is None or importlib.util.find_spec(mod)) and (not args.only or k in args.only or k == "clarabel")
    ]
    print(f"candidates: {names} (not run: {[k for k in CANDIDATES if k not in names]})")
    for preset in args.presets:
        qps = capture(preset, args.n, args.duration)
        times = {k: [] for k in names}
        excess = {k: 0.0 for k in names}
        cut = 0
        for i, (qp, v) in enumerate(qps):
            res = {}
            for k in names if i % 2 == 0 else names[::-1]:
                c0 = time.thread_time()
                res[k] = CANDIDATES[k][0](qp, v)
                times[k].append(time.thread_time() - c0)
            J = {k: objective(v, U) if U is not None else np.inf for k, U in res.items()}
            best = min(J.values())
            for k in names:
                excess[k] = max(excess[k], J[k] - best)
            Ur = res["clarabel"]
            r = v["terminal_set_map"] @ Ur + v["terminal_set_offset"] if Ur is not None else np.zeros(1)
            cut += int(float(r @ r) > 1.0)
        print(f"\n{preset} preset, N = {args.n}: {len(qps)} QPs; terminal set active at Clarabel's answer: {cut}")
        print(f"{'solver':10s} {'median us':>10s} {'p99 us':>8s} {'max excess':>11s}")
        for k in names:
            t = np.array(times[k]) * 1e6
            print(f"{k:10s} {np.median(t):10.1f} {np.percentile(t, 99):8.1f} {excess[k]:11.2e}")


if __name__ == "__main__":
    main()
