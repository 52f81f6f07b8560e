"""``rdlmpc replay RUN.mcap``: what a recording holds, re-checked offline.

The summary is computed from the MCAP file alone (through the one message definition and
the metadata the recorder wrote): channels and counts, ticks, missing or duplicated
messages, deadline misses, per-link cost, bound violations, and every recorded LMI
certificate re-checked by eigenvalues from the recorded gains and the recorded vertex
matrices. ``--plot DIR`` draws states and inputs per subsystem; ``--republish`` puts the
recorded messages back on Zenoh with their original timing (:mod:`~rdlmpc.launch.republish`).
:func:`load` gives a recording as arrays with a time vector (:mod:`~rdlmpc.launch.export` writes
them as CSV or Parquet).
"""

from __future__ import annotations

import json
import logging
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import numpy as np

from ..agents.base import CERTIFIED_STATUSES, LMICertificate
from ..agents.certify import input_margin
from ..agents.lapack import sqrtm_psd
from ..agents.lmi import lmi_blocks, stack_vertices
from ..agents.methods import certifies_inputs
from ..agents.verdict import INSIDE_TOL, MARGIN_TOL, RunCounts, Verdict, input_counted, judge
from ..plant.discrete import AgentModel
from ..plant.policy import decides_at
from ..protocol.config import RunConfig
from ..protocol.mcapcheck import EXIT_CODES, INTACT
from ..protocol.mcapread import RunLog, read_run
from ..protocol.messages import Control, Estimate, Measurement, NodeLog, PlantStats, PlantTruth, RunEvent
from ..protocol.nodes import run_nodes
from .containment import tally_containment
from .delivery import delivery, integrity_lines, lost_in_file
from .inforce import Decision, Decisions, decisions
from .outages import Outage, outages, recorded_marks
from .recording import config_of
from .replug_replay import ReplayTopology

#: Relative tolerance of the offline eigenvalue check: ``lambda_min >= -tol * max(1, ||block||)``.
#: The solver imposes each block ``>= 1e-7 I`` on order-one (normalised) data; rescaling for the
#: offline check is exact, so only round-off of the recorded float64 values is left.
RECHECK_TOL = 1e-6


