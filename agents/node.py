"""The agent node: one OS process per link (RD-LMPC, D-MPC, L1) and the C-MPC central node.

Per tick ``k`` an agent node (architecture, "one lockstep tick"):

1. on ``link/<i>/measurement`` ``y_i(k)``: :meth:`LinkAgent.measure`, publish ``link/<i>/estimate``;
2. once every neighbour's estimate for ``k`` is in, or ``neighbour_deadline`` has passed (then
   its own prediction of the missing one, flagged in the certificate):
   :meth:`LinkAgent.decide`, publish ``link/<i>/control`` (the input and its check against the certificate
   in force, :func:`decision_messages`) and, when the gains changed, ``link/<i>/certificate``.

The maths is :class:`~rdlmpc.agents.agent.LinkAgent`, the same object the reference loop
drives; this module only moves messages. Stale ticks (older than the one in progress) and
far-future ticks are rejected and counted; the node never crashes on input.

Robustness rules (``docs/reliability.md``):

* **Duplicates: first wins.** The first well-formed message for a (link, tick) is kept; any
  later one for the same slot is rejected as ``duplicate_tick`` (or ``stale_tick`` once the
  tick is over). A well-formed forgery that arrives *before* the real message cannot be told
  apart from it (that is what access control is for, see the docs).
* **Dead neighbours are not waited for.** Each neighbour is watched (liveliness token and
  heartbeat, :class:`~rdlmpc.protocol.peers.PeerMonitor`); once one is down the agent decides
  at once with its own prediction of it (``neighbours_missing`` on the Control) instead of
  waiting for ``neighbour_deadline``.
* **Rejoin.** A restarted agent (``RDLMPC_RESTARTS`` > 0 in its environment, set by the
  supervisor) does not wait for tick 0: it adopts the tick of the newest measurement it sees
  and restarts its filter from that measurement (:func:`restart_filter`). An agent that falls
  more than :data:`RESYNC_LAG` ticks behind the measurements (e.g. resumed after SIGSTOP) does
  the same.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from contextlib import AbstractContextManager, nullcontext

import numpy as np

from ..plant.discrete import discretise
from ..plant.policy import decides_at
from ..plant.topology import start_system
from ..protocol.cachedir import cache_dir
from ..protocol.config import RunConfig
from ..protocol.fields import ProtocolError
from ..protocol.heap import settle
from ..protocol.keys import agent_node, events_key, link_key, link_wildcard
from ..protocol.localbus import LocalBus
from ..protocol.messages import Estimate, Measurement, Plan, RunEvent, system_dims
from ..protocol.nodes import PLANT
from ..protocol.peers import PeerChange
from ..protocol.problemcache import DiskProblemCache
from ..protocol.profiling import profiled
from ..protocol.solverguard import process_guard
from ..protocol.transport import NodeTransport, limits_for
from ..protocol.wire import Message
from . import pnpnode
from .base import ControlDecision, input_plan
from .build import central_agent, link_agent
from .compiled import set_solver_hooks
from .methods import iterations_of
from .outbox import decision_messages, estimate_message, outgoing, plan_iterate, uncertified_control
from .tickstate import TickState, effective_neighbour_deadline, iteration_deadline, resync_lag

log = logging.getLogger("rdlmpc")

#: Seconds, at most, to wait for more of a backlog while more than one tick's measurement is queued: a
#: process resumed after SIGSTOP gets its backlog from the router over a few milliseconds, not at once,
#: and it must see the newest measurement before it steps, or it publishes inputs that are all too late.
BACKLOG_SETTLE = 0.05
#: Prior variance of the unmeasured rate when a filter restarts from a measurement.
REJOIN_RATE_VAR = 1e-2
#: Niceness the controllers of a real-time run add to themselves when the launcher's admission finds the
#: CPU short of the period (it sets :data:`NICENESS_ENV` for every controller alike). The plant is the
#: clock of a real-time run and the recorder must not lose data: when the CPU falls short, the
#: controllers are the ones to wait (they coast through the ticks they fall behind on, the plant
#: applies their plans), not the plant, whose stretched ticks would slow every link at once. All alike:
#: an agent lowered alone would starve beside the others. A run that fits is not lowered, so its agents
#: do not lose against other work on a shared machine.
REALTIME_NICENESS = 10
#: Set by the launcher in a controller's environment: the niceness to add to itself (an integer).
NICENESS_ENV = "RDLMPC_NICENESS"
#: Set by the supervisor in a restarted child's environment (number of restarts so far).
RESTARTS_ENV = "RDLMPC_RESTARTS"
#: The turn of an agent alone in its process: no one to take turns with (agents/host.py).
_ALONE = nullcontext()
#: numpy's float64 dtype: an array's dtype is this instance when it is native float64 (protocol/builders.py's test)
_F64 = np.dtype(np.float64)


def restarts_from_env() -> int:
    try:
        return max(0, int(os.environ.get(RESTARTS_ENV, "0")))
    except ValueError:
        return 0


def restart_filter(agent, k: int, y: np.ndarray) -> None:
    """Restart ``agent``'s filter at tick ``k`` from the measurement ``y`` alone
    (:meth:`~rdlmpc.agents.dkf.KalmanPredictor.restart_from`, :data:`REJOIN_RATE_VAR` on the
    unmeasured directions). The controller keeps its state."""
    agent.dkf.own.restart_from(y, REJOIN_RATE_VAR)
    log.warning("synchronised at tick %d: filter restarted from the measurement y=%s", k, np.asarray(y).tolist())


def run_agent(cfg: RunConfig, link: int, run: str, connect: list[str], zenoh_config: str | None = None) -> int:
    """The agent process of ``link``; returns when the plant says the run is finished. Under cProfile when
    ``RDLMPC_PROFILE`` asks for it (benchmarks: :mod:`~rdlmpc.protocol.profiling`)."""
    return profiled(agent_node(link), lambda: _run_agent(cfg, link, run, connect, zenoh_config))


def _run_agent(cfg: RunConfig, link: int, run: str, connect: list[str], zenoh_config: str | None) -> int:
    install_solver_guard()
    agent = build_agent(cfg, link)
    yield_cpu_if_asked()
    agent.warm_up()
    settle()  # what start-up built stays out of full collections during the run (protocol/heap.py)
    serve_agent(cfg, agent, link, run, connect, zenoh_config)
    return 0


#: This thread's node transport and solver panics not counted yet (:func:`install_solver_guard`).
_PANICS = threading.local()


def install_solver_guard() -> None:
    """This process's solvers under :func:`~rdlmpc.protocol.solverguard.process_guard` (Rust's panic text off
    stderr), each panic reported by :func:`_solver_panicked`. Called once, before any solver runs."""
    set_solver_hooks(guard=process_guard(), panicked=_solver_panicked)


def _solver_panicked(message: str) -> None:
    """A Clarabel panic in this thread: counted (``solver_panic``; before the transport exists, when it comes);
    the first one logged in one line, through the node's logger."""
    tr = getattr(_PANICS, "tr", None)
    _PANICS.seen = getattr(_PANICS, "seen", 0) + 1
    if tr is not None:
        tr.count("solver_panic")
    else:
        _PANICS.pending = getattr(_PANICS, "pending", 0) + 1
    if _PANICS.seen == 1:
        log.warning(
            "the solver panicked (Clarabel: %s): that solve counts as failed and its step as not certified; "
            "any further panics are counted as solver_panic",
            message,
        )


