"""``rdlmpc run``: a launch described (:func:`describe`), then supervised (:func:`launch`).

The launcher opens the run's Zenoh router in-process (``tcp/127.0.0.1:<free port>``,
scouting off) unless ``--connect`` names an existing one, spawns the plant, one agent per
link (or the central controller) and the recorder as separate OS processes, waits for every
liveliness token, shows progress from the plant's stats, and stops everything on SIGINT
(SIGINT, then SIGTERM, then SIGKILL). At the end it prints the cost table read back from the
MCAP file. The exit code says whether the run completed.

Faults (``docs/reliability.md``): the recorder is started first and the others only once its
liveliness token is up, so nothing published by a node is missed by the recording. Every node
is watched (:class:`~rdlmpc.protocol.transport.PeerMonitor`: liveliness token and heartbeat); a
node going down or coming back is reported and published as a ``RunEvent`` of node
``launcher`` (``liveliness_lost``, ``heartbeat_stale``, ``up``), which the recorder logs. Agents
are restarted when they die (``ProcessSpec(restart=True)``, at most :data:`AGENT_RESTARTS`
times); a restart is reported (``restarted``) and does not fail the run. The plant, the central
controller and the recorder are not restarted: their death ends the run.

``agents_per_process`` K > 1 (``rdlmpc run --agents-per-process K``, opt-in) starts the agents K to
a process (:func:`agent_groups`, :mod:`~rdlmpc.agents.host`): each agent keeps its own session,
credentials, token and loop; a host process is restarted as a whole (all its agents rejoin).
"""

from __future__ import annotations

import json
import os
import queue
import secrets
import sys
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable
from pathlib import Path

import zenoh

from ..agents.node import NICENESS_ENV, REALTIME_NICENESS
from ..plant.system import ConfigError
from ..protocol.config import RunConfig
from ..protocol.keys import alive_all, events_key, plant_key
from ..protocol.mcaplog import recorded_count
from ..protocol.messages import PlantStats, RunEvent
from .admission import admit, preflight
from ..protocol.problemcache import DiskProblemCache, cache_dir, precompile
from .progress import Progress
from .provenance import PROVENANCE_ENV, provenance
from ..protocol.nodes import CENTRAL, PLANT, RECORDER, agent_node, controllers, run_nodes
from ..protocol.security import LAUNCHER, MONITOR, RunSecurity, process_env, write_private
from .supervisor import ProcessSpec, Supervisor, shutdown_signals
from ..protocol.transport import ROUTER_LOST_AFTER, PeerChange, PeerMonitor
from ..protocol.zenohcfg import EmbeddedRouter, LivelinessWatcher, client_config

#: Automatic restarts of one agent within a run.
AGENT_RESTARTS = 3


def new_run_id() -> str:
    """A fresh run namespace: time plus randomness, so two runs on one machine never collide."""
    return time.strftime("r%Y%m%d%H%M%S") + secrets.token_hex(3)


@dataclass(frozen=True)
class LaunchPlan:
    """Everything :func:`launch` starts, decided up front (pure: no process is started here)."""

    run: str
    config_path: Path
    out: Path
    run_dir: Path
    processes: tuple[ProcessSpec, ...]
    expected: frozenset[str]
    #: the nodes each process runs, by process name, for the hosts of several agents (others: their name)
    hosted: dict[str, tuple[str, ...]] = field(default_factory=dict)


def agent_groups(n_agents: int, per_process: int) -> list[tuple[int, ...]]:
    """The links of each agent process: consecutive links, ``per_process`` a process, the last one
    holding what is left (``per_process`` >= 1; 1: one process per agent, the default layout)."""
    if per_process < 1:
        raise ConfigError(f"--agents-per-process: expected K >= 1, got {per_process}")
    return [tuple(range(s, min(s + per_process, n_agents))) for s in range(0, n_agents, per_process)]


def host_name(links: tuple[int, ...]) -> str:
    """The process name of a host of the agents ``links`` (consecutive): ``agents-4-7``."""
    return f"agents-{links[0]}-{links[-1]}"