@dataclass
class Summary:
    """What :func:`summarise` found."""

    run: str
    config: RunConfig
    counts: dict[str, int]
    ticks: int
    per_tick: dict[str, Counter] = field(default_factory=dict)
    missing: dict[str, int] = field(default_factory=dict)
    duplicated: dict[str, int] = field(default_factory=dict)
    deadline_misses: int = 0
    #: What the plant applied to a link whose input missed, summed over links and ticks:
    #: ``planned`` (the next element of its last plan), ``held`` (its last input, or its late
    #: input one sample behind), ``zeroed`` (plant/policy.py)
    missed_inputs: dict[str, int] = field(default_factory=lambda: {"planned": 0, "held": 0, "zeroed": 0})
    #: inputs the plant applied from a link's plan by its decision schedule (``run.decide_every``), links x
    #: ticks: not misses
    scheduled_inputs: int = 0
    cost_per_link: list[float] = field(default_factory=list)
    bound_violations: int = 0
    #: decisions with a certificate (a Certificate's gains and the tick's Control), and those re-checked OK
    certificates: int = 0
    certificates_ok: int = 0
    #: Certificate messages (each sent when its link's gains changed), and the Controls and Certificates
    #: refused (:func:`~rdlmpc.launch.inforce.decisions`) with their first reasons
    certificates_issued: int = 0
    certificates_refused: int = 0
    refusals: list[str] = field(default_factory=list)
    certificates_unchecked: int = 0
    fallbacks: int = 0
    worst_recheck: float = float("inf")
    truncated: bool = False
    lost_bytes: int = 0
    #: intact, truncated or damaged (protocol/mcapcheck.py), each damaged part in one line, and per message
    #: type what the damaged chunks held (lost in the file, not in transit)
    integrity: str = INTACT
    damage_lines: list[str] = field(default_factory=list)
    lost_in_file: dict[str, int] = field(default_factory=dict)
    tick_walls: list[float] = field(default_factory=list)
    first_tick_wall: float | None = None  # tick 0's wall: in real time it waits for every first input
    step_times: list[float] = field(default_factory=list)
    #: Per message type: what the nodes say they published (``sent.*`` in their ``stopped``
    #: events) and what the file holds. Equal for a recording that lost nothing.
    published: dict[str, int] = field(default_factory=dict)
    recorded: dict[str, int] = field(default_factory=dict)
    nodes_reporting: tuple[str, ...] = ()
    nodes_expected: tuple[str, ...] = ()
    #: Per tick, seconds from the first y_i(k) to the last u_i(k) by the records' receipt times (the router's
    #: timestamps; the recorder's clock for a sample without one). Informative in real time, where the plant's
    #: tick wall is always ~Ts; by the recorder's clock, a recorder short of CPU receives late, so it can exceed
    #: what the plant saw.
    input_latency: list[float] = field(default_factory=list)
    #: Raw samples that did not decode (malformed, another version), per key.
    undecodable_by_key: dict[str, int] = field(default_factory=dict)
    #: Messages recorded more than once, counted per extra copy and per type (an exact copy of a
    #: real message is one of them; a forgery with other contents is a second message for its slot).
    extra_copies: dict[str, int] = field(default_factory=dict)
    #: RD-LMPC and C-MPC (:func:`count_applied`): every input the plant applied, per link and tick
    #: (``PlantStats``, held, zeroed, planned and scheduled ones included), and those certified: the link's own
    #: decision for the tick with its certificate, (*) re-checked at the applied input from the file
    #: (:func:`recheck_input`; C-MPC: the tick's certificate certified); the certified ones by ``applied``,
    #: the others by reason (:data:`~rdlmpc.agents.verdict.POLICY_REASONS`, ``missing``, ``no solution``, ...).
    inputs_certified: int = 0
    inputs_applied: int = 0
    #: plug and play: each request, decision and applied change of the topology, one line each
    topology_lines: list[str] = field(default_factory=list)
    applied: dict[str, int] = field(default_factory=dict)
    uncertified: dict[str, int] = field(default_factory=dict)
    worst_margin: float = float("inf")
    #: ``||x(0)||`` and ``max_k ||x(k)||`` of the recorded true state (every agent stacked)
    x0_norm: float = 0.0
    peak_norm: float = 0.0
    #: RD-LMPC: agent-ticks with the *true* x_i(k) (``plant/truth``) in ``{x : x'Q^-1 x <= 1}``, of those with gains.
    inside: int = 0
    inside_total: int = 0
    worst_inside: float = 0.0
    #: RD-LMPC: the containment block re-checked at the recorded E and multiplier, and the true state in the
    #: recorded error set (:func:`~rdlmpc.launch.containment.tally_containment`)
    contained: int = 0
    contained_total: int = 0
    worst_containment: float = float("inf")
    in_error_set: int = 0
    #: RD-LMPC: agent-ticks with the *true* ||z_i(k)||^2 <= beta, and with ||z_i(k+n)||^2 <= beta for
    #: every n <= H that the file holds (beta bounds the interaction for the future, math notes section 2).
    bound_held: int = 0
    bound_held_horizon: int = 0
    bound_total: int = 0
    #: The nodes' log records in the file (``NodeLog``), by level (``warning``, ``error``, ``critical``)
    #: and by node; and how many their senders did not forward, over their rate cap (protocol/nodelog.py).
    node_logs: dict[str, int] = field(default_factory=dict)
    node_logs_by_node: dict[str, int] = field(default_factory=dict)
    node_logs_dropped: int = 0
    #: The peers the launcher saw go down and come back, paired (launch/outages.py), from its recorded events
    outages: list[Outage] = field(default_factory=list)

    @property
    def cost(self) -> float:
        return float(sum(self.cost_per_link))

    @property
    def verdict(self) -> Verdict:
        """Whether the recorded run kept its promises, judged from the file alone
        (:func:`~rdlmpc.agents.verdict.judge`)."""
        method = self.config.run.method
        return judge(
            RunCounts(
                applied=self.inputs_applied,
                certified=self.inputs_certified,
                uncertified=dict(self.uncertified),
                certifies=certifies_inputs(method, self.config.rd_lmpc),
                inside=self.inside,
                inside_total=self.inside_total,
                confidence=self.config.rd_lmpc.confidence if method.link_certificates else 0.0,
                x0_norm=self.x0_norm,
                peak_norm=self.peak_norm,
            )
        )

    @property
    def lost_messages(self) -> int:
        """Published but neither in the file nor in its damaged chunks (lost in transit), summed over message
        types (0 when nothing was lost): per type, ``max(0, published - recorded - lost in the file)``."""
        return sum(max(0, n - self.recorded.get(t, 0) - self.lost_in_file.get(t, 0)) for t, n in self.published.items())

    @property
    def exit_code(self) -> int:
        """The file's own exit code: 0 intact, 7 truncated, 8 damaged (protocol/mcapcheck.py)."""
        return EXIT_CODES[self.integrity]


