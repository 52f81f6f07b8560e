"""Lockstep tick rate, per-tick latency and MCAP size of real multi-process runs.

Run::

    python benchmarks/runtime.py --agents 3 8 --duration 20

For each N it runs ``rdlmpc run`` (plant, N agents and the recorder as processes over the
embedded Zenoh router) in lockstep and prints: the tick rate (ticks per wall second, from
tick 0 to the last), the per-tick latency measured by the plant (``y(k)`` published to every
``u_i(k)`` received and applied: median and p99), launch to every node ready, the MCAP size per
simulated second, the peak resident memory of an agent process and of all processes, and the
recorder's delivery: messages the nodes say they published against messages in the file
(``lost`` must be 0). The runs are made one after the other in one invocation.

``--startup K`` instead measures one agent process, K times each way: from ``Popen`` to its
liveliness token (ready: problems loaded or compiled, warmed up, subscribed), with the compiled
problems found in the disk cache (what ``rdlmpc run`` gives its agents) and with the disk cache
off (``RDLMPC_CACHE=off``: the agent imports cvxpy and compiles its own), and its peak RSS.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from rdlmpc.launch.replay import summarise
from rdlmpc.launch.problemcache import CACHE_ENV, DiskProblemCache, precompile
from rdlmpc.launch.run import launch, new_run_id, node_env
from rdlmpc.launch.zenohcfg import EmbeddedRouter, LivelinessWatcher, client_config
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.keys import alive_all


def _peak_rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def startup(samples: int) -> None:
    """Popen -> liveliness token of one agent (link 1 of the paper preset), cache on and off."""
    cfg = preset("paper")
    with tempfile.TemporaryDirectory() as tmp, EmbeddedRouter() as router, \
            zenoh.open(client_config([router.endpoint])) as session:
        cfg_path = Path(tmp) / "config.json"
        cfg_path.write_text(json.dumps(cfg.to_dict()))
        cache = Path(tmp) / "problems"
        precompile(cfg, DiskProblemCache(cache))
        rows = {}
        for label, cache_env in (("cached problems (rdlmpc run)", str(cache)), ("no cache: import cvxpy, compile", "off")):
            times, rss = [], []
            for _ in range(samples):
                run = new_run_id()
                env = {**os.environ, **node_env(), CACHE_ENV: cache_env}
                with LivelinessWatcher(session, alive_all(run)) as alive:
                    t0 = time.perf_counter()
                    proc = subprocess.Popen([sys.executable, "-m", "rdlmpc.launch.cli", "agent", "--config", str(cfg_path),
                                             "--run", run, "--connect", router.endpoint, "--link", "1"],
                                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                    try:
                        alive.wait_for({"agent-1"}, timeout=60.0)
                        times.append(time.perf_counter() - t0)
                        rss.append(_peak_rss_mb(proc.pid))
                    finally:
                        proc.terminate()
                        proc.wait(timeout=30)
            rows[label] = (np.median(times), np.percentile(times, 99), np.median(rss))
    print(f"\none agent process, Popen to ready (liveliness token), {samples} starts each")
    print(f"{'variant':34s} {'median s':>9s} {'p99 s':>7s} {'RSS MB':>7s}")
    for label, (med, p99, mb) in rows.items():
        print(f"{label:34s} {med:9.2f} {p99:7.2f} {mb:7.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[3, 8])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--method", default="rd-lmpc")
    ap.add_argument("--preset", choices=["paper", "fast"], default="paper",
                    help="paper: eq. 20 every step; fast: lmi_reuse + lmi_headroom (docs/performance.md)")
    ap.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    ap.add_argument("--startup", type=int, default=0, metavar="K",
                    help="measure one agent's start-up K times (cache on/off) instead of runs")
    args = ap.parse_args()
    if args.startup:
        startup(args.startup)
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.agents:
            cfg = preset(args.preset).replace(run={"duration": args.duration, "method": args.method, "mode": args.mode},
                                              chain={"n_links": n})
            out = Path(tmp) / f"n{n}.mcap"
            res = launch(cfg, out, progress=False)
            tw = np.array(res.tick_walls)
            size = out.stat().st_size if out.exists() else 0
            agents = [v for k, v in res.peak_rss_mb.items() if k.startswith("agent-")]
            summ = summarise(str(out)) if out.exists() else None
            pub = sum(summ.published.values()) if summ else 0
            lost = summ.lost_messages if summ else -1
            rows.append((n, res.completed, res.ticks, res.ticks / max(tw.sum(), 1e-9), np.median(tw) * 1e3,
                         np.percentile(tw, 99) * 1e3, res.ready_s, size / args.duration / 1024, res.deadline_misses,
                         max(agents) if agents else float("nan"), sum(res.peak_rss_mb.values()), pub, lost))
            print(f"  done N={n}: {res.reason or 'completed'}", flush=True)
    print(f"\n{args.method}, preset {args.preset}, {args.mode}, {args.duration:g} s simulated per run")
    print(f"{'N':>4s} {'ok':>3s} {'ticks':>6s} {'ticks/s':>8s} {'lat med ms':>11s} {'p99 ms':>8s} "
          f"{'ready s':>8s} {'MCAP KiB/sim s':>15s} {'misses':>7s} {'agent RSS MB':>13s} {'total RSS MB':>13s} "
          f"{'published':>10s} {'lost':>5s}")
    for n, ok, ticks, rate, med, p99, ready, kib, misses, rss, total, pub, lost in rows:
        print(f"{n:4d} {'y' if ok else 'n':>3s} {ticks:6d} {rate:8.1f} {med:11.2f} {p99:8.2f} {ready:8.1f} "
              f"{kib:15.1f} {misses:7d} {rss:13.0f} {total:13.0f} {pub:10d} {lost:5d}")


if __name__ == "__main__":
    main()
