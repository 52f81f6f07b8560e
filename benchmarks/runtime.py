"""Lockstep tick rate, per-tick latency and MCAP size of real multi-process runs.

Run::

    python benchmarks/runtime.py --agents 3 8 --duration 20

For each N it runs ``rdlmpc run`` (plant, N agents and the recorder as processes over the
embedded Zenoh router) in lockstep and prints: the tick rate (ticks per wall second, from
tick 0 to the last), the per-tick latency measured by the plant (``y(k)`` published to every
``u_i(k)`` received and applied: median and p99), launch to every node ready, the MCAP size per
simulated second, and the peak resident memory of an agent process and of all processes. The runs are made one after the other in one invocation.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from rdlmpc.launch.run import launch
from rdlmpc.protocol.config import preset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[3, 8])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--method", default="rd-lmpc")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.agents:
            cfg = preset("paper").replace(run={"duration": args.duration, "method": args.method},
                                          chain={"n_links": n})
            out = Path(tmp) / f"n{n}.mcap"
            res = launch(cfg, out, progress=False)
            tw = np.array(res.tick_walls)
            size = out.stat().st_size if out.exists() else 0
            agents = [v for k, v in res.peak_rss_mb.items() if k.startswith("agent-")]
            rows.append((n, res.completed, res.ticks, res.ticks / max(tw.sum(), 1e-9), np.median(tw) * 1e3,
                         np.percentile(tw, 99) * 1e3, res.ready_s, size / args.duration / 1024, res.deadline_misses,
                         max(agents) if agents else float("nan"), sum(res.peak_rss_mb.values())))
            print(f"  done N={n}: {res.reason or 'completed'}", flush=True)
    print(f"\n{args.method}, lockstep, {args.duration:g} s simulated per run")
    print(f"{'N':>4s} {'ok':>3s} {'ticks':>6s} {'ticks/s':>8s} {'lat med ms':>11s} {'p99 ms':>8s} "
          f"{'ready s':>8s} {'MCAP KiB/sim s':>15s} {'misses':>7s} {'agent RSS MB':>13s} {'total RSS MB':>13s}")
    for n, ok, ticks, rate, med, p99, ready, kib, misses, rss, total in rows:
        print(f"{n:4d} {'y' if ok else 'n':>3s} {ticks:6d} {rate:8.1f} {med:11.2f} {p99:8.2f} {ready:8.1f} "
              f"{kib:15.1f} {misses:7d} {rss:13.0f} {total:13.0f}")


if __name__ == "__main__":
    main()