def _count_panics_on(tr: NodeTransport) -> None:
    """This thread's solver panics from now on counted on ``tr``, and those before it (warm-up)."""
    _PANICS.tr = tr
    pending, _PANICS.pending = getattr(_PANICS, "pending", 0), 0
    if pending:
        tr.count("solver_panic", pending)


def build_agent(cfg: RunConfig, link: int):
    """``link``'s :class:`~rdlmpc.agents.agent.LinkAgent` as the run's config makes it, its problems from the
    launcher's disk cache (not warmed up yet)."""
    system = cfg.system_spec
    if not 0 <= link < system.n_agents:
        raise ValueError(f"--link: this system has agents 0..{system.n_agents - 1}, got {link}")
    problems = DiskProblemCache(cache_dir())  # filled by the launcher: no cvxpy import here
    agent = link_agent(
        cfg.run.method, discretise(start_system(system, link), cfg.run.Ts), link, cfg.noise, cfg.method_params, problems
    )
    if problems.compiled:
        log.info("compiled %d optimisation problem(s) (none cached in %s)", problems.compiled, problems.directory)
    agent.plan_inputs = cfg.run.input_plans
    return agent


def serve_agent(
    cfg: RunConfig,
    agent,
    link: int,
    run: str,
    connect: list[str],
    zenoh_config: str | None = None,
    *,
    hosted: bool = False,
    stop=None,
    bus: LocalBus | None = None,
    turn: AbstractContextManager = _ALONE,
) -> bool:
    """``agent``'s session and main loop, until the plant says the run is finished (True: its ``stopped``
    event sent) or ``stop`` (an Event: the process hosting it is stopping; False, no ``stopped``, as an
    agent process ends on a signal). ``hosted``: one of several agents of this process
    (:class:`~rdlmpc.protocol.transport.NodeTransport`), ``bus`` theirs (:mod:`~rdlmpc.protocol.localbus`),
    ``turn`` the lock they take turns at their maths with (:mod:`~rdlmpc.agents.host`)."""
    system = cfg.system_spec
    node = agent_node(link)
    rejoin = restarts_from_env() > 0
    st = TickState(
        next_k=None if rejoin else 0,
        n_ticks=cfg.scenario.n_ticks,
        period=cfg.run.Ts if cfg.run.mode == "realtime" else None,
        decide_every=cfg.run.decide_every,
        full_wait=cfg.run.neighbour_deadline,
    )
    deadline = effective_neighbour_deadline(cfg)
    iterations = iterations_of(cfg.run.method, cfg.method_params)
    it_deadline = iteration_deadline(cfg)
    dims = system_dims(system)
    if pnpnode.needed(cfg):
        st.topology = pnpnode.AgentTopology(cfg, link, agent, DiskProblemCache(cache_dir()))
        st.topology.start(st)
    hears = pnpnode.potential_neighbours(cfg, link) if st.topology else agent.neighbours
    with NodeTransport(
        node, run, connect, system.n_agents, zenoh_config=zenoh_config, limits=limits_for(cfg), hosted=hosted, bus=bus
    ) as tr:
        _count_panics_on(tr)
        if st.topology is not None:
            st.topology.subscribe(tr, run)
        # read-only checks in the Zenoh thread
        tr.subscribe(link_key(run, link, "measurement"), Measurement, lambda k: st.window(k, "measurement"), dims=dims)
        for j in hears:
            tr.subscribe(link_key(run, j, "estimate"), Estimate, st.window, dims=dims)
            if iterations > 1:
                tr.subscribe(link_key(run, j, "plan"), Plan, st.window, dims=dims)
        tr.subscribe(events_key(run, PLANT), RunEvent)  # only the plant says when the run is over
        for topic in ("estimate", "control", "certificate") + (("plan",) if iterations > 1 else ()):
            tr.publisher(link_key(run, link, topic))
        peers = tr.monitor({agent_node(j) for j in hears})
        tr.ready()
        if rejoin:
            tr.event("rejoining", f"restart {restarts_from_env()}: waiting for the current measurement")
        finished = False
        while not finished and not (stop is not None and stop.is_set()):
            wake = st.wake_at(deadline, it_deadline)
            timeout = 0.5 if wake is None else max(0.0, wake - time.monotonic())
            msg: Message | PeerChange | None
            try:
                msg = tr.inbox.get(timeout=timeout)
            except Exception:
                msg = None
            finished = _take(msg, st, agent, tr, iterations) or _file_queued(st, agent, tr, iterations)
            while (agent := _stepping(st, agent)) is not None and _advance(
                st,
                agent,
                tr,
                run,
                link,
                deadline,
                peers.is_down,
                plans=cfg.run.input_plans,
                iterations=iterations,
                iteration_deadline=it_deadline,
                turn=turn,
            ):
                pass  # one tick per call: ticks whose messages are all in run back to back
            agent = st.topology.agent if st.topology else agent
            tr.tick = st.next_k or 0
        if finished:
            tr.stopped(k=st.next_k or 0)
    return finished


