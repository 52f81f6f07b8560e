"""``rdlmpc host --name NAME``: the daemon of one machine of a many-machine run (``rdlmpc run --hosts``).

It connects to the run's router with its own user (``host-NAME``, written by ``rdlmpc deploy --host NAME=...``),
holds its liveliness token ``@rdlmpc_host/NAME`` and waits for orders (:mod:`~rdlmpc.protocol.hosting`):

* :class:`~rdlmpc.protocol.hosting.Prepare`: a run. It writes the run's config and its agents' Zenoh configs
  (their credentials and certificates, sent over the secured session) into a private folder of its own (0700,
  files 0600, removed when the run ends or the daemon exits; a killed daemon's, when it starts again), fills the
  problem cache, measures whether it keeps the period with its agents (a real-time run), and answers
  :class:`~rdlmpc.protocol.hosting.Prepared`; with a router in it (``rdlmpc run --router-per-host``), it opens
  this machine's own router for the run, on a Unix socket in a private folder, linked to the main router, and its
  agents connect to it (closed when the run ends, after them);
* :class:`~rdlmpc.protocol.hosting.Start`: one agent process (or K agents in one, ``rdlmpc agents``), started
  again if it runs: the launcher decides restarts, as its own supervisor does on one machine;
* :class:`~rdlmpc.protocol.hosting.Stop`: every process stopped (SIGINT, SIGTERM, SIGKILL), the folder removed.

It reports each process's output (:class:`~rdlmpc.protocol.hosting.Log`) and end
(:class:`~rdlmpc.protocol.hosting.Exited`, :class:`~rdlmpc.protocol.hosting.Stopped`). The processes are
started by :class:`~rdlmpc.launch.supervisor.Supervisor` (``subprocess``, never a fork with the session open);
they end with the daemon (they die with their parent, :func:`~rdlmpc.launch.node_cmd.die_with_launcher`). One
run at a time: an order for another run while processes of one are running is refused, in one line. A run whose
launcher is gone (its liveliness token for this host went) is ended: its agents would wait for a plant that went
with it.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from ..plant.validate import ConfigError
from ..protocol import hosting
from ..protocol.config import RunConfig, from_dict
from ..protocol.security import write_private
from .supervisor import RESTARTS_ENV, ProcessSpec, Supervisor

log = logging.getLogger("rdlmpc")

#: How often the daemon looks at its orders and its processes [s].
HOST_POLL = 0.1
#: The most output of one process sent in one :class:`~rdlmpc.protocol.hosting.Log` [bytes].
LOG_CHUNK = 32768
#: How long one attempt to reach the router lasts before the next [s] (the daemon waits for its router).
CONNECT_ATTEMPT = 5.0
#: How long a host's own router may take to link to the main router (seen by the daemon's token) [s].
ROUTER_READY = 10.0
#: The Unix socket of a host's own router, in the run's private folder.
ROUTER_SOCKET = "router.sock"


@dataclass
class HostedRun:
    """The run this host holds: where its files are, its processes' supervisor, how far each log was sent."""

    run: str
    directory: Path
    config_path: Path
    endpoint: str
    zenoh: dict[str, Path]
    sup: Supervisor
    sent: dict[str, int] = field(default_factory=dict)
    router: zenoh.Session | None = None  #: this host's own router for the run (``run --router-per-host``)


