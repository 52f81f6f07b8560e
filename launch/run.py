"""``rdlmpc run``: a launch planned (:func:`~rdlmpc.launch.plan.describe`), then followed to its end
(:func:`~rdlmpc.launch.phases.supervise`), by :func:`launch`.

The launcher opens the run's Zenoh router in-process (``tcp/127.0.0.1:<free port>``,
scouting off) unless ``--connect`` names an existing one or ``--listen`` asks for the deployment's own
(``--deploy DIR``: ``DIR/router.json5``, on the address other machines reach), spawns the plant, one agent per
link (or the central controller) and the recorder as separate OS processes, waits for every
liveliness token, shows progress from the plant's stats, and stops everything on SIGINT
(SIGINT, then SIGTERM, then SIGKILL). At the end it prints the cost table read back from the
MCAP file. The exit code says whether the run completed.

Faults (``docs/reliability.md``): the recorder is started first and the others only once its
liveliness token is up, so nothing published by a node is missed by the recording. Every node
is watched (:class:`~rdlmpc.protocol.peers.PeerMonitor`: liveliness token and heartbeat); a
node going down or coming back is reported and published as a ``RunEvent`` of node
``launcher`` (``liveliness_lost``, ``heartbeat_stale``, ``up``), which the recorder logs. Agents
are restarted when they die (``ProcessSpec(restart=True)``, at most :data:`~rdlmpc.launch.plan.AGENT_RESTARTS`
times); a restart is reported (``restarted``) and does not fail the run. The plant, the central
controller and the recorder are not restarted: their death ends the run.

``agents_per_process`` K > 1 (``rdlmpc run --agents-per-process K``, opt-in) starts the agents K to
a process (:func:`~rdlmpc.launch.plan.agent_groups`, :mod:`~rdlmpc.agents.host`): each agent keeps its own session,
credentials, token and loop; a host process is restarted as a whole (all its agents rejoin).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import zenoh

from ..agents.node import NICENESS_ENV, REALTIME_NICENESS
from ..agents.pnpnode import needed as pnp_needed
from ..plant.validate import ConfigError
from ..protocol import hosting
from ..protocol.cachedir import cache_dir
from ..protocol.config import RunConfig
from ..protocol.keys import agent_node, plant_key
from ..protocol.mcapread import recorded_count
from ..protocol.problemcache import DiskProblemCache, precompile
from ..protocol.security import LAUNCHER, RunSecurity, write_private
from ..protocol.transport import ROUTER_LOST_AFTER
from ..protocol.zenohcfg import EmbeddedRouter, client_config
from .admission import admit, preflight
from .deploy import open_router, router_endpoint, router_files
from .fleet import Fleet
from .inputs import HOSTS_TIMEOUT
from .phases import LaunchResult, say, supervise
from .placement import HostSpec, check_placement, remote_processes
from .plan import (
    check_agents_per_process,
    deploy_files,
    describe,
    new_run_id,
    node_env,
    run_dir_of,
    yielding_controllers,
)
from .progress import CompileNotice
from .provenance import provenance
from .replug_socket import ChangeSocket, socket_path


def launch(
    cfg: RunConfig,
    out: Path,
    *,
    connect: str | None = None,
    listen: str | None = None,
    zenoh_config: str | None = None,
    progress: bool = True,
    ready_timeout: float = 120.0,
    run: str | None = None,
    restart_agents: bool = True,
    insecure: bool = False,
    security: RunSecurity | None = None,
    port: int | None = None,
    deploy: Path | None = None,
    overwrite: bool = False,
    strict_realtime: bool = False,
    live: tuple[str, int] | None = None,
    agents_per_process: int = 1,
    hosts: dict[str, HostSpec] | None = None,
    hosts_timeout: float = HOSTS_TIMEOUT,
    router_per_host: bool = False,
) -> LaunchResult:
    """Run ``cfg`` as separate processes over Zenoh, recording to ``out``.

    The embedded router (no ``connect``) authenticates every node with its own per-run
    credentials and applies the run's access-control list (:mod:`~rdlmpc.protocol.security`;
    ``security`` to choose them, e.g. in a test); ``insecure`` turns that off, loudly. ``port``:
    the embedded router's TCP port on 127.0.0.1 (default: a free one). ``deploy``: with
    ``connect``, the folder ``rdlmpc deploy`` wrote; each node (and the launcher) then logs in
    with its own ``<node>.json5`` from it, as the router's access-control list expects. ``listen``
    (instead of ``connect``, with ``deploy``): the deployment's router is opened here, listening there
    from ``deploy/router.json5``, and every node, the launcher's session too, connects to it as to
    ``connect`` (:func:`_routers`). An
    existing ``out`` is refused (ConfigError) unless ``overwrite``. A real-time run is admitted
    first (:mod:`~rdlmpc.launch.admission`): a warning if this machine cannot keep the period,
    a refusal (ConfigError) with ``strict_realtime``. ``live``: ``(host, port)`` of the
    live view (:func:`~rdlmpc.launch.plan.describe`). ``agents_per_process``: K agents to a process
    (:func:`~rdlmpc.launch.plan.describe`; 1, the
    default: one each). ``hosts``: the agents placed on other machines (:mod:`~rdlmpc.launch.placement`), whose
    ``rdlmpc host`` daemons must show up within ``hosts_timeout`` s (:mod:`~rdlmpc.launch.fleet`); needs
    ``deploy``, and ``listen`` or ``connect``. ``router_per_host``: each host opens a router of its own for the run
    (``rdlmpc deploy``'s ``hosts/<host>/router-<host>.json5``, sent to it), linked to the main router, and its
    agents connect to it (:meth:`~rdlmpc.launch.hostd.HostDaemon.prepare`).
    """
    check_agents_per_process(cfg, agents_per_process)
    connect = _routers(connect, listen, deploy, insecure, zenoh_config, hosts)
    if hosts:
        check_placement(cfg, hosts)
    routers = host_routers(deploy, hosts or {}) if router_per_host else {}
    if deploy is not None:
        node_files = deploy_files(cfg, deploy, connect, live=live is not None)  # checked before anything starts
        zenoh_config = None
    else:
        node_files = None
    # --listen: the deployment's router, in this process, opened first (an address in use or not this machine's
    # is said before the compile and leaves nothing behind); everybody, this launcher too, logs in to it as a client
    router_file = Path(deploy) / "router.json5" if listen and deploy else None
    deployed = open_router([listen], router_file) if listen and router_file else None
    try:
        if deployed is not None:
            say(progress, f"router listening on {listen} ({router_file})")
        return _claim_and_launch(
            cfg,
            out,
            connect=connect,
            zenoh_config=zenoh_config,
            progress=progress,
            ready_timeout=ready_timeout,
            run=run,
            restart_agents=restart_agents,
            insecure=insecure,
            security=security,
            port=port,
            node_files=node_files,
            overwrite=overwrite,
            strict_realtime=strict_realtime,
            live=live,
            agents_per_process=agents_per_process,
            hosts=hosts or {},
            hosts_timeout=hosts_timeout,
            routers=routers,
        )
    finally:
        if deployed is not None:
            deployed.close()


def _claim_and_launch(cfg: RunConfig, out: Path, *, overwrite: bool, progress: bool, **launch_options) -> LaunchResult:
    """``out`` claimed, the run admitted before anything starts (:func:`~rdlmpc.launch.admission.preflight`), then
    :func:`_launch` with ``launch_options``."""
    out = Path(out).resolve()
    lock_file = out.with_name(out.name + ".lock")
    had_lock = lock_file.exists()
    # --out first (held until this function returns: one run per --out at a time), so that a refused --out is
    # said before a first run's compile, which can take a while
    lock = claim_out(out, overwrite=overwrite)
    try:
        # refused before anything starts (admission.py); a first run of the system compiles its problems: said
        problems = CompileNotice(
            cache_dir(),
            f"{cfg.system_spec.name} ({cfg.n_agents} agents, {cfg.run.method})",
            lambda line: say(progress, line),
        )
        try:
            preflight(cfg, problems)
        except BaseException:
            if not had_lock:  # a refused run leaves nothing behind, not even the lock it took
                lock_file.unlink(missing_ok=True)
            raise
        return _launch(cfg, out, problems, progress=progress, **launch_options)
    finally:
        lock.close()


def _routers(
    connect: str | None,
    listen: str | None,
    deploy: Path | None,
    insecure: bool,
    zenoh_config: str | None,
    hosts: dict[str, HostSpec] | None,
) -> str | None:
    """The router every node connects to (None: the embedded one), with the bad combinations of ``--connect``,
    ``--listen``, ``--deploy`` and ``--hosts`` refused in one line each, before anything starts."""
    if listen is not None:
        if connect is not None:
            raise ConfigError(
                "--listen: not with --connect (--listen starts the deployment's router here, --connect uses "
                "one that runs elsewhere: give one of them)"
            )
        if deploy is None:
            raise ConfigError(
                "--listen: needs --deploy DIR (the router starts from DIR/router.json5: the deployment's users, "
                "access control and certificate)"
            )
        if insecure:
            raise ConfigError("--listen: not with --insecure (the deployment's router logs in every node)")
        if zenoh_config is not None:
            raise ConfigError(
                "--zenoh-config: not with --listen (the router's config is DIR/router.json5, each node's "
                "DIR/<node>.json5)"
            )
        connect = router_endpoint(deploy, listen)
    if hosts and (connect is None or deploy is None):
        raise ConfigError(
            "--hosts: needs --deploy DIR and a router the hosts reach: --listen ENDPOINT (the deployment's "
            "router, started here) or --connect ROUTER (rdlmpc router); the embedded one (127.0.0.1, "
            "per-run credentials) is not; docs/tutorials/many-machines.md"
        )
    return connect


def host_routers(deploy: Path | None, hosts: dict[str, HostSpec]) -> dict[str, tuple[str, str]]:
    """``--router-per-host``: each host's own router's files from the deployment (its config, its users), read
    before anything starts; a missing one is one line."""
    if not hosts or deploy is None:
        raise ConfigError("--router-per-host: needs --hosts (or --host) and --deploy DIR (the hosts' routers' files)")
    texts = {}
    for name, spec in hosts.items():
        folder = Path(deploy) / "hosts" / name
        try:
            conf, users = texts[name] = tuple((folder / f).read_text() for f in router_files(name))
        except OSError:
            raise ConfigError(
                f"--router-per-host: {folder} has no {' and '.join(router_files(name))} (deploy again with "
                f"--host {name}=...: it writes them)"
            ) from None
        admitted = [line.split(":", 1)[0] for line in users.split()]
        strangers = [agent_node(i) for i in spec.links if agent_node(i) not in admitted]
        if strangers:
            raise ConfigError(
                f"--router-per-host: host {name}'s router admits {', '.join(admitted)} (deploy --host {name}=...), "
                f"not {', '.join(strangers)}: deploy again with this placement"
            )
    return texts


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
        raise ConfigError(
            f"--out: another run is writing {out} now (it holds {out.name}.lock); choose another path or wait for it"
        ) from None
    if out.exists() and not overwrite:
        lock.close()
        raise ConfigError(f"--out: {out} exists; give --overwrite to replace it, or another path")
    return lock


def _launch(
    cfg: RunConfig,
    out: Path,
    problems: DiskProblemCache,
    *,
    connect: str | None,
    zenoh_config: str | None,
    progress: bool,
    ready_timeout: float,
    run: str | None,
    restart_agents: bool,
    insecure: bool,
    security: RunSecurity | None,
    port: int | None,
    node_files: dict[str, str] | None,
    strict_realtime: bool = False,
    live: tuple[str, int] | None = None,
    agents_per_process: int = 1,
    hosts: dict[str, HostSpec] | None = None,
    hosts_timeout: float = HOSTS_TIMEOUT,
    routers: dict[str, tuple[str, str]] | None = None,
) -> LaunchResult:
    """The launch in its order (security, router, plan, files, cache, admission, session, supervision): long, as
    each step takes what the one before made."""
    run = run or new_run_id()
    hosts = hosts or {}
    mode = "external" if connect else ("insecure" if insecure else "acl")
    security = (
        None
        if mode != "acl"
        else security or RunSecurity.generate(run, cfg.n_agents, cfg.run.method.centralized, run_dir_of(out))
    )
    if security is not None:
        security.write()
    if mode == "insecure":
        say(
            True,
            "WARNING: --insecure: the run's router has no authentication and no access control; anybody "
            "who reaches it can publish inputs, measurements and events into this run",
        )
    router = (
        None
        if connect
        else EmbeddedRouter(
            port, zenoh_config_file=zenoh_config, extra=security.router_extra() if security else None
        ).open()
    )
    try:
        endpoint = connect or router.endpoint  # type: ignore[union-attr]
        plan = describe(
            cfg,
            out,
            endpoint,
            run=run,
            zenoh_config=zenoh_config,
            restart_agents=restart_agents,
            security=security,
            mode=mode,
            node_files=node_files,
            origin=provenance(),
            live=live,
            agents_per_process=agents_per_process,
            links=check_placement(cfg, hosts) if hosts else None,
        )
        plan.run_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        write_private(plan.config_path, json.dumps(cfg.to_dict(), indent=1))  # the run's own files: 0600
        if live is not None:
            say(
                progress,
                f"live view: ws://{live[0]}:{live[1]} (Foxglove: Open connection, Foxglove WebSocket; "
                "layout: rdlmpc config layout)",
            )
        # Fill the problem cache once here, so the N agents only load it (no cvxpy in them).
        if problems.directory is not None:
            before = problems.compiled  # those the preflight compiled, with the ones compiled now
            n, _ = precompile(cfg, problems)
            if n + before:
                say(
                    progress,
                    f"compiled {n + before} optimisation problem(s) in {problems.seconds:.1f} s into "
                    f"{problems.directory}",
                )
        here = len(check_placement(cfg, hosts)) if hosts else None  # the agents this machine runs
        if cfg.run.mode == "realtime":
            adm = admit(cfg, problems if problems.directory is not None else None, agents=here)
            if not adm.ok and strict_realtime:
                raise ConfigError(f"--strict-realtime: {adm.message()}")
            if not adm.ok:
                say(True, f"WARNING: {adm.message()}")
                plan = yielding_controllers(plan, cfg)
            else:
                say(
                    progress,
                    f"real time: about {adm.need_s * 1e3:.0f} ms of CPU per tick, of "
                    f"{adm.budget_s * 1e3:.0f} ms available on {adm.cores} core(s)",
                )
        own = node_files[LAUNCHER] if node_files else zenoh_config
        session = router.session if router else zenoh.open(client_config([endpoint], zenoh_config_file=own))
        # plug and play: rdlmpc join RUN.mcap asks this launcher on a socket only the run's user can open
        changes = ChangeSocket(socket_path(out), session, plan.run) if pnp_needed(cfg) else None
        try:
            if hosts:
                hosted = Hosted(
                    cfg,
                    hosts,
                    node_files or {},
                    agents_per_process,
                    restart_agents,
                    progress,
                    hosts_timeout,
                    ready_timeout,
                    strict_realtime,
                    routers or {},
                )
                res = _with_hosts(hosted, plan, session)
            else:
                res = supervise(
                    cfg, plan, session, progress, ready_timeout, router_watch=None if router else _router_watch(session)
                )
        finally:
            if changes is not None:
                changes.close()
            if router is None:
                session.close()
    finally:
        if router is not None:
            router.close()
        if security is not None:  # the users file, and any credentials file a process did not take
            security.remove()
    return _check_recording(res, out, plan.run, cfg.scenario.n_ticks)


@dataclass(frozen=True)
class Hosted:
    """The settings of a run with hosts, as :func:`_with_hosts` and :func:`_gather` take them."""

    cfg: RunConfig
    hosts: dict[str, HostSpec]
    node_files: dict[str, str]  #: each node's Zenoh file (the deployment's), the hosts' agents' sent to them
    per_process: int
    restart: bool
    progress: bool
    hosts_timeout: float
    ready_timeout: float
    strict_realtime: bool
    routers: dict[str, tuple[str, str]]  #: each host's own router's config and users (``--router-per-host``)


def _with_hosts(h: Hosted, plan, session: zenoh.Session) -> LaunchResult:
    """A run with hosts (:mod:`~rdlmpc.launch.fleet`): they gather and are prepared, then the run is supervised as
    on one machine, the hosts' processes started in the plan's order (after the recorder) through the fleet."""
    fleet = _gather(h, plan, session)
    try:
        plan = replace(
            plan,
            processes=(*plan.processes, *(r.proc.spec for r in fleet.remote.values())),
            hosted={**plan.hosted, **{n: r.proc.nodes for n, r in fleet.remote.items()}},
        )
        return supervise(
            h.cfg,
            plan,
            session,
            h.progress,
            h.ready_timeout,
            router_watch=_router_watch(session),
            supervisor=fleet.supervisor,
        )
    finally:
        fleet.close()


def _gather(h: Hosted, plan, session: zenoh.Session) -> Fleet:
    """The hosts up (within ``hosts_timeout``) and prepared: each sent the config and its own agents' Zenoh
    files; in real time each one's admission said (a refusal with ``strict_realtime``, else its agents yield)."""
    remote = remote_processes(h.hosts, h.per_process, node_env(), "external", h.restart)
    prepares = {
        name: hosting.Prepare(
            run=plan.run,
            config=h.cfg.to_dict(),
            zenoh={n: Path(h.node_files[n]).read_text() for p in remote if p.host == name for n in p.nodes},
            realtime=h.cfg.run.mode == "realtime",
            **dict(zip(("router", "router_users"), h.routers.get(name, ("", "")))),
        )
        for name in h.hosts
    }
    fleet = Fleet(session, plan.run, plan.run_dir, remote, prepares, lambda line: say(True, line))
    try:
        say(h.progress, f"waiting for host(s) {', '.join(h.hosts)} (at most {h.hosts_timeout:g} s)")
        fleet.gather(h.hosts_timeout)
        for name, ans in fleet.prepare(h.ready_timeout).items():
            if not ans.admission:
                say(h.progress, f"host {name}: ready ({ans.cores} cores)")
            elif ans.fits:
                say(h.progress, f"host {name}: real time: {ans.admission}")
            elif h.strict_realtime:
                raise ConfigError(f"--strict-realtime: host {name}: {ans.admission}")
            else:
                say(True, f"WARNING: host {name}: {ans.admission}")
                fleet.with_env(name, {NICENESS_ENV: str(REALTIME_NICENESS)})
    except BaseException:
        fleet.close()
        raise
    return fleet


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
