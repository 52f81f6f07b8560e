"""The plant's tick in one process, without Zenoh: its CPU per tick at N links, old and new alternated.

The plant node's tick (``plant/node.py``, ``_Ticks.tick``) on the real plant, policy and messages, with a
stand-in transport: ``publish`` encodes (no put), and a stand-in agent thread answers each tick's measurements
with one Control per link, ``--spacing`` seconds apart (the inputs' arrival spread over the tick), built before
the timing. The figure is the process's CPU per tick (the tick's thread, the stand-in's puts and sleeps: the
same on both sides), median over the ticks after the first five. What it leaves out is the Zenoh side: the puts,
and the receiving thread's strict decode of every Control.

``--zenoh`` has them: a router in this process, the plant's tick on a real NodeTransport in a child process (the
node's subscriptions and publishers), and stand-in agents in another (one session) answering each link's
Measurement at once with a Control as an rd-lmpc agent sends it (the certificate's per-tick part). It prints the
plant process's CPU per tick (every thread: the tick, Zenoh's receive and decode, the puts), and from the tick's
start the last Measurement's put returning and its arrival at the stand-in agents (medians, ms); ``--realtime``
ticks on the clock (``Ts``). ``benchmarks/ab_runtime.py`` has the whole run.

    python benchmarks/plant_tick.py --old-python OLD/.venv/bin/python --repeat 2
    python benchmarks/plant_tick.py --zenoh --old-python OLD/.venv/bin/python --repeat 2 --duration 10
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
                self.measured(msg.k)

        def publisher(self, key: str) -> "Transport":
            return self  # the tree that puts its Measurements on publishers found once

        def put(self, data: bytes) -> None:
            self.measured(ticks.plant.k)

        def measured(self, k: int) -> None:
            self.sent += 1
            if self.sent == n:
                self.sent = 0
                threading.Thread(target=answer, args=(k,), daemon=True).start()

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


def _controls(n: int, ticks: int) -> dict[tuple[int, int], bytes]:
    """Every link's Control of every tick as the wire has it, with the certificate's per-tick part: a 3-link
    ``fast`` chain's decision of its tick 2 (the reference loop), link 0's for link 0, link 2's for the last link,
    link 1's for the others (their neighbour counts)."""
    import numpy as np

    from rdlmpc.agents import outbox
    from rdlmpc.agents.base import ControlDecision
    from rdlmpc.agents.reference import simulate
    from rdlmpc.protocol.config import preset

    cfg = preset("fast").replace(run={"duration": 0.5}, chain={"n_links": 3})
    ref = simulate(cfg.scenario, cfg.run.method, cfg.method_params)
    H = cfg.rd_lmpc.horizon
    made = {}
    for j in range(3):
        c = ref.certificates[2][j]
        u = np.asarray(ref.u[2, j : j + 1], dtype=float)
        made[j] = (ControlDecision(u=u, certificate=c), u, c.status, np.repeat(u[None, :], H, axis=0))
    out = {}
    for k in range(ticks):
        for i in range(n):
            d, u, status, plan = made[0 if i == 0 else 2 if i == n - 1 else 1]
            ctl, _ = outbox.decision_messages(outbox.CertificateIssuer(), "r", k, i, d, u, status, 1e-3, plan, [])
            out[k, i] = ctl.encode()
    return out


