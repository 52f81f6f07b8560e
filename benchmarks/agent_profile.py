"""Where one agent's main thread spends its CPU in a real lockstep run: the maths against the rest.

Run::

    python benchmarks/agent_profile.py --agents 16 --duration 10 --preset fast --link 1

It runs ``rdlmpc run`` (lockstep) with ``RDLMPC_PROFILE`` set for one agent (protocol/profiling.py: cProfile of its
main thread, CPU clock; ``--agents-per-process K``: of its thread in a host of K) and prints, per tick, the
cumulative CPU of what the main loop calls: the maths (``LinkAgent.measure``/``propose``/``commit``), building the
messages it sends, ``publish`` (encode and put), filing what arrives, waiting on the inbox; and the rest of the
loop. cProfile slows Python calls several times over (numpy and the solvers, which make few calls, much less), so
the messaging's share here is larger than without the profiler: read it next to ``benchmarks/runtime.py --cpu``,
which splits the unprofiled CPU by thread. The Zenoh threads (the receive callbacks) are not in this profile.

``--unprofiled``: the same agent's parts without the profiler, in one process (the reference loop of all N agents,
timed by ``perf_counter`` around each part, per agent-tick): the filter's parts of the tick and the controller's
step; and the cost of one read of the profiler's clock (``time.thread_time``, read at every call and return), which
is what inflates the rows above of code that makes many small calls (``benchmarks/wire_tick.py`` times the
messages' parts unprofiled).

``--sections``: a real lockstep run again, without the profiler: every agent process imports a ``sitecustomize``
(from ``PYTHONPATH``) that wraps the parts of a tick (the maths, the node's helpers, ``publish``, the local bus,
``encode``, the Zenoh callbacks, the heartbeats and peer checks) with the thread's CPU clock (one read of 1-2 µs at
each end of a part), and prints each part per agent-tick over all the agents, with its calls per agent-tick. The
clock leaves out the time a thread waits for a core or for the GIL.
"""

from __future__ import annotations

import argparse
import json
import os
import pstats
import sys
import tempfile
import time
import timeit
from collections import defaultdict
from pathlib import Path

from rdlmpc.launch.plan import new_run_id
from rdlmpc.launch.run import launch
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.profiling import PROFILE_ENV

#: (row, file suffix, function name) whose cumulative time is printed, in the loop's order; the maths
#: first. A row's time includes what it calls (the messages' construction is inside the node's helpers).
ROWS = (
    ("maths: LinkAgent.measure", "agents/agent.py", "measure"),
    ("maths: LinkAgent.propose", "agents/agent.py", "propose"),
    ("maths: LinkAgent.commit", "agents/agent.py", "commit"),
    ("Estimate built (estimate_message)", "agents/outbox.py", "estimate_message"),
    ("Control and Certificate built (decision_messages)", "agents/outbox.py", "decision_messages"),
    ("NodeTransport.publish (encode, key, put)", "protocol/transport.py", "publish"),
    ("  of which Message.encode", "protocol/wire.py", "encode"),
    ("  of which Publisher.put", "~", "<method 'put' of 'builtins.Publisher' objects>"),
    ("input and certificate out (_finish, all of it)", "agents/node.py", "_finish"),
    ("filing what arrives (_take)", "agents/node.py", "_take"),
    ("inbox gets (SimpleQueue.get, not its waits)", "~", "<method 'get' of '_queue.SimpleQueue' objects>"),
    ("one tick's steps (_advance, all of it)", "agents/node.py", "_advance"),
    ("the main loop (serve_agent: its session and loop)", "agents/node.py", "serve_agent"),
)


def _cum(stats: pstats.Stats, suffix: str, name: str) -> tuple[float, int]:
    """Cumulative seconds and calls of the functions named ``name`` in files ending with ``suffix``."""
    total, calls = 0.0, 0
    for (file, _, func), (_, nc, _, ct, _) in stats.stats.items():  # type: ignore[attr-defined]
        if func == name and file.endswith(suffix):
            total += ct
            calls += nc
    return total, calls


#: (row, module, class, method) timed by --unprofiled; a row's time includes what it calls
UNPROFILED = (
    ("LinkAgent.measure", "agent", "LinkAgent", "measure"),
    ("LinkAgent.propose (its step included)", "agent", "LinkAgent", "propose"),
    ("  the controller's step", "rdlmpc", "RDLMPCController", "step"),
    ("  own filtered sets", "dkf", "DistributedKalmanFilter", "filtered_sets"),
    ("  neighbours' filtered sets", "dkf", "DistributedKalmanFilter", "neighbour_filtered_sets"),
    ("LinkAgent.commit", "agent", "LinkAgent", "commit"),
    ("  DKF prediction (DistributedKalmanFilter.update)", "dkf", "DistributedKalmanFilter", "update"),
    ("    of which the model-error step", "dkf", "DistributedKalmanFilter", "_model_error_step"),
    ("  the certified law's input plan (law_plan)", "agent", None, "law_plan"),
    ("  the neighbours' predicted states (predict_neighbours)", "agent", None, "predict_neighbours"),
)


