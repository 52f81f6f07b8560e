"""A flood from one agent's credentials, with the per-key rate limits on and off, alternated.

Run::

    python benchmarks/flood.py                      # real time, 3 rounds of (on, off)
    python benchmarks/flood.py --mode lockstep --rounds 2

Each run is the paper preset (``--duration`` s, seed 4) under the launcher's secured router.
After tick 5, a client in its own process holding agent 0's credentials (the worst the ACL allows: a node gone
bad) puts ``--flood`` stale copies of an estimate on agent 0's own estimate key, paced at
``--rate`` a second. Rounds alternate the limits on and off (``RDLMPC_RATE_LIMITS=off`` for the
off runs), so both see the same machine load. Printed per run and as medians over the rounds:
the plant's deadline misses, the real messages the recorder lost (published minus recorded,
per type, the flooded Estimate type aside), the cost, and the flood refused by agent 1 (agent
0's neighbour) and by the recorder.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from rdlmpc.launch.replay import summarise
from rdlmpc.launch.run import launch
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.keys import link_key, plant_key
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.messages import Estimate, RunEvent
from rdlmpc.protocol.security import RunSecurity, client_extra
from rdlmpc.protocol.transport import RATE_LIMITS_ENV
from rdlmpc.protocol.zenohcfg import client_config, free_port

START_TICK = 5  #: the flood starts once the plant has published this many ticks


def flood(endpoint: str, run: str, n: int, rate: float) -> None:
    """The attacker, in its own process: agent 0's credentials come in the environment."""
    creds = (os.environ["RDLMPC_ZENOH_USER"], os.environ["RDLMPC_ZENOH_PASSWORD"])
    with zenoh.open(client_config([endpoint], connect_timeout=60.0, extra=client_extra(*creds))) as s:
        ticks = threading.Semaphore(0)
        sub = s.declare_subscriber(plant_key(run, "stats"), lambda _smp: ticks.release())
        for _ in range(START_TICK):
            if not ticks.acquire(timeout=120):
                return
        pub = s.declare_publisher(link_key(run, 0, "estimate"), congestion_control=zenoh.CongestionControl.BLOCK)
        stale = Estimate(
            run=run,
            k=0,
            link=0,
            x_prior=[0.1, 0.0],
            innovation=[0.0],
            sigma=np.eye(2) * 1e-4,
            q_lmax=1.0,
            plan=np.zeros((3, 2)),
            pi=np.zeros((2, 2)),
        ).encode()
        t0 = time.monotonic()
        for i in range(n):
            pub.put(stale)
            if i % 500 == 499:
                time.sleep(max(0.0, t0 + (i + 1) / rate - time.monotonic()))
        print(f"{time.monotonic() - t0:.3f}")
        sub.undeclare()


def counters(path: Path) -> dict[str, dict[str, int]]:
    out = {}
    for _, _, m in read_run(str(path)).of_type(RunEvent):
        if m.event == "stopped" and m.detail.startswith("{"):
            out[m.node] = json.loads(m.detail)
    return out


def one(limits: bool, args: argparse.Namespace, tmp: Path, i: int) -> dict[str, float]:
    cfg = preset("paper").replace(run={"duration": args.duration, "seed": 4, "mode": args.mode})
    run, port = "b" + os.urandom(6).hex(), free_port()
    out = tmp / f"flood-{i}-{'on' if limits else 'off'}.mcap"
    sec = RunSecurity.generate(run, cfg.n_agents, False, tmp / f"{out.stem}.logs")
    if limits:
        os.environ.pop(RATE_LIMITS_ENV, None)
    else:
        os.environ[RATE_LIMITS_ENV] = "off"
    user, password = sec.credentials("agent-0")
    attacker = subprocess.Popen(
        [sys.executable, __file__, "--flooder", f"tcp/127.0.0.1:{port}", run, str(args.flood), str(args.rate)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "RDLMPC_ZENOH_USER": user, "RDLMPC_ZENOH_PASSWORD": password},
    )
    res = launch(cfg, out, run=run, progress=False, security=sec, port=port)
    try:
        flood_s = float(attacker.communicate(timeout=60)[0].strip() or "nan")
    except subprocess.TimeoutExpired:
        attacker.kill()
        flood_s = float("nan")
    os.environ.pop(RATE_LIMITS_ENV, None)
    s = summarise(str(out))
    lost = sum(max(0, n - s.recorded.get(k, 0)) for k, n in s.published.items() if k != "Estimate")
    c = counters(out)
    return {
        "completed": float(res.completed),
        "misses": float(s.deadline_misses),
        "lost": float(lost),
        "cost": s.cost,
        "flood_s": flood_s,
        "refused_agent1": float(c.get("agent-1", {}).get("rate_limited.agent-0", 0)),
        "refused_recorder": float(c.get("recorder", {}).get("rate_limited.agent-0", 0)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of simulated time per run")
    ap.add_argument("--flood", type=int, default=50_000, help="stale estimates in the flood")
    ap.add_argument("--rate", type=float, default=10_000.0, help="flood messages per second")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of (limits on, limits off)")
    ap.add_argument("--flooder", nargs=4, metavar=("ENDPOINT", "RUN", "N", "RATE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.flooder:
        endpoint, run, n, rate = args.flooder
        flood(endpoint, run, int(n), float(rate))
        return
    rows: dict[bool, list[dict[str, float]]] = {True: [], False: []}
    with tempfile.TemporaryDirectory(prefix="rdlmpc-flood-") as d:
        for i in range(args.rounds):
            for limits in (True, False):
                r = one(limits, args, Path(d), i)
                rows[limits].append(r)
                print(
                    f"round {i} limits {'on ' if limits else 'off'}: "
                    + "  ".join(f"{k} {v:.4g}" for k, v in r.items()),
                    flush=True,
                )
    print(
        f"\n{args.mode}, {args.flood} stale estimates at {args.rate:.0f}/s from agent 0's credentials, "
        f"{args.rounds} rounds; medians:"
    )
    for limits in (True, False):
        med = {k: statistics.median(r[k] for r in rows[limits]) for k in rows[limits][0]}
        print(
            f"  limits {'on ' if limits else 'off'}: deadline misses {med['misses']:.0f}  real messages lost "
            f"{med['lost']:.0f}  cost {med['cost']:.4f}  refused by agent 1 {med['refused_agent1']:.0f}, "
            f"by the recorder {med['refused_recorder']:.0f}"
        )


if __name__ == "__main__":
    sys.exit(main())