#: Thread pools of the numerical libraries, one thread per node process. Every node is
#: single-threaded by design (N processes already share the cores), and an idle OpenBLAS pool
#: spins, burning cores for nothing (measured in docs/performance.md, "Node processes").
SINGLE_THREADED = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def node_env() -> dict[str, str]:
    """:data:`SINGLE_THREADED`, except what the user set in the environment (theirs wins)."""
    return {k: v for k, v in SINGLE_THREADED.items() if k not in os.environ}


def node_argv(role: str, config_path: Path, run: str, connect: str, *extra: str,
              zenoh_config: str | None = None) -> list[str]:
    argv = [sys.executable, "-m", "rdlmpc.launch.cli", role, "--config", str(config_path), "--run", run,
            "--connect", connect, *extra]
    if zenoh_config:
        argv += ["--zenoh-config", zenoh_config]
    return argv


def run_dir_of(out: Path) -> Path:
    """Where a run's config, logs and (with the embedded router) credentials live: beside ``out``."""
    return out.with_suffix("").with_name(out.stem + ".logs")


def describe(cfg: RunConfig, out: Path, endpoint: str, *, run: str | None = None,
             zenoh_config: str | None = None, restart_agents: bool = True,
             security: RunSecurity | None = None, mode: str = "external",
             node_files: dict[str, str] | None = None, origin: dict[str, str] | None = None,
             live: tuple[str, int] | None = None, agents_per_process: int = 1) -> LaunchPlan:
    """The processes of one run: plant, recorder, and the agents or the central controller.

    ``live``: ``(host, port)`` of the live view (:mod:`~rdlmpc.launch.live`), one more process, logged
    in as the read-only ``monitor`` user; not required (its end does not end the run) and not
    among the expected nodes (it has no liveliness token: the monitor may not declare one).
    Without it nothing of the live view is started (nor imported).

    With ``security`` each process gets its own credentials in its environment; ``mode`` (what
    the recording's metadata says of the run's security) otherwise. ``node_files``: a Zenoh
    config per node (``--deploy``), instead of ``zenoh_config`` for all. ``origin``: the launcher's
    :func:`~rdlmpc.launch.provenance.provenance`, which the recorder writes into the metadata.
    ``agents_per_process``: K > 1 runs the agents K to a host process (:func:`agent_groups`), each
    host with every one of its agents' credentials and Zenoh configs.
    """
    def zc(name: str) -> str | None:
        return node_files[name] if node_files else zenoh_config

    run = run or new_run_id()
    run_dir = run_dir_of(out)
    config_path = run_dir / "config.json"
    base = node_env()
    if origin is not None:
        base[PROVENANCE_ENV] = json.dumps(origin)

    def env(name: str) -> dict[str, Any]:
        return process_env(security, (name,), base, mode)

    hosted: dict[str, tuple[str, ...]] = {}
    procs = [ProcessSpec(RECORDER, node_argv("record", config_path, run, endpoint, "--out", str(out),
                                             zenoh_config=zc(RECORDER)), **env(RECORDER)),
             ProcessSpec(PLANT, node_argv("plant", config_path, run, endpoint, zenoh_config=zc(PLANT)),
                         **env(PLANT))]
    if live is not None:
        host, port = live
        procs.append(ProcessSpec("live", node_argv("live", config_path, run, endpoint, "--host", host, "--port",
                                                   str(port), zenoh_config=zc(MONITOR)),
                                 **env(MONITOR), required=False))
    if cfg.run.method.centralized:
        procs.append(ProcessSpec(CENTRAL, node_argv("central", config_path, run, endpoint,
                                                    zenoh_config=zc(CENTRAL)), **env(CENTRAL)))
    elif agents_per_process == 1:
        procs += [ProcessSpec(agent_node(i), node_argv("agent", config_path, run, endpoint, "--link", str(i),
                                                       zenoh_config=zc(agent_node(i))),
                              restart=restart_agents, max_restarts=AGENT_RESTARTS, **env(agent_node(i)))
                  for i in range(cfg.n_agents)]
    else:
        for links in agent_groups(cfg.n_agents, agents_per_process):
            nodes = hosted[host_name(links)] = tuple(map(agent_node, links))
            procs.append(_host_spec(host_name(links), node_argv("agents", config_path, run, endpoint, "--links",
                                                                *map(str, links)), [zc(n) for n in nodes],
                                    restart_agents, **process_env(security, nodes, base, mode)))
    expected = frozenset(run_nodes(cfg))
    return LaunchPlan(run=run, config_path=config_path, out=out, run_dir=run_dir, processes=tuple(procs),
                      expected=expected, hosted=hosted)