def _agents(endpoint: str, n: int, ticks: int) -> None:
    """The stand-in agents (one process, one Zenoh session): each link's Control of tick k as soon as its
    Measurement of k is in; prints, per tick, when the last Measurement came (``time.monotonic``)."""
    import zenoh

    from rdlmpc.protocol.keys import link_key, link_wildcard
    from rdlmpc.protocol.messages import Measurement
    from rdlmpc.protocol.zenohcfg import client_config

    ctl = _controls(n, ticks)
    last: dict[int, float] = {}
    seen: Counter = Counter()
    done = threading.Event()
    with zenoh.open(client_config([endpoint])) as s:
        pubs = [s.declare_publisher(link_key("r", i, "control")) for i in range(n)]

        def on(sample) -> None:
            m = Measurement.decode(sample.payload.to_bytes())
            seen[m.k] += 1
            if seen[m.k] == n:
                last[m.k] = time.monotonic()
            if m.k < ticks:
                pubs[m.link].put(ctl[m.k, m.link])
            if m.k == ticks - 1 and seen[m.k] == n:
                done.set()

        sub = s.declare_subscriber(link_wildcard("r", "measurement"), on)
        done.wait(600)
        sub.undeclare()
    print(" ".join(f"{k}:{t!r}" for k, t in sorted(last.items())), flush=True)


