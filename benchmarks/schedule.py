"""Scheduled decisions (``run.decide_every = d``) in the in-process reference loop: cost and step CPU per tick.

Run::

    python benchmarks/schedule.py                          # fast preset, N = 3 and 16, d = 1..4, seed 0, 20 s
    python benchmarks/schedule.py --n 16 --every 1 2 --rounds 3

For each chain length N and each ``d``, :func:`~rdlmpc.agents.reference.simulate` (what a lockstep run
reproduces bit for bit) runs the ``fast`` preset with ``decide_every = d`` and prints: the cost ``J``
(deterministic: the same for every round), its ratio to ``d = 1`` and its part in the first
:data:`TRANSIENT_TICKS` ticks; the CPU of all agents' steps in a
tick (the calling thread's CPU, ``time.thread_time``, summed over the agents), median and p99 over the
ticks after the first :data:`WARM_TICKS` and over the rounds; the mean per agent and tick; and one
agent's step on its decision ticks and on its other ticks (the filter only), medians. The runs of one
N alternate their order of ``d`` from round to round, so a load that changes meanwhile loads every
``d`` alike; the load average is printed before and after.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from rdlmpc.agents.reference import simulate
from rdlmpc.plant.policy import decides_at
from rdlmpc.protocol.config import preset

#: ticks left out of the step statistics (the first solves after the warm-up)
WARM_TICKS = 3
#: the first ticks, whose share of the cost the table gives (the transient from x(0))
TRANSIENT_TICKS = 10


def one_run(n: int, every: int, duration: float, seed: int) -> tuple[tuple[float, float], np.ndarray]:
    """The cost, its part in the first :data:`TRANSIENT_TICKS` ticks and the ``(T, N)`` step CPU of one
    reference run."""
    cfg = preset("fast").replace(chain={"n_links": n}, run={"duration": duration, "seed": seed, "decide_every": every})
    tr = simulate(
        cfg.scenario, cfg.run.method, cfg.method_params, clock=time.thread_time, decide_every=cfg.run.decide_every
    )
    return (tr.cost(), float(tr.stage_costs()[:TRANSIENT_TICKS].sum())), tr.step_time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[3, 16])
    ap.add_argument("--every", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args()
    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(
        f"| N | d | cost J | J / J(d=1) | J of the first {TRANSIENT_TICKS} ticks | tick CPU median [ms] | tick CPU "
        "p99 [ms] | per agent and tick [ms] "
        "| decision step median [ms] | off-tick step median [ms] |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for n in args.n:
        costs: dict[int, tuple[float, float]] = {}
        steps: dict[int, list[np.ndarray]] = {d: [] for d in args.every}
        for r in range(args.rounds):
            for d in args.every if r % 2 == 0 else args.every[::-1]:
                costs[d], st = one_run(n, d, args.duration, args.seed)
                steps[d].append(st[WARM_TICKS:])
        base = costs[1][0] if 1 in costs else None
        for d in args.every:
            st = np.concatenate(steps[d])
            per_tick = st.sum(axis=1) * 1e3
            ks = np.concatenate([np.arange(WARM_TICKS, WARM_TICKS + len(s)) for s in steps[d]])
            due = np.array([[decides_at(k, i, d) for i in range(n)] for k in ks])
            off = f"{np.median(st[~due]) * 1e3:.3f}" if (~due).any() else "-"
            ratio = f"{costs[d][0] / base:.4f}" if base else "-"
            print(
                f"| {n} | {d} | {costs[d][0]:.6g} | {ratio} | {costs[d][1]:.6g} | {np.median(per_tick):.2f} | "
                f"{np.percentile(per_tick, 99):.2f} | {st.mean() * 1e3:.3f} | {np.median(st[due]) * 1e3:.3f} | "
                f"{off} |",
                flush=True,
            )
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