def _host_spec(name: str, argv: list[str], zenoh_configs: list[str | None], restart: bool, *, env: dict[str, str],
               prepare: Callable[[], None] | None) -> ProcessSpec:
    """The process of a host of agents: ``argv`` with their Zenoh configs (each its own, ``--deploy``; or the
    one they share, given once), ``env`` with their credentials; restarted as a whole, like an agent."""
    files = [f for f in zenoh_configs if f]
    if files:
        argv = [*argv, "--zenoh-config", *(files if len(set(files)) > 1 else files[:1])]
    return ProcessSpec(name, argv, restart=restart, max_restarts=AGENT_RESTARTS, env=env, prepare=prepare)


@dataclass(frozen=True)
class Death:
    """A node whose end ended the run: its name and how it ended (``str``: ``"<node> (<how>)"``)."""

    node: str
    how: str

    def __str__(self) -> str:
        return f"{self.node} ({self.how})"


#: :attr:`LaunchResult.reason` of a run stopped by SIGINT or SIGTERM.
INTERRUPTED = "interrupted"


@dataclass
class LaunchResult:
    """What happened: completed or not, why, and where the recording is."""

    completed: bool
    run: str
    out: Path
    reason: str = ""
    ticks: int = 0
    deadline_misses: int = 0
    tick_walls: list[float] = field(default_factory=list)
    wall: float = 0.0
    died: list[Death] = field(default_factory=list)
    restarted: list[str] = field(default_factory=list)  #: "agent-1 (pid 123): killed by SIGKILL, restarted (1)"
    #: (seconds since launch, node, "liveliness_lost" | "heartbeat_stale" | "up")
    peer_events: list[tuple[float, str, str]] = field(default_factory=list)
    sent: int = 0  #: RunEvents the launcher published
    peak_rss_mb: dict[str, float] = field(default_factory=dict)  #: per process, sampled once a second
    ready_s: float = float("nan")  #: launch to every node's liveliness token

    @property
    def interrupted(self) -> bool:
        """Stopped by SIGINT or SIGTERM (the user's, or a supervisor's above the launcher)."""
        return self.reason == INTERRUPTED


def launch(cfg: RunConfig, out: Path, *, connect: str | None = None, zenoh_config: str | None = None,
           progress: bool = True, ready_timeout: float = 120.0, run: str | None = None,
           restart_agents: bool = True, insecure: bool = False,
           security: RunSecurity | None = None, port: int | None = None,
           deploy: Path | None = None, overwrite: bool = False, strict_realtime: bool = False,
           live: tuple[str, int] | None = None, agents_per_process: int = 1) -> LaunchResult:
    """Run ``cfg`` as separate processes over Zenoh, recording to ``out``.

    The embedded router (no ``connect``) authenticates every node with its own per-run
    credentials and applies the run's access-control list (:mod:`~rdlmpc.protocol.security`;
    ``security`` to choose them, e.g. in a test); ``insecure`` turns that off, loudly. ``port``:
    the embedded router's TCP port on 127.0.0.1 (default: a free one). ``deploy``: with
    ``connect``, the folder ``rdlmpc deploy`` wrote; each node (and the launcher) then logs in
    with its own ``<node>.json5`` from it, as the router's access-control list expects. An
    existing ``out`` is refused (ConfigError) unless ``overwrite``. A real-time run is admitted
    first (:mod:`~rdlmpc.launch.admission`): a warning if this machine cannot keep the period,
    a refusal (ConfigError) with ``strict_realtime``. ``live``: ``(host, port)`` of the
    live view (:func:`describe`). ``agents_per_process``: K agents to a process (:func:`describe`; 1, the
    default: one each).
    """
    check_agents_per_process(cfg, agents_per_process)
    if deploy is not None:
        node_files = deploy_files(cfg, deploy, connect, live=live is not None)  # checked before anything starts
        zenoh_config = None
    else:
        node_files = None
    preflight(cfg, DiskProblemCache(cache_dir()))  # refused before anything starts (admission.py)
    out = Path(out).resolve()
    lock = claim_out(out, overwrite=overwrite)  # held until this function returns: one run per --out at a time
    try:
        return _launch(cfg, out, connect=connect, zenoh_config=zenoh_config, progress=progress,
                       ready_timeout=ready_timeout, run=run, restart_agents=restart_agents, insecure=insecure,
                       security=security, port=port, node_files=node_files, strict_realtime=strict_realtime,
                       live=live, agents_per_process=agents_per_process)
    finally:
        lock.close()


