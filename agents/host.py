"""Several agents in one OS process: the opt-in mode of ``rdlmpc run --agents-per-process K``.

By default every link's agent is its own process (:func:`~rdlmpc.agents.node.run_agent`). A host
process runs K of them instead, each exactly as its own process would: its own
:class:`~rdlmpc.protocol.transport.NodeTransport` (Zenoh session, credentials, liveliness token,
heartbeat, counters, ``stopped`` event, log key), its own
:class:`~rdlmpc.agents.agent.LinkAgent` and its own main loop
(:func:`~rdlmpc.agents.node.serve_agent`), on a thread of its own. The agents share what is per
process: the interpreter and its imports, Zenoh's runtime threads, the process's CPU priority.
Each agent logs in with its own user, so the router's access-control list binds each link's keys
to its own identity as before; nothing is widened.

What is per process, and how the host keeps today's behaviour:

* **Signals** reach the main thread only. The caller (the CLI) turns SIGINT/SIGTERM into ``stop``
  (a :class:`~rdlmpc.protocol.signals.ShutdownFlag`, or any object with ``is_set``/``set``);
  every agent's loop checks it and ends within one wait (at most 0.5 s), closing its session.
* **Failure is shared.** An agent whose loop raises sets ``stop``: the others end too and the host
  exits 1, so the supervisor restarts the whole host (``RDLMPC_RESTARTS`` > 0): all K agents then
  rejoin from the current measurement, as one agent restarted alone does.
* **Priority** (``RDLMPC_NICENESS``) is lowered once, by the main thread, before any agent thread
  and any Zenoh thread exists (Linux applies ``nice`` per thread; threads inherit it).
* **Logs**: each agent thread is marked as its node (:func:`~rdlmpc.protocol.nodelog.speak_as`),
  so its records carry its name on stderr and reach its own ``node/<name>/log`` only.
* **Messages between co-hosted neighbours** are handed over in process (:mod:`~rdlmpc.protocol.localbus`),
  and still put on Zenoh once, for the recorder and for neighbours in other processes.
* **The agents take turns at their maths** (``turn``, one lock around each agent's step and filter
  prediction, never around a wait or its estimate). Only one thread runs Python at a time anyway, but K threads
  that all want the GIL at once (every agent's measurement comes at once) hand it to each other at every release
  (each LAPACK call, each Zenoh put) and every switch interval: two context switches each, the step's caches
  refilled after every one, and each step's wall time the host's whole work. An agent's measurement update and
  its Estimate are outside the turn: other hosts' agents wait for that Estimate, not for this host's steps.
* **No fork**, and each session is closed by its own thread before the host exits.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from ..protocol.config import RunConfig
from ..protocol.heap import settle
from ..protocol.keys import agent_node
from ..protocol.localbus import LocalBus
from ..protocol.nodelog import speak_as
from ..protocol.profiling import profiled
from .node import build_agent, install_solver_guard, serve_agent, yield_cpu_if_asked

log = logging.getLogger("rdlmpc")

#: Exit code of a host one of whose agents failed (the others were stopped): the supervisor restarts it.
HOST_FAILED = 1
#: Seconds between the main thread's checks of its agent threads (signals are handled in between).
JOIN_POLL = 0.2
#: Exit code base of a host stopped by a signal (128 + the signal's number, as a shell reports it).
SIGNAL_EXIT_BASE = 128


def run_host(
    cfg: RunConfig, links: list[int], run: str, connect: list[str], zenoh_configs: list[str | None], stop: Any
) -> int:
    """The agents of ``links`` in this process, one thread each (module notes); returns the exit code:
    0 when every one ran to the end of the run, :data:`HOST_FAILED` when one failed, 128 + the signal's
    number when ``stop`` was set by a signal (``stop.signum``)."""
    if not links or len(set(links)) != len(links) or len(zenoh_configs) != len(links):
        raise ValueError(f"links {links} must be distinct, each with its Zenoh config (got {zenoh_configs})")
    install_solver_guard()
    agents = {i: build_agent(cfg, i) for i in links}
    yield_cpu_if_asked()
    for agent in agents.values():
        agent.warm_up()
    settle()  # a full collection would stop all K agents at once in a real-time tick (protocol/heap.py)
    finished: dict[int, bool] = {}
    failed: list[int] = []
    bus = LocalBus({agent_node(i) for i in links})  # co-hosted neighbours' messages in process
    turn = threading.Lock()  # the agents take turns at their maths (module notes)

    def body(i: int, zenoh_config: str | None) -> None:
        speak_as(agent_node(i))  # this thread is this agent's for its life
        try:
            # under cProfile when RDLMPC_PROFILE names this agent (benchmarks): its own thread, as an agent process
            finished[i] = profiled(
                agent_node(i),
                lambda: serve_agent(
                    cfg, agents[i], i, run, connect, zenoh_config, hosted=True, stop=stop, bus=bus, turn=turn
                ),
            )
        except BaseException:  # noqa: BLE001 - one agent's failure ends the host, restarted as a whole
            log.exception("agent %d failed; stopping the %d agents of this process", i, len(links))
            failed.append(i)
            stop.set()

    threads = [threading.Thread(target=body, args=(i, zc), name=agent_node(i)) for i, zc in zip(links, zenoh_configs)]
    for t in threads:
        t.start()
    for t in threads:
        while t.is_alive():
            t.join(JOIN_POLL)  # bounded: the main thread must run its signal handlers
    if failed:
        return HOST_FAILED
    if all(finished.get(i, False) for i in links):
        return 0
    signum = getattr(stop, "signum", None)
    return SIGNAL_EXIT_BASE + signum if signum else HOST_FAILED


__all__ = ["HOST_FAILED", "run_host"]
