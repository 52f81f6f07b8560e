"""The recorder's receive path: a Python callback and queue against Zenoh's FIFO taken in batches.

Run::

    python benchmarks/recorder_rx.py --rounds 3 --work 10

A publisher process puts ``--samples`` 500 B samples in bursts of ``--burst`` every 100 ms (a tick of N = 32
in lockstep is about 120 samples) through a router in this process, to a subscriber process that takes them
either as the recorder did (``callback``: zenoh-python's callback thread appends to a deque and sets an
event; the main thread waits for it, sleeps 10 ms and drains) or as it does now (``fifo``: a
``zenoh.handlers.FifoChannel`` that the main thread empties every ``--poll`` seconds, the sample's key, bytes
and router timestamp taken there). For each sample the main thread also spends ``--work`` µs of pure-Python
CPU (the recorder's write, about 10 µs), so that the callback thread competes for the GIL as in the recorder.
It prints the subscriber process's CPU per sample (every thread; the router is not in it), the variants
alternated round by round, and their medians.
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

#: the old recorder's wait after a wake-up before it drained (its DRAIN_BATCH)
CALLBACK_BATCH_S = 0.01
#: seconds after the last sample at which the subscriber stops (no sample for this long: the end)
QUIET_S = 1.0


def publish(endpoint: str, n: int, burst: int) -> None:
    s = zenoh.open(client_config([endpoint]))
    p = s.declare_publisher("bench/x")
    data = os.urandom(500)
    time.sleep(1.5)  # the subscriber's declaration reaches the router
    for _ in range(n // burst):
        for _ in range(burst):
            p.put(data)
        time.sleep(0.1)
    time.sleep(0.5)
    s.close()


def _spin(us: float) -> None:
    """``us`` µs of CPU in Python (holding the GIL), as the recorder's write does."""
    end = time.thread_time() + us * 1e-6
    while time.thread_time() < end:
        pass


def subscribe(endpoint: str, variant: str, poll: float, n: int, work: float, switch: float) -> None:
    """The subscriber process: prints its CPU [s] from its first sample to its last, and how many it took."""
    sys.setswitchinterval(switch)
    s = zenoh.open(client_config([endpoint]))
    got, first = 0, None
    if variant == "callback":
        dq: collections.deque = collections.deque()
        wake = threading.Event()

        def cb(smp: zenoh.Sample) -> None:
            dq.append((str(smp.key_expr), smp.payload.to_bytes(), time.time_ns()))
            wake.set()

        sub = s.declare_subscriber("bench/**", cb)
        last = time.monotonic()
        while got < n and time.monotonic() - last < QUIET_S + 5.0 * (first is None):
            if wake.wait(0.25):
                time.sleep(CALLBACK_BATCH_S)
            wake.clear()
            while dq:
                dq.popleft()
                first = time.process_time() if first is None else first
                got, last = got + 1, time.monotonic()
                _spin(work)
    elif variant == "fifo-wake":
        sub = s.declare_subscriber("bench/**", zenoh.handlers.FifoChannel(1 << 20))
        fifo = sub.handler
        held: collections.deque = collections.deque()
        wake, drained = threading.Event(), threading.Event()

        def waker() -> None:  # blocks in Rust without the GIL; one wake-up of each thread per burst
            while True:
                try:
                    held.append(fifo.recv())
                except zenoh.ZError:
                    return
                wake.set()
                drained.wait()
                drained.clear()

        threading.Thread(target=waker, daemon=True).start()
        last = time.monotonic()
        while got < n and time.monotonic() - last < QUIET_S + 5.0 * (first is None):
            if not wake.wait(0.25):
                continue
            time.sleep(CALLBACK_BATCH_S)
            wake.clear()
            while held or (smp := fifo.try_recv()) is not None:
                smp = held.popleft() if held else smp
                ts = smp.timestamp
                (str(smp.key_expr), smp.payload.to_bytes(), ts.get_time_as_ntp64().as_nanos() if ts else 0)
                first = time.process_time() if first is None else first
                got, last = got + 1, time.monotonic()
                _spin(work)
            drained.set()
    else:
        sub = s.declare_subscriber("bench/**", zenoh.handlers.FifoChannel(1 << 20))
        last = time.monotonic()
        while got < n and time.monotonic() - last < QUIET_S + 5.0 * (first is None):
            while (smp := sub.try_recv()) is not None:
                ts = smp.timestamp
                (str(smp.key_expr), smp.payload.to_bytes(), ts.get_time_as_ntp64().as_nanos() if ts else 0)
                first = time.process_time() if first is None else first
                got, last = got + 1, time.monotonic()
                _spin(work)
            time.sleep(poll)
    cpu = time.process_time() - (first or 0.0)
    sub.undeclare()
    s.close()
    print(f"{cpu} {got}")


def one(router: EmbeddedRouter, variant: str, poll: float, n: int, burst: int, work: float, switch: float) -> float:
    sub = subprocess.Popen(
        [sys.executable, __file__, "--subscribe", router.endpoint, variant, str(poll), str(n), str(work), str(switch)],
        stdout=subprocess.PIPE,
        text=True,
    )
    time.sleep(0.5)
    pub = subprocess.Popen([sys.executable, __file__, "--publish", router.endpoint, str(n), str(burst)])
    pub.wait()
    out, _ = sub.communicate()
    cpu, got = out.split()
    if int(got) != n:
        print(f"  {variant}: {got} of {n} samples arrived", flush=True)
    return float(cpu) / max(int(got), 1) * 1e6


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--publish":
        publish(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
        return
    if len(sys.argv) > 1 and sys.argv[1] == "--subscribe":
        subscribe(
            sys.argv[2], sys.argv[3], float(sys.argv[4]), int(sys.argv[5]), float(sys.argv[6]), float(sys.argv[7])
        )
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=6000)
    ap.add_argument("--burst", type=int, default=120)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--poll", type=float, nargs="+", default=[0.01], help="the FIFO's poll periods [s]")
    ap.add_argument("--work", type=float, default=10.0, help="the main thread's CPU per sample [us]")
    ap.add_argument("--switch", type=float, default=5e-4, help="the subscriber's GIL switch interval [s]")
    args = ap.parse_args()
    variants = [("callback", 0.0), ("fifo-wake", 0.0)] + [("fifo", p) for p in args.poll]
    res: dict[str, list[float]] = collections.defaultdict(list)
    with EmbeddedRouter() as router:
        for r in range(args.rounds):
            for variant, poll in variants if r % 2 == 0 else variants[::-1]:
                name = {"callback": "callback and queue", "fifo-wake": "FIFO, woken"}.get(
                    variant, f"FIFO, poll {poll * 1e3:g} ms"
                )
                res[name].append(one(router, variant, poll, args.samples, args.burst, args.work, args.switch))
                print(f"{name}: {res[name][-1]:.1f} us of CPU per sample", flush=True)
    print(
        f"load average {os.getloadavg()[0]:.1f}; main thread's work {args.work:g} us per sample; medians over "
        f"{args.rounds} rounds, us of the subscriber process's CPU per sample:"
    )
    for name, v in res.items():
        print(f"  {name:>20s} {statistics.median(v):6.1f}")


if __name__ == "__main__":
    main()