def vertices_of(log: RunLog, i: int) -> tuple[AgentModel, ...]:
    """Agent ``i``'s discrete vertex models, as the recorder wrote them (``agent<i>.vertex<l>``)."""
    meta = log.metadata["rdlmpc.model"]

    def model(tag: str) -> AgentModel:
        d = json.loads(meta[f"agent{i}.{tag}"])
        return AgentModel(
            A=np.array(d["A"]),
            B=np.array(d["B"]),
            D=np.array(d["D"]),
            C=np.array(d["C"]),
            neighbours=tuple(d["neighbours"]),
            neighbour_dims=tuple(d.get("neighbour_dims", ())),
        )

    out = []
    while f"agent{i}.vertex{len(out)}" in meta:
        out.append(model(f"vertex{len(out)}"))
    return tuple(out)


def recheck(
    cert: LMICertificate, vertices: tuple[AgentModel, ...], M: np.ndarray, R: np.ndarray, u_max: np.ndarray
) -> float:
    """Worst relative smallest eigenvalue of the decrease and input LMIs at the recorded values.

    The recorded values are in original coordinates; they are rescaled exactly (``Q / c``,
    ``gamma / c``, ``alpha c``, ``beta / c``, ``rho / c`` with ``c = lambda_max(Q)``) so the
    blocks are of order one. The ``x in ellipsoid`` block needs ``x(k|k)``, which is not
    recorded, so it is not re-checked here. The input bound is checked in its exact, theta-free
    form ``sqrt(F_h Q F_h') + sqrt(beta) ||K_h|| <= u_max_h`` (what :func:`lmi_blocks` returns for it),
    which the controller's Young block implies whatever theta it used.
    """
    Q = np.array(cert.Q)
    c = float(np.linalg.eigvalsh(Q).max())
    Qn, gn, an, bn = Q / c, cert.gamma / c, cert.alpha * c, cert.beta / c
    Yn = np.array(cert.F) @ Qn
    ab = cert.alpha * cert.beta
    n = Q.shape[0]
    blocks = lmi_blocks(
        vertices,
        sqrtm_psd(M),
        sqrtm_psd(R),
        Qn,
        Yn,
        np.array(cert.K),
        gn,
        np.zeros(n),
        an,
        ab,
        bn,
        np.asarray(u_max, dtype=float) ** 2 / c,
    )
    return min(float(np.linalg.eigvalsh(b).min()) / max(1.0, float(np.abs(b).max())) for b in blocks[1:])


def recheck_input(
    cert: LMICertificate, u: np.ndarray, vertices: tuple[AgentModel, ...], M: np.ndarray, R: np.ndarray
) -> tuple[float, float]:
    """``(margin, scale)`` of (*) at the applied input ``u``, recomputed from the recorded certificate:
    ``P = gamma Q^-1``, ``alpha``, ``beta`` and ``x(k|k)`` from ``cert``, the vertices from the metadata."""
    P = cert.gamma * np.linalg.inv(np.array(cert.Q))  # the agent's arithmetic (RDLMPCController.gains)
    ball = (np.array(cert.z_hat), cert.z_radius**2) if cert.ball == "error" else None  # the agent's own ball
    return input_margin(
        P,
        cert.gamma,
        cert.alpha,
        cert.beta,
        M,
        R,
        stack_vertices(vertices),
        np.array(cert.x_hat),
        np.asarray(u, dtype=float),
        ball,
    )


