"""The floor of Python and zenoh-python under one message, and what our transport adds to it.

Run::

    python benchmarks/transport_floor.py                       # 3 rounds, 4000 messages each
    python benchmarks/transport_floor.py --rounds 5 --profile  # and cProfile our share

Two processes (spawned with ``subprocess``, never forked with a session open), a publisher and a
subscriber, each a client of a router opened in this process on 127.0.0.1 (the configs of
:mod:`rdlmpc.protocol.zenohcfg`: scouting off, free port). The publisher puts ``--messages``
messages of the size of a real Estimate at ``--rate`` a second (paced, as an agent publishes: one at
a time, not in bursts Zenoh would batch); the subscriber hands each to its main thread through a
queue. Variants, alternated in every round so that all see the same load:

``bare``
    ``put`` of a pre-encoded Estimate's bytes; a plain Python callback (zenoh-python's default:
    the sample is handed to a Python thread of its own) putting the payload into a
    ``queue.Queue``, drained by the main thread's ``get`` loop.
``bare-direct``
    the same with the callback run on the Zenoh thread that received the sample
    (:func:`~rdlmpc.protocol.zenohcfg.direct`, what our transport uses).
``bare-direct-pinned`` (an experiment, only when asked for with ``--variants``)
    ``bare-direct`` whose callback, the first time it runs on a thread, takes one more
    ``PyGILState_Ensure`` that it never releases: the Zenoh thread then keeps its Python thread
    state between samples instead of creating and deleting one around every callback. What
    ``direct`` itself now does (:func:`~rdlmpc.protocol.zenohcfg.direct`); ``bare-direct`` turns
    it off (``RDLMPC_CALLBACK_KEEP_STATE=0``) to stay zenoh-python's own direct callback.
``ours``
    :class:`~rdlmpc.protocol.transport.NodeTransport` on both sides, as between two agents (``ours-unpinned``:
    the same with ``RDLMPC_CALLBACK_KEEP_STATE=0``, each callback's thread state made anew): the
    publisher builds a real :class:`~rdlmpc.protocol.messages.Estimate` each time and
    ``publish``-es it (construction validation, encoding, counters); the subscriber
    ``subscribe``-s with the agent's window, dims and the run's rate limits (rate limit, strict
    decoding and validation, key checks, window) and its main thread ``get``-s from the inbox.

Printed, per variant, medians over the rounds of the CPU per message: each process's total
(``time.process_time``) and by thread (every thread's CPU clock, read from its TID: ``main``, the
Zenoh runtimes ``rx``/``tx``/``net``/..., Python threads), and the router's (this process, whose
main thread only waits). And, per message, the median and p99 of the CPU (``time.thread_time``) of
one ``put``/``publish``, of one callback and of one ``get``. Differences against ``bare-direct`` are
our code's share. ``--profile`` then runs ``ours`` once more with cProfile around every callback and
every publish and prints the top functions by own time per message (cProfile slows what it
measures: read it as a breakdown, not as costs).
"""

from __future__ import annotations

import argparse
import cProfile
import ctypes
import json
import os
import pstats
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from rdlmpc.agents.tickstate import TickState
from rdlmpc.launch.plan import new_run_id, node_env
from rdlmpc.protocol import transport as transport_mod
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.keys import link_key
from rdlmpc.protocol.messages import Estimate, system_dims
from rdlmpc.protocol.ratelimit import RateLimits
from rdlmpc.protocol.transport import NodeTransport
from rdlmpc.protocol.zenohcfg import CALLBACK_KEEP_STATE_ENV, EmbeddedRouter, client_config, direct, wait_matching

VARIANTS = ("bare", "bare-direct", "ours")
#: an experiment, not in the default set (see the module docstring)
EXPERIMENTS = ("bare-direct-pinned", "ours-unpinned")
#: variants whose subscriber's direct callbacks make a thread state per sample, as zenoh-python does
UNPINNED = ("bare-direct", "bare-direct-pinned", "ours-unpinned")
#: the paper preset's QP horizon (docs/config.md): an Estimate's plan is (H, n_x)
PLAN_HORIZON = 20
#: seconds the subscriber waits for a missing message before it reports what it got
QUIET_TIMEOUT = 5.0
#: seconds it waits for the first one: the publisher process starts after the subscriber is ready, and on a
#: loaded machine its start-up alone can take longer than QUIET_TIMEOUT
START_TIMEOUT = 60.0
#: cProfile rows printed per side
PROFILE_TOP = 14