def _stepping(st: TickState, agent):
    """The agent to step now: ``agent``, or under plug and play the one the topology says (None: wait)."""
    return agent if st.topology is None else st.topology.gate(st)


def yield_cpu_if_asked() -> None:
    """:func:`yield_cpu` by :data:`NICENESS_ENV` when the launcher set it; a bad value is logged and ignored."""
    value = os.environ.get(NICENESS_ENV)
    if value is None:
        return
    try:
        niceness = int(value)
    except ValueError:
        log.warning("%s: expected an integer, got %r; priority unchanged", NICENESS_ENV, value)
        return
    yield_cpu(niceness)


def yield_cpu(niceness: int = REALTIME_NICENESS) -> None:
    """Lower this process's CPU priority (:data:`REALTIME_NICENESS`); where the OS refuses, carry on."""
    try:
        os.nice(niceness)
        log.info("CPU priority lowered by %d: the machine is short of the period, the plant keeps it", niceness)
    except (AttributeError, OSError) as exc:  # not POSIX, or a sandbox that forbids it
        log.info("could not lower the process priority: %s", exc)


def _file_queued(st: TickState, agent, tr: NodeTransport, iterations: int) -> bool:
    """File everything already queued before any step; True when the run is over.

    An agent that fell behind (resumed after SIGSTOP, starved of CPU) thus sees the newest
    measurement and coasts or resynchronises to it rather than working through a backlog whose
    inputs are all too late. While a backlog is queued it waits for more of it, up to
    :data:`BACKLOG_SETTLE` in all: a wait restarted per message would never end with messages
    arriving every few milliseconds, and the agent would fall further behind.
    """
    settle_until = time.monotonic() + BACKLOG_SETTLE
    while queued := _poll(tr, settle_until - time.monotonic() if len(st.measurements) > 1 else 0.0):
        if _take(queued, st, agent, tr, iterations):
            return True
    return False


