"""Every method on every preset, in one process: cost, step time, C-MPC's vertex count.

Run::

    python benchmarks/presets.py --duration 10 --seeds 1
    python benchmarks/presets.py --presets grid ring --methods rd-lmpc d-mpc

For each preset (the paper's chain, the platoon, the grid, the ring, KBM's benchmark) and each
method, the in-process reference loop (which the lockstep runtime reproduces exactly) is run
per seed and prints: the cost ``J`` (eq. 14 without the l1 term, each agent's ``M_i``, ``R_i``,
true state, summed over agents and ticks) mean over the seeds, its ratio to C-MPC where C-MPC
ran, the peak ``|u| / u_max``, the certificate statuses, and the wall time of one controller
step (per agent for the distributed methods, the whole system for C-MPC), median and p99,
without the first 3 ticks (compilation, warm-up). C-MPC is skipped with its vertex count and
estimated step time when it is refused (``c_mpc.max_vertices``) or would take longer than
``--central-budget`` seconds per step. A method whose assumptions fail on a preset (e.g. L1's)
prints its one-line reason.
"""

from __future__ import annotations

import argparse
import collections
import time

import numpy as np

from rdlmpc.agents.cmpc_params import estimated_step_time
from rdlmpc.agents.methods import METHODS, Method
from rdlmpc.agents.reference import simulate
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol.config import preset

PRESETS = ("paper", "platoon", "grid", "ring", "kbm")
WARM_TICKS = 3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=list(PRESETS))
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--central-budget", type=float, default=2.0, help="s per C-MPC step (estimated) to run it")
    args = ap.parse_args()
    print(
        "| preset | agents | C-MPC vertices | method | cost J | ratio to C-MPC | peak abs(u)/u_max | certificates "
        "| step median [ms] | step p99 [ms] |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in args.presets:
        base = preset(name).replace(run={"duration": args.duration})
        system = base.system_spec
        V = system.n_whole_vertices
        costs: dict[str, float] = {}
        # C-MPC first: the ratios' reference
        for method in sorted(args.methods, key=lambda m: not Method(m).centralized):
            row = f"| {name} | {system.n_agents} | {V} | {method} |"
            if Method(method).centralized:
                est = estimated_step_time(V, system.n_states)
                if V > base.c_mpc.max_vertices or est > args.central_budget:
                    print(f"{row} not run: {V} vertices, estimated {est:.3g} s per step | | | | | |", flush=True)
                    continue
            try:
                cfg = base.replace(run={"method": method})
            except ConfigError as exc:
                print(f"{row} refused: {exc} | | | | | |", flush=True)
                continue
            J, peaks, steps, status = [], [], [], collections.Counter()
            try:
                for seed in range(args.seeds):
                    c = cfg.replace(run={"seed": seed})
                    tr = simulate(c.scenario, method, c.method_params, clock=time.perf_counter)
                    J.append(tr.cost())
                    peaks.append(float(np.max(np.abs(tr.u) / system.u_max_vector())))
                    st = tr.step_time[WARM_TICKS:]
                    steps.extend((st[:, :1] if Method(method).centralized else st).ravel().tolist())
                    status.update(c_.status for r in tr.certificates for c_ in r if c_ is not None)
            except ConfigError as exc:
                print(f"{row} refused: {exc} | | | | | |", flush=True)
                continue
            costs[method] = float(np.mean(J))
            ratio = f"{costs[method] / costs[Method.C_MPC]:.4f}" if Method.C_MPC in costs else "n/a"
            ms = np.array(steps) * 1e3
            certs = ", ".join(f"{k} {v}" for k, v in sorted(status.items())) or "n/a"
            print(
                f"{row} {costs[method]:.6g} | {ratio} | {max(peaks):.3f} | {certs} | {np.median(ms):.2f} "
                f"| {np.percentile(ms, 99):.2f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