# -- CPU clocks ---------------------------------------------------------------------------------


def _thread_clock(tid: int) -> int:
    """Linux's CPU clock id of thread ``tid`` of this process (``MAKE_THREAD_CPUCLOCK(tid, SCHED)``):
    nanosecond CPU time of any thread, Zenoh's Rust threads too, where /proc's stat has 10 ms ticks."""
    return ((~tid) << 3) | 6


def _kind(tid: int, comm: str) -> str:
    if tid == os.getpid():
        return "main"
    if comm.startswith("python") or comm.startswith("Thread-"):
        return "python"
    return comm.rstrip("0123456789-") or comm


def thread_cpu() -> dict[str, float]:
    """CPU seconds of this process's threads, summed by kind (see :func:`_kind`)."""
    out: dict[str, float] = {}
    for name in os.listdir("/proc/self/task"):
        tid = int(name)
        try:
            with open(f"/proc/self/task/{name}/comm") as f:
                comm = f.read().strip()
            cpu = time.clock_gettime(_thread_clock(tid))
        except OSError:
            continue  # a thread that ended in between
        kind = _kind(tid, comm)
        out[kind] = out.get(kind, 0.0) + cpu
    return out


def _delta(a: dict[str, float], b: dict[str, float]) -> dict[str, float]:
    """``b - a`` by thread kind (a thread kind may appear or go between the two)."""
    return {k: b.get(k, 0.0) - a.get(k, 0.0) for k in set(a) | set(b)}


class Stamps:
    """CPU time (``time.thread_time_ns``) of each call of a wrapped function, in ns."""

    def __init__(self) -> None:
        self.ns: list[int] = []

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        ns, clock = self.ns, time.thread_time_ns

        def timed(*a: Any) -> Any:
            t0 = clock()
            try:
                return fn(*a)
            finally:
                ns.append(clock() - t0)

        return timed


class Profiled:
    """One cProfile around every call of the wrapped functions (whatever thread calls them)."""

    def __init__(self) -> None:
        self.prof = cProfile.Profile(time.thread_time)  # CPU of the calling thread, not wall time
        self._lock = threading.Lock()

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        def profiled(*a: Any) -> Any:
            with self._lock:  # one thread in the profiler at a time
                self.prof.enable()
                try:
                    return fn(*a)
                finally:
                    self.prof.disable()

        return profiled


# -- the two child processes ---------------------------------------------------------------------


def estimate_fields(run: str, k: int) -> dict[str, Any]:
    """The fields of an Estimate of link 0 at tick ``k``, with the paper preset's shapes (n_x = 2, n_y = 1, H)."""
    rng = np.random.default_rng(k)
    a = rng.standard_normal((2, 2))
    return dict(
        run=run,
        k=k,
        link=0,
        x_prior=rng.standard_normal(2),
        innovation=rng.standard_normal(1),
        sigma=a @ a.T + np.eye(2),
        q_lmax=1.5,
        plan=rng.standard_normal((PLAN_HORIZON, 2)),
        pi=np.zeros((2, 2)),
    )


def _limits(m: int) -> RateLimits:
    cfg = preset("paper")
    return RateLimits.for_run(cfg.n_agents, m + 1, cfg.run.Ts, False)