def _poll(tr: NodeTransport, settle: float = 0.0) -> Message | PeerChange | None:
    """The next queued message, waiting up to ``settle`` seconds for one (0: only what is there)."""
    if settle <= 0 and tr.inbox.empty():  # the usual case after a wake: no exception raised and caught
        return None
    try:
        return tr.inbox.get(timeout=settle) if settle > 0 else tr.inbox.get_nowait()
    except Exception:  # queue.Empty
        return None


def _take(msg: Message | PeerChange | None, st: TickState, agent, tr: NodeTransport, iterations: int = 1) -> bool:
    """File one incoming message; True when the run is over."""
    if msg is None:
        return False
    if isinstance(msg, PeerChange):  # recorded; _advance re-decides whether to wait for it
        tr.event("peer_up" if msg.up else "peer_down", f"{msg.node} {msg.why}", k=st.next_k or 0)
        return False
    if isinstance(msg, RunEvent):
        return msg.node == PLANT and msg.event == "finished"
    if st.topology is not None and st.topology.take(msg):
        return False
    why = st.window(msg.k, msg.TOPIC)  # re-check: the tick may have moved on since the callback
    if why is not None:
        tr.reject(why, f"{type(msg).__name__} k={msg.k} while at {st.next_k}")
        if why == "stale_tick" and isinstance(msg, Estimate) and msg.link in agent.neighbours:
            agent.hear_late(msg.link, outgoing(msg))  # too late for its tick, not for predicting the next ones
        return False
    if (isinstance(msg, Measurement) and msg.link != agent.i) or (
        isinstance(msg, (Estimate, Plan)) and msg.link not in (st.topology.hears if st.topology else agent.neighbours)
    ):
        tr.reject("link", f"{type(msg).__name__} of link {msg.link} is not for agent {agent.i}")
        return False
    if isinstance(msg, Measurement):
        if msg.k in st.measurements:
            tr.reject("duplicate_tick", f"Measurement k={msg.k} twice")
        else:
            st.measurements[msg.k] = msg
            st.arrived[msg.k] = time.monotonic()
    elif isinstance(msg, Estimate):
        slot = st.estimates.setdefault(msg.k, {})
        if msg.link in slot:
            tr.reject("duplicate_tick", f"Estimate link={msg.link} k={msg.k} twice")
        else:
            slot[msg.link] = outgoing(msg)
    elif isinstance(msg, Plan):
        if msg.iteration >= iterations - 1:  # iterates 0 .. p - 2 are sent; the last one is applied
            tr.reject("iteration", f"Plan link={msg.link} k={msg.k} iteration {msg.iteration} of {iterations}")
            return False
        slot_p = st.plans.setdefault((msg.k, msg.iteration), {})
        if msg.link in slot_p:
            tr.reject("duplicate_tick", f"Plan link={msg.link} k={msg.k} iteration {msg.iteration} twice")
        else:
            slot_p[msg.link] = plan_iterate(msg)
    return False