def _one_zenoh(
    n: int, duration: float, realtime: bool, endpoint: str, agents_python: str
) -> tuple[float, float, float, float]:
    """The plant's CPU per tick [ms] (every thread of its process: the tick, Zenoh's receive and decode, the puts)
    and, from the tick's start, the last Measurement's put returning (median, p99) and its arrival at the agents
    [ms], medians over the ticks after the first five; over a router in another process, against the stand-in
    agents. The tick's start: in real time the scheduled one (the previous tick's deadline: what the last inputs
    filed, the step and the stats take after it is on the path), in lockstep when it measures ``y(k)``."""
    from rdlmpc.plant import node as pn
    from rdlmpc.plant.plant import SystemPlant
    from rdlmpc.protocol.config import preset
    from rdlmpc.protocol.keys import link_key
    from rdlmpc.protocol.messages import Control, system_dims
    from rdlmpc.protocol.transport import NodeTransport

    cfg = preset("fast").replace(run={"duration": duration, "mode": "realtime" if realtime else "lockstep"})
    cfg = cfg.replace(chain={"n_links": n})
    sc = cfg.scenario
    plant = SystemPlant(sc.system, cfg.run.Ts, sc.uncertainty, sc.noise, sc.n_ticks, sc.seed)
    agents = subprocess.Popen(
        [agents_python, __file__, "--agents-at", endpoint, "--agents", str(n), "--ticks", str(sc.n_ticks)],
        stdout=subprocess.PIPE,
        text=True,
    )
    t_start: list[float] = []
    t_sched: list[float] = []
    t_put: list[float] = []
    with NodeTransport("plant", "r", [endpoint], n) as tr:
        tr.inbox = pn.TickInbox()
        current = {"k": 0}
        measured = [-1] * n
        window = pn.late_window(cfg)
        for i in range(n):
            tr.subscribe(
                link_key("r", i, "control"),
                Control,
                lambda k, i=i: pn.admit_control(k, current["k"], measured[i], window),
                dims=system_dims(sc.system),
            )
        measure, publisher = plant.measure, tr.publisher
        sent = [0]

        def timed_measure():
            t_start.append(time.monotonic())
            return measure()

        class Timed:
            """A Measurement's publisher: when the tick's last put returned (either tree's path to it)."""

            def __init__(self, pub) -> None:
                self.pub = pub

            def __getattr__(self, name: str):
                return getattr(self.pub, name)  # the matching status the plant waits for

            def put(self, data: bytes) -> None:
                self.pub.put(data)
                sent[0] += 1
                if sent[0] == n:
                    sent[0] = 0
                    t_put.append(time.monotonic())

        timed = {link_key("r", i, "measurement"): Timed(publisher(link_key("r", i, "measurement"))) for i in range(n)}
        plant.measure = timed_measure
        tr.publisher = lambda key: timed.get(key) or publisher(key)

        class Peers:
            def is_down(self, node: str) -> bool:
                return False

        ticks = pn._Ticks(cfg, "r", tr, plant, Peers(), measured)
        for i in range(n):  # the stand-in agents' subscriber is up
            if not tr.wait_matching(link_key("r", i, "measurement"), 60.0):
                raise SystemExit("the stand-in agents did not come up")
        t_next, cpu = time.monotonic(), []
        for k in range(sc.n_ticks):
            current["k"] = k
            c0 = time.process_time()
            if realtime:
                t_sched.append(t_next)
            t_next = ticks.tick(k, t_next, realtime)
            cpu.append(time.process_time() - c0)
        misses = ticks.misses
    out, _ = agents.communicate(timeout=120)
    arrived = {int(a): float(b) for a, b in (p.split(":") for p in out.split())}
    if misses:
        print(f"  ({misses} deadline misses)", file=sys.stderr)
    start = t_sched if realtime else t_start
    lat_put = [(p - s) * 1e3 for s, p in zip(start, t_put)][5:]
    lat_in = [(arrived[k] - s) * 1e3 for k, s in enumerate(start) if k in arrived][5:]
    p99 = statistics.quantiles(lat_put, n=100)[98]
    return statistics.median(cpu[5:]) * 1e3, statistics.median(lat_put), p99, statistics.median(lat_in)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old-python", help="the old tree's interpreter: old and new alternated (old new new old ...)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--agents", type=int, default=64)
    ap.add_argument("--spacing", type=float, default=5e-4, help="between two links' inputs [s]")
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--zenoh", action="store_true", help="over Zenoh: a router, the plant, the stand-in agents")
    ap.add_argument("--realtime", action="store_true", help="with --zenoh: the plant ticks on the clock")
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--agents-at", help=argparse.SUPPRESS)
    ap.add_argument("--agents-python", default=sys.executable, help=argparse.SUPPRESS)
    ap.add_argument("--ticks", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.agents_at:
        _agents(args.agents_at, args.agents, args.ticks)
        return
    if args.one and args.endpoint:
        figures = _one_zenoh(args.agents, args.duration, args.realtime, args.endpoint, args.agents_python)
        print(" ".join(f"{v:.3f}" for v in figures))
        return
    if args.one or not args.old_python:
        if not args.zenoh:
            print(f"{_one(args.agents, args.spacing, args.duration):.3f}")
            return
    sides = {"old": args.old_python, "new": sys.executable}
    if not args.old_python:
        sides = {"new": sys.executable}
    runs: dict[str, list[list[float]]] = {s: [] for s in sides}
    order = [s for r in range(args.repeat) for s in (("old", "new") if r % 2 == 0 else ("new", "old")) if s in sides]
    common = ["--one", "--agents", str(args.agents), "--spacing", str(args.spacing), "--duration", str(args.duration)]
    names = ["plant tick CPU"]
    router = None
    if args.zenoh:
        from rdlmpc.protocol.zenohcfg import EmbeddedRouter

        router = EmbeddedRouter().open()
        common += ["--endpoint", router.endpoint, "--agents-python", sys.executable]
        common += ["--realtime"] if args.realtime else []
        names = ["plant CPU", "last y put", "last y put p99", "last y in"]
    try:
        for side in order:
            load = os.getloadavg()[0]
            out = subprocess.run([sides[side], __file__, *common], capture_output=True, text=True, check=True)
            runs[side].append([float(v) for v in out.stdout.split()[-len(names) :]])
            figs = "  ".join(f"{name} {v:7.3f}" for name, v in zip(names, runs[side][-1]))
            print(f"  {side}: load {load:4.1f}  {figs} ms", flush=True)
    finally:
        if router is not None:
            router.close()
    med = {s: [statistics.median(r[j] for r in runs[s]) for j in range(len(names))] for s in sides}
    for j, name in enumerate(names):
        line = "  ".join(f"{s} {med[s][j]:.3f}" for s in sides)
        ratio = f"  new/old {med['new'][j] / med['old'][j]:.2f}" if "old" in sides else ""
        print(f"median over {args.repeat} runs each, {name}: {line} ms{ratio}")


if __name__ == "__main__":
    main()
