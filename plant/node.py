"""The plant node: owns the true state and ``alpha(t)``; publishes ``y_i(k)``, applies ``u_i(k)``.

Lockstep: after publishing ``y(k)`` it waits for every ``u_i(k)`` up to ``input_deadline``.
Real time: it ticks on the wall clock every ``Ts`` and applies whatever inputs arrived for the tick; tick 0 lasts
until every input of it is in, the start-up (:func:`~rdlmpc.plant.policy.waits_for_every_input`; in either mode tick
0 waits up to :data:`~rdlmpc.plant.policy.FIRST_TICK_WAIT` times ``input_deadline``). Either way a link whose input
is missing is counted as a deadline miss and gets the input of :func:`~rdlmpc.plant.policy.next_input` (published in
the stats): what its newest late message planned for this one (the link is alive, some samples behind: counted
``late_input``), else the next element of the last plan it sent (``planned``), else its last input (``held``), and
once that has lasted ``zero_after`` ticks, zero: the documented fallback for a dead agent. Holding an older input or
zeroing a link that is only late turned one overloaded tick of an unstable chain into a divergence. The input is
always saturated to the bound before it is applied. With scheduled decisions (``run.decide_every = d``) the plant
waits, and counts misses, only for the links that decide at the tick (:func:`~rdlmpc.plant.policy.decides_at`); the
others get the row of their last plan by design (``scheduled`` in the stats, not a miss).

The plant watches its controllers (liveliness token and heartbeat,
:class:`~rdlmpc.protocol.peers.PeerMonitor`) and logs and counts when one goes down, but in
lockstep it still waits ``input_deadline`` for a missing input: simulated time must not race
ahead of a restarting agent (hundreds of open-loop ticks in the few seconds a restart takes
would let an unstable chain diverge), so an outage lasts about ``wall time / input_deadline``
ticks, as it would in real time with ``Ts = input_deadline``.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque

import numpy as np

from ..plant.topology import neighbours
from ..protocol.config import RunConfig
from ..protocol.heap import settle
from ..protocol.keys import alive_all, link_key
from ..protocol.messages import Control, Measurement, PlantStats, PlantTruth, system_dims
from ..protocol.nodes import PLANT, controller_of, controllers, waited_for
from ..protocol.peers import PeerChange
from ..protocol.profiling import profiled
from ..protocol.transport import NodeTransport, limits_for
from ..protocol.zenohcfg import LivelinessWatcher
from .plant import SystemPlant
from .pnpnode import PlantTopology
from .policy import (
    FRESH,
    HELD,
    LATE,
    ON_TIME,
    PLANNED,
    SCHEDULED,
    SOURCES,
    ZEROED,
    LinkInputs,
    Sent,
    admit_control,
    decides_at,
    input_wait,
    last_decision,
    next_input,
    period_start,
    waits_for_every_input,
)

log = logging.getLogger("rdlmpc")


#: How long the plant waits for every node's liveliness token before tick 0 [s].
READY_TIMEOUT = 120.0
#: How long it waits for each measurement key to have a subscriber before tick 0 [s] (then warns).
MATCH_TIMEOUT = 5.0
#: Pause before the session closes, so the last samples leave this process [s].
LAST_SAMPLES_PAUSE = 0.2
#: Messages queued that wake the plant's main thread to file them while it waits (TickInbox): a few wakes per
#: tick of N = 64 instead of 64, and at most this many left to file once the last input is in.
WAKE_BATCH = 16
#: the transport's counter of the Measurements this node sent (``sent.<type>``)
SENT_MEASUREMENT = f"sent.{Measurement.__name__}"


def run_plant(
    cfg: RunConfig,
    run: str,
    connect: list[str],
    *,
    zenoh_config: str | None = None,
    with_recorder: bool = True,
    ready_timeout: float = READY_TIMEOUT,
) -> int:
    """The plant process. Returns 0 when every tick ran. Under cProfile when ``RDLMPC_PROFILE`` asks for it
    (:mod:`~rdlmpc.protocol.profiling`)."""
    return profiled(PLANT, lambda: _run_plant(cfg, run, connect, zenoh_config, with_recorder, ready_timeout))


def _run_plant(
    cfg: RunConfig, run: str, connect: list[str], zenoh_config: str | None, with_recorder: bool, ready_timeout: float
) -> int:
    sc = cfg.scenario
    system = sc.system
    N, T, Ts = system.n_agents, sc.n_ticks, cfg.run.Ts
    plant = SystemPlant(system, Ts, sc.uncertainty, sc.noise, T, sc.seed)
    realtime = cfg.run.mode == "realtime"
    with NodeTransport(PLANT, run, connect, N, zenoh_config=zenoh_config, limits=limits_for(cfg)) as tr:
        tr.inbox = TickInbox()  # before any subscriber or monitor puts on it: see TickInbox
        # the tick in progress, and per link the last tick whose measurement is out: read by the Zenoh thread
        current = {"k": 0}
        measured = [-1] * N
        # Inputs of earlier ticks are let through too, while a plan could still reach this tick: one
        # that missed its deadline is still the freshest input of its link (see _collect). One for a
        # tick whose y_i(k) is not out yet is refused at receipt (policy.admit_control): one subscriber
        # per link, so that the check knows the link (the key's link is checked against the message's).
        window = late_window(cfg)
        pnp = PlantTopology.needed(cfg)
        for i in range(N):
            tr.subscribe(
                link_key(run, i, "control"),
                Control,
                lambda k, i=i: admit_control(k, current["k"], measured[i], window),
                # plug and play: a Control's z_hat is its neighbours in force (read in the Zenoh thread)
                dims=system_dims(system, (lambda i: neighbours(system, plant.topology, i)) if pnp else None),
            )
        for i in range(N):
            tr.publisher(link_key(run, i, "measurement"))
        ticks = _Ticks(cfg, run, tr, plant, tr.monitor(set(controllers(N, cfg.run.method.centralized))), measured)
        topology = PlantTopology(cfg, run, tr) if pnp else None
        ticks.aside = topology.file if topology is not None else None
        settle()  # the run's clock: its start-up heap out of full collections (protocol/heap.py)
        tr.ready()
        assert tr.session is not None
        with LivelinessWatcher(tr.session, alive_all(run)) as alive:
            alive.wait_for(waited_for(cfg, PLANT, with_recorder), ready_timeout)
        for i in range(N):
            if not tr.wait_matching(link_key(run, i, "measurement"), MATCH_TIMEOUT):
                log.warning("measurement of link %d has no subscriber yet", i)
        tr.event("started", f"{T} ticks, mode {cfg.run.mode}")
        t_next = time.monotonic()
        for k in range(T):
            current["k"] = k
            if topology is not None:
                topology.before_tick(k, plant)
            t_next = ticks.tick(k, t_next, realtime)
        current["k"] = T
        # The final state x(T), so a recording holds the whole trajectory x(0..T): nothing is applied
        # after it (w = 0) and lambda stays at its last value.
        d = plant.disturbances
        tr.publish(
            PlantTruth.trusted(
                run=run,
                k=T,
                x=plant.x.copy(),
                weights=d.weights[T - 1],
                w=np.zeros_like(plant.x),
                v_noise=d.v[T],
                t=T * Ts,
            )
        )
        tr.event("finished", f"{T} ticks, {ticks.misses} deadline misses", k=T)
        tr.count("deadline_misses", ticks.misses)
        tr.stopped(k=T)
        time.sleep(LAST_SAMPLES_PAUSE)
    return 0


class _Ticks:
    """One tick of the plant: publish ``y(k)``, collect the inputs, apply what the policy says."""

    def __init__(
        self, cfg: RunConfig, run: str, tr: NodeTransport, plant: SystemPlant, peers, measured: list[int]
    ) -> None:
        self.cfg, self.run, self.tr, self.plant, self.peers = cfg, run, tr, plant, peers
        self.measured = measured  #: per link, the last tick whose measurement is published (run_plant)
        self.system = plant.system
        self.N = self.system.n_agents
        self.n_inputs = self.system.n_inputs  # a property that sums over the agents
        self.central = cfg.run.method.centralized
        us = self.system.input_slices
        self.links = [LinkInputs.start(us[i].stop - us[i].start) for i in range(self.N)]
        self.misses = 0
        self.aside = None  #: what takes a message that is not an input (plug and play's requests), or None
        self._slow_said = False  #: whether the lockstep warning of a controller slower than the deadline was logged
        self.measurements = Measurements(tr, run, cfg.run.Ts, self.system.output_slices, measured)

    def _live_missing(self, k: int, links: list[int]) -> None:
        """Lockstep: no input of ``links`` by ``input_deadline`` while their controllers are up (liveliness token,
        fresh heartbeat). Counted every tick; said once per run, with what to do: a controller slower than the
        deadline makes the plant move on, so the run is no longer the reference loop's."""
        self.tr.count("input_from_live_controller_missing", len(links))
        if not self._slow_said:
            self._slow_said = True
            log.warning(
                "tick %d: lockstep: no input from links %s within run.input_deadline = %g s while their controllers "
                "are up: a controller slower than the deadline (or stopped less than a heartbeat timeout ago) makes "
                "the plant hold its inputs, and the run is no longer the reference loop's; raise run.input_deadline",
                k,
                links,
                self.cfg.run.input_deadline,
            )

    def tick(self, k: int, t_next: float, realtime: bool) -> float:
        """Tick ``k``; returns the next tick's start (real time) or this one's deadline (lockstep)."""
        tr, plant, system, N, run, Ts = self.tr, self.plant, self.system, self.N, self.run, self.cfg.run.Ts
        us = system.input_slices
        t_tick = time.monotonic()
        y = plant.measure()
        x = plant.x.copy()
        present = plant.topology.present
        self.measurements.publish(k, y, sorted(present))
        # the truth after the measurements: the agents' deadlines run from y(k), the recorder's from nothing
        d = plant.disturbances
        tr.publish(PlantTruth.trusted(run=run, k=k, x=x, weights=d.weights[k], w=d.w[k], v_noise=d.v[k], t=k * Ts))
        plant.prepare()  # the step's dynamics while the inputs are on their way, not after the last is in
        if realtime:
            start = period_start(t_next, t_tick, Ts)
            if start != t_next:  # the plant itself fell behind: its clock slips, the links keep a whole period
                tr.count("clock_slipped")
                log.warning(
                    "tick %d: the plant began %.0f ms late; its clock slips by that much", k, (start - t_next) * 1e3
                )
            t_next = start + Ts
        else:
            t_next = t_tick + self.cfg.run.input_deadline
        waits = waits_for_every_input(k, realtime)  # real time: tick 0 only (policy: the first tick)
        tr.tick = k
        every = self.cfg.run.decide_every
        due = frozenset(i for i in present if decides_at(k, i, every))
        got, late = _collect(
            tr,
            k,
            N,
            t_tick + input_wait(k, self.cfg.run.input_deadline) if waits else t_next,
            stop_early=waits,
            made_at=[link.made_at for link in self.links],
            waiting=due,
            aside=self.aside,
        )
        if waits and realtime:  # the period starts once the first inputs are in, and lasts one period at least
            t_next = max(t_next, time.monotonic())
            time.sleep(max(0.0, t_next - time.monotonic()))
        if not due <= got.keys():
            missing = [i for i in due if i not in got]
            down = [i for i in missing if self.peers.is_down(controller_of(i, self.central))]
            if down:
                tr.count("input_from_down_controller_missing", len(down))
            if not realtime and len(down) < len(missing):
                self._live_missing(k, [i for i in missing if i not in down])
        u = np.zeros(self.n_inputs)
        by: dict[str, list[int]] = {s_: [] for s_ in SOURCES}
        for i in sorted(present):  # an absent agent has no input (the plant zeroes it)
            u[us[i]], source, self.links[i] = next_input(
                self.links[i], k, got.get(i), late.get(i), self.cfg.run.zero_after, last_decision(k, i, every)
            )
            by[source].append(i)
        on_time = sum(len(by[s_]) for s_ in ON_TIME)
        self.misses += len(present) - on_time
        held = by[HELD] + by[LATE]  # a late input is one sample behind: held, as before plans existed
        if on_time < len(present):
            log.warning(
                "tick %d: no input from links %s by the deadline (late %s, planned %s, held %s, zeroed %s)",
                k,
                sorted(set(present) - set(by[FRESH]) - set(by[SCHEDULED])),
                by[LATE],
                by[PLANNED],
                by[HELD],
                by[ZEROED],
            )
        applied = plant.apply(u)
        tr.publish(
            PlantStats.trusted(
                run=run,
                k=k,
                u_applied=applied,
                held=tuple(sorted(held)),
                zeroed=tuple(by[ZEROED]),
                planned=tuple(by[PLANNED]),
                scheduled=tuple(by[SCHEDULED]),
                deadline_misses_total=self.misses,
                tick_wall=time.monotonic() - t_tick,
                stage_cost=plant.stage_cost(x, applied),
            )
        )
        return t_next