def publisher(variant: str, endpoint: str, run: str, m: int, rate: float, wrap: Callable | None) -> dict:
    key, done_key = link_key(run, 0, "estimate"), f"bench/{run}/done"
    done = threading.Event()
    stamps = Stamps()
    if variant == "ours":
        tr = NodeTransport("agent-0", run, [endpoint], preset("paper").n_agents, heartbeat_period=0)
        ctx: Any = tr
    else:
        ctx = zenoh.open(client_config([endpoint]))
    with ctx:
        session = tr.session if variant == "ours" else ctx
        sub = session.declare_subscriber(done_key, direct(lambda _s: done.set()))
        fields = [estimate_fields(run, k) for k in range(m)]  # the filter's output: not messaging
        if variant == "ours":
            assert tr.wait_matching(key, 30.0), "no subscriber"
            send = stamps.wrap(lambda k: tr.publish(Estimate(**fields[k])))  # built, validated, encoded, put
        else:
            pub = session.declare_publisher(key)
            wait_matching(pub, 30.0)
            payloads = [Estimate(**f).encode() for f in fields]  # encoded before: not the floor
            send = stamps.wrap(lambda k: pub.put(payloads[k]))
        if wrap is not None:
            send = wrap(send)
        c0, t0, p0 = thread_cpu(), time.monotonic(), time.process_time()
        for k in range(m):
            send(k)
            time.sleep(max(0.0, t0 + (k + 1) / rate - time.monotonic()))
        p1, c1 = time.process_time(), thread_cpu()
        got = done.wait(QUIET_TIMEOUT + 30.0)
        sub.undeclare()
    return {"process": p1 - p0, "threads": _delta(c0, c1), "call_ns": stamps.ns, "done": got}


def subscriber(variant: str, endpoint: str, run: str, m: int, wrap: Callable | None) -> dict:
    key, done_key = link_key(run, 0, "estimate"), f"bench/{run}/done"
    cb_stamps, get_stamps = Stamps(), Stamps()

    def hook(cb: Callable) -> Callable:
        cb = cb_stamps.wrap(cb)
        return wrap(cb) if wrap is not None else cb

    if variant == "ours":
        # the transport's callback, timed: NodeTransport.subscribe passes it to zenohcfg.direct
        transport_mod.direct = lambda cb: direct(hook(cb))  # type: ignore[assignment]
        cfg = preset("paper")
        tr = NodeTransport("agent-1", run, [endpoint], cfg.n_agents, heartbeat_period=0, limits=_limits(m))
        ctx: Any = tr
    else:
        ctx = zenoh.open(client_config([endpoint]))
    received = 0
    with ctx:
        session = tr.session if variant == "ours" else ctx
        done = session.declare_publisher(done_key)
        if variant == "ours":
            st = TickState(next_k=0, n_ticks=m + 1)
            tr.subscribe(key, Estimate, st.window, dims=system_dims(cfg.system_spec))
            inbox = tr.inbox
        else:
            inbox = queue.Queue()

            pinned: set[int] = set()

            def on_sample(sample: zenoh.Sample) -> None:
                if variant == "bare-direct-pinned" and threading.get_ident() not in pinned:
                    pinned.add(threading.get_ident())
                    ctypes.pythonapi.PyGILState_Ensure()  # never released: this thread keeps its state
                inbox.put(sample.payload.to_bytes())

            cb = hook(on_sample)
            session.declare_subscriber(key, direct(cb) if variant.startswith("bare-direct") else cb)
        get = get_stamps.wrap(lambda: inbox.get(timeout=QUIET_TIMEOUT if received else START_TIMEOUT))
        if variant == "ours":

            def get_and_step() -> None:  # as the agent's loop: done with tick k, the window moves on
                st.next_k = get().k + 1

            step = get_and_step
        else:
            step = get
        print("ready", flush=True)  # subscribed: the parent starts the publisher
        c0, p0 = thread_cpu(), time.process_time()
        try:
            while received < m:
                step()
                received += 1
        except queue.Empty:
            pass
        p1, c1 = time.process_time(), thread_cpu()
        wait_matching(done, 10.0)
        done.put(b"")
        rejected = (
            {k: v for k, v in tr.counters.items() if k.startswith(("rejected", "rate_limited"))}
            if variant == "ours"
            else {}
        )
    return {
        "process": p1 - p0,
        "threads": _delta(c0, c1),
        "received": received,
        "call_ns": cb_stamps.ns,
        "get_ns": get_stamps.ns,
        "rejected": rejected,
    }


def child(args: argparse.Namespace) -> None:
    role, variant, endpoint, run, m, rate = args.child
    prof = Profiled() if args.profile else None
    wrap = prof.wrap if prof is not None else None
    if role == "pub":
        res = publisher(variant, endpoint, run, int(m), float(rate), wrap)
    else:
        res = subscriber(variant, endpoint, run, int(m), wrap)
    if prof is not None:
        res["profile"] = _profile_rows(prof.prof)
    print(json.dumps(res), flush=True)