def whole_vertices_of(log: RunLog) -> list[tuple[np.ndarray, np.ndarray]] | None:
    text = log.metadata.get("rdlmpc.model", {}).get("whole_vertices")
    return None if text is None else [(np.array(P), np.array(G)) for P, G in json.loads(text)]


def recheck_central(
    cert: LMICertificate, vertices: list[tuple[np.ndarray, np.ndarray]], M: np.ndarray, R: np.ndarray, u_max: np.ndarray
) -> float:
    """KBM certificate re-checked from the recorded ``gamma, Q, F`` and the whole system's vertex matrices.

    Decrease LMIs as in :func:`~rdlmpc.agents.cmpc.kbm_blocks` (rescaled by ``c = lambda_max(Q)``),
    and the input bound in its equivalent form ``(F Q F')_hh <= u_max_h^2`` (``max |F x|`` over the
    ellipsoid), since the slack matrix ``X`` is not recorded. Returns the worst relative eigenvalue.
    """
    from ..agents.cmpc import kbm_blocks

    Q = np.array(cert.Q)
    c = float(np.linalg.eigvalsh(Q).max())
    Qn, gn = Q / c, cert.gamma / c
    F = np.array(cert.F)
    Yn = F @ Qn
    n, m = Q.shape[0], F.shape[0]
    blocks = kbm_blocks(vertices, sqrtm_psd(M), sqrtm_psd(R), Qn, Yn, np.eye(m), gn, np.zeros(n), np.ones(m))[1:-2]
    blocks.append(np.diag(1.0 - np.diag(F @ Q @ F.T) / u_max**2))
    return min(float(np.linalg.eigvalsh(b).min()) / max(1.0, float(np.abs(b).max())) for b in blocks)


def summarise(path: str) -> Summary:
    """Read ``path`` (one :func:`~rdlmpc.protocol.mcapread.read_run`) and compute its :class:`Summary`."""
    return summary_of(read_run(path))


def summary_of(log: RunLog) -> Summary:
    """The :class:`Summary` of a recording already read."""
    run, cfg = config_of(log)
    system = cfg.system_spec
    N = system.n_agents
    u_max_all = system.u_max_vector()
    s = Summary(
        run=run, config=cfg, counts=dict(log.counts), ticks=0, truncated=log.truncated, lost_bytes=log.lost_bytes
    )
    seen: dict[str, Counter] = defaultdict(Counter)
    x_by_k: dict[int, np.ndarray] = {}
    u_by_k: dict[int, np.ndarray] = {}
    verts: dict = {"topology": ReplayTopology.of(cfg, log)}  # plug and play: what was in force at each tick
    ds = decisions(log, cfg.run.method.centralized)
    s.certificates_issued, s.certificates_refused, s.refusals = ds.issued, ds.refused, list(ds.reasons)
    t_meas: dict[int, int] = {}
    t_ctrl: dict[int, int] = {}
    for key, t_rx, msg in log.messages:
        if isinstance(msg, Measurement):
            t_meas[msg.k] = min(t_meas.get(msg.k, t_rx), t_rx)
        elif isinstance(msg, Control):
            t_ctrl[msg.k] = max(t_ctrl.get(msg.k, t_rx), t_rx)
        if isinstance(msg, (Measurement, Estimate, Control)):
            seen[type(msg).__name__][(msg.link, msg.k)] += 1
        elif isinstance(msg, NodeLog):
            _count_log(s, msg)
        elif isinstance(msg, PlantTruth):
            x_by_k[msg.k] = np.array(msg.x)
        elif isinstance(msg, PlantStats):
            u_by_k[msg.k] = np.array(msg.u_applied)
            _tally_stats(s, msg, u_max_all)
    s.ticks = len(u_by_k)
    ticks = sorted(u_by_k)
    _tally_missing(s, seen, ticks, N, cfg.run.method, cfg.run.decide_every, verts["topology"])
    if cfg.run.method.certified:
        s.missing["Certificate"], s.duplicated["Certificate"] = ds.missing, 0
    for d in ds.by_tick.values():
        _tally_certificate(s, d, log, system, verts)
    rd = [d for d in ds.by_tick.values() if d.link >= 0] if cfg.run.method.link_certificates else []
    s.cost_per_link = _cost_per_link(system, ticks, x_by_k, u_by_k)
    s.published, s.recorded, s.nodes_reporting = delivery(log, cfg.run.method.centralized)
    s.nodes_expected, s.lost_in_file = run_nodes(cfg), lost_in_file(log)
    s.integrity, s.damage_lines = log.integrity.status, integrity_lines(log)
    s.undecodable_by_key = dict(Counter(key for key, _, _ in log.rejected))
    s.extra_copies = extra_copies(log)
    s.input_latency = [(t_ctrl[k] - t_meas[k]) / 1e9 for k in sorted(t_meas) if k in t_ctrl]
    _check_applied(s, log, system, rd, x_by_k, verts, cfg.rd_lmpc.horizon)
    count_applied(s, log, system, cfg.run.method, verts, ds)
    _state_norms(s, x_by_k, system)
    s.topology_lines = [f"topology: {line}" for line in verts["topology"].lines] if verts["topology"] else []
    s.outages = _outages(log, N)
    return s