def check_agents_per_process(cfg: RunConfig, k: int) -> None:
    """``--agents-per-process``: K >= 1, and 1 with C-MPC (one controller); a one-line ConfigError otherwise."""
    if k < 1:
        raise ConfigError(f"--agents-per-process: expected K >= 1, got {k}")
    if k > 1 and cfg.run.method.centralized:
        raise ConfigError(f"--agents-per-process: {cfg.run.method} has one controller process; give 1 (got {k})")


def claim_out(out: Path, *, overwrite: bool = False):
    """Check ``out`` can be written and take its lock (``<out>.lock``, an exclusive ``flock``).

    Raises ConfigError with one line when the place is not writable, ``out`` is a directory,
    another run holds the lock (two runs on one path would truncate each other's recording and
    share their logs), or ``out`` exists and ``overwrite`` is not set (the default
    ``runs/run.mcap`` was silently replaced by every run). The lock is taken before the
    existence check, so a run refused because another is writing says that, not "exists".
    The lock is released when the returned file is closed, or the process ends.
    """
    import fcntl

    if out.is_dir():
        raise ConfigError(f"--out: {out} is a directory; give a file path such as {out / 'run.mcap'}")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        lock = open(out.with_name(out.name + ".lock"), "a")
    except OSError as exc:
        raise ConfigError(f"--out: cannot write in {out.parent}: {exc.strerror or exc}") from None
    try:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.close()
        raise ConfigError(f"--out: another run is writing {out} now (it holds {out.name}.lock); "
                          "choose another path or wait for it") from None
    if out.exists() and not overwrite:
        lock.close()
        raise ConfigError(f"--out: {out} exists; give --overwrite to replace it, or another path")
    return lock


def deploy_files(cfg: RunConfig, deploy: Path, connect: str | None, *, live: bool = False) -> dict[str, str]:
    """Each node's (and the launcher's; with ``live`` the monitor's) Zenoh config in ``deploy``, checked:
    one line if any is missing."""
    if not connect:
        raise ConfigError("--deploy: only with --connect (the embedded router makes its own credentials)")
    deploy = Path(deploy)
    if not deploy.is_dir():
        raise ConfigError(f"--deploy: {deploy} is not a directory (write one with: rdlmpc deploy --out {deploy})")
    names = (*run_nodes(cfg), LAUNCHER, *((MONITOR,) if live else ()))
    files = {n: deploy / f"{n}.json5" for n in names}
    missing = sorted(n for n, f in files.items() if not f.is_file())
    if missing:
        raise ConfigError(f"--deploy: {deploy} has no {', '.join(f'{n}.json5' for n in missing)} "
                          f"(rdlmpc deploy writes one per node of the config it is given)")
    return {n: str(f.resolve()) for n, f in files.items()}


