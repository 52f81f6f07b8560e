"""Test-only echo node: connects to the router, echoes ``<ns>/ping`` to ``<ns>/echo``.

Order of readiness: echo publisher declared and matched (the test's subscriber
exists before this node starts), ping subscriber declared, then the liveliness token
``<ns>/v1/alive/<name>``. A ping payload ``stop`` or SIGINT ends the node: the
session is closed (``with`` block) and ``closed=True`` is printed before exit 0.

    python tests/_ping_node.py --connect tcp/127.0.0.1:7447 --ns rdlmpc/t123 --name echo
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

import zenoh

from rdlmpc.protocol.zenohcfg import client_config, declare_ready, wait_matching


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--ns", required=True)
    ap.add_argument("--name", default="echo")
    ap.add_argument("--timeout", type=float, default=30.0)
    args = ap.parse_args(argv)

    stop = threading.Event()
    # SIGINT (the supervisor's first stop signal) ends the node like a stop message.
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    t0 = time.perf_counter()
    with zenoh.open(client_config([args.connect])) as session:
        print(f"open_ms={(time.perf_counter() - t0) * 1e3:.2f}", flush=True)
        echo = session.declare_publisher(f"{args.ns}/echo")
        wait_matching(echo, timeout=10.0)

        def on_ping(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            if payload == b"stop":
                stop.set()
            else:
                echo.put(payload)

        session.declare_subscriber(f"{args.ns}/ping", on_ping)
        token = declare_ready(session, f"{args.ns}/v1/alive/{args.name}")
        print("ready", flush=True)
        if not stop.wait(args.timeout):
            print("timed out waiting for stop", flush=True)
            return 2
        token.undeclare()
    print(f"closed={session.is_closed()}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