def _tally_stats(s: Summary, msg: PlantStats, u_max_all: np.ndarray) -> None:
    """Count one tick's ``PlantStats``: deadline misses, what replaced the missed inputs, bound violations."""
    s.deadline_misses = max(s.deadline_misses, msg.deadline_misses_total)
    for policy, links in (("planned", msg.planned), ("held", msg.held), ("zeroed", msg.zeroed)):
        s.missed_inputs[policy] += len(links)
    s.scheduled_inputs += len(msg.scheduled)
    if msg.k == 0:
        s.first_tick_wall = msg.tick_wall
    s.tick_walls.append(msg.tick_wall)
    if msg.u_applied.shape == u_max_all.shape:
        s.bound_violations += int(np.sum(np.abs(msg.u_applied) > u_max_all + 1e-12))


def _outages(log: RunLog, n_links: int) -> list[Outage]:
    """The launcher's recorded peer changes, timed from the recording's first message, paired into outages."""
    t0 = min((t for _, t, _ in log.messages), default=0)
    marks = recorded_marks([(t, ev) for _, t, ev in log.of_type(RunEvent)], t0)
    return outages(marks, [m for _, _, m in log.of_type(PlantStats)], n_links)


def _cost_per_link(
    system, ticks: list[int], x_by_k: dict[int, np.ndarray], u_by_k: dict[int, np.ndarray]
) -> list[float]:
    """Each link's cost over the ticks with a true state and an applied input of the system's sizes."""
    cost = np.zeros(system.n_agents)
    for k in ticks:
        if k in x_by_k and x_by_k[k].shape == (system.n_states,) and u_by_k[k].shape == (system.n_inputs,):
            cost += system.stage_costs(x_by_k[k], u_by_k[k])
    return cost.tolist()


def _tally_missing(
    s: Summary, seen: dict[str, Counter], ticks: list[int], N: int, method, every: int = 1, topology=None
) -> None:
    """Per message type, the (link, tick) slots of the ticks that ran with no message, and those with
    more than one; a type the method does not publish is not counted, nor a link's Control off its decision
    schedule (``run.decide_every``), nor an absent agent's (``topology``). Certificates are not per tick
    (:func:`~rdlmpc.launch.inforce.decisions`)."""
    for name, counter in seen.items():
        decided = name == "Control" and not method.centralized
        expect_links = list(range(N))
        if name == "Estimate" and method.centralized:
            continue
        s.missing[name] = sum(
            1
            for k in ticks
            for i in expect_links
            if counter[(i, k)] == 0
            and (not decided or decides_at(k, i, every))
            and (topology is None or i < 0 or topology.present(i, k))
        )
        s.duplicated[name] = sum(1 for v in counter.values() if v > 1)


