"""The recorder node: every sample of the run into one MCAP file, as received.

Subscribes ``rdlmpc/<run>/v1/**`` into Zenoh's own FIFO: no Python runs on the receiving thread,
which queues each sample in Rust without the GIL, so the recorder's writing never holds up its
receipt. A callback that wrote itself (decode, JSON view, compression) let the router's queue
towards the recorder fill whenever the recorder was short of CPU, and the router drops what does
not fit: at N = 64 on 2 cores a 5 s burst of every message type was lost. The main thread takes
the FIFO a burst at a time (:class:`Batches`) and writes; the FIFO absorbs bursts, and the
recorder catches up after the run if it must. Each sample's time is the router's timestamp
(:func:`receipt_ns`), not the moment the recorder gets to it.

During the run each sample is one raw record (msgpack, as received), after the receipt check
of :class:`~rdlmpc.protocol.mcaplog.McapRecorder` (its key, its envelope, its size): no decode,
no JSON. The JSON views Foxglove reads (and ``/log``, and the strict decode's verdict on
``/rejected``) are made once the run is over, from the raw records kept in memory, and appended
to the same file (``views="close"``; the module notes of :mod:`~rdlmpc.protocol.mcaplog`, Views).
That pass runs after the session is closed: nothing more arrives, and a signal (the launcher's,
if the pass outlasts its wait) ends it with the file closed cleanly and a one-line warning that
names ``rdlmpc views``, which makes the missing views afterwards; so does a file the recorder
kept no views for (past :data:`~rdlmpc.protocol.mcaplog.VIEW_BUDGET`) or one cut by SIGKILL. The
live view (``rdlmpc run --live``) is a process of its own, which decodes for itself: it needs
nothing of the recorder. The run events the recorder follows (who stopped, what they sent) it
decodes itself, as they come.

The run's config, the discrete model (every vertex matrix) and the versions go in as metadata
first, so a replay can re-check everything offline. Flushed at least once a second; on
SIGINT/SIGTERM, or once the plant has finished and every node has said it stopped, the file
is finished cleanly (views, summary and index). The recorder's own ``stopped`` event (its
counters) is the last message it records. A SIGKILL leaves every chunk flushed so far readable;
``rdlmpc replay`` reads such a file linearly and prints a ``TRUNCATED`` line with the bytes lost.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from importlib import metadata as importlib_metadata

import zenoh

from ..plant.discrete import discretise
from ..plant.hull import held_input_error, hull_error
from ..plant.system import System
from ..protocol.config import RunConfig
from ..protocol.fields import ProtocolError
from ..protocol.heap import settle
from ..protocol.keys import all_keys, key_node
from ..protocol.mcaplog import McapRecorder
from ..protocol.messages import MESSAGE_TYPES, RunEvent
from ..protocol.nodes import PLANT, RECORDER, waited_for
from ..protocol.security import mode_from_env
from ..protocol.signals import shutdown_signals
from ..protocol.transport import NodeTransport, limits_for
from .modelcache import cached_model_metadata
from .provenance import from_env as provenance_from_env

log = logging.getLogger("rdlmpc")

#: GIL switch interval of the recorder process [s] (Python's default is ten times longer): how long the
#: FIFO's watcher (:class:`Batches`, once a burst) and the heartbeat wait for the GIL while the main thread
#: writes (``benchmarks/callback_gil.py`` measures such waits). No Python is on the receive path itself.
SWITCH_INTERVAL = 5e-4


#: Zenoh's runtime in the recorder's process, unless the environment sets its own: every Zenoh task on one
#: thread. The recorder receives on one link (read by one task whatever the pool) and sends only heartbeats
#: and events; Zenoh's default pools (two rx workers, app, tx, net) wake one another for each sample that
#: comes alone, which costs more than the receiving itself (docs/performance.md, The recorder).
RECORDER_ZENOH_RUNTIME = (
    "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), net: (handover: app), acc: (handover: app))"
)
#: the environment variable Zenoh reads its runtime's configuration from, when it first needs it
ZENOH_RUNTIME_ENV = "ZENOH_RUNTIME"


#: Whole-system vertex matrices are recorded while they hold at most this many numbers in all
#: (C-MPC's re-check needs them; past this the metadata would outweigh a short run).
WHOLE_VERTEX_BUDGET = 200_000


def model_metadata(system: System, Ts: float) -> dict[str, str]:
    """Every matrix a replay needs to re-check certificates: per-agent vertices and nominal models.

    ``system`` is the system itself (its file form, ``System.from_dict`` reads it back);
    ``agent<i>.nominal`` and ``agent<i>.vertex<l>`` the discrete per-agent models;
    ``whole_vertices`` the whole system's vertices when they fit :data:`WHOLE_VERTEX_BUDGET`.
    """
    dc = discretise(system, Ts)
    out: dict[str, str] = {
        "Ts": repr(Ts),
        "n_agents": str(system.n_agents),
        "time": system.time,
        "system": json.dumps(system.to_dict()),
    }
    for i, verts in enumerate(dc.vertices):
        for tag, m in (("nominal", dc.nominal[i]), *((f"vertex{l}", v) for l, v in enumerate(verts))):
            out[f"agent{i}.{tag}"] = json.dumps(
                {
                    "A": m.A.tolist(),
                    "B": m.B.tolist(),
                    "D": m.D.tolist(),
                    "C": m.C.tolist(),
                    "neighbours": list(m.neighbours),
                    "neighbour_dims": list(m.neighbour_dims),
                }
            )
    n, m = system.n_states, system.n_inputs
    if system.n_whole_vertices * n * (n + m) <= WHOLE_VERTEX_BUDGET:
        out["whole_vertices"] = json.dumps([[P.tolist(), G.tolist()] for P, G in dc.whole_vertices()])
    out["hull_error"] = json.dumps(hull_error(system, Ts, samples=11))
    out["held_input_error"] = repr(held_input_error(system, Ts)) if system.time == "continuous" else "0.0"
    return out


def _sender(key: str) -> str | None:
    try:
        return key_node(key)
    except ProtocolError:
        return None


#: Types the recorder does not wait for at the end: events (the launcher's are in no node's count)
#: and node log records (best effort: capped, dropped under congestion, logged after ``stopped``).
UNCOUNTED = ("RunEvent", "NodeLog")


def versions() -> dict[str, str]:
    out = {}
    for pkg in ("rdlmpc", "numpy", "scipy", "cvxpy", "clarabel", "eclipse-zenoh", "msgpack", "mcap"):
        try:
            out[pkg] = importlib_metadata.version(pkg)
        except importlib_metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


#: the recorder's exit code when it cannot write its file (disk full, file too large)
RECORDER_IO_FAILED = 3
#: How long the recorder waits, once the plant has finished, for the nodes' ``stopped`` events [s].
LINGER = 3.0
#: Longest sleep of the recording loop between two drains when nothing arrives [s].
IDLE = 0.25
#: Once woken by a sample, how long the loop waits before it drains [s]: what comes meanwhile is written in
#: one pass with one wake-up of each thread, a tick's burst at once and, when a tick's messages come one by
#: one over the tick, the tick of a run at 10 Hz (one wake-up a tick, not one every few samples: Zenoh then
#: queues the samples without waking the watcher either; docs/performance.md).
#: Nothing waits on the recorder's writes, and each sample's time is the router's (:func:`receipt_ns`). Once
#: the plant has finished, the loop drains as samples come: the run's last events end the recording sooner.
DRAIN_BATCH = 0.1
#: Samples Zenoh's FIFO holds for the recorder (it grows as they come: nothing is allocated up front).
#: Full, it would hold up Zenoh's receiving thread, and the router would drop what its queue towards the
#: recorder cannot take; this many is minutes of the largest runs' traffic.
RX_CAPACITY = 1 << 20
#: How long the recorder waits for its own ``stopped`` event to come back and be written [s],
#: and its poll meanwhile.
OWN_STOP_WAIT = 2.0
OWN_STOP_POLL = 0.05


def run_recorder(
    cfg: RunConfig, run: str, connect: list[str], out: str, *, zenoh_config: str | None = None, linger: float = LINGER
) -> int:
    """Record the run to ``out`` until it is over (or a signal arrives), then make its views."""
    meta = {
        "rdlmpc.config": {"json": json.dumps(cfg.to_dict()), "run": run},
        "rdlmpc.model": cached_model_metadata(cfg.system_spec, cfg.run.Ts, model_metadata),  # launch/modelcache.py
        "rdlmpc.versions": versions(),
        "rdlmpc.schemas": {t.SCHEMA: str(t.VERSION) for t in MESSAGE_TYPES},
        # acl: the launcher's router with per-run credentials and access control; external: a router
        # the user brought; insecure: anybody who reached the router could publish (--insecure)
        "rdlmpc.security": {"mode": mode_from_env()},
        "rdlmpc.provenance": provenance_from_env(),  # command line, git commit, host, CPU (launch.provenance)
    }
    sys.setswitchinterval(SWITCH_INTERVAL)  # this process is the recorder only (see SWITCH_INTERVAL)
    os.environ.setdefault(ZENOH_RUNTIME_ENV, RECORDER_ZENOH_RUNTIME)  # before its session: Zenoh reads it then

    # Lockstep: the timeline is simulated time (Foxglove shows the run's seconds evenly).
    sim_clock = (time.time_ns(), cfg.run.Ts) if cfg.run.mode == "lockstep" else None
    with (
        shutdown_signals(raise_on_repeat=False) as stop,
        McapRecorder(out, metadata=meta, run=run, n_links=cfg.n_agents, sim_clock=sim_clock) as rec,
    ):
        _record(cfg, run, connect, zenoh_config, linger, rec, stop)
        # The session is closed: the views, until done or a signal that comes during the pass (a
        # signal that ended the run does not count: its views are still made). The file closes
        # cleanly either way.
        t0 = time.monotonic()
        with shutdown_signals(raise_on_repeat=False) as again:
            made = rec.make_views(should_stop=again.is_set)
        log.info("views %s: %d in %.1f s", made, rec.views, time.monotonic() - t0)
    if rec.failed is not None:
        # one line, the launcher shows it and ends the run; what was flushed before stays readable
        log.error("%s; stopping the run (%d messages recorded before, %d lost)", rec.failed, rec.written, rec.io_errors)
        return RECORDER_IO_FAILED
    log.info("recorded %d messages (%d rejected) to %s", rec.written, rec.rejected, out)
    return 0


def receipt_ns(sample: zenoh.Sample) -> int:
    """When ``sample`` reached the run's router [ns since the epoch]: the timestamp the router gives
    every sample without one (Zenoh's hybrid logical clock, on the router's wall clock), else (a router
    with timestamping off) now, when the recorder takes it."""
    ts = sample.timestamp
    if ts is None:
        return time.time_ns()
    if _NTP64:
        return ts.get_time_as_ntp64().as_nanos()
    return int(ts.get_time().timestamp() * 1e9)  # zenoh-python before 1.5: a datetime (microseconds)


#: zenoh-python has ``Timestamp.get_time_as_ntp64`` (the integer nanoseconds, no datetime on the way)
_NTP64 = hasattr(zenoh.Timestamp, "get_time_as_ntp64")


class Batches:
    """The samples of Zenoh's FIFO ``fifo``, in arrival order, a burst at a time.

    A thread of its own blocks in the FIFO's ``recv`` (in Rust, without the GIL) for the first sample of a
    burst, hands it over, sets :attr:`wake` and waits until :meth:`take` has emptied the FIFO behind it;
    so each burst wakes each thread once, whatever its size, and no Python runs on Zenoh's receiving
    thread. The FIFO is only read by :meth:`take` while the watcher waits, which keeps the order. Once the
    subscriber is undeclared, the watcher's ``recv`` ends when the FIFO is empty: :attr:`closed`.
    """

    def __init__(self, fifo: zenoh.handlers.Handler) -> None:
        self._fifo = fifo
        self._first: list[zenoh.Sample] = []  # the sample the watcher took, until take() has it
        self.wake = threading.Event()
        self._taken = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="recorder-fifo", daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        while True:
            try:
                sample = self._fifo.recv()
            except Exception as exc:  # noqa: BLE001 - the thread's end, whatever ends it
                if not isinstance(exc, zenoh.ZError):  # ZError: "empty and closed", the subscriber undeclared
                    log.error("the recorder's FIFO watcher stopped (%r); reading the FIFO on each wake-up", exc)
                self.wake.set()
                return
            self._first.append(sample)
            self.wake.set()
            self._taken.wait()
            self._taken.clear()

    @property
    def closed(self) -> bool:
        """The watcher has ended (the subscriber undeclared and the FIFO empty) and handed over all it took."""
        return not self._thread.is_alive() and not self._first

    def take(self) -> Iterator[zenoh.Sample]:
        """Every sample queued now, oldest first: none while the watcher waits for the next burst; once it
        has ended, what the FIFO holds, read directly."""
        watching = self._thread.is_alive()
        if watching and not self._first:
            return
        self.wake.clear()  # before the watcher is let go: it sets it again with the next burst
        try:
            if self._first:
                yield self._first.pop()
            take = self._fifo.try_recv
            while (sample := take()) is not None:
                yield sample
        except zenoh.ZError:  # "empty and closed" (undeclared): the watcher's recv says so too, and ends
            pass
        finally:
            self._taken.set()


def _record(
    cfg: RunConfig, run: str, connect: list[str], zenoh_config: str | None, linger: float, rec: McapRecorder, stop
) -> None:
    """The run, recorded into ``rec`` until it is over or ``stop`` is set, and the session closed.

    One function, longer than most: the drain and the loop share the run's state (finished, who has
    stopped), which reads best in one place.
    """
    waiting = waited_for(cfg, RECORDER)
    expected: Counter[str] = Counter()  # data messages the stopped nodes say they sent, by type
    state = {"finished_at": None, "own_stop": False}
    with NodeTransport(RECORDER, run, connect, cfg.n_agents, zenoh_config=zenoh_config, limits=limits_for(cfg)) as tr:
        assert tr.session is not None
        # Zenoh's own FIFO: the receiving thread queues each sample in Rust, no Python and no GIL on the
        # receive path; this thread takes them in batches (module notes)
        sub = tr.session.declare_subscriber(all_keys(run), zenoh.handlers.FifoChannel(RX_CAPACITY))
        batches = Batches(sub.handler)  # the handler outlives the subscriber: what it queued is still taken
        limited = tr.rate_limited if tr.limits is not None else None

        def drain() -> None:
            """Write everything queued, in arrival order, in one :meth:`McapRecorder.write_many`; then
            follow the run's events of the lot."""
            burst, events = [], []
            for sample in batches.take():
                key, data = str(sample.key_expr), sample.payload.to_bytes()
                if limited is not None and limited(key, data):
                    continue  # over its key's budget and not a new tick: not recorded, counted
                ts = sample.timestamp  # receipt_ns, inline: the router's stamp as integer ns
                t = ts.get_time_as_ntp64().as_nanos() if ts is not None and _NTP64 else receipt_ns(sample)
                burst.append((key, data, t, t))
                if key.endswith("/events"):
                    events.append((key, data))
            if burst:
                rec.write_many(burst)
            for key, data in events:
                _follow(key, data)

        def _follow(key: str, data: bytes) -> None:
            try:
                ev = RunEvent.decode(data, run=run)
            except Exception:
                return  # recorded as received; rejected ones are counted by the writer
            if ev.node != _sender(key):
                # the key names the sender (the ACL makes it true); a content that disagrees is ignored
                return
            if ev.event == "stopped" and ev.node == RECORDER:
                state["own_stop"] = True
            if ev.event == "finished" and ev.node == PLANT and state["finished_at"] is None:
                state["finished_at"] = time.monotonic()
            if ev.event == "stopped":
                waiting.discard(ev.node)
                expected.update({t: n for t, n in ev.sent().items() if t not in UNCOUNTED})

        def idle(timeout: float, batch: float = 0.0) -> None:
            if batches.wake.wait(timeout) and batch > 0:
                time.sleep(batch)
            rec.maybe_flush()
            tr.counters.update({f"recorded.{k}": v for k, v in rec.stats().items()})

        settle()  # before the run's messages come: what the recorder built so far stays out of full collections
        tr.ready()
        while not stop.is_set():
            drain()
            if rec.failed is not None:
                tr.event("failed", rec.failed)  # the launcher ends the run with this line
                break  # disk full or the like: the run cannot be recorded, so it must not go on
            fin = state["finished_at"]
            if fin is not None and not waiting and all(rec.by_type[t] >= n for t, n in expected.items()):
                # every node said it stopped, and as many messages as they say they sent are written:
                # events travel on a higher priority than data, so a node's last data can come after them
                break
            if fin is not None and time.monotonic() - fin > linger:
                if waiting:
                    log.warning("run finished but %s never said they stopped; closing the file", sorted(waiting))
                else:
                    short = {t: n - rec.by_type[t] for t, n in expected.items() if rec.by_type[t] < n}
                    log.warning("run finished but messages the nodes sent never arrived %s; closing the file", short)
                break
            # while the run ticks, a batch at a time; once the plant has finished, what comes is the run's last
            idle(IDLE, DRAIN_BATCH if state["finished_at"] is None else 0.0)
        # Our own last message (with its counters) goes into the file too: local delivery, bounded wait.
        tr.stopped()
        deadline = time.monotonic() + OWN_STOP_WAIT
        while not state["own_stop"] and time.monotonic() < deadline:
            idle(OWN_STOP_POLL)
            drain()
        sub.undeclare()
        deadline = time.monotonic() + OWN_STOP_WAIT
        while not batches.closed and time.monotonic() < deadline:  # what was queued before, to the last sample
            idle(OWN_STOP_POLL)
            drain()
        drain()
        rec.add_metadata(
            "rdlmpc.stop",
            {"reason": "signal" if stop.is_set() else "run finished", "missing_stops": ",".join(sorted(waiting))},
        )


__all__ = ["run_recorder", "model_metadata", "versions"]
