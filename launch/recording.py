"""A recording read once, as arrays: one :func:`~rdlmpc.protocol.mcapread.read_run` gives a
:class:`~rdlmpc.protocol.mcapread.RunLog`, and everything here is made from that one object.

:func:`recording_of` (:func:`load` from a path) gives the run as arrays with a time vector (what
``--export``, ``--plot`` and notebooks use); :func:`trajectory_of` (:func:`load_trajectory`) the same
ticks as the reference loop's :class:`~rdlmpc.agents.reference.Trajectory`; :func:`states_and_inputs`
(:func:`trajectories`) the true states and applied inputs of every tick the file holds, complete or
not (what the comparison and the fault tests measure). :func:`config_of` is the run's config as the
recorder wrote it.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from ..protocol.config import RunConfig, from_dict
from ..protocol.mcapcheck import DAMAGED, DamagedRecording
from ..protocol.mcapread import RunLog, read_run
from ..protocol.messages import Control, Estimate, Measurement, PlantStats, PlantTruth
from ..protocol.nodes import CENTRAL
from .inforce import decisions
from .replug_replay import ReplayTopology


def config_of(log: RunLog) -> tuple[str, RunConfig]:
    """The recorded run's id and config (its ``rdlmpc.config`` metadata); ValueError if it has none."""
    meta = log.metadata.get("rdlmpc.config")
    if not meta:
        raise ValueError(
            "not an rdlmpc recording: no rdlmpc.config metadata"
            + (
                f" (the file is cut short, {log.lost_bytes} bytes unreadable: its recorder was killed "
                "before it wrote the metadata)"
                if log.truncated
                else ""
            )
        )
    return meta.get("run", ""), from_dict(json.loads(meta["json"]))


def states_and_inputs(log: RunLog) -> tuple[RunConfig, np.ndarray, np.ndarray]:
    """True states ``(T, n_states)`` and applied inputs ``(T, n_inputs)`` of every tick ``log`` holds both of."""
    _, cfg = config_of(log)
    xs = {m.k: np.array(m.x) for _, _, m in log.of_type(PlantTruth)}
    us = {m.k: np.array(m.u_applied) for _, _, m in log.of_type(PlantStats)}
    ks = sorted(set(xs) & set(us))
    return cfg, np.array([xs[k] for k in ks]), np.array([us[k] for k in ks])


def trajectories(path: str | os.PathLike) -> tuple[RunConfig, np.ndarray, np.ndarray]:
    """:func:`states_and_inputs` of the recording at ``path``."""
    return states_and_inputs(read_run(path))


def trajectory_of(log: RunLog, cfg: RunConfig | None = None):
    """The recorded run as the reference loop's :class:`~rdlmpc.agents.reference.Trajectory` (for notebooks).

    ``t`` [s], true ``x`` and the measurements from ``PlantTruth`` / ``Measurement``, applied ``u``
    from ``PlantStats``, over the ticks the file holds completely; the certificates are not
    loaded (``solve_time`` holds each agent's step time from its ``Control``). ``cfg``: the
    recording's own (:func:`config_of`) unless given. :func:`recording_of` gives these and the
    estimates and certificates as arrays.
    """
    from ..agents.reference import Trajectory

    cfg = cfg if cfg is not None else config_of(log)[1]
    system = cfg.system_spec
    xs, ws = {}, {}
    for _, _, m in log.of_type(PlantTruth):
        xs[m.k], ws[m.k] = np.array(m.x), np.array(m.weights)
    us = {m.k: np.array(m.u_applied) for _, _, m in log.of_type(PlantStats)}
    ys: dict[int, dict[int, np.ndarray]] = defaultdict(dict)
    steps: dict[int, dict[int, float]] = defaultdict(dict)
    for _, _, m in log.of_type(Measurement):
        ys[m.k].setdefault(m.link, np.array(m.y))
    for _, _, m in log.of_type(Control):
        steps[m.k].setdefault(m.link, m.step_time)
    N = system.n_agents
    topo = ReplayTopology.of(cfg, log)  # plug and play: an absent agent has no measurement (NaN in y)
    ks = [k for k in sorted(set(xs) & set(us)) if len(ys[k]) == (N if topo is None else len(topo.at(k).present))]
    ks = ks[: next((n for n, k in enumerate(ks) if k != n), len(ks))]  # the complete prefix 0..T-1
    T = len(ks)
    x = np.array([xs[k] for k in ks] + ([xs[T]] if T in xs else []))
    if x.shape[0] == T:  # no state after the last input recorded: the trajectory ends at x(T-1)
        ks, T = ks[:-1], T - 1
    y = np.array([np.concatenate([ys[k].get(i, np.full(system.agents[i].n_y, np.nan)) for i in range(N)]) for k in ks])
    return Trajectory(
        system=system,
        t=np.arange(T + 1) * cfg.run.Ts,
        x=x[: T + 1].reshape(T + 1, system.n_states),
        u=np.array([us[k] for k in ks]).reshape(T, system.n_inputs),
        weights=np.array([ws[k] for k in ks]).reshape(T, system.n_weights),
        y=y.reshape(T, system.n_outputs),
        certificates=[],
        solve_time=np.array([[steps[k].get(i, np.nan) for i in range(N)] for k in ks]).reshape(T, N),
    )


def load_trajectory(path: str | os.PathLike):
    """:func:`trajectory_of` the recording at ``path``. Raises ValueError for a file that is not an rdlmpc
    recording."""
    return trajectory_of(read_run(path))


