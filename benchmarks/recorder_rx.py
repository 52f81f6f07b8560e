"""The recorder's receive path: its Python callback and queue against Zenoh's FIFO drained by a poll.

Run::

    python benchmarks/recorder_rx.py --rounds 3 --poll 0.002 0.01

A publisher process puts ``--samples`` 500 B samples in bursts of ``--burst`` every 100 ms (a tick of N = 64
is about 200 samples) through a router in this process, to one subscriber here, taken either as the
recorder takes them (``callback``: zenoh-python's callback thread appends to a deque and sets an event;
the main thread waits for it, sleeps 10 ms and drains) or from a ``zenoh.handlers.FifoChannel`` that the
main thread polls every ``POLL`` seconds (``fifo``). It prints this process's CPU (the router and the
subscriber) per sample, the variants alternated round by round, and their medians.
"""

from __future__ import annotations

import argparse
import collections
import os
import statistics
import subprocess
import sys
import threading
import time

import zenoh

from rdlmpc.protocol.zenohcfg import EmbeddedRouter, client_config

#: the recorder's wait after a wake-up before it drains (launch/recorder.py, DRAIN_BATCH)
CALLBACK_BATCH_S = 0.01


def publish(endpoint: str, n: int, burst: int) -> None:
    s = zenoh.open(client_config([endpoint]))
    p = s.declare_publisher("bench/x")
    data = os.urandom(500)
    time.sleep(1.0)  # the subscriber's declaration reaches the router
    for _ in range(n // burst):
        for _ in range(burst):
            p.put(data)
        time.sleep(0.1)
    time.sleep(0.5)
    s.close()


def one(router: EmbeddedRouter, variant: str, poll: float, n: int, burst: int) -> float:
    s = zenoh.open(client_config([router.endpoint]))
    stop = threading.Event()
    if variant == "callback":
        dq: collections.deque = collections.deque()
        wake = threading.Event()

        def cb(smp: zenoh.Sample) -> None:
            dq.append((str(smp.key_expr), smp.payload.to_bytes(), time.time_ns()))
            wake.set()

        sub = s.declare_subscriber("bench/**", cb)

        def loop() -> None:
            while not stop.is_set():
                if wake.wait(0.25):
                    time.sleep(CALLBACK_BATCH_S)
                wake.clear()
                while dq:
                    dq.popleft()
    else:
        sub = s.declare_subscriber("bench/**", zenoh.handlers.FifoChannel(1 << 17))

        def loop() -> None:
            while not stop.is_set():
                while (smp := sub.try_recv()) is not None:
                    (str(smp.key_expr), smp.payload.to_bytes(), time.time_ns())
                time.sleep(poll)

    t = threading.Thread(target=loop)
    t.start()
    pub = subprocess.Popen([sys.executable, __file__, "--publish", router.endpoint, str(n), str(burst)])
    time.sleep(0.9)
    c0 = time.process_time()
    pub.wait()
    c1 = time.process_time()
    stop.set()
    t.join()
    sub.undeclare()
    s.close()
    return (c1 - c0) / n * 1e6


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--publish":
        publish(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=6000)
    ap.add_argument("--burst", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--poll", type=float, nargs="+", default=[0.002, 0.01], help="the FIFO's poll periods [s]")
    args = ap.parse_args()
    variants = [("callback", 0.0)] + [("fifo", p) for p in args.poll]
    res: dict[str, list[float]] = collections.defaultdict(list)
    with EmbeddedRouter() as router:
        for r in range(args.rounds):
            for variant, poll in variants if r % 2 == 0 else variants[::-1]:
                name = variant if variant == "callback" else f"fifo, poll {poll * 1e3:g} ms"
                res[name].append(one(router, variant, poll, args.samples, args.burst))
                print(f"{name}: {res[name][-1]:.1f} us of CPU per sample", flush=True)
    print(
        f"load average {os.getloadavg()[0]:.1f}; medians over {args.rounds} rounds, us of CPU per sample "
        "(router + subscriber):"
    )
    for name, v in res.items():
        print(f"  {name:>18s} {statistics.median(v):6.1f}")


if __name__ == "__main__":
    main()