def _sync(st: TickState, agent, tr: NodeTransport) -> None:
    """Adopt the newest measurement's tick when not synchronised or too far behind."""
    if st.measured_at is not None or not st.measurements:
        return
    newest = max(st.measurements)
    if st.next_k is not None and newest <= st.next_k + resync_lag(st):
        return
    behind = "" if st.next_k is None else f" ({newest - st.next_k} ticks behind)"
    for k in [k for k in st.measurements if k < newest]:
        st.measurements.pop(k)
        st.arrived.pop(k, None)
    for k in [k for k in st.estimates if k < newest]:
        st.estimates.pop(k)
    for kq in [kq for kq in st.plans if kq[0] < newest]:
        st.plans.pop(kq)
    restart_filter(agent, newest, np.array(st.measurements[newest].y))
    tr.count("resync")
    tr.event("synchronised", f"at tick {newest}{behind}", k=newest)
    st.next_k = newest


def _advance(
    st: TickState,
    agent,
    tr: NodeTransport,
    run: str,
    link: int,
    deadline: float,
    is_down=lambda node: False,
    *,
    plans: bool = True,
    iterations: int = 1,
    iteration_deadline: float = 1.0,
    turn: AbstractContextManager = _ALONE,
) -> bool:
    """Do every step of the current tick whose inputs are in; True when the tick was completed.

    In real time (``st.period`` set; in lockstep the plant waits, so no tick is ever too late) a tick
    whose successor's measurement is already in is done without the
    controller (:meth:`~rdlmpc.agents.agent.LinkAgent.coast`, counted ``coasted``): the plant is
    applying this agent's last plan meanwhile, and the CPU goes to the newest tick instead. So is a tick whose
    input would already be too late (:meth:`~rdlmpc.agents.tickstate.TickState.too_late`) when the agent's
    neighbours' estimates are in and its turn comes (a host's agents take turns at their steps): in a burst of
    late ticks the CPU goes to the next tick, not to inputs the plant no longer applies. A tick off this
    agent's schedule (``run.decide_every``) waits for the neighbours' estimates as any other, then coasts
    (counted ``scheduled_off``): its filter must see what the reference loop's does.
    """
    _sync(st, agent, tr)
    k = st.next_k
    if k is None:
        return False
    if st.measured_at is None and k in st.measurements:
        m = st.measurements[k]
        out = agent.measure(k, np.array(m.y))  # not in turn: other hosts wait for this estimate, not for steps
        tr.publish(estimate_message(run, link, out))
        st.measured_at = time.monotonic()
        st.t0 = time.perf_counter()
    if st.measured_at is None:
        return False
    if st.waiting_q is None:
        got = st.estimates.get(k, {})
        if st.period is not None and max(st.measurements) > k:  # behind: this tick's input would be too late
            agent.coast({j: got.get(j) for j in agent.neighbours})
            tr.count("coasted")
            return _next_tick(st, k)
        missing = [j for j in agent.neighbours if j not in got]
        dead = [j for j in missing if is_down(agent_node(j))]
        if len(dead) < len(missing) and time.monotonic() < st.measured_at + st.estimate_wait(k, deadline):
            return False
        if missing:
            tr.count("neighbour_missing", len(missing))
            if dead:
                tr.count("neighbour_down", len(dead))
            log.warning(
                "tick %d: no estimate from %s (%s); using own prediction",
                k,
                missing,
                f"down: {dead}" if dead else "deadline",
            )
        st.missing = missing
        if not decides_at(k, agent.i, st.decide_every):  # by the schedule: filter only, the plant applies the plan
            agent.coast({j: got.get(j) for j in agent.neighbours})
            tr.count("scheduled_off")
            return _next_tick(st, k)
        with turn:
            if st.too_late(k):  # the turn came past the deadline: the step would only delay the next tick
                agent.coast({j: got.get(j) for j in agent.neighbours})
                tr.count("coasted")
                return _next_tick(st, k)
            agent.propose({j: got.get(j) for j in agent.neighbours}, solve_budget=st.solve_budget(k, time.monotonic()))
            d = agent.commit(late=st.too_late(k)) if iterations == 1 else None
        if d is not None:
            return _finish(st, agent, tr, run, link, d, plans)
        _publish_iterate(st, agent, tr, run, link, 0)
        # no return: the neighbours' plans of iterate 0 may be filed already (they were faster), and no
        # further message would come to wake the loop before the deadline
    if not _iterate(st, agent, tr, run, link, iterations, iteration_deadline, is_down):
        return False
    with turn:
        d = agent.commit(late=st.too_late(k))
    return _finish(st, agent, tr, run, link, d, plans)