@dataclass
class Recording:
    """A recorded run as arrays over its complete ticks ``k = 0..T-1`` (what :func:`load` returns).

    ``t`` ``(T + 1,)`` [s] and the true state ``x`` ``(T + 1, n_states)`` include the state after the
    last input; everything else is per tick ``(T, ...)``. Stacked columns follow the system
    (``system.state_slices[i]`` and friends); a value that is not in the file is NaN.
    """

    config: RunConfig
    run: str
    t: np.ndarray  #: (T + 1,) simulated time [s]
    x: np.ndarray  #: (T + 1, n_states) true state (``plant/truth``)
    u: np.ndarray  #: (T, n_inputs) applied input (``plant/stats``), saturated to ``|u| <= u_max``
    y: np.ndarray  #: (T, n_outputs) measurements
    weights: np.ndarray  #: (T, n_weights) true uncertainty weights lambda_i(k) over each agent's vertices
    x_hat: np.ndarray  #: (T, n_states) each agent's prior estimate x_i(k|k-1) (``link/<i>/estimate``)
    #: Certificate owners: the agents' names, or ``("central",)`` for C-MPC; none for D-MPC and L1.
    certifiers: tuple[str, ...]
    gamma: np.ndarray  #: (T, len(certifiers)) LMI objective gamma(k) (an upper bound on the cost-to-go)
    #: (T, len(certifiers)) Lyapunov function ``V(k) = gamma x' Q^-1 x`` at the true state and that tick's certificate
    V: np.ndarray
    fallback: np.ndarray  #: (T, len(certifiers)) the certificate's controller fell back to the last certified gains
    u_max: np.ndarray  #: (n_inputs,) the input bounds
    deadline_misses: np.ndarray  #: (T,) deadline misses so far, as the plant counts them
    tick_wall: np.ndarray  #: (T,) wall time of each tick [s]
    step_time: np.ndarray  #: (T, N) wall time of each agent's step [s] (C-MPC: the whole step in every column)

    @property
    def system(self):
        return self.config.system_spec

    @property
    def T(self) -> int:
        return len(self.u)

    def cost(self) -> float:
        """The run's cost ``J = sum_k sum_i (x_i' M_i x_i + u_i' R_i u_i)`` on the true state, as
        :meth:`~rdlmpc.agents.reference.Trajectory.cost` computes it."""
        return float(self.system.stage_costs(self.x[:-1], self.u).sum())


def recording_of(log: RunLog) -> Recording:
    """The recorded run ``log`` as arrays with a time vector: states, estimates, inputs, certificates.

    Raises ValueError (ProtocolError) for a log that is not of an rdlmpc recording.
    """
    run, cfg = config_of(log)
    tr = trajectory_of(log, cfg)
    system = cfg.system_spec
    T, N = len(tr.u), system.n_agents
    central = cfg.run.method.centralized
    certified = cfg.run.method.certified
    certifiers = (CENTRAL,) if central else tuple(a.name for a in system.agents) if certified else ()
    x_hat = np.full((T, system.n_states), np.nan)
    gamma = np.full((T, len(certifiers)), np.nan)
    V = np.full((T, len(certifiers)), np.nan)
    fallback = np.zeros((T, len(certifiers)), dtype=bool)
    for _, _, m in log.of_type(Estimate):
        if m.k < T and 0 <= m.link < N and m.x_prior.shape == (system.agents[m.link].n_x,):
            x_hat[m.k, system.state_slices[m.link]] = m.x_prior
    for d in decisions(log, central).by_tick.values() if certifiers else ():
        m = d.certificate
        col = 0 if central else d.link
        if m is None or not (d.k < T and 0 <= col < len(certifiers)) or (d.link == -1) != central:
            continue
        gamma[d.k, col] = m.gamma
        fallback[d.k, col] = m.fallback
        xi = tr.x[d.k] if central else tr.x[d.k, system.state_slices[d.link]]
        Q = np.asarray(m.Q, dtype=float)
        if Q.shape == (xi.size, xi.size) and np.all(np.isfinite(Q)) and np.isfinite(m.gamma):
            try:
                V[d.k, col] = m.gamma * float(xi @ np.linalg.solve(Q, xi))
            except np.linalg.LinAlgError:
                pass  # a singular Q certifies nothing: V stays NaN
    stats = {m.k: m for _, _, m in log.of_type(PlantStats)}
    misses = np.array([stats[k].deadline_misses_total for k in range(T)], dtype=int)
    walls = np.array([stats[k].tick_wall for k in range(T)], dtype=float)
    return Recording(
        config=cfg,
        run=run,
        t=tr.t,
        x=tr.x,
        u=tr.u,
        y=tr.y,
        weights=tr.weights,
        x_hat=x_hat,
        certifiers=certifiers,
        gamma=gamma,
        V=V,
        fallback=fallback,
        u_max=system.u_max_vector(),
        deadline_misses=misses,
        tick_wall=walls,
        step_time=tr.solve_time,
    )


def load(path: str | os.PathLike, *, allow_damaged: bool = False) -> Recording:
    """:func:`recording_of` the recording at ``path`` (for notebooks). Raises ValueError (ProtocolError)
    for a file that is not an rdlmpc recording, and DamagedRecording (a ValueError naming the damaged part,
    protocol/mcapcheck.py) for one whose CRCs do not match unless ``allow_damaged`` (then the damaged
    chunks' ticks are missing, as a truncated file's are)."""
    log = read_run(path)
    if log.integrity.status == DAMAGED and not allow_damaged:
        raise DamagedRecording(os.fspath(path), log.integrity)
    return recording_of(log)