def _launch(cfg: RunConfig, out: Path, *, connect: str | None, zenoh_config: str | None, progress: bool,
            ready_timeout: float, run: str | None, restart_agents: bool, insecure: bool,
            security: RunSecurity | None, port: int | None, node_files: dict[str, str] | None,
            strict_realtime: bool = False, live: tuple[str, int] | None = None,
            agents_per_process: int = 1) -> LaunchResult:
    run = run or new_run_id()
    mode = "external" if connect else ("insecure" if insecure else "acl")
    security = None if mode != "acl" else security or RunSecurity.generate(run, cfg.n_agents,
                                                                            cfg.run.method.centralized, run_dir_of(out))
    if security is not None:
        security.write()
    if mode == "insecure":
        _say(True, "WARNING: --insecure: the run's router has no authentication and no access control; anybody "
                   "who reaches it can publish inputs, measurements and events into this run")
    router = None if connect else EmbeddedRouter(port, zenoh_config_file=zenoh_config,
                                                 extra=security.router_extra() if security else None).open()
    try:
        endpoint = connect or router.endpoint  # type: ignore[union-attr]
        plan = describe(cfg, out, endpoint, run=run, zenoh_config=zenoh_config, restart_agents=restart_agents,
                        security=security, mode=mode, node_files=node_files, origin=provenance(), live=live,
                        agents_per_process=agents_per_process)
        plan.run_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        write_private(plan.config_path, json.dumps(cfg.to_dict(), indent=1))  # the run's own files: 0600
        if live is not None:
            _say(progress, f"live view: ws://{live[0]}:{live[1]} (Foxglove: Open connection, Foxglove WebSocket; "
                           "layout: rdlmpc config layout)")
        # Fill the problem cache once here, so the N agents only load it (no cvxpy in them).
        problems = DiskProblemCache(cache_dir())
        if problems.directory is not None:
            n, dt = precompile(cfg, problems)
            if n:
                _say(progress, f"compiled {n} optimisation problem(s) in {dt:.1f} s into {problems.directory}")
        if cfg.run.mode == "realtime":
            adm = admit(cfg, problems if problems.directory is not None else None)
            if not adm.ok and strict_realtime:
                raise ConfigError(f"--strict-realtime: {adm.message()}")
            if not adm.ok:
                _say(True, f"WARNING: {adm.message()}")
                plan = yielding_controllers(plan, cfg)
            else:
                _say(progress, f"real time: about {adm.need_s * 1e3:.0f} ms of CPU per tick, of "
                               f"{adm.budget_s * 1e3:.0f} ms available on {adm.cores} core(s)")
        own = node_files[LAUNCHER] if node_files else zenoh_config
        session = router.session if router else zenoh.open(client_config([endpoint], zenoh_config_file=own))
        try:
            res = _supervise(cfg, plan, session, progress, ready_timeout,
                             router_watch=None if router else _router_watch(session))
        finally:
            if router is None:
                session.close()
    finally:
        if router is not None:
            router.close()
        if security is not None:  # the users file, and any credentials file a process did not take
            security.remove()
    return _check_recording(res, out, plan.run, cfg.scenario.n_ticks)


def yielding_controllers(plan: LaunchPlan, cfg: RunConfig) -> LaunchPlan:
    """``plan`` with every controller process told to lower its CPU priority (:data:`NICENESS_ENV`): a real-time
    run the machine cannot keep up with must slow its controllers, all alike, not the plant, which is
    the run's clock, nor the recorder (agents/node.py, ``REALTIME_NICENESS``)."""
    ours = set(controllers(cfg.n_agents, cfg.run.method.centralized))
    return replace(plan, processes=tuple(
        replace(p, env={**p.env, NICENESS_ENV: str(REALTIME_NICENESS)})
        if set(plan.hosted.get(p.name, (p.name,))) <= ours else p
        for p in plan.processes))


def _check_recording(res: LaunchResult, out: Path, run: str, T: int) -> LaunchResult:
    """A run is complete only if the recording holds every tick: the plant's stats as the file counts them."""
    if not res.completed:
        return res
    n = recorded_count(out, plant_key(run, "stats"))
    if n is None:
        res.completed, res.reason = False, f"the recording {out} was not closed (no summary)"
    elif n < T:
        res.completed, res.reason = False, f"the recording holds {n} of {T} ticks"
    return res


def _router_watch(session: zenoh.Session):
    """The (external) router's state: ``"ok"``, ``"gone"`` (no link now), ``"lost"`` (gone ``ROUTER_LOST_AFTER`` s)."""
    state = {"since": None}

    def watch() -> str:
        try:
            connected = bool(list(session.info.routers_zid()))
        except Exception:
            return "ok"
        if connected:
            state["since"] = None
            return "ok"
        state["since"] = state["since"] or time.monotonic()
        return "gone" if time.monotonic() - state["since"] < ROUTER_LOST_AFTER else "lost"

    return watch