def _publish_iterate(st: TickState, agent, tr: NodeTransport, run: str, link: int, q: int) -> None:
    """Send the plan of iterate ``q`` and wait for the neighbours' (cooperative iterations)."""
    it = agent.outgoing_iterate(q)
    tr.publish(Plan.trusted(run=run, k=it.k, link=link, iteration=q, plan=it.plan, terminal_weight=it.P))
    st.waiting_q, st.iterate_at = q, time.monotonic()


def _iterate(
    st: TickState, agent, tr: NodeTransport, run: str, link: int, iterations: int, deadline: float, is_down
) -> bool:
    """Next iterate once the neighbours' plans of iterate ``st.waiting_q`` are in; True when the tick's
    iterations are over (the last one done, or a neighbour's plan missed its deadline: the agent keeps
    its last iterate, counted as ``iteration_missed``)."""
    while True:  # the plans of the next iterate may be filed already: then go on at once, not at the deadline
        k, q = st.next_k, st.waiting_q
        got = st.plans.get((k, q), {})
        missing = [j for j in agent.neighbours if j not in got]
        dead = [j for j in missing if is_down(agent_node(j))]
        if len(dead) < len(missing):
            if time.monotonic() < st.iterate_at + deadline:
                return False
            tr.count("iteration_missed")
            st.iteration_note = f"iterate {q + 1} of {iterations - 1} not made: no plan from {missing}"
            log.warning("tick %d: no plan of iterate %d from %s; keeping iterate %d", k, q, missing, q)
            return True
        agent.iterate(q + 1, {j: got.get(j) for j in agent.neighbours})  # a dead neighbour: its last plan
        if q + 1 >= iterations - 1:
            return True
        _publish_iterate(st, agent, tr, run, link, q + 1)


def _finish(st: TickState, agent, tr: NodeTransport, run: str, link: int, d: ControlDecision, plans: bool) -> bool:
    """Publish the tick's Control (and the Certificate, when the gains changed) and move to the next tick; True."""
    k, missing = st.next_k, st.missing
    step_time = time.perf_counter() - st.t0
    status = d.certificate.status if d.certificate else d.qp_status
    u = np.asarray(d.u, dtype=float)
    if not _finite(u):  # never put a non-finite input on the wire: zero, flagged
        tr.count("nonfinite_input")
        log.error("tick %d: non-finite input %s; sending 0", k, u.tolist())
        u, status = np.zeros_like(u), "nonfinite_input"
    plan = _input_plan(d, u.shape[0]) if plans else np.zeros((0, u.shape[0]))
    try:
        ctl, cert = decision_messages(
            st.issuer, run, k, link, d, u, status, step_time, plan, missing, st.iteration_note
        )
    except ProtocolError as exc:  # e.g. inf in a solver answer: the input goes out; say it is not certified
        tr.count("certificate_invalid")
        log.error("tick %d: certificate not publishable (%s); publishing it as status 'none'", k, exc)
        ctl, cert = (
            uncertified_control(run, k, link, d, u, step_time, plan, missing, f"certificate not publishable: {exc}"),
            None,
        )
    tr.publish(ctl)  # first: the plant waits for it; the Certificate it names follows at once
    if cert is not None:
        tr.publish(cert)
    return _next_tick(st, k)