#: the clocks ``--clock`` may time the parts by: wall (``perf_counter``) or the thread's CPU (``thread_time``, which
#: leaves out the time the thread waits for a core on a loaded machine, at the cost of a slower read)
CLOCKS = {"wall": time.perf_counter, "thread": time.thread_time}


def _instrument(prefix: str, spent: dict[str, float], calls: dict[str, int], clock=time.perf_counter) -> None:
    """Wrap each part of :data:`UNPROFILED` in the package ``prefix`` (``rdlmpc``, or an old tree's alias) with a
    timer (``clock``) adding into ``spent`` and ``calls``; the inner parts count only within a tick's propose
    or commit (not the warm-up's solves)."""
    import importlib

    ticking = [False]

    def timed(label: str, fn):
        def run(*a, **kw):
            t0 = clock()
            try:
                return fn(*a, **kw)
            finally:
                if ticking[0] or label.startswith("LinkAgent"):
                    spent[label] += clock() - t0
                    calls[label] += 1

        return run

    for label, mod, cls, name in UNPROFILED:
        owner = importlib.import_module(f"{prefix}.agents.{mod}")
        owner = owner if cls is None else getattr(owner, cls)
        fn = getattr(owner, name)
        if name in ("propose", "commit"):
            inner = fn

            def fn(*a, _inner=inner, **kw):
                ticking[0] = True
                try:
                    return _inner(*a, **kw)
                finally:
                    ticking[0] = False

        setattr(owner, name, timed(label, fn))


def _print_parts(title: str, spent: dict[str, float], calls: dict[str, int]) -> None:
    n = max(calls["LinkAgent.commit"], 1)
    print(f"{title}, {n} agent-ticks")
    print(f"{'per agent-tick':56s} {'us':>8s} {'calls':>6s}")
    for label, *_ in UNPROFILED:
        print(f"{label:56s} {spent[label] / n * 1e6:8.1f} {calls[label] / n:6.2f}")


def unprofiled(cfg, clock: str = "wall") -> None:
    """``--unprofiled``: the reference loop with each part of :data:`UNPROFILED` timed, per agent-tick."""
    from rdlmpc.agents.reference import simulate

    spent: dict[str, float] = defaultdict(float)
    calls: dict[str, int] = defaultdict(int)
    _instrument("rdlmpc", spent, calls, CLOCKS[clock])
    load = os.getloadavg()[0]
    simulate(cfg.scenario, cfg.run.method, cfg.method_params)
    _print_parts(f"unprofiled, in one process (the reference loop); load average {load:.1f} at the start", spent, calls)
    clock = min(timeit.repeat(time.thread_time, number=20000, repeat=5)) / 20000
    print(f"{'one read of the profiler clock (time.thread_time)':56s} {clock * 1e6:8.2f}")


def unprofiled_ab(args: argparse.Namespace) -> None:
    """``--unprofiled --ab OLD_TREE``: the parts of :data:`UNPROFILED` in the old tree's reference loop and the
    installed one's, in one process, stepped alternately tick by tick (which goes first alternating, so both see
    the same load; benchmarks/control_step.py's loops), and each part's new against old."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from control_step import WARM_TICKS, _alias_tree, _Loop, _modules

    with tempfile.TemporaryDirectory() as tmp:
        _alias_tree(Path(args.ab), Path(tmp), "rdlmpc_old")
        parts = {}
        loops = {}
        for name, prefix in (("old", "rdlmpc_old"), ("new", "rdlmpc")):
            parts[name] = (defaultdict(float), defaultdict(int))
            _instrument(prefix, *parts[name], CLOCKS[args.clock])
            loops[name] = _Loop(_modules(prefix), args.agents, args.duration, args.preset)
        load0 = os.getloadavg()[0]
        lo, ln = loops["old"], loops["new"]
        for k in range(lo.n_ticks):
            if k == WARM_TICKS:  # the first ticks compile the problems: not counted
                for spent, calls in parts.values():
                    spent.clear()
                    calls.clear()
            for lp in (lo, ln) if k % 2 == 0 else (ln, lo):
                lp.tick(k)
        load1 = os.getloadavg()[0]
    print(
        f"preset {args.preset}, N = {args.agents}, {lo.n_ticks} ticks ({WARM_TICKS} not counted), old ({args.ab}) "
        f"and new alternated tick by tick; load average {load0:.1f} before, {load1:.1f} after; costs old "
        f"{float(lo.cost).hex()} new {float(ln.cost).hex()}"
    )
    (so, co), (sn, cn) = parts["old"], parts["new"]
    no, nn = max(co["LinkAgent.commit"], 1), max(cn["LinkAgent.commit"], 1)
    print(
        f"{'per agent-tick, us (' + args.clock + ' clock)':56s} {'old':>8s} {'new':>8s} {'new/old':>8s} {'calls':>6s}"
    )
    for label, *_ in UNPROFILED:
        o, n = so[label] / no * 1e6, sn[label] / nn * 1e6
        print(f"{label:56s} {o:8.1f} {n:8.1f} {n / o if o else float('nan'):8.2f} {cn[label] / nn:6.2f}")


#: ``--sections``: the module run at the start of every node process (as ``sitecustomize``, from ``PYTHONPATH``):
#: it wraps the parts below with the thread's CPU clock and writes each agent process's sums at its exit
SECTIONS_HOOK = r"""
import atexit, functools, json, os, threading, time