def _profile_rows(prof: cProfile.Profile) -> list[tuple[str, int, float, float]]:
    """(function, calls, own s, cumulative s) by own time, top :data:`PROFILE_TOP` (our wrappers left out)."""
    stats = pstats.Stats(prof)
    rows = []
    for (file, line, fn), (_cc, nc, tt, ct, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        if file == __file__:
            continue
        where = f"{os.path.basename(file)}:{line}({fn})" if line else fn
        rows.append((where, nc, tt, ct))
    return sorted(rows, key=lambda r: -r[2])[:PROFILE_TOP]


# -- our share by stage, in this process (no Zenoh: the same code on a stand-in session) ----------------


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    """What a callback reads of a zenoh.Sample: ``str(key_expr)`` and ``payload.to_bytes()``."""

    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr, self.payload = key, _Payload(data)


class _Session:
    """A stand-in session: keeps the callbacks given to ``declare_subscriber``; puts go nowhere."""

    def __init__(self) -> None:
        self.callbacks: list[Callable] = []

    def declare_subscriber(self, _key: str, cb: Callable) -> None:
        self.callbacks.append(cb)

    def declare_publisher(self, _key: str, **_kw: Any) -> "_Session":
        return self

    def put(self, _data: bytes) -> None:
        pass


#: ticks a second the stand-in's rate limits allow: calls back to back must all pass (the same arithmetic)
UNLIMITED_TICK_RATE = 1e9


def stand_in_transport(node: str, run: str, m: int) -> NodeTransport:
    """A NodeTransport on a :class:`_Session` (never entered: no Zenoh session is opened)."""
    n = preset("paper").n_agents
    tr = NodeTransport(
        node,
        run,
        ["tcp/127.0.0.1:1"],
        n,
        heartbeat_period=0,
        limits=RateLimits(n_links=n, tick_rate=UNLIMITED_TICK_RATE, n_ticks=m + 1),
    )
    tr.session = _Session()  # type: ignore[assignment]
    return tr


def stages(m: int, repeats: int) -> list[tuple[str, float, float]]:
    """(stage, median us, p99 us) per call of each piece of our per-message path, ``repeats`` x ``m`` calls."""
    cfg = preset("paper")
    run = new_run_id()
    key = link_key(run, 0, "estimate")
    fields = [estimate_fields(run, k) for k in range(m)]
    msgs = [Estimate(**f) for f in fields]
    payloads = [e.encode() for e in msgs]
    dims = system_dims(cfg.system_spec)
    st = TickState(next_k=0, n_ticks=m + 1)
    orig = transport_mod.direct
    transport_mod.direct = lambda cb: cb  # type: ignore[assignment]  # the stand-in session calls it as is
    try:
        pieces: dict[str, Callable[[int], Any]] = {}
        q: queue.Queue = queue.Queue()
        samples = [_Sample(key, d) for d in payloads]
        bare_cb = pieces["bare callback: payload.to_bytes + Queue.put"] = lambda k: q.put(samples[k].payload.to_bytes())
        get_queued = pieces["Queue.get"] = lambda k: q.get_nowait()
        from rdlmpc.protocol.wire import unpack_payload

        pieces["msgpack unpack only"] = lambda k: unpack_payload("Estimate", payloads[k])
        pieces["Estimate.decode (unpack, validate)"] = lambda k: Estimate.decode(
            payloads[k], run=run, n_links=cfg.n_agents
        )
        pieces["check_dims"] = lambda k: msgs[k].check_dims(dims(msgs[k]))
        pieces["window"] = lambda k: st.window(k)
        lim = RateLimits(n_links=cfg.n_agents, tick_rate=UNLIMITED_TICK_RATE, n_ticks=m + 1)
        pieces["rate limit (over_budget)"] = lambda k: lim.over_budget(key, time.monotonic())
        pieces["Estimate(...) (construct, validate)"] = lambda k: Estimate(**fields[k])
        pieces["Estimate.encode"] = lambda k: msgs[k].encode()
        pieces["key_for"] = lambda k: transport_mod.key_for(msgs[k])
        pub = stand_in_transport("agent-0", run, m)
        pieces["NodeTransport.publish (put to nowhere)"] = lambda k: pub.publish(msgs[k])
        out: list[tuple[str, float, float]] = []
        for name, fn in pieces.items():
            if fn is get_queued:
                continue  # timed with the callback that fills the queue
            ns, ns_get = [], []
            for _ in range(repeats):
                ns.extend(_timed_calls(fn, m))
                if fn is bare_cb:
                    ns_get.extend(_timed_calls(get_queued, m))
            out.append((name, float(np.median(ns)) / 1e3, float(np.percentile(ns, 99)) / 1e3))
            if ns_get:
                out.append(
                    (
                        "Queue.get (an item waiting)",
                        float(np.median(ns_get)) / 1e3,
                        float(np.percentile(ns_get, 99)) / 1e3,
                    )
                )
        # the whole callback last: each repeat needs a fresh transport (rate limits, window) and a drained inbox
        ns = []
        for _ in range(repeats):
            sub = stand_in_transport("agent-1", run, m)
            tick = TickState(next_k=0, n_ticks=m + 1)
            sub.subscribe(key, Estimate, tick.window, dims=dims)
            cb = sub.session.callbacks[0]  # type: ignore[union-attr]
            ns.extend(_timed_calls(lambda k: (cb(samples[k]), setattr(tick, "next_k", k)), m))  # as the loop moves
            assert sub.inbox.qsize() == m, sub.counters
        out.append(
            ("ours callback (NodeTransport.subscribe)", float(np.median(ns)) / 1e3, float(np.percentile(ns, 99)) / 1e3)
        )
    finally:
        transport_mod.direct = orig  # type: ignore[assignment]
    return out


def _timed_calls(fn: Callable[[int], Any], m: int) -> list[int]:
    ns, clock = [], time.thread_time_ns
    for k in range(m):
        t0 = clock()
        fn(k)
        ns.append(clock() - t0)
    return ns


# -- the parent: router, rounds, tables ----------------------------------------------------------


def one(router: EmbeddedRouter, variant: str, m: int, rate: float, profile: bool) -> dict:
    run = new_run_id()
    env = {**os.environ, **node_env()}
    if variant in UNPINNED:
        env[CALLBACK_KEEP_STATE_ENV] = "0"
    variant = variant.removesuffix("-unpinned")
    argv = [sys.executable, __file__, *(["--profile"] if profile else []), "--child"]
    r0 = thread_cpu()
    sub = subprocess.Popen(
        [*argv, "sub", variant, router.endpoint, run, str(m), str(rate)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = sub.stdout.readline()  # type: ignore[union-attr]
        if line.strip() != "ready":
            raise RuntimeError(f"subscriber did not start: {line!r} {sub.stderr.read()}")  # type: ignore[union-attr]
        pub = subprocess.run(
            [*argv, "pub", variant, router.endpoint, run, str(m), str(rate)],
            env=env,
            capture_output=True,
            text=True,
            timeout=m / rate + 120,
        )
        out, err = sub.communicate(timeout=120)
    finally:
        if sub.poll() is None:
            sub.kill()
            sub.wait()
    router_cpu = _delta(r0, thread_cpu())
    router_cpu.pop("main", None)  # this process's main thread only waits for the children
    if pub.returncode or sub.returncode:
        raise RuntimeError(
            f"{variant}: publisher rc {pub.returncode}: {pub.stderr[-2000:]}\n"
            f"subscriber rc {sub.returncode}: {err[-2000:]}"
        )
    return {
        "pub": json.loads(pub.stdout.strip().splitlines()[-1]),
        "sub": json.loads(out.strip().splitlines()[-1]),
        "router": sum(router_cpu.values()),
        "m": m,
    }


def _us(x: float, m: int) -> float:
    return x / m * 1e6


def summarise(results: dict[str, list[dict]]) -> None:
    kinds = sorted(
        {
            (side, k)
            for rs in results.values()
            for r in rs
            for side in ("pub", "sub")
            for k, v in r[side]["threads"].items()
            if abs(v) > 0
        }
    )
    print("\nCPU per message, us, median over rounds (min-max):")
    head = ["pub process", "sub process", "router"] + [f"{s} {k}" for s, k in kinds]
    rows = {}
    for v, rs in results.items():
        cols = [
            [_us(r["pub"]["process"], r["m"]) for r in rs],
            [_us(r["sub"]["process"], r["m"]) for r in rs],
            [_us(r["router"], r["m"]) for r in rs],
        ]
        cols += [[_us(r[s]["threads"].get(k, 0.0), r["m"]) for r in rs] for s, k in kinds]
        rows[v] = [float(np.median(c)) for c in cols]
        print(f"  {v}")
        for h, c in zip(head, cols):
            if max(c) >= 0.05:
                print(f"    {h:>18s} {np.median(c):9.1f}   ({min(c):.1f}-{max(c):.1f})")
    print("\nper call, us of the calling thread's CPU: median / p99 (all rounds pooled)")
    print(f"  {'variant':19s} {'put/publish':>16s} {'callback':>16s} {'get':>16s}")
    for v, rs in results.items():
        cells = []
        for side, field in (("pub", "call_ns"), ("sub", "call_ns"), ("sub", "get_ns")):
            ns = np.concatenate([np.asarray(r[side][field], dtype=float) for r in rs]) / 1e3
            cells.append(f"{np.median(ns):7.1f} / {np.percentile(ns, 99):6.1f}")
        print(f"  {v:19s} {cells[0]:>16s} {cells[1]:>16s} {cells[2]:>16s}")
    if "ours" in rows and "bare-direct" in rows:
        print("\nour share (ours - bare-direct), us per message, of the medians:")
        for h, a, b in zip(head, rows["ours"], rows["bare-direct"]):
            if abs(a - b) >= 0.05 or h.endswith("process"):
                print(f"    {h:>18s} {a - b:+9.1f}")
    for v, rs in results.items():
        lost = [r["m"] - r["sub"]["received"] for r in rs]
        rej = [r["sub"]["rejected"] for r in rs if r["sub"]["rejected"]]
        if any(lost) or rej:
            print(f"  {v}: lost {lost}, rejected {rej}")


def print_profile(res: dict) -> None:
    m = res["m"]
    for side, what in (("sub", "subscriber callback (the Zenoh rx thread)"), ("pub", "publisher: publish()")):
        rows = res[side].get("profile", [])
        total = sum(r[2] for r in rows)
        print(f"\ncProfile, {what}: top {len(rows)} by own time, us per message (profiled run)")
        print(f"  {'own us':>8s} {'cum us':>8s} {'calls/msg':>10s}  function")
        for where, nc, tt, ct in rows:
            print(f"  {_us(tt, m):8.2f} {_us(ct, m):8.2f} {nc / m:10.2f}  {where}")
        print(f"  {_us(total, m):8.2f} in these rows")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=4000, help="messages per variant and round")
    ap.add_argument("--rate", type=float, default=800.0, help="messages per second the publisher paces")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of all the variants, alternated")
    ap.add_argument("--variants", nargs="+", choices=VARIANTS + EXPERIMENTS, default=list(VARIANTS))
    ap.add_argument("--profile", action="store_true", help="then profile `ours` once (cProfile)")
    ap.add_argument(
        "--stages", action="store_true", help="only time each piece of our path in this process (no Zenoh), per call"
    )
    ap.add_argument("--child", nargs=6, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    if args.stages:
        print(
            f"our per-message path by stage, in one process without Zenoh, {args.rounds} x {args.messages} calls;"
            f" load average {os.getloadavg()[0]:.1f}"
        )
        print(f"  {'stage':44s} {'median us':>10s} {'p99 us':>8s}")
        for name, med, p99 in stages(args.messages, args.rounds):
            print(f"  {name:44s} {med:10.2f} {p99:8.2f}")
        return
    if args.messages < 1 or args.rounds < 1 or args.rate <= 0:
        ap.error("--messages and --rounds must be >= 1, --rate > 0")
    size = len(Estimate(**estimate_fields(new_run_id(), 1)).encode())
    print(
        f"{args.rounds} rounds x {len(args.variants)} variants, {args.messages} Estimates of {size} B at "
        f"{args.rate:g}/s; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores",
        flush=True,
    )
    results: dict[str, list[dict]] = {v: [] for v in args.variants}
    with EmbeddedRouter() as router:
        for i in range(args.rounds):
            for v in args.variants:
                results[v].append(one(router, v, args.messages, args.rate, False))
            print(f"  round {i + 1} done, load average {os.getloadavg()[0]:.1f}", flush=True)
        summarise(results)
        if args.profile:
            print_profile(one(router, "ours", args.messages, args.rate, True))


if __name__ == "__main__":
    main()