#: The live view's process name (not a node of the run: no token, never waited for).
LIVE = "live"
#: Poll periods [s]: while waiting for the recorder's token (the run waits on it), and otherwise.
RECORDER_POLL = 0.02
POLL = 0.05
#: How often the children's resident memory is sampled [s].
RSS_PERIOD = 1.0
#: How long the recorder may take to finish recording once the plant is done (its token goes) [s].
RECORDER_FINISH = 15.0
#: How long it may then take to make the JSON views and close the file [s] (docs/performance.md); past
#: it the launcher's SIGINT ends the pass, the file closes without the rest (``rdlmpc views`` makes them).
RECORDER_VIEWS = 120.0


class _Feed:
    """What the launcher hears of the run: the plant's stats, and the recorder's ``failed`` event.

    Zenoh callbacks (``on_stats``, ``on_failure``) take a sample; anything undecodable is dropped
    (the recorder counts it; the launcher only follows the run)."""

    def __init__(self, run: str) -> None:
        self.run = run
        self.stats: list[PlantStats] = []
        self.failures: dict[str, str] = {}  # node -> what it said when it gave up

    def on_stats(self, sample) -> None:
        try:
            self.stats.append(PlantStats.decode(sample.payload.to_bytes(), run=self.run))
        except Exception:
            pass

    def on_failure(self, sample) -> None:
        try:
            ev = RunEvent.decode(sample.payload.to_bytes(), run=self.run)
        except Exception:
            return
        if ev.event == "failed" and ev.node == RECORDER:  # its own key: only the recorder may publish it
            self.failures.setdefault(ev.node, ev.detail)