def extra_copies(log: RunLog) -> dict[str, int]:
    """Per message type, the copies recorded beyond the first of the same payload on the same key."""
    copies: Counter = Counter((type(m).__name__, key, m.encode()) for key, _, m in log.messages)
    out: dict[str, int] = {}
    for (name, _, _), n in copies.items():
        if n > 1:
            out[name] = out.get(name, 0) + n - 1
    return out


def _tally_certificate(s: Summary, d: Decision, log: RunLog, system, verts: dict) -> None:
    """Count one decision's certificate, and re-check its LMI at the recorded vertices (the system's weights)."""
    msg = d.certificate
    if msg is None:
        return
    s.certificates += 1
    s.step_times.append(d.step_time)
    if msg.fallback:
        s.fallbacks += 1
    if msg.status in CERTIFIED_STATUSES and d.link >= 0:
        a = system.agents[d.link]
        v = _vertices(verts, log, d.link, d.k)
        # a certificate for other neighbours than the system in force has (plug and play) is not about it: failed
        w = recheck(msg, v, a.M, a.R, a.u_max) if _fits(msg, v) else float("-inf")
    elif msg.status == "optimal":
        if "whole" not in verts:
            verts["whole"] = whole_vertices_of(log)
        if verts["whole"] is None:  # too many vertices to have been recorded
            s.certificates_unchecked += 1
            return
        w = recheck_central(msg, verts["whole"], *system.weights(), system.u_max_vector())
    else:
        return
    s.worst_recheck = min(s.worst_recheck, w)
    s.certificates_ok += w >= -RECHECK_TOL


def _vertices(verts: dict, log: RunLog, i: int, k: int) -> tuple[AgentModel, ...]:
    """Agent ``i``'s vertices at tick ``k``: from the recording's metadata, or under plug and play those of the
    system in force at ``k`` (:class:`~rdlmpc.launch.replug_replay.ReplayTopology`)."""
    if verts.get("topology") is not None:
        return verts["topology"].vertices(i, k)
    if i not in verts:
        verts[i] = vertices_of(log, i)
    return verts[i]


def _fits(c, vertices: tuple[AgentModel, ...]) -> bool:
    """Whether ``c``'s gains have the shapes of the model ``vertices`` (its neighbours' columns in ``K``)."""
    return np.shape(c.K)[1:] == vertices[0].D.shape[1:] and np.shape(c.Q) == vertices[0].A.shape


def _check_applied(
    s: Summary, log: RunLog, system, certs: list[Decision], x_by_k: dict, verts: dict, horizon: int
) -> None:
    """The inside-set and interaction-bound counts of :class:`Summary` (RD-LMPC; the applied inputs:
    :func:`count_applied`)."""
    slices = system.state_slices
    for d in certs:
        c = d.certificate
        if c is None or c.status == "none" or d.link >= system.n_agents:
            continue  # no gains: u = 0 is not certified, nor is any set
        x = x_by_k.get(d.k)
        n_i = system.agents[d.link].n_x
        if np.shape(c.Q) != (n_i, n_i):
            continue
        if x is None or x.shape != (system.n_states,):
            continue
        Qi = np.linalg.inv(np.array(c.Q))
        xi = x[slices[d.link]]
        v = float(xi @ Qi @ xi)
        s.inside_total += 1
        s.inside += v <= 1.0 + INSIDE_TOL
        s.worst_inside = max(s.worst_inside, v)
        if c.status in CERTIFIED_STATUSES and c.x_hat.shape == (n_i,) and c.error_shape.shape == (n_i, n_i):
            tally_containment(s, c, xi, RECHECK_TOL)
        nbs = _vertices(verts, log, d.link, d.k)[0].neighbours

        def zz(k: int) -> float | None:
            xk = x_by_k.get(k)
            if xk is None or xk.shape != (system.n_states,):
                return None
            return float(sum(xk[slices[j]] @ xk[slices[j]] for j in nbs))

        s.bound_total += 1
        s.bound_held += zz(d.k) <= c.beta
        ahead = [zz(d.k + n) for n in range(horizon + 1)]
        s.bound_held_horizon += all(v2 <= c.beta for v2 in ahead if v2 is not None)


