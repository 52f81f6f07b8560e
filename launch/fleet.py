"""The launcher's side of a many-machine run (``rdlmpc run --hosts``): the hosts gathered and prepared, then the
run's processes supervised wherever they run, through the one interface the launcher's phases use.

:class:`Fleet` gathers the hosts (:meth:`Fleet.gather`: every host's liveliness token within a bound, else
:class:`~rdlmpc.launch.inputs.HostsMissing`, one line naming them), prepares them (:meth:`Fleet.prepare`: each
is sent the run's config and only its own agents' Zenoh configs, over the secured session, and answers once its
problem cache is filled and, in real time, with its admission), and then is the supervisor of
:class:`~rdlmpc.launch.phases.Phases` (:meth:`Fleet.supervisor`): ``start``, ``poll``, ``is_running``,
``returncode``, ``tail``, ``shutdown``, ``names``, ``pid`` over the launcher's own processes (a
:class:`~rdlmpc.launch.supervisor.Supervisor`) and the hosts' (orders and reports,
:mod:`~rdlmpc.protocol.hosting`). So the start order (the recorder first), readiness by liveliness, restarts
and the verdict are those of one machine.

A host's processes write their output into ``<run_dir>/logs/<name>.log`` here, as local ones do. Restarts are
decided here, as :meth:`Supervisor.poll` decides them: a process that failed is started again (at most
``max_restarts`` times). A host whose token goes (its daemon killed, its machine or link down) has lost its
processes: each is reported as ended, and started again as soon as the host is back and prepared.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from ..protocol import hosting
from ..protocol.zenohcfg import key_suffix
from .inputs import HostsMissing, RunFailed
from .placement import RemoteProcess
from .supervisor import ChildReport, ExitEvent, Supervisor

#: How often an unanswered Prepare is sent again [s] (the host may not have heard the first one yet).
PREPARE_RESEND = 1.0
#: How long the hosts may take to stop their processes and say how they ended [s] (each escalates
#: SIGINT, SIGTERM, SIGKILL within 8 s: the supervisor's shutdown).
STOP_WAIT = 15.0
#: The exit status a process of a lost host is given (it was lost with its host, as if killed).
LOST = -9
POLL = 0.05


@dataclass(frozen=True)
class HostExit(ExitEvent):
    """A process of a host that went away."""

    host: str = ""

    def describe(self) -> str:
        again = f", to be restarted ({self.restarts}) when {self.host} is back" if self.restarted else ""
        return f"{self.name} (on host {self.host}): the host was lost{again}"


@dataclass
class _Remote:
    proc: RemoteProcess
    started: bool = False
    returncode: int | None = None
    restarts: int = 0
    pending: bool = False  #: to be started once its host is back


@dataclass
class _Host:
    name: str
    pub: zenoh.Publisher
    up: bool = False
    prepared: bool = False
    lost: int = 0  #: times its token went
    asked: float = 0.0  #: when the last Prepare was sent
    stopped: dict[str, tuple[int, str]] | None = None
    refusals: list[str] = field(default_factory=list)


class Fleet:
    """The hosts of one run and their processes (module notes). Drive it from one thread."""

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        run_dir: Path,
        remote: list[RemoteProcess],
        prepares: dict[str, hosting.Prepare],
        say: Callable[[str], None],
    ) -> None:
        self.run, self.say = run, say
        self.log_dir = Path(run_dir) / "logs"
        self.remote = {p.spec.name: _Remote(p) for p in remote}
        self.prepares = prepares
        self.news: queue.Queue[tuple[str, object]] = queue.Queue()
        self.bad_reports = 0
        self.strangers: set[str] = set()
        self.hosts = {h: _Host(h, session.declare_publisher(hosting.order_key(h))) for h in prepares}
        self._subs = [
            session.declare_subscriber(hosting.report_key(h), lambda s, h=h: self.news.put((h, s.payload.to_bytes())))
            for h in prepares
        ]
        self._tokens = session.liveliness().declare_subscriber(hosting.ALL_HOSTS, self._on_token, history=True)
        # held while the run lasts: a host whose launcher is gone ends the run's processes (launch/hostd.py)
        self._held = [session.liveliness().declare_token(hosting.launcher_token(h)) for h in prepares]
        self.local: Supervisor | None = None
        self.answers: dict[str, hosting.Prepared] = {}
        self._reports: dict[str, ChildReport] | None = None

    # -- Zenoh callbacks: onto the queue, handled by the driving thread -------------------------------------

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = key_suffix(hosting.ALL_HOSTS, str(sample.key_expr))
        self.news.put((name, sample.kind == zenoh.SampleKind.PUT))

    # -- before the run ------------------------------------------------------------------------------------

    def gather(self, timeout: float) -> None:
        """Wait until every host's token is up; :class:`HostsMissing` naming those not up after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while not all(h.up for h in self.hosts.values()) and time.monotonic() < deadline:
            self._drain(POLL)
        missing = sorted(h.name for h in self.hosts.values() if not h.up)
        if missing:
            raise HostsMissing(
                f"host(s) {', '.join(missing)} did not show up within {timeout:g} s (start "
                f"`rdlmpc host --name NAME --connect ROUTER --zenoh-config host-NAME.json5` on each; "
                "--hosts-timeout to wait longer)"
            )

    def prepare(self, timeout: float) -> dict[str, hosting.Prepared]:
        """Send every host its Prepare (again each :data:`PREPARE_RESEND` s until answered); their answers. A host
        that refuses, or does not answer within ``timeout`` s, fails the launch (RunFailed, one line)."""
        deadline = time.monotonic() + timeout
        while not all(h.prepared for h in self.hosts.values()):
            refused = [f"{h.name}: {h.refusals[-1]}" for h in self.hosts.values() if h.refusals]
            if refused:
                raise RunFailed(f"host(s) refused the run: {'; '.join(refused)}")
            if time.monotonic() > deadline:
                late = sorted(h.name for h in self.hosts.values() if not h.prepared)
                raise RunFailed(f"host(s) {', '.join(late)} not ready within {timeout:g} s")
            self._ask()
            self._drain(POLL)
        return self.answers

    def _ask(self) -> None:
        for h in self.hosts.values():
            if h.up and not h.prepared and time.monotonic() - h.asked > PREPARE_RESEND:
                h.asked = time.monotonic()
                h.pub.put(hosting.encode(self.prepares[h.name]))

    def with_env(self, host: str, extra: dict[str, str]) -> None:
        """``extra`` in the environment of every process of ``host`` (admission's lower priority)."""
        for r in self.remote.values():
            if r.proc.host == host:
                spec = r.proc.spec
                r.proc = RemoteProcess(
                    host,
                    type(spec)(
                        spec.name,
                        spec.argv,
                        env={**spec.env, **extra},
                        restart=spec.restart,
                        max_restarts=spec.max_restarts,
                    ),
                    r.proc.nodes,
                )

    # -- what the phases see: a supervisor ----------------------------------------------------------------------

    def supervisor(self, run_dir: Path) -> "Fleet":
        self.local = Supervisor(run_dir=run_dir)
        return self

    def __enter__(self) -> "Fleet":
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    @property
    def names(self) -> list[str]:
        return [*(self.local.names if self.local else []), *self.remote]

    def start(self, spec) -> int:
        r = self.remote.get(spec.name)
        if r is None:
            return self.local.start(spec)
        r.started = True
        self._send_start(r)
        return 0

    def _send_start(self, r: _Remote) -> None:
        host = self.hosts[r.proc.host]
        if not (host.up and host.prepared):
            r.pending, r.returncode = True, LOST
            return
        spec = r.proc.spec
        r.pending, r.returncode = False, None
        host.pub.put(
            hosting.encode(
                hosting.Start(
                    run=self.run,
                    name=spec.name,
                    argv=list(spec.argv),
                    nodes=list(r.proc.nodes),
                    env=dict(spec.env),
                    restarts=r.restarts,
                )
            )
        )

    def pid(self, name: str) -> int:
        if name in self.remote:
            raise KeyError(f"{name} runs on host {self.remote[name].proc.host}")
        return self.local.pid(name)

    def is_running(self, name: str) -> bool:
        r = self.remote.get(name)
        if r is None:
            return self.local.is_running(name)
        return r.started and (r.returncode is None or r.pending)

    def returncode(self, name: str) -> int | None:
        r = self.remote.get(name)
        return self.local.returncode(name) if r is None else r.returncode

    def tail(self, name: str, n: int | None = None) -> str:
        return self.local.tail(name, n)

    def poll(self, *, raise_on_required: bool = False) -> list[ExitEvent]:
        """The local supervisor's exits, then the hosts' news: each remote process that ended (by itself, or
        with its host), restarted as the local supervisor restarts its own."""
        events = self.local.poll(raise_on_required=raise_on_required)
        return events + self._drain(0.0)

    # -- the hosts' news ------------------------------------------------------------------------------------

    def _drain(self, timeout: float) -> list[ExitEvent]:
        events: list[ExitEvent] = []
        try:
            item = self.news.get(timeout=timeout) if timeout else self.news.get_nowait()
        except queue.Empty:
            return events
        while True:
            name, what = item
            if isinstance(what, bool):
                events += self._token(name, what)
            else:
                events += self._report(name, what)
            try:
                item = self.news.get_nowait()
            except queue.Empty:
                return events

    def _token(self, name: str, up: bool) -> list[ExitEvent]:
        host = self.hosts.get(name)
        if host is None:
            if up and name not in self.strangers:
                self.strangers.add(name)
                self.say(
                    f"host {name} is up but not one of this run's hosts ({', '.join(self.hosts)}): it is given nothing"
                )
            return []
        if up == host.up:
            return []
        host.up = up
        if up:
            if host.lost:
                self.say(f"host {name} is back: preparing it again")
            host.asked = 0.0
            self._ask()
            return []
        host.lost, host.prepared = host.lost + 1, False
        self.say(f"host {name} lost (its liveliness token went)")
        events: list[ExitEvent] = []
        for r in self.remote.values():
            if r.proc.host == name and r.started and r.returncode is None:
                events.append(self._ended(r, LOST, lost=True))
        return events

    def _report(self, name: str, data: bytes) -> list[ExitEvent]:
        try:
            rep = hosting.decode_report(data)
        except ValueError:
            self.bad_reports += 1
            return []
        host = self.hosts[name]
        if rep.run != self.run and not isinstance(rep, hosting.Refused):
            return []
        if isinstance(rep, hosting.Log):
            if rep.name in self.remote:
                self.log_dir.mkdir(parents=True, exist_ok=True)
                with open(self.log_dir / f"{rep.name}.log", "a", encoding="utf-8") as f:
                    f.write(rep.text)
        elif isinstance(rep, hosting.Prepared):
            if not host.prepared:
                host.prepared = True
                self.answers[name] = rep
                pending = [r for r in self.remote.values() if r.proc.host == name and r.pending]
                for r in pending:
                    self._send_start(r)
        elif isinstance(rep, hosting.Exited):
            r = self.remote.get(rep.name)
            if r is not None and r.proc.host == name and r.returncode is None:
                return [self._ended(r, rep.returncode)]
        elif isinstance(rep, hosting.Stopped):
            host.stopped = dict(rep.codes)
        elif isinstance(rep, hosting.Refused):
            host.refusals.append(rep.reason)
            self.say(f"host {name} refused an order: {rep.reason}")
            if self._reports is not None and host.stopped is None:
                host.stopped = {}  # refused the Stop: it holds nothing of the run (back, not prepared again)
        return []

    def _ended(self, r: _Remote, returncode: int, lost: bool = False) -> ExitEvent:
        spec = r.proc.spec
        again = spec.restart and returncode != 0 and r.restarts < spec.max_restarts
        r.returncode = returncode
        if again:
            r.restarts += 1
            self._send_start(r)
        kind = HostExit if lost else ExitEvent
        extra = {"host": r.proc.host} if lost else {}
        return kind(
            name=spec.name,
            pid=0,
            returncode=returncode,
            required=spec.required,
            restarted=again,
            restarts=r.restarts,
            **extra,
        )

    # -- the end ----------------------------------------------------------------------------------------------

    def shutdown(self) -> dict[str, ChildReport]:
        """The local processes stopped, then every host told to stop the run's; how each ended (idempotent)."""
        if self._reports is not None:
            return self._reports
        reports = self._reports = dict(self.local.shutdown()) if self.local else {}
        for h in self.hosts.values():
            if h.up:
                h.pub.put(hosting.encode(hosting.Stop(run=self.run)))
        deadline = time.monotonic() + STOP_WAIT
        while any(h.up and h.stopped is None for h in self.hosts.values()) and time.monotonic() < deadline:
            self._drain(POLL)
        for name, r in self.remote.items():
            if not r.started:
                continue
            code, needed = (self.hosts[r.proc.host].stopped or {}).get(name, (None, ""))
            if code is None or r.pending:
                code, needed = (r.returncode if r.returncode is not None else LOST), ""
            reports[name] = ChildReport(
                name=name, pid=0, returncode=code, signal_needed=needed or None, restarts=r.restarts, elapsed=0.0
            )
        return reports

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._tokens.undeclare()
        for t in self._held:
            t.undeclare()
        for h in self.hosts.values():
            h.pub.undeclare()


__all__ = ["Fleet", "HostExit"]