class Measurements:
    """A tick's measurements ``y_i(k)`` on the wire, link after link: what every agent waits for.

    Each is the message's own encoding (:meth:`Measurement.trusted(...).encode()
    <rdlmpc.protocol.wire.Message.encode>`) put on its link's publisher, found once, and counted ``sent.Measurement``
    once per tick, not looked up and counted under the transport's lock per message. A transport that hands its
    messages to co-hosted subscribers (``bus``) takes each one through ``publish``, as before."""

    def __init__(self, tr, run: str, Ts: float, slices, measured: list[int]) -> None:
        self.tr, self.run, self.Ts, self.measured = tr, run, Ts, measured
        #: per link, ``(start, stop)`` of its outputs in ``y``
        self.slices = [(sl.start, sl.stop) for sl in slices]
        self.direct = getattr(tr, "bus", None) is None and hasattr(tr, "publisher")
        self.pubs = [tr.publisher(link_key(run, i, "measurement")) for i in range(len(slices))] if self.direct else []

    def publish(self, k: int, y: np.ndarray, links: list[int]) -> None:
        """``y_i(k)`` of each of ``links`` (in that order), ``y`` the whole output vector; a ``y`` that is not
        finite (a diverged plant) is refused by the message, with its one-line reason, at the first such link."""
        tr, run, measured, t, slices = self.tr, self.run, self.measured, k * self.Ts, self.slices
        sent = 0
        try:
            for i in links:
                a, b = slices[i]
                # From here on a Control of link i for k can be genuine. Set before the put starts, not after it
                # returns: the agent's answer cannot overtake it, however this process is scheduled.
                measured[i] = k
                msg = Measurement.trusted(run=run, k=k, link=i, y=y[a:b], t=t)
                if self.direct:
                    self.pubs[i].put(msg.encode())
                    sent += 1
                else:
                    tr.publish(msg)
        finally:
            if sent:
                tr.count(SENT_MEASUREMENT, sent)


