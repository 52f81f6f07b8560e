"""The plant's tick in one process, without Zenoh: its CPU per tick at N links, old and new alternated.

The plant node's tick (``plant/node.py``, ``_Ticks.tick``) on the real plant, policy and messages, with a
stand-in transport: ``publish`` encodes (no put), and a stand-in agent thread answers each tick's measurements
with one Control per link, ``--spacing`` seconds apart (the inputs' arrival spread over the tick), built before
the timing. The figure is the process's CPU per tick (the tick's thread, the stand-in's puts and sleeps: the
same on both sides), median over the ticks after the first five. What it leaves out is the Zenoh side: the puts,
and the receiving thread's strict decode of every Control (``benchmarks/ab_runtime.py`` has the whole plant).

    python benchmarks/plant_tick.py --old-python OLD/.venv/bin/python --repeat 2
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from collections import Counter


def _one(n: int, spacing: float, duration: float) -> float:
    """CPU per tick [ms], median, of this interpreter's rdlmpc."""
    import numpy as np

    from rdlmpc.plant import node as pn
    from rdlmpc.plant.plant import SystemPlant
    from rdlmpc.protocol.config import preset
    from rdlmpc.protocol.messages import Control, Measurement

    cfg = preset("fast").replace(run={"duration": duration}, chain={"n_links": n})
    sc = cfg.scenario
    plant = SystemPlant(sc.system, cfg.run.Ts, sc.uncertainty, sc.noise, sc.n_ticks, sc.seed)
    H = cfg.rd_lmpc.horizon
    ctl = {
        (k, i): Control.of("r", k, i, np.full(1, 0.01), step_time=1e-3, plan=np.full((H, 1), 0.01))
        for k in range(sc.n_ticks)
        for i in range(n)
    }

    class Transport:
        def __init__(self) -> None:
            import queue

            self.inbox = pn.TickInbox() if hasattr(pn, "TickInbox") else queue.SimpleQueue()
            self.counters: Counter = Counter()
            self.tick, self.sent = 0, 0

        def count(self, name: str, k: int = 1) -> None:
            self.counters[name] += k

        def reject(self, why: str, detail: str = "", key: str = "") -> None:
            self.counters[why] += 1

        def publish(self, msg) -> None:
            msg.encode()
            if isinstance(msg, Measurement):
                self.sent += 1
                if self.sent == n:
                    self.sent = 0
                    threading.Thread(target=answer, args=(msg.k,), daemon=True).start()

    def answer(k: int) -> None:
        for i in range(n):
            time.sleep(spacing)
            tr.inbox.put(ctl[k, i])

    class Peers:
        def is_down(self, node: str) -> bool:
            return False

    tr = Transport()
    ticks = pn._Ticks(cfg, "r", tr, plant, Peers(), [-1] * n)
    t_next, cpu = time.monotonic(), []
    for k in range(sc.n_ticks):
        c0 = time.process_time()
        t_next = ticks.tick(k, t_next, False)
        cpu.append(time.process_time() - c0)
    if ticks.misses:
        raise SystemExit(f"{ticks.misses} deadline misses: the figure would not be the plant's usual tick")
    return statistics.median(cpu[5:]) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old-python", help="the old tree's interpreter: old and new alternated (old new new old ...)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--agents", type=int, default=64)
    ap.add_argument("--spacing", type=float, default=5e-4, help="between two links' inputs [s]")
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one or not args.old_python:
        print(f"{_one(args.agents, args.spacing, args.duration):.3f}")
        return
    sides = {"old": args.old_python, "new": sys.executable}
    runs: dict[str, list[float]] = {"old": [], "new": []}
    order = [s for r in range(args.repeat) for s in (("old", "new") if r % 2 == 0 else ("new", "old"))]
    common = ["--one", "--agents", str(args.agents), "--spacing", str(args.spacing), "--duration", str(args.duration)]
    for side in order:
        load = os.getloadavg()[0]
        out = subprocess.run([sides[side], __file__, *common], capture_output=True, text=True, check=True)
        runs[side].append(float(out.stdout.split()[-1]))
        print(f"  {side}: load {load:4.1f}  plant tick CPU {runs[side][-1]:6.3f} ms")
    o, n_ = statistics.median(runs["old"]), statistics.median(runs["new"])
    print(f"median over {args.repeat} runs each: old {o:.3f}  new {n_:.3f} ms per tick  new/old {n_ / o:.2f}")


if __name__ == "__main__":
    main()