class HostDaemon:
    """The orders of one host's session, carried out (:meth:`step`, from one thread); see the module notes."""

    def __init__(self, name: str, session: zenoh.Session, directory: Path, connect: str) -> None:
        self.name = hosting.check_host_name(name)
        self.connect = connect  #: the router, as this host reaches it: its agents connect there too
        self.directory = directory
        self.orders: queue.Queue[bytes] = queue.Queue()
        self.refused = 0  #: orders refused (bad, or for another run)
        self.current: HostedRun | None = None
        self._ready: hosting.Prepared | None = None  #: the answer to the current run's Prepare
        self._sub = session.declare_subscriber(hosting.order_key(name), lambda s: self.orders.put(s.payload.to_bytes()))
        self._pub = session.declare_publisher(
            hosting.report_key(name), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._token = session.liveliness().declare_token(hosting.host_token(name))
        self.launcher: queue.Queue[bool] = queue.Queue()  # the launcher's token for this host: came, went
        self._launcher = session.liveliness().declare_subscriber(
            hosting.launcher_token(name), lambda s: self.launcher.put(s.kind == zenoh.SampleKind.PUT), history=True
        )

    def say(self, message) -> None:
        self._pub.put(hosting.encode(message))

    def step(self, timeout: float = HOST_POLL) -> None:
        """One order if one comes within ``timeout``, then the processes' news."""
        try:
            data = self.orders.get(timeout=timeout)
        except queue.Empty:
            data = None
        if data is not None:
            try:
                self.handle(hosting.decode_order(data))
            except (ValueError, ConfigError) as exc:
                self.refused += 1
                log.warning("host %s: order refused: %s", self.name, exc)
                self.say(hosting.Refused(run=self.current.run if self.current else "", reason=str(exc)))
        self.watch()

    def handle(self, order: hosting.Order) -> None:
        if isinstance(order, hosting.Prepare):
            self.prepare(order)
        elif self.current is None or order.run != self.current.run:
            raise ValueError(f"{type(order).__name__.lower()} for run {order.run}, which this host does not hold")
        elif isinstance(order, hosting.Start):
            self.start(order)
        else:
            self.end()

    def prepare(self, p: hosting.Prepare) -> None:
        cur = self.current
        if cur is not None and cur.run != p.run:
            running = [n for n in cur.sup.names if cur.sup.is_running(n)]
            if running:
                raise ValueError(f"busy with run {cur.run} ({len(running)} process(es) running)")
            self.end(report=False)
        if self.current is None:
            try:
                cfg = from_dict(p.config)
            except (ConfigError, ValueError, TypeError) as exc:
                raise ConfigError(f"run {p.run}: its config is not valid here: {exc}") from None
            d = Path(tempfile.mkdtemp(prefix=f"{p.run}-", dir=self.directory))  # 0700
            config_path = d / "config.json"
            write_private(config_path, json.dumps(p.config))
            files = {}
            for node, text in p.zenoh.items():
                files[node] = d / f"{hosting.check_host_name(node)}.json5"
                write_private(files[node], text)
            try:
                router, endpoint = self._open_router(d, p) if p.router else (None, self.connect)
            except BaseException:
                shutil.rmtree(d, ignore_errors=True)
                raise
            self.current = HostedRun(p.run, d, config_path, endpoint, files, Supervisor(run_dir=d), router=router)
            log.info("host %s: run %s, agents %s", self.name, p.run, ", ".join(p.zenoh))
            admission, fits = _get_ready(cfg, len(p.zenoh), p.realtime)
            self._ready = hosting.Prepared(run=p.run, cores=os.cpu_count() or 1, admission=admission, fits=fits)
        self.say(self._ready)

    def _open_router(self, d: Path, p: hosting.Prepare) -> tuple[zenoh.Session, str]:
        """This host's own router for the run ``p`` (its files written into ``d``): listening on a Unix socket in a
        folder of its own (0700), linked to the main router at this daemon's ``--connect``; ready once it sees this
        daemon's own token, which only the main router holds. Its session, and the endpoint its agents connect to."""
        from ..protocol.zenohcfg import HOST_ROUTER_SCHEME, host_router_config, wait_for_liveliness
        from .deploy import router_files
        from .inputs import one_line

        conf_name, users_name = router_files(self.name)
        write_private(d / conf_name, p.router)
        write_private(d / users_name, p.router_users)
        # a folder of its own in the temporary directory: a socket's path is at most 107 bytes, and the run's folder
        # (under --dir) may be deeper; 0700 as the run's, removed with it
        sock = Path(tempfile.mkdtemp(prefix=socket_prefix(self.name))) / ROUTER_SOCKET
        try:
            session = zenoh.open(host_router_config(sock, self.connect, d / conf_name))
        except (zenoh.ZError, ValueError) as exc:
            shutil.rmtree(sock.parent, ignore_errors=True)
            raise ConfigError(f"run {p.run}: this host's router did not open: {one_line(str(exc))}") from None
        try:
            wait_for_liveliness(session, hosting.host_token(self.name), [""], ROUTER_READY)
        except TimeoutError:
            session.close()
            shutil.rmtree(sock.parent, ignore_errors=True)
            raise ConfigError(
                f"run {p.run}: this host's router was not linked to the main router at {self.connect} within "
                f"{ROUTER_READY:g} s (is {router_files(self.name)[0]} of this deployment?)"
            ) from None
        log.info("host %s: run %s: its own router on %s, linked to %s", self.name, p.run, sock, self.connect)
        return session, f"{HOST_ROUTER_SCHEME}/{sock}"

    def start(self, s: hosting.Start) -> None:
        cur = self.current
        assert cur is not None
        missing = [n for n in s.nodes if n not in cur.zenoh]
        if missing:
            raise ValueError(f"start {s.name}: no Zenoh config was sent for {', '.join(missing)}")
        argv = [
            sys.executable,
            "-m",
            "rdlmpc.launch.cli",
            *s.argv,
            "--config",
            str(cur.config_path),
            "--run",
            cur.run,
            "--connect",
            cur.endpoint,
            "--zenoh-config",
            *(str(cur.zenoh[n]) for n in s.nodes),
        ]
        cur.sup.add(ProcessSpec(s.name, argv, env={**s.env, RESTARTS_ENV: str(s.restarts)}), replace=True)
        if cur.sup.is_running(s.name):
            cur.sup.restart(s.name)
        else:
            cur.sup.start(s.name)
        log.info("host %s: started %s (start #%d)", self.name, s.name, s.restarts)

    def watch(self) -> None:
        """Send what each process wrote since the last look, and the ends of those that ended; end the run if its
        launcher is gone (its token for this host went: killed, or cut off past the session's lease)."""
        gone = False
        while not self.launcher.empty():
            gone = not self.launcher.get_nowait()
        cur = self.current
        if cur is None:
            return
        if gone:
            log.warning("host %s: the launcher of run %s is gone: stopping its processes", self.name, cur.run)
            self.end(report=False)
            return
        events = cur.sup.poll()
        self._send_logs(cur)
        for ev in events:
            self.say(hosting.Exited(run=cur.run, name=ev.name, returncode=ev.returncode))

    def _send_logs(self, cur: HostedRun) -> None:
        for name in cur.sup.names:
            path = cur.sup.log_path(name)
            try:
                with open(path, "rb") as f:
                    f.seek(cur.sent.get(name, 0))
                    data = f.read(LOG_CHUNK)
            except OSError:
                continue
            if data:
                cur.sent[name] = cur.sent.get(name, 0) + len(data)
                self.say(hosting.Log(run=cur.run, name=name, text=data.decode(errors="replace")))

    def end(self, report: bool = True) -> None:
        """Stop the run's processes, report how each ended, remove its files (credentials included)."""
        cur, self.current = self.current, None
        if cur is None:
            return
        reports = cur.sup.shutdown()
        if cur.router is not None:  # after its clients: they end with their last messages sent through it
            cur.router.close()
            shutil.rmtree(Path(cur.endpoint.partition("/")[2]).parent, ignore_errors=True)  # its socket's folder
        if report:
            self._send_logs(cur)
            self.say(
                hosting.Stopped(
                    run=cur.run, codes={n: (r.returncode, r.signal_needed or "") for n, r in reports.items()}
                )
            )
        shutil.rmtree(cur.directory, ignore_errors=True)
        log.info("host %s: run %s over", self.name, cur.run)

    def close(self) -> None:
        self.end(report=True)
        self._token.undeclare()
        self._launcher.undeclare()
        self._sub.undeclare()
        self._pub.undeclare()


def socket_prefix(name: str) -> str:
    """The prefix of the folders of host ``name``'s routers' sockets, in the temporary directory."""
    return f"rdlmpc-{hosting.host_user(name)}-sock-"


def _get_ready(cfg: RunConfig, agents: int, realtime: bool) -> tuple[str, bool]:
    """Fill this machine's problem cache for the run (its agents then only load it), and with ``realtime`` its
    admission for its ``agents`` (:func:`~rdlmpc.launch.admission.admit`): ``(the verdict's line, fits)``."""
    from ..protocol.cachedir import cache_dir
    from ..protocol.problemcache import DiskProblemCache, precompile
    from .admission import admit

    cache = DiskProblemCache(cache_dir())
    if cache.directory is not None:
        precompile(cfg, cache)
    if not realtime:
        return "", True
    adm = admit(cfg, cache if cache.directory is not None else None, agents=agents)
    if adm.ok:
        return (
            f"about {adm.need_s * 1e3:.0f} ms of CPU per tick, of {adm.budget_s * 1e3:.0f} ms available on "
            f"{adm.cores} core(s)"
        ), True
    return adm.message(), False


def host_command(args) -> int:
    """``rdlmpc host``: connect (retrying until the router is there), serve orders until SIGINT/SIGTERM."""
    from ..protocol.signals import shutdown_signals
    from ..protocol.transport import setup_logging
    from ..protocol.zenohcfg import client_config
    from .inputs import endpoints, zenoh_config_file

    try:
        hosting.check_host_name(args.name)
    except ValueError as exc:
        raise ConfigError(f"--name: {exc}") from None
    zenoh_config_file(args.zenoh_config)
    endpoints([args.connect], "--connect")
    setup_logging(hosting.host_user(args.name))
    base = Path(args.dir) if args.dir else Path(tempfile.gettempdir())
    base.mkdir(parents=True, exist_ok=True)
    prefix = f"rdlmpc-{hosting.host_user(args.name)}-"
    for stale in base.glob(prefix + "*"):  # a killed daemon's folder: its runs' credentials, removed
        shutil.rmtree(stale, ignore_errors=True)
    for stale in Path(tempfile.gettempdir()).glob(socket_prefix(args.name) + "*"):  # and its router's socket
        shutil.rmtree(stale, ignore_errors=True)
    directory = Path(tempfile.mkdtemp(prefix=prefix, dir=base))
    with shutdown_signals(raise_on_repeat=False) as stop:
        session = None
        while session is None and not stop.is_set():
            try:
                session = zenoh.open(
                    client_config([args.connect], zenoh_config_file=args.zenoh_config, connect_timeout=CONNECT_ATTEMPT)
                )
            except zenoh.ZError as exc:
                print(
                    f"rdlmpc: host {args.name}: no router at {args.connect} yet ({exc}); trying again",
                    file=sys.stderr,
                    flush=True,
                )
                time.sleep(1.0)
        if session is None:
            shutil.rmtree(directory, ignore_errors=True)
            return 128 + (stop.signum or 2)
        try:
            daemon = HostDaemon(args.name, session, directory, args.connect)
            print(f"host {args.name} ready on {args.connect}", flush=True)
            try:
                while not stop.is_set():
                    daemon.step()
            finally:
                daemon.close()
        finally:
            session.close()
            shutil.rmtree(directory, ignore_errors=True)
    return 0


__all__ = ["HostDaemon", "host_command"]