def late_window(cfg: RunConfig) -> int:
    """How many ticks late a link's input may be and still be applied: one, or with plans the longest
    plan a controller of this config sends (its horizon)."""
    if not cfg.run.input_plans:
        return 1
    return max(1, cfg.rd_lmpc.horizon, cfg.d_mpc.horizon)


def _collect(
    tr: NodeTransport,
    k: int,
    N: int,
    until: float,
    *,
    stop_early: bool,
    made_at: list[int] | None = None,
    waiting: frozenset[int] | None = None,
    aside=None,
) -> tuple[dict[int, Sent], dict[int, Sent]]:
    """Inputs of tick ``k`` received before ``until`` (monotonic) or already queued then, and per link
    the newest input for an earlier tick received meanwhile, if newer than ``made_at[link]`` (the
    tick of the last message the plant applied from; counted ``late_input``); in lockstep, stop
    when all of ``k`` are in: of every link, or of the links ``waiting`` (those that decide at ``k``)."""
    got: dict[int, Sent] = {}
    late: dict[int, Sent] = {}
    inbox: TickInbox = tr.inbox
    while True:
        if stop_early and (len(got) == N if waiting is None else waiting <= got.keys()):
            return got, late
        # one wake per tick, not one per input: once the inputs waited for are in (lockstep), else at the
        # deadline; past the deadline, what is already queued is still taken: a plant behind its schedule
        # (ticks back to back to catch up) would otherwise never read an input again
        missing = (set(range(N)) if waiting is None else set(waiting)) - got.keys() if stop_early else None
        batch = inbox.take(k, missing, until)
        if not batch:
            return got, late
        for msg in batch:
            _file(tr, k, msg, got, late, made_at, aside)