_OUT = os.environ["RDLMPC_SECTIONS_OUT"]
_TT = time.thread_time_ns
_SPENT, _CALLS, _LOCK = {}, {}, threading.Lock()
_LOOP = threading.local()


def _add(label, ns):
    with _LOCK:
        _SPENT[label] = _SPENT.get(label, 0) + ns
        _CALLS[label] = _CALLS.get(label, 0) + 1


def _timed(label, fn):
    @functools.wraps(fn)
    def run(*a, **kw):
        t0 = _TT()
        try:
            return fn(*a, **kw)
        finally:
            _add(label, _TT() - t0)
    return run


def _dump():
    if _CALLS.get("maths: LinkAgent.commit"):
        with _LOCK, open(os.path.join(_OUT, f"{os.getpid()}.json"), "w") as f:
            json.dump({"spent": _SPENT, "calls": _CALLS}, f)


def _install():
    from rdlmpc.agents import agent, host, node, outbox
    from rdlmpc.protocol import localbus, peers, periodic, transport, wire

    for name in ("measure", "propose", "commit"):
        setattr(agent.LinkAgent, name, _timed(f"maths: LinkAgent.{name}", getattr(agent.LinkAgent, name)))
    for name in ("estimate_message", "decision_messages", "_take", "_finish", "_input_plan"):
        if hasattr(node, name):
            setattr(node, name, _timed(f"node: {name}", getattr(node, name)))
    advance = node._advance

    def _advance(*a, **kw):
        if getattr(_LOOP, "t0", None) is None:
            _LOOP.t0 = _TT()  # the loop's first tick: its session and subscriptions are made
        t0 = _TT()
        try:
            return advance(*a, **kw)
        finally:
            _add("node: _advance", _TT() - t0)

    node._advance = _advance
    serve = node.serve_agent

    def serve_agent(*a, **kw):
        try:
            return serve(*a, **kw)
        finally:
            if getattr(_LOOP, "t0", None) is not None:
                _add("node: the main loop from its first tick", _TT() - _LOOP.t0)
            _dump()

    node.serve_agent = host.serve_agent = serve_agent
    transport.NodeTransport.publish = _timed("publish (encode, put, local bus)", transport.NodeTransport.publish)
    wire.Message.encode = _timed("Message.encode (every one: publish, heartbeat, log)", wire.Message.encode)
    localbus.LocalBus.publish = _timed("  of which LocalBus.publish", localbus.LocalBus.publish)
    transport.NodeTransport._heartbeat = _timed("periodic: heartbeat", transport.NodeTransport._heartbeat)
    run = periodic.Job.run
    periodic.Job.run = lambda job: run(job) if job.fn.__name__ == "_heartbeat" else _timed(
        "periodic: peer checks", run)(job)
    for mod, label in ((transport, "Zenoh callbacks: messages"), (peers, "Zenoh callbacks: heartbeats")):
        direct = mod.direct
        mod.direct = lambda cb, _d=direct, _l=label: _d(_timed(_l, cb))


try:
    _install()
except ImportError:
    pass
