"""How steady this machine's CPU is, window by window: the floor of any real-time figure measured on it.

One process per core runs the same fixed unit of work (a few small numpy products and Python arithmetic, the
shape of an agent's step) back to back for ``--duration`` seconds and counts the units finished in each
window of ``--window`` seconds (the real-time runs' period, 0.1 s, by default). On a machine that gives its
cores steadily every window finishes about the same number; on a shared virtual machine the count swings with
what its neighbours do. Printed: per core and for all cores together, the median units per window, the 1st and
99th percentiles and the minimum, each also relative to the median, and how many windows fell below a half
and below three quarters of it.

    python benchmarks/machine_speed.py --duration 60

A real-time run at N = 64 needs a share of the two cores in every period: a window in which the machine gives
three quarters of its median is one in which a run that used more than three quarters of its capacity misses
inputs, whatever the code does.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

import numpy as np

#: Small products of the step's sizes (the chain's 2-by-2 and 4-by-2 blocks, an 11-by-11 block).
_SIZES = ((2, 2), (4, 2), (11, 11))


def _unit(mats: list[np.ndarray], v: list[float]) -> float:
    """One unit of work: a few numpy calls on tiny arrays and some Python float arithmetic."""
    acc = 0.0
    for m in mats:
        acc += float((m @ m.T).trace())
    for x in v:
        acc += x * x - 0.5 * x
    return acc


def _core(duration: float, window: float, out: mp.Queue) -> None:
    rng = np.random.default_rng(os.getpid())
    mats = [rng.standard_normal(s) for s in _SIZES]
    v = rng.standard_normal(64).tolist()
    counts: list[int] = []
    t_end = time.monotonic() + duration
    w_end = time.monotonic() + window
    n = 0
    while True:
        _unit(mats, v)
        n += 1
        now = time.monotonic()
        if now >= w_end:
            counts.append(n)
            n = 0
            w_end += window
            if now >= t_end:
                break
    out.put(counts)


def _summary(name: str, counts: np.ndarray) -> str:
    med = float(np.median(counts))
    p1, p99 = np.percentile(counts, [1, 99])
    low = counts.min()
    below_half = int(np.sum(counts < 0.5 * med))
    below_3q = int(np.sum(counts < 0.75 * med))
    return (
        f"{name:>10}  median {med:9.0f}  p1 {p1:9.0f} ({p1 / med:4.2f})  p99 {p99:9.0f} ({p99 / med:4.2f})  "
        f"min {low:9.0f} ({low / med:4.2f})  windows < 0.5 median {below_half:4d}, < 0.75 median {below_3q:4d} "
        f"of {counts.size}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds [s]")
    ap.add_argument("--window", type=float, default=0.1, help="window length [s] (a real-time run's period)")
    ap.add_argument("--cores", type=int, default=os.cpu_count() or 1, help="processes, one per core")
    a = ap.parse_args()
    if a.duration <= 0 or a.window <= 0 or a.cores < 1 or a.window > a.duration:
        ap.error("--duration and --window must be > 0, --window <= --duration, --cores >= 1")
    load = os.getloadavg()[0]
    q: mp.Queue = mp.Queue()
    procs = [mp.Process(target=_core, args=(a.duration, a.window, q)) for _ in range(a.cores)]
    for p in procs:
        p.start()
    per = [np.array(q.get()) for _ in procs]
    for p in procs:
        p.join()
    n = min(c.size for c in per)
    print(
        f"units of work per {a.window * 1e3:.0f} ms window, {a.cores} processes, {a.duration:.0f} s; "
        f"load average {load:.1f} before, {os.getloadavg()[0]:.1f} after"
    )
    for i, c in enumerate(per):
        print(_summary(f"core {i}", c))
    print(_summary("all", sum(c[:n] for c in per)))


if __name__ == "__main__":
    main()