def _file(tr, k: int, msg, got: dict[int, Sent], late: dict[int, Sent], made_at: list[int] | None, aside) -> None:
    """One message taken from the inbox during tick ``k``: an input of ``k`` (``got``), the newest late one of its
    link (``late``), a request for ``aside``, or rejected (:func:`_collect`)."""
    if isinstance(msg, PeerChange) or (aside is not None and aside(msg)):
        return  # re-check who is down; a request to change the topology, kept for the next tick
    if (
        isinstance(msg, Control)
        and msg.k < k
        and made_at is not None
        and 0 <= msg.link < len(made_at)
        and max(made_at[msg.link], late[msg.link].k if msg.link in late else -1) < msg.k
    ):
        late[msg.link] = Sent(msg.u, msg.plan, msg.k)
        tr.count("late_input")
        return
    if not isinstance(msg, Control) or msg.k != k:
        tr.reject("stale_tick", f"Control k={msg.k} during tick {k}")
        return
    if msg.link in got:
        tr.reject("duplicate_tick", f"Control link={msg.link} k={k} twice")
        return
    got[msg.link] = Sent(msg.u, msg.plan, k)  # read-only arrays, only read: shared, not copied


class TickInbox:
    """The plant's inbox (in place of the transport's queue): its main thread woken a few times per tick, not once
    per input.

    A wake per input costs the process a thread switch and a hand-over of the GIL for each of the N inputs of a
    tick (docs/performance.md). :meth:`take` sleeps until the inputs it waits for are in, :data:`WAKE_BATCH`
    messages are queued, or its deadline, and returns everything queued at once, in order: the batches are filed
    while the last inputs are still on their way, so at most a batch is left to file once the last is in.
    :meth:`get` is a queue's (any message wakes it)."""

    def __init__(self) -> None:
        self._items: deque = deque()
        self._cv = threading.Condition(threading.Lock())
        self._k = -1
        #: the links whose input for tick ``_k`` :meth:`take` waits for; None: no take waiting (a put wakes any
        #: reader); with ``_until_deadline`` the take waits for its deadline or a batch only
        self._missing: set[int] | None = None
        self._until_deadline = False

    def put(self, msg) -> None:
        with self._cv:
            self._items.append(msg)
            missing = self._missing
            if missing is None:
                self._cv.notify()
                return
            if not self._until_deadline and isinstance(msg, Control) and msg.k == self._k:
                missing.discard(msg.link)
            if len(self._items) >= WAKE_BATCH or not (self._until_deadline or missing):
                self._cv.notify()

    def take(self, k: int, missing: set[int] | None, until: float) -> list:
        """Every message queued, once a Control of tick ``k`` of each link in ``missing`` is among them,
        :data:`WAKE_BATCH` messages are, or at ``until`` (monotonic), whichever is first; ``missing`` None: no
        input ends the wait. Past ``until``, at once."""
        with self._cv:
            self._k, self._until_deadline = k, missing is None
            self._missing = set() if missing is None else missing
            if missing:
                for msg in self._items:
                    if isinstance(msg, Control) and msg.k == k:
                        missing.discard(msg.link)
            try:
                while (self._until_deadline or self._missing) and len(self._items) < WAKE_BATCH:
                    left = until - time.monotonic()
                    if left <= 0:
                        break
                    self._cv.wait(left)
            finally:
                self._missing = None
            out = list(self._items)
            self._items.clear()
            return out

    def get(self, timeout: float | None = None):
        """The oldest message, waiting up to ``timeout`` [s] for one (:class:`queue.Empty`: none came)."""
        with self._cv:
            if not self._items and not self._cv.wait_for(lambda: self._items, timeout):
                raise queue.Empty
            return self._items.popleft()

    def get_nowait(self):
        with self._cv:
            if not self._items:
                raise queue.Empty
            return self._items.popleft()

    def empty(self) -> bool:
        with self._cv:
            return not self._items
