"""How fast a Zenoh subscriber callback takes samples while the process's main thread is busy.

Run::

    python benchmarks/callback_gil.py --samples 3000

A Python callback needs the GIL. While the main thread computes (here a pure-Python loop; in the
recorder, decoding and writing MCAP), the callback waits for the GIL up to one switch interval
per sample (Python's default: 5 ms). This publishes ``--samples`` samples from another process, in
bursts of 100, to a subscriber whose main thread is busy, and prints when the last one reached the
callback, for both callback kinds (zenoh-python's default Python thread, and ``direct`` on the
receiving thread) and two switch intervals. Why the recorder runs with 0.5 ms
(``launch/recorder.py``, ``SWITCH_INTERVAL``).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time

import zenoh

from rdlmpc.protocol.zenohcfg import EmbeddedRouter, client_config, direct

PUBLISHER = """
import sys, time, zenoh
from rdlmpc.protocol.zenohcfg import client_config, wait_matching
endpoint, n = sys.argv[1], int(sys.argv[2])
with zenoh.open(client_config([endpoint])) as s:
    p = s.declare_publisher("bench/callback")
    wait_matching(p, 10.0)
    t0 = time.monotonic()
    for i in range(n):
        p.put(b"x" * 300)  # about an Estimate's size
        if i % 100 == 99:
            time.sleep(0.01)
    print(time.monotonic() - t0)
    time.sleep(1.0)  # keep the session while the subscriber drains
"""


def one(router: EmbeddedRouter, kind: str, interval: float, n: int) -> tuple[float, float, int]:
    """(publish time, time to the last sample in the callback, samples received)."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(interval)
    try:
        with zenoh.open(client_config([router.endpoint])) as s:
            stamps: list[float] = []

            def cb(_sample: zenoh.Sample) -> None:
                stamps.append(time.monotonic())

            s.declare_subscriber("bench/callback", direct(cb) if kind == "direct" else cb)
            stop = threading.Event()

            def busy() -> None:  # the main thread's work, as the recorder's writer
                x = 0
                while not stop.is_set():
                    for i in range(1000):
                        x += i * i

            worker = threading.Thread(target=busy)
            worker.start()
            t0 = time.monotonic()
            out = subprocess.run(
                [sys.executable, "-c", PUBLISHER, router.endpoint, str(n)],
                capture_output=True,
                text=True,
                timeout=120,
                check=True,
            )
            deadline = time.monotonic() + 30.0
            while len(stamps) < n and time.monotonic() < deadline:
                time.sleep(0.05)
            stop.set()
            worker.join()
            return float(out.stdout.strip()), (stamps[-1] - t0) if stamps else float("nan"), len(stamps)
    finally:
        sys.setswitchinterval(old)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=3000)
    args = ap.parse_args()
    print(f"{args.samples} samples published in bursts of 100 to a subscriber whose main thread is busy")
    print(f"{'callback':>10s} {'switch ms':>10s} {'published in s':>15s} {'last received at s':>19s} {'received':>9s}")
    with EmbeddedRouter() as router:
        for kind in ("default", "direct"):
            for interval in (5e-3, 5e-4):
                pub, last, got = one(router, kind, interval, args.samples)
                print(f"{kind:>10s} {interval * 1e3:10.1f} {pub:15.2f} {last:19.2f} {got:9d}")


if __name__ == "__main__":
    main()