@dataclass
class _Phases:
    """The launcher's phases of one run, in order: :meth:`start_recorder`, :meth:`start_the_others`,
    :meth:`wait_ready`, :meth:`run_ticks`, :meth:`let_recorder_finish`, :meth:`collect`.

    Each is a short poll on the supervisor, the liveliness watcher and the stop flag (duck-typed,
    so each phase is tested with stand-ins, without Zenoh or processes: ``tests/test_supervision.py``).
    """

    plan: LaunchPlan
    res: LaunchResult
    sup: Any  #: a Supervisor: start, poll, is_running, returncode, tail, shutdown, names, pid
    alive: Any  #: a LivelinessWatcher: .alive, .lost
    stop: Any  #: a ShutdownFlag: is_set(), wait(timeout)
    publish: Callable[[str, str], None]
    progress: bool
    ready_timeout: float
    t_start: float = field(default_factory=time.monotonic)

    def __post_init__(self) -> None:
        self.ready_deadline = self.t_start + self.ready_timeout

    def over(self) -> bool:
        """Something ended the run: a stop, a death, or a reason."""
        return self.stop.is_set() or bool(self.res.died) or bool(self.res.reason)

    def all_seen(self) -> bool:
        """Every node's token seen, not seen at the same poll: a 0.5 s run can start (the plant saw
        them all), finish and take its tokens away between two polls here."""
        return self.plan.expected <= (self.alive.alive | set(self.alive.lost))

    def _wait(self, done: Callable[[], bool], period: float) -> None:
        """Poll until ``done()``, a death (collected and published), the ready deadline, or a stop."""
        while not self.stop.is_set() and not done():
            if _dead(self.sup, self.res, self.publish) or time.monotonic() > self.ready_deadline:
                return
            self.stop.wait(period)

    def start_recorder(self) -> None:
        """The recorder first: once its token is up, everything the others publish is recorded. The
        live view with it (not waited for: it has no token), so a viewer can connect before the run."""
        for p in self.plan.processes:
            if p.name in (RECORDER, LIVE):
                self.sup.start(p)
        if not any(p.name == RECORDER for p in self.plan.processes):
            return
        self._wait(lambda: RECORDER in self.alive.alive, RECORDER_POLL)
        if RECORDER not in self.alive.alive and not self.res.died and not self.stop.is_set():
            self.res.reason = f"recorder not ready after {self.ready_timeout:.0f} s"

    def start_the_others(self) -> None:
        if self.over():
            return
        for p in self.plan.processes:
            if p.name not in (RECORDER, LIVE):
                self.sup.start(p)

    def wait_ready(self) -> None:
        if not self.over():
            self._wait(self.all_seen, POLL)
        if self.all_seen():
            self.res.ready_s = time.monotonic() - self.t_start
            _say(self.progress, f"all {len(self.plan.expected)} nodes ready in {self.res.ready_s:.1f} s")

    def run_ticks(self, stats: list[PlantStats], T: int, changes: "queue.Queue[PeerChange]",
                  router_watch: Callable[[], str] | None, bar: Progress) -> None:
        """Follow the run until every tick ran, the plant exits, a node dies, the router is lost,
        the nodes are not ready in time, or a stop."""
        last_rss, was_ready = 0.0, False
        while not self.over():
            if self._ended(stats, T, router_watch):
                return
            _peer_changes(changes, self.res, self.publish, self.progress, self.t_start)
            was_ready = was_ready or self.all_seen()
            if not was_ready and time.monotonic() > self.ready_deadline:
                self.res.reason = (f"nodes not ready after {self.ready_timeout:.0f} s: "
                                   f"{sorted(self.plan.expected - self.alive.alive)}")
                return
            if time.monotonic() - last_rss > RSS_PERIOD:
                last_rss = time.monotonic()
                _sample_rss(self.sup, self.res.peak_rss_mb)
            if stats:
                bar.update(len(stats), f"deadline misses {stats[-1].deadline_misses_total}")
            self.stop.wait(POLL)

    def _ended(self, stats: list[PlantStats], T: int, router_watch: Callable[[], str] | None) -> bool:
        if len(stats) >= T:
            return True  # every tick ran: what follows is the normal shutdown
        router = "ok" if router_watch is None else router_watch()
        if router == "lost":
            self.res.reason = "lost the router (--connect): the run cannot go on without it"
            _say(True, f"rdlmpc: {self.res.reason}")
            return True
        if router == "gone":
            return False  # nodes ending now end because of it (they stop themselves): wait for the verdict
        if not self.sup.is_running(PLANT):
            rc = self.sup.returncode(PLANT)
            if rc != 0:
                self.res.died.append(Death(PLANT, str(rc)))
            return True
        return _dead(self.sup, self.res, self.publish)

    def let_recorder_finish(self) -> None:
        """The plant is done (or something failed): let the recorder finish the file by itself, first the
        recording (:data:`RECORDER_FINISH`), then, once its token is gone, the views (:data:`RECORDER_VIEWS`)."""
        end, views = time.monotonic() + RECORDER_FINISH, False
        while self.sup.is_running(RECORDER) and time.monotonic() < end and not self.stop.is_set() \
                and not self.res.died:
            if not views and RECORDER not in self.alive.alive:  # recording done, session closed: the views
                end, views = time.monotonic() + RECORDER_VIEWS, True
            self.stop.wait(POLL)
        if self.stop.is_set():
            self.res.reason = INTERRUPTED

    def collect(self, reports: dict) -> None:
        """The deaths the shutdown found, each with the end of its log."""
        optional = {p.name for p in self.plan.processes if not p.required}
        self.res.died.extend(deaths_at_shutdown(reports, optional, self.res.died))
        for d in self.res.died:
            _say(True, f"--- {d}; last lines of its log:\n{self.sup.tail(d.node, 20)}")


def deaths_at_shutdown(reports: dict, optional: set[str], died: list[Death]) -> list[Death]:
    """The children that had failed by themselves before the shutdown (not those it had to signal),
    but the optional ones (the live view: how it ended is in its log, not the run's verdict) and
    those already reported."""
    known = {d.node for d in died}
    return [Death(name, rep.describe()) for name, rep in reports.items()
            if name not in optional and name not in known
            and rep.returncode not in (0, None) and rep.signal_needed is None]


def verdict(res: LaunchResult, stats: list[PlantStats], T: int, failures: dict[str, str]) -> LaunchResult:
    """The run's figures and whether it completed: every tick, no death, no reason; else why not."""
    res.ticks = len(stats)
    res.deadline_misses = stats[-1].deadline_misses_total if stats else 0
    res.tick_walls = [s.tick_wall for s in stats]
    res.completed = res.ticks == T and not res.died and not res.reason
    if not res.completed and not res.reason and RECORDER in failures:
        res.reason = f"the recorder stopped the run: {failures[RECORDER]}"
    if not res.completed and not res.reason:
        res.reason = "a node died: " + ", ".join(map(str, res.died)) if res.died else f"only {res.ticks} of {T} ticks ran"
    return res


