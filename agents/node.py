"""The agent node: one OS process per link (RD-LMPC, D-MPC, L1) and the C-MPC central node.

Per tick ``k`` an agent node (architecture, "one lockstep tick"):

1. on ``link/<i>/measurement`` ``y_i(k)``: :meth:`LinkAgent.measure`, publish ``link/<i>/estimate``;
2. once every neighbour's estimate for ``k`` is in, or ``neighbour_deadline`` has passed (then
   its own prediction of the missing one, flagged in the certificate):
   :meth:`LinkAgent.decide`, publish ``link/<i>/control`` and ``link/<i>/certificate``.

The maths is :class:`~rdlmpc.agents.agent.LinkAgent`, the same object the reference loop
drives; this module only moves messages. Stale ticks (older than the one in progress) and
far-future ticks are rejected and counted; the node never crashes on input.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from ..launch.transport import NodeTransport
from ..plant.model import discretise
from ..protocol.config import RunConfig
from ..protocol.keys import agent_node, events_key, link_key, link_wildcard
from ..protocol.messages import Certificate, Control, Estimate, Measurement, Message, RunEvent
from .agent import Outgoing
from .base import ControlDecision
from .methods import central_agent, link_agent

log = logging.getLogger("rdlmpc")

#: Ticks ahead of the one in progress that a message may be for; anything further is rejected.
#: Generous, because in real time a slow agent may be several samples behind and must catch up
#: tick by tick (its filter needs every sample), while a tick id far ahead is surely corrupt.
FAR_FUTURE = 100


@dataclass
class TickState:
    """Messages gathered for the ticks an agent has not finished yet."""

    next_k: int = 0
    measurements: dict[int, Measurement] = field(default_factory=dict)
    estimates: dict[int, dict[int, Outgoing]] = field(default_factory=dict)
    measured_at: float | None = None  # monotonic time the current tick's measurement was processed
    t0: float = 0.0  # perf_counter at that moment, for the step time

    def window(self, k: int) -> str | None:
        """Why a message for tick ``k`` is unusable now, or None."""
        if k < self.next_k:
            return "stale_tick"
        if k > self.next_k + FAR_FUTURE:
            return "future_tick"
        return None


def outgoing(msg: Estimate) -> Outgoing:
    return Outgoing(k=msg.k, x_prior=np.array(msg.x_prior), innovation=np.array(msg.innovation),
                    sigma=np.array(msg.sigma), q_lmax=float(msg.q_lmax), plan=np.array(msg.plan))


def certificate_message(run: str, k: int, link: int, d: ControlDecision, step_time: float,
                        missing: list[int]) -> Certificate | None:
    c = d.certificate
    if c is None:
        return None
    return Certificate(run=run, k=k, link=link, gamma=c.gamma, Q=c.Q, F=c.F, K=c.K, alpha=c.alpha, beta=c.beta,
                       status=c.status, fallback=c.fallback, solver_status=c.solver_status,
                       lmi_min_eig=np.array(c.lmi_min_eig),
                       lmi_names=c.lmi_names, solve_time=c.solve_time, step_time=step_time,
                       detail=(c.detail + (f" qp={d.qp_status}" if d.qp_status not in ("", "optimal") else "")).strip(),
                       neighbours_missing=tuple(missing))


def effective_neighbour_deadline(cfg: RunConfig) -> float:
    """``neighbour_deadline``; in real time at most half a sample, so the input still makes its tick."""
    d = cfg.run.neighbour_deadline
    return min(d, 0.5 * cfg.run.Ts) if cfg.run.mode == "realtime" else d


def run_agent(cfg: RunConfig, link: int, run: str, connect: list[str], zenoh_config: str | None = None) -> int:
    """The agent process of ``link``; returns when the plant says the run is finished."""
    chain = discretise(cfg.chain, cfg.run.Ts)
    agent = link_agent(cfg.run.method, chain, link, cfg.noise, cfg.method_params)
    node = agent_node(link)
    agent.warm_up()
    st = TickState()
    deadline = effective_neighbour_deadline(cfg)
    with NodeTransport(node, run, connect, cfg.chain.n_links, zenoh_config=zenoh_config) as tr:
        accept = lambda m: st.window(m.k)  # noqa: E731  (read-only check in the Zenoh thread)
        tr.subscribe(link_key(run, link, "measurement"), Measurement, accept)
        for j in agent.neighbours:
            tr.subscribe(link_key(run, j, "estimate"), Estimate, accept)
        tr.subscribe(events_key(run), RunEvent)
        for topic in ("estimate", "control", "certificate"):
            tr.publisher(link_key(run, link, topic))
        tr.ready()
        finished = False
        while not finished:
            timeout = 0.5 if st.measured_at is None else max(0.0, st.measured_at + deadline - time.monotonic())
            msg: Message | None
            try:
                msg = tr.inbox.get(timeout=timeout)
            except Exception:
                msg = None
            finished = _take(msg, st, agent, tr)
            _advance(st, agent, tr, run, link, deadline)
        tr.event("stopped", f"counters {dict(tr.counters)}")
    return 0


def _take(msg: Message | None, st: TickState, agent, tr: NodeTransport) -> bool:
    """File one incoming message; True when the run is over."""
    if msg is None:
        return False
    if isinstance(msg, RunEvent):
        return msg.node == "plant" and msg.event == "finished"
    why = st.window(msg.k)  # re-check: the tick may have moved on since the callback
    if why is not None:
        tr.reject(why, f"{type(msg).__name__} k={msg.k} while at {st.next_k}")
        return False
    if isinstance(msg, Measurement):
        if msg.k in st.measurements:
            tr.reject("duplicate_tick", f"Measurement k={msg.k} twice")
        else:
            st.measurements[msg.k] = msg
    elif isinstance(msg, Estimate):
        slot = st.estimates.setdefault(msg.k, {})
        if msg.link in slot:
            tr.reject("duplicate_tick", f"Estimate link={msg.link} k={msg.k} twice")
        else:
            slot[msg.link] = outgoing(msg)
    return False


def _advance(st: TickState, agent, tr: NodeTransport, run: str, link: int, deadline: float) -> None:
    """Do every step of the current tick whose inputs are in."""
    k = st.next_k
    if st.measured_at is None and k in st.measurements:
        m = st.measurements[k]
        out = agent.measure(k, np.array(m.y))
        tr.publish(Estimate(run=run, k=k, link=link, x_prior=out.x_prior, innovation=out.innovation,
                            sigma=out.sigma, q_lmax=out.q_lmax, plan=out.plan))
        st.measured_at = time.monotonic()
        st.t0 = time.perf_counter()
    if st.measured_at is None:
        return
    got = st.estimates.get(k, {})
    if len(got) < len(agent.neighbours) and time.monotonic() < st.measured_at + deadline:
        return
    missing = [j for j in agent.neighbours if j not in got]
    if missing:
        tr.count("neighbour_missing", len(missing))
        log.warning("tick %d: no estimate from %s by the deadline; using own prediction", k, missing)
    d = agent.decide({j: got.get(j) for j in agent.neighbours})
    step_time = time.perf_counter() - st.t0
    tr.publish(Control(run=run, k=k, link=link, u=d.u, status=d.certificate.status if d.certificate else d.qp_status,
                       step_time=step_time))
    cert = certificate_message(run, k, link, d, step_time, missing)
    if cert is not None:
        tr.publish(cert)
    st.measurements.pop(k, None)
    st.estimates.pop(k, None)
    st.measured_at = None
    st.next_k = k + 1


def run_central(cfg: RunConfig, run: str, connect: list[str], zenoh_config: str | None = None) -> int:
    """The C-MPC process: all measurements in, all inputs out, one certificate (link -1)."""
    chain = discretise(cfg.chain, cfg.run.Ts)
    central = central_agent(chain, cfg.noise, cfg.method_params)
    central.warm_up()
    N = cfg.chain.n_links
    st = TickState()
    with NodeTransport("central", run, connect, N, zenoh_config=zenoh_config) as tr:
        tr.subscribe(link_wildcard(run, "measurement"), Measurement,
                     lambda m: st.window(m.k))
        tr.subscribe(events_key(run), RunEvent)
        tr.ready()
        got: dict[int, dict[int, float]] = {}
        while True:
            try:
                msg = tr.inbox.get(timeout=0.5)
            except Exception:
                continue
            if isinstance(msg, RunEvent):
                if msg.node == "plant" and msg.event == "finished":
                    break
                continue
            if st.window(msg.k) is not None:
                tr.reject(st.window(msg.k) or "", f"Measurement k={msg.k}")
                continue
            slot = got.setdefault(msg.k, {})
            if msg.link in slot:
                tr.reject("duplicate_tick", f"Measurement link={msg.link} k={msg.k} twice")
                continue
            slot[msg.link] = float(msg.y[0])
            k = st.next_k
            if len(got.get(k, {})) == N:
                t0 = time.perf_counter()
                y = np.array([got[k][i] for i in range(N)])
                d = central.decide(k, y)
                step_time = time.perf_counter() - t0
                for i in range(N):
                    tr.publish(Control(run=run, k=k, link=i, u=d.u[i:i + 1], status=d.certificate.status,
                                       step_time=step_time))
                cert = certificate_message(run, k, -1, d, step_time, [])
                if cert is not None:
                    tr.publish(cert)
                got.pop(k)
                st.next_k = k + 1
        tr.event("stopped", f"counters {dict(tr.counters)}")
    return 0