def _input_plan(d: ControlDecision, m: int) -> np.ndarray:
    """:func:`~rdlmpc.agents.base.input_plan` of ``d`` (the array itself, as there, when it is a finite float64
    plan of width ``m``), its finite check on the plan's few floats (:func:`_finite`) instead of numpy's."""
    p = d.u_plan
    if type(p) is np.ndarray and p.dtype is _F64 and p.ndim == 2 and p.shape[0] > 0 and p.shape[1] == m and _finite(p):
        return p
    return input_plan(d, m)


def _finite(u: np.ndarray) -> bool:
    """Every element of the input finite: the sum of a few floats is finite only if each one is (numpy's
    ``all(isfinite)`` costs a few µs on an array of one or two), else numpy's check (the sum overflowed)."""
    return math.isfinite(sum(u.ravel().tolist())) or bool(np.all(np.isfinite(u)))


def _next_tick(st: TickState, k: int) -> bool:
    """Forget tick ``k``'s messages and move to ``k + 1``; True."""
    st.measurements.pop(k, None)
    st.arrived.pop(k, None)
    st.estimates.pop(k, None)
    for kq in [kq for kq in st.plans if kq[0] <= k]:
        st.plans.pop(kq)
    st.measured_at, st.waiting_q, st.missing, st.iteration_note = None, None, [], ""
    st.next_k = k + 1
    return True


def run_central(cfg: RunConfig, run: str, connect: list[str], zenoh_config: str | None = None) -> int:
    """The C-MPC process: all measurements in, all inputs out, one certificate (link -1)."""
    system = cfg.system_spec
    install_solver_guard()
    central = central_agent(discretise(system, cfg.run.Ts), cfg.noise, cfg.method_params)
    central.warm_up()
    yield_cpu_if_asked()
    N = system.n_agents
    us = system.input_slices
    st = TickState()
    with NodeTransport("central", run, connect, N, zenoh_config=zenoh_config, limits=limits_for(cfg)) as tr:
        _count_panics_on(tr)
        tr.subscribe(link_wildcard(run, "measurement"), Measurement, st.window, dims=system_dims(system))
        tr.subscribe(events_key(run, PLANT), RunEvent)
        tr.ready()
        got: dict[int, dict[int, np.ndarray]] = {}
        while True:
            try:
                msg = tr.inbox.get(timeout=0.5)
            except Exception:
                continue
            if isinstance(msg, RunEvent):
                if msg.node == PLANT and msg.event == "finished":
                    break
                continue
            if st.window(msg.k) is not None:
                tr.reject(st.window(msg.k) or "", f"Measurement k={msg.k}")
                continue
            slot = got.setdefault(msg.k, {})
            if msg.link in slot:
                tr.reject("duplicate_tick", f"Measurement link={msg.link} k={msg.k} twice")
                continue
            slot[msg.link] = np.array(msg.y)
            k = st.next_k
            if len(got.get(k, {})) == N:
                t0 = time.perf_counter()
                y = np.concatenate([got[k][i] for i in range(N)])
                d = central.decide(k, y)
                step_time = time.perf_counter() - t0
                new = None
                for i in range(N):
                    m_i = us[i].stop - us[i].start
                    plan = input_plan(d, m_i, us[i]) if cfg.run.input_plans else np.zeros((0, m_i))
                    try:
                        ctl, cert = decision_messages(
                            st.issuer,
                            run,
                            k,
                            i,
                            d,
                            d.u[us[i]],
                            d.certificate.status,
                            step_time,
                            plan,
                            [],
                            owner=-1,
                            arrays=False,
                        )
                    except ProtocolError as exc:
                        tr.count("certificate_invalid")
                        ctl, cert = (
                            uncertified_control(
                                run,
                                k,
                                i,
                                d,
                                d.u[us[i]],
                                step_time,
                                plan,
                                [],
                                f"certificate not publishable: {exc}",
                                arrays=False,
                            ),
                            None,
                        )
                    new = new or cert
                    tr.publish(ctl)
                if new is not None:
                    tr.publish(new)
                got.pop(k)
                st.next_k = k + 1
                tr.tick = st.next_k
        tr.stopped(k=st.next_k or 0)
    return 0