def _state_norms(s: Summary, x_by_k: dict[int, np.ndarray], system) -> None:
    """``||x(0)||`` and ``max_k ||x(k)||`` of the recorded true state (the config's ``x(0)`` if none is recorded)."""
    norms = [float(np.linalg.norm(x_by_k[k])) for k in sorted(x_by_k)]
    s.x0_norm = norms[0] if norms else float(np.linalg.norm(system.x0_vector()))
    s.peak_norm = max(norms, default=0.0)


def count_applied(s: Summary, log: RunLog, system, method, verts: dict, ds: Decisions | None = None) -> None:
    """Every input the plant applied (each link at each tick its ``PlantStats`` records), certified or why not
    (:func:`~rdlmpc.agents.verdict.input_counted`, the reference loop's rule): a certified method only. The
    first ``PlantStats`` of a tick and the first certificate of a (link, tick) count, as for the nodes.

    Not certified: an input the plant took from elsewhere than the link's decision for the tick (``scheduled``,
    ``planned``, ``held``, ``zeroed``), a decision without its certificate in the file (``missing``), a
    certificate without a solution of eq. 20 (``no solution``), and (*) failing its re-check at the input
    the plant applied (``check failed``, RD-LMPC), or a C-MPC certificate that is not certified. ``ds``: the
    decisions of ``log`` (:func:`~rdlmpc.launch.inforce.decisions`) when already joined.
    """
    if not method.certified:
        return
    stats: dict[int, PlantStats] = {}
    for _, _, m in log.of_type(PlantStats):
        stats.setdefault(m.k, m)
    joined = (ds or decisions(log, method.centralized)).by_tick
    certs = {key: d.certificate for key, d in joined.items() if d.certificate is not None}
    for k in sorted(stats):
        st = stats[k]
        policy = {i: name for name in ("scheduled", "planned", "held", "zeroed") for i in getattr(st, name)}
        for i in range(system.n_agents):
            if verts.get("topology") is not None and not verts["topology"].present(i, k):
                continue  # absent (plug and play): no input
            s.inputs_applied += 1
            if i in policy:
                why = policy[i]
            else:
                c = certs.get((-1 if method.centralized else i, k))
                why = input_counted(
                    c.status if c else None,
                    c.applied if c else "",
                    c is not None and _input_ok(s, log, system, c, st, i, verts, method.centralized),
                    method.centralized,
                )
                if not why:
                    s.inputs_certified += 1
                    s.applied[c.applied] = s.applied.get(c.applied, 0) + 1
            if why:
                s.uncertified[why] = s.uncertified.get(why, 0) + 1


def _input_ok(
    s: Summary, log: RunLog, system, c: LMICertificate, st: PlantStats, i: int, verts: dict, centralized: bool = False
) -> bool:
    """(*) re-checked at the input the plant applied to link ``i`` (RD-LMPC; C-MPC: not asked, True)."""
    if centralized:
        return True
    a = system.agents[i]
    if (
        c.status == "none"
        or c.applied not in ("qp", "law")
        or c.x_hat.shape != (a.n_x,)
        or not np.all(np.isfinite(c.x_hat))
        or np.shape(c.Q) != (a.n_x, a.n_x)
    ):
        return False
    u = np.asarray(st.u_applied)[system.input_slices[i]] if st.u_applied.shape == (system.n_inputs,) else None
    if u is None or u.shape != (a.n_u,):
        return False
    v = _vertices(verts, log, i, st.k)
    if not _fits(c, v):
        return False
    margin, scale = recheck_input(c, u, v, a.M, a.R)
    s.worst_margin = min(s.worst_margin, margin / max(scale, 1e-300))
    return bool(margin >= -MARGIN_TOL * scale)


def _count_log(s: Summary, msg: NodeLog) -> None:
    if msg.dropped:  # the sender's summary of what it did not forward, not a record of its own
        s.node_logs_dropped += msg.dropped
        return
    level = "critical" if msg.level >= logging.CRITICAL else "error" if msg.level >= logging.ERROR else "warning"
    s.node_logs[level] = s.node_logs.get(level, 0) + 1
    s.node_logs_by_node[msg.node] = s.node_logs_by_node.get(msg.node, 0) + 1