def _supervise(cfg: RunConfig, plan: LaunchPlan, session: zenoh.Session, progress: bool,
               ready_timeout: float, router_watch=None) -> LaunchResult:
    """Start the run's processes and follow it to its end, in the phases of :class:`_Phases`."""
    T = cfg.scenario.n_ticks
    res = LaunchResult(completed=False, run=plan.run, out=plan.out)
    feed = _Feed(plan.run)
    subs = [session.declare_subscriber(plant_key(plan.run, "stats"), feed.on_stats),
            session.declare_subscriber(events_key(plan.run, RECORDER), feed.on_failure)]
    events_pub = session.declare_publisher(events_key(plan.run, LAUNCHER))
    changes: queue.Queue[PeerChange] = queue.Queue()

    def publish(event: str, detail: str) -> None:
        ev = RunEvent(run=plan.run, k=len(feed.stats), node=LAUNCHER, event=event, detail=detail)
        events_pub.put(ev.encode())
        res.sent += 1

    try:
        with shutdown_signals(raise_on_repeat=False) as stop, \
                LivelinessWatcher(session, alive_all(plan.run)) as alive, \
                PeerMonitor(session, plan.run, plan.expected, changes.put), \
                Supervisor(run_dir=plan.run_dir) as sup:
            ph = _Phases(plan, res, sup, alive, stop, publish, progress, ready_timeout)
            _say(progress, f"run {plan.run}: {cfg.run.method}, {cfg.system_spec.name} of {cfg.n_agents} agents, "
                           f"{T} ticks, {cfg.run.mode}; logs in {plan.run_dir}")
            ph.start_recorder()
            ph.start_the_others()
            ph.wait_ready()
            bar = Progress(T, "tick", enabled=progress)
            ph.run_ticks(feed.stats, T, changes, router_watch, bar)
            ph.let_recorder_finish()
            if len(feed.stats) < T:
                _peer_changes(changes, res, publish, progress, ph.t_start)
            reports = sup.shutdown()
            if feed.stats:
                bar.update(len(feed.stats), f"deadline misses {feed.stats[-1].deadline_misses_total}")
            bar.close()
            ph.collect(reports)
    finally:
        for s in subs:
            s.undeclare()
        events_pub.undeclare()
    res.wall = time.monotonic() - ph.t_start
    return verdict(res, feed.stats, T, feed.failures)


def _dead(sup: Supervisor, res: LaunchResult, publish=lambda event, detail: None) -> bool:
    """Collect exits; a restarted agent is reported, anything else that failed ends the run."""
    for ev in sup.poll():
        if not ev.failed:
            continue
        if not ev.required:  # the live view: a viewer's trouble never ends the run
            _say(True, f"{ev.describe()}; the run goes on without it; last lines of its log:\n{sup.tail(ev.name, 5)}")
            continue
        if ev.restarted:
            res.restarted.append(ev.describe())
            publish("restarted", ev.describe())
            _say(True, f"{ev.describe()}")
        else:
            res.died.append(Death(ev.name, ev.describe()))
            publish("died", ev.describe())
    return bool(res.died)


def _peer_changes(changes: "queue.Queue[PeerChange]", res: LaunchResult, publish, progress: bool,
                  t_start: float) -> None:
    while True:
        try:
            ch = changes.get_nowait()
        except queue.Empty:
            return
        event = "up" if ch.up else ch.why
        res.peer_events.append((time.monotonic() - t_start, ch.node, event))
        publish(event, ch.node)
        _say(progress or not ch.up, f"{ch.node}: {event}")


def _sample_rss(sup: Supervisor, peak: dict[str, float]) -> None:
    """Resident memory of every running child (Linux ``/proc``), keeping each one's maximum."""
    for name in sup.names:
        try:
            if not sup.is_running(name):
                continue
            with open(f"/proc/{sup.pid(name)}/status") as f:
                kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
        except (OSError, StopIteration, KeyError, ValueError):
            continue  # exited in between, or not Linux
        peak[name] = max(peak.get(name, 0.0), kb / 1024.0)


def _say(on: bool, text: str) -> None:
    if on:
        print(text, file=sys.stderr, flush=True)


__all__ = ["Death", "LaunchPlan", "LaunchResult", "describe", "launch", "new_run_id"]
