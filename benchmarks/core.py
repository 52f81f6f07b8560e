"""Closed-loop cost and per-step controller time of every method, in one process.

Run::

    python benchmarks/core.py --seeds 5 --duration 20

Prints, for each method on the paper's preset: the cost ``J`` (eq. 14 without the l1 term,
summed over agents and ticks with each agent's M_i, R_i, true state) mean +- std over the seeds and its ratio to C-MPC,
the fallback count, and the wall time of one controller step (per agent for the distributed
methods, the whole chain for C-MPC), median and p99, after a warm-up of 3 steps. All methods
run in the same invocation, so their ratios are comparable on a noisy machine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rdlmpc.agents.build import central_agent, link_agent
from rdlmpc.agents.methods import METHODS, Method, MethodParams
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.plant import Scenario, SystemPlant
from rdlmpc.protocol.config import preset


def timed_run(sc: Scenario, method: str, params: MethodParams) -> tuple[float, list[float], int, float]:
    """The reference loop with each controller step timed; returns (cost, step times, fallbacks, max|u|)."""
    system = sc.system
    dsys = discretise(system, sc.Ts)
    plant = SystemPlant(system, sc.Ts, sc.uncertainty, sc.noise, sc.n_ticks, sc.seed)
    N, ys = system.n_agents, system.output_slices
    times: list[float] = []
    fallbacks = 0
    cost = 0.0
    umax = 0.0
    if Method(method).centralized:
        central = central_agent(dsys, sc.noise, params)
    else:
        agents = [link_agent(method, dsys, i, sc.noise, params) for i in range(N)]
    for k in range(sc.n_ticks):
        x = plant.x.copy()
        y = plant.measure()
        if Method(method).centralized:
            t0 = time.perf_counter()
            d = central.decide(k, y)
            times.append(time.perf_counter() - t0)
            decisions = [d]
            u = d.u
        else:
            out = [a.measure(k, y[ys[i]]) for i, a in enumerate(agents)]
            decisions = []
            for a in agents:
                t0 = time.perf_counter()
                decisions.append(a.decide({j: out[j] for j in a.neighbours}))
                times.append(time.perf_counter() - t0)
            u = np.concatenate([d.u for d in decisions])
        fallbacks += sum(1 for d in decisions if d.certificate is not None and d.certificate.fallback)
        u = plant.apply(u)
        umax = max(umax, float(np.abs(u).max()))
        cost += system.stage_cost(x, u)  # x_i' M_i x_i + u_i' R_i u_i, the system's weights
    warm = 3 * (1 if Method(method).centralized else N)
    return cost, times[warm:], fallbacks, umax


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--methods", nargs="*", default=list(METHODS))
    args = ap.parse_args()
    cfg = preset("paper")
    params = cfg.method_params
    rows = {}
    for method in args.methods:
        costs, times, fb, um = [], [], 0, 0.0
        for seed in range(args.seeds):
            sc = cfg.replace(run={"seed": seed, "duration": args.duration}).scenario
            c, t, f, u = timed_run(sc, method, params)
            costs.append(c)
            times += t
            fb += f
            um = max(um, u)
        rows[method] = (np.mean(costs), np.std(costs), np.median(times) * 1e3, np.percentile(times, 99) * 1e3, fb, um)
        print(f"  done {method}", flush=True)
    ref = rows.get(Method.C_MPC, (np.nan,))[0]
    print(f"\npaper preset, {args.seeds} seeds x {args.duration:g} s, Ts = {cfg.run.Ts} s")
    print(
        f"{'method':8s} {'cost mean':>10s} {'std':>8s} {'/C-MPC':>8s} {'step med ms':>12s} {'p99 ms':>8s} "
        f"{'fallbacks':>9s} {'max|u|':>7s}"
    )
    for m, (mu, sd, med, p99, fb, um) in rows.items():
        print(f"{m:8s} {mu:10.4f} {sd:8.4f} {mu / ref:8.4f} {med:12.2f} {p99:8.2f} {fb:9d} {um:7.3f}")


if __name__ == "__main__":
    main()