atexit.register(_dump)
"""


#: the order ``--sections`` prints its rows in: the loop, the maths, the messages out, in, the periodic work
SECTIONS_ORDER = (
    "node: the main loop from its first tick",
    "node: _advance",
    "maths: LinkAgent.measure",
    "maths: LinkAgent.propose",
    "maths: LinkAgent.commit",
    "node: estimate_message",
    "node: _finish",
    "node: decision_messages",
    "node: _input_plan",
    "publish (encode, put, local bus)",
    "  of which LocalBus.publish",
    "Message.encode (every one: publish, heartbeat, log)",
    "node: _take",
    "Zenoh callbacks: messages",
    "Zenoh callbacks: heartbeats",
    "periodic: heartbeat",
    "periodic: peer checks",
)


def _run(cfg, tmp: str, args):
    """One lockstep run of ``cfg`` by the launcher, its recording in ``tmp``."""
    return launch(
        cfg,
        Path(tmp) / "run.mcap",
        progress=False,
        run=new_run_id(),
        overwrite=True,
        agents_per_process=args.agents_per_process,
    )


def sections(args: argparse.Namespace, cfg) -> None:
    """``--sections``: a real lockstep run (``--agents-per-process`` K) with each part of an agent's tick timed on
    its thread's CPU clock in every agent process (:data:`SECTIONS_HOOK`), per agent-tick over all agents."""
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "sitecustomize.py").write_text(SECTIONS_HOOK)
        out = Path(tmp) / "out"
        out.mkdir()
        saved = {k: os.environ.get(k) for k in ("PYTHONPATH", "RDLMPC_SECTIONS_OUT")}
        os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (tmp, saved["PYTHONPATH"]) if p)
        os.environ["RDLMPC_SECTIONS_OUT"] = str(out)
        load = os.getloadavg()[0]
        try:
            res = _run(cfg, tmp, args)
        finally:
            for k, v in saved.items():
                os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
        spent: dict[str, float] = defaultdict(float)
        calls: dict[str, int] = defaultdict(int)
        for f in out.glob("*.json"):
            d = json.loads(f.read_text())
            for k, v in d["spent"].items():
                spent[k] += v
                calls[k] += d["calls"][k]
    n = max(calls["maths: LinkAgent.commit"], 1)
    print(
        f"N = {args.agents}, preset {args.preset}, lockstep, hosts of {args.agents_per_process}, {res.ticks} ticks "
        f"({n} agent-ticks timed); load average {load:.1f} at the start, {os.getloadavg()[0]:.1f} at the end"
    )
    print(f"{'thread CPU per agent-tick':52s} {'us':>8s} {'calls':>7s}")
    for label in sorted(spent, key=lambda s: SECTIONS_ORDER.index(s) if s in SECTIONS_ORDER else len(spent)):
        print(f"{label:52s} {spent[label] / n / 1e3:8.1f} {calls[label] / n:7.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=16)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--preset", choices=["paper", "fast"], default="fast")
    ap.add_argument("--link", type=int, default=1, help="the agent profiled")
    ap.add_argument(
        "--agents-per-process", type=int, default=1, metavar="K", help="rdlmpc run --agents-per-process (its thread)"
    )
    ap.add_argument("--top", type=int, default=0, metavar="T", help="also print the T functions of most own CPU")
    ap.add_argument("--unprofiled", action="store_true", help="the parts without the profiler, in one process")
    ap.add_argument("--clock", choices=sorted(CLOCKS), default="wall", help="--unprofiled: the clock of the parts")
    ap.add_argument(
        "--sections", action="store_true", help="a real run's parts of an agent-tick on its threads' CPU clocks"
    )
    ap.add_argument(
        "--ab",
        metavar="OLD_TREE",
        help="with --unprofiled: that source tree's parts and these, alternated tick by tick",
    )
    args = ap.parse_args()
    cfg = preset(args.preset).replace(run={"duration": args.duration}, chain={"n_links": args.agents})
    if args.unprofiled and args.ab:
        unprofiled_ab(args)
        return
    if args.unprofiled:
        unprofiled(cfg, args.clock)
        return
    if args.sections:
        sections(args, cfg)
        return
    node = f"agent-{args.link}"
    with tempfile.TemporaryDirectory() as tmp:
        os.environ[PROFILE_ENV] = f"{tmp}:{node}"  # inherited by the nodes the launcher starts
        load = os.getloadavg()[0]
        res = _run(cfg, tmp, args)
        os.environ.pop(PROFILE_ENV)
        stats = pstats.Stats(str(Path(tmp) / f"{node}.prof"))
        if args.top:
            stats.sort_stats("tottime").print_stats(args.top)
    ticks = max(res.ticks, 1)
    print(
        f"{node} of N = {args.agents}, preset {args.preset}, lockstep, {res.ticks} ticks; load average {load:.1f} "
        f"at the start, {os.getloadavg()[0]:.1f} at the end"
    )
    print(f"{'cumulative CPU of the main thread, profiled':52s} {'us/tick':>9s} {'calls/tick':>11s}")
    for label, suffix, name in ROWS:
        t, calls = _cum(stats, suffix, name)
        print(f"{label:52s} {t / ticks * 1e6:9.1f} {calls / ticks:11.2f}")


if __name__ == "__main__":
    main()
