"""Process supervision for a launch: describe the processes, then supervise them.

Design (POSIX only)
-------------------
* Every child is started with :class:`subprocess.Popen` (never ``multiprocessing``
  fork: forking while a Zenoh session is open hangs the child). ``Popen`` is safe
  while the launcher holds its open router session: CPython's ``_posixsubprocess``
  forks and execs in C, running no Python code and touching none of Zenoh's threads
  in between; checked on this machine with zenoh-python 1.10 (router session open,
  callback subscriber declared, children opening their own sessions). Never pass
  ``preexec_fn`` for the same reason; ``close_fds=True`` (the default) keeps the
  router's sockets out of the children.
* Each child gets its **own process group** (``process_group=0``, done in C, so no
  ``preexec_fn``). A terminal Ctrl-C therefore reaches only the launcher (the
  foreground group), which then propagates the stop in a controlled way: SIGINT to
  every child's group, wait, SIGTERM, wait, SIGKILL. Signalling the group also
  reaches grandchildren that stayed in it. ``stdin`` is ``/dev/null`` (a background
  group reading the terminal would get SIGTTIN).
* stdout and stderr of a child go, interleaved, to ``<run_dir>/logs/<name>.log``
  (appended across restarts, with a header line per start); :meth:`Supervisor.tail`
  returns the last lines for error reports. ``PYTHONUNBUFFERED=1`` is set so Python
  children's logs are current. The pid of the current start is in ``<name>.pid`` next to
  the log (for tests and operators that need to signal one node), and every child gets
  ``RDLMPC_RESTARTS=<n>`` (0 on the first start) so it can tell a restart from a first start.
* If the launcher itself is SIGKILLed its children are orphaned (nothing can run).
  Children may watch ``os.getppid()`` against ``RDLMPC_SUPERVISOR_PID`` (set in their
  environment), or their Zenoh link to the launcher's router, and exit.
* :func:`~rdlmpc.protocol.signals.shutdown_signals` turns SIGINT/SIGTERM to the launcher into a
  flag, as it does in every node, so the caller's loop can stop and let the supervisor shut down
  cleanly.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import IO, Callable

from ..protocol.signals import signal_name

__all__ = [
    "ChildReport",
    "ExitEvent",
    "ProcessSpec",
    "RequiredProcessDied",
    "Supervisor",
    "describe_returncode",
]

SUPERVISOR_PID_ENV = "RDLMPC_SUPERVISOR_PID"
RESTARTS_ENV = "RDLMPC_RESTARTS"
_HEADER = "=== rdlmpc.supervisor "  # starts the line written to a log before each start


def describe_returncode(returncode: int | None) -> str:
    """``"running"``, ``"exit 0"``, ``"exit 3"`` or ``"killed by SIGKILL"``."""
    if returncode is None:
        return "running"
    if returncode < 0:
        return f"killed by {signal_name(-returncode)}"
    return f"exit {returncode}"


@dataclass(frozen=True)
class ProcessSpec:
    """One process of a launch.

    Attributes
    ----------
    name : str
        Unique within the launch; names the log file (``<run_dir>/logs/<name>.log``).
    argv : sequence of str
        Command line (``argv[0]`` looked up on ``PATH``); stored as a tuple.
    env : mapping
        Overrides on top of the launcher's environment; a ``None`` value removes the
        variable.
    cwd : str or None
        Working directory (default: the launcher's).
    required : bool
        The launch fails if this process dies (see :meth:`Supervisor.poll`).
    restart : bool
        Restart it when it exits with a non-zero code or a signal while the launch is
        running (a clean ``exit 0`` is not restarted), at most ``max_restarts`` times.
    max_restarts : int
        Bound on automatic restarts.
    prepare : callable or None
        Called before each start, restarts included: e.g. writes the credentials file the process
        reads and removes as it starts (protocol/security.py).
    """

    name: str
    argv: Sequence[str]
    env: Mapping[str, str | None] = field(default_factory=dict)
    cwd: str | None = None
    required: bool = True
    restart: bool = False
    max_restarts: int = 3
    prepare: Callable[[], None] | None = None

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name or self.name.startswith("."):
            raise ValueError(f"bad process name {self.name!r}")
        if not self.argv:
            raise ValueError(f"{self.name}: empty argv")
        object.__setattr__(self, "argv", tuple(str(a) for a in self.argv))
        object.__setattr__(self, "env", MappingProxyType(dict(self.env)))
        if self.max_restarts < 0:
            raise ValueError(f"{self.name}: max_restarts must be >= 0")


@dataclass(frozen=True)
class ExitEvent:
    """A child found dead by :meth:`Supervisor.poll`."""

    name: str
    pid: int
    returncode: int
    required: bool
    restarted: bool  #: an automatic restart was done (a new pid is running)
    restarts: int  #: restarts done so far for this name

    @property
    def signal(self) -> str | None:
        """Name of the killing signal, or None for a normal exit."""
        return signal_name(-self.returncode) if self.returncode < 0 else None

    @property
    def failed(self) -> bool:
        return self.returncode != 0

    def describe(self) -> str:
        extra = f", restarted ({self.restarts})" if self.restarted else ""
        return f"{self.name} (pid {self.pid}): {describe_returncode(self.returncode)}{extra}"


@dataclass(frozen=True)
class ChildReport:
    """What :meth:`Supervisor.shutdown` did to one child."""

    name: str
    pid: int
    returncode: int
    #: "SIGINT", "SIGTERM" or "SIGKILL": the last signal it was sent before it
    #: exited; None when it had already exited before shutdown started.
    signal_needed: str | None
    restarts: int
    elapsed: float  #: seconds from the start of shutdown until it was reaped

    @property
    def exit_signal(self) -> str | None:
        return signal_name(-self.returncode) if self.returncode < 0 else None

    def describe(self) -> str:
        how = f"after {self.signal_needed}" if self.signal_needed else "already exited"
        return f"{self.name} (pid {self.pid}): {describe_returncode(self.returncode)}, {how}"


class RequiredProcessDied(RuntimeError):
    """A ``required`` process died; carries the events and the log tails."""

    def __init__(self, events: list[ExitEvent], tails: Mapping[str, str]) -> None:
        self.events = events
        self.tails = dict(tails)
        parts = []
        for ev in events:
            parts.append(f"required process {ev.describe()}")
            tail = self.tails.get(ev.name, "")
            if tail:
                parts.append(f"--- last lines of {ev.name} ---\n{tail.rstrip()}")
        super().__init__("\n".join(parts))


@dataclass
class _Child:
    spec: ProcessSpec
    proc: subprocess.Popen[bytes]
    log: IO[bytes]
    restarts: int = 0
    reported: bool = False
    signal_sent: str | None = None


class Supervisor:
    """Start, watch, restart and stop the processes of one launch.

    >>> with Supervisor(specs, run_dir=Path("runs/r1")) as sup:   # doctest: +SKIP
    ...     while not flag.is_set():
    ...         sup.poll(raise_on_required=True)
    ...         flag.wait(0.1)

    Entering starts every spec in order; leaving always calls :meth:`shutdown`.
    Not thread-safe: drive it from one thread.
    """

    def __init__(
        self,
        specs: Iterable[ProcessSpec] = (),
        *,
        run_dir: str | os.PathLike[str],
        tail_lines: int = 40,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.log_dir = self.run_dir / "logs"
        self.tail_lines = tail_lines
        self._specs: dict[str, ProcessSpec] = {}
        for spec in specs:
            self.add(spec)
        self._children: dict[str, _Child] = {}
        self._closed = False
        self.reports: dict[str, ChildReport] = {}

    # -- description ---------------------------------------------------------

    def add(self, spec: ProcessSpec, *, replace: bool = False) -> None:
        """Add a spec (started by :meth:`start_all` / :meth:`start`); ``replace``: the next start of that name
        uses this spec (a host daemon told a restart's count, launch/hostd.py)."""
        if spec.name in self._specs and not replace:
            raise ValueError(f"duplicate process name {spec.name!r}")
        self._specs[spec.name] = spec

    @property
    def names(self) -> list[str]:
        return list(self._specs)

    # -- starting ------------------------------------------------------------

    def _spawn(self, spec: ProcessSpec, restarts: int) -> _Child:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path(spec.name), "ab", buffering=0)  # noqa: SIM115
        header = f"{_HEADER}{time.strftime('%H:%M:%S')} start #{restarts}: {list(spec.argv)}\n"
        log.write(header.encode())
        if spec.prepare is not None:
            spec.prepare()
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        env[SUPERVISOR_PID_ENV] = str(os.getpid())
        env[RESTARTS_ENV] = str(restarts)
        for key, value in spec.env.items():
            if value is None:
                env.pop(key, None)
            else:
                env[key] = value
        try:
            proc = subprocess.Popen(
                list(spec.argv),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                cwd=spec.cwd,
                close_fds=True,
                process_group=0,
            )
        except BaseException:
            log.close()
            raise
        try:
            # Atomically (write, then rename): a reader never sees the file empty or half written.
            tmp = self.log_dir / f".{spec.name}.pid.tmp"
            tmp.write_text(f"{proc.pid}\n")
            os.replace(tmp, self.log_dir / f"{spec.name}.pid")
        except OSError:
            pass
        return _Child(spec=spec, proc=proc, log=log, restarts=restarts)

    def start(self, name_or_spec: str | ProcessSpec) -> int:
        """Start one process (adding the spec if new); returns its pid."""
        if self._closed:
            raise RuntimeError("supervisor is shut down")
        if isinstance(name_or_spec, ProcessSpec):
            if name_or_spec.name not in self._specs:
                self.add(name_or_spec)
            name = name_or_spec.name
        else:
            name = name_or_spec
        if name in self._children and self._children[name].proc.poll() is None:
            raise RuntimeError(f"{name!r} is already running")
        old = self._children.get(name)
        if old is not None:
            old.log.close()
        child = self._spawn(self._specs[name], old.restarts if old else 0)
        self._children[name] = child
        return child.proc.pid

    def start_all(self) -> None:
        """Start every added spec that is not started yet, in order."""
        for name in self._specs:
            if name not in self._children:
                self.start(name)

    # -- inspection ----------------------------------------------------------

    def _child(self, name: str) -> _Child:
        try:
            return self._children[name]
        except KeyError:
            raise KeyError(f"no started process named {name!r}") from None

    def pid(self, name: str) -> int:
        return self._child(name).proc.pid

    def returncode(self, name: str) -> int | None:
        return self._child(name).proc.poll()

    def is_running(self, name: str) -> bool:
        return name in self._children and self._children[name].proc.poll() is None

    def restarts(self, name: str) -> int:
        return self._child(name).restarts

    def log_path(self, name: str) -> Path:
        return self.log_dir / f"{name}.log"

    def tail(self, name: str, n: int | None = None) -> str:
        """The last ``n`` (default ``tail_lines``) lines of ``name``'s log."""
        n = self.tail_lines if n is None else n
        path = self.log_path(name)
        if n <= 0 or not path.exists():
            return ""
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            block, data = 8192, b""
            while size > 0 and data.count(b"\n") <= n:
                step = min(block, size)
                size -= step
                fh.seek(size)
                data = fh.read(step) + data
                block *= 2
        lines = data.decode(errors="replace").splitlines()[-n:]
        return "\n".join(lines) + ("\n" if lines else "")

    def wait_for_log(self, name: str, needle: str, timeout: float) -> None:
        """Poll ``name``'s log until the current start's output contains ``needle``
        (a readiness line for processes without Zenoh; the supervisor's own header
        lines are ignored). Raises :class:`TimeoutError`, or :class:`RuntimeError`
        if the process exits first."""
        deadline = time.monotonic() + timeout
        path = self.log_path(name)
        while True:
            if path.exists():
                text = path.read_text(errors="replace").rsplit(_HEADER, 1)[-1]
                if needle in text.partition("\n")[2]:
                    return
            rc = self.returncode(name)
            if rc is not None:
                raise RuntimeError(f"{name} {describe_returncode(rc)} before logging {needle!r}:\n" + self.tail(name))
            if time.monotonic() > deadline:
                raise TimeoutError(f"{name} did not log {needle!r} within {timeout:g}s:\n" + self.tail(name))
            time.sleep(0.01)

    # -- supervision ---------------------------------------------------------

    def poll(self, *, raise_on_required: bool = False) -> list[ExitEvent]:
        """Children found dead since the last call, each reported once.

        Specs with ``restart=True`` that failed are restarted here while restarts
        remain (``event.restarted``). With ``raise_on_required`` a dead required
        process that was not restarted raises :class:`RequiredProcessDied`.
        """
        events: list[ExitEvent] = []
        if self._closed:
            return events
        for name, child in list(self._children.items()):
            if child.reported:
                continue
            rc = child.proc.poll()
            if rc is None:
                continue
            child.reported = True
            spec = child.spec
            restart = spec.restart and rc != 0 and child.restarts < spec.max_restarts
            if restart:
                child.log.close()
                new = self._spawn(spec, child.restarts + 1)
                self._children[name] = new
            events.append(
                ExitEvent(
                    name=name,
                    pid=child.proc.pid,
                    returncode=rc,
                    required=spec.required,
                    restarted=restart,
                    restarts=child.restarts + (1 if restart else 0),
                )
            )
        if raise_on_required:
            fatal = [e for e in events if e.required and not e.restarted]
            if fatal:
                raise RequiredProcessDied(fatal, {e.name: self.tail(e.name) for e in fatal})
        return events

    def restart(self, name: str, *, grace_int: float = 2.0, grace_term: float = 2.0) -> int:
        """Stop ``name`` if running (SIGINT, SIGTERM, SIGKILL) and start it again.

        Manual restarts are not bounded by ``max_restarts`` but are counted.
        Returns the new pid.
        """
        child = self._child(name)
        if child.proc.poll() is None:
            self._stop([child], grace_int, grace_term, time.monotonic())
        child.log.close()
        new = self._spawn(child.spec, child.restarts + 1)
        self._children[name] = new
        return new.proc.pid

    # -- stopping ------------------------------------------------------------

    @staticmethod
    def _signal_group(child: _Child, sig: signal.Signals) -> None:
        # pgid == pid (process_group=0). Only signal while the leader is unreaped,
        # so the pid cannot have been reused.
        if child.proc.returncode is not None:
            return
        try:
            os.killpg(child.proc.pid, sig)
        except ProcessLookupError:
            pass
        child.signal_sent = sig.name

    def _stop(self, children: list[_Child], grace_int: float, grace_term: float, t0: float) -> dict[str, float]:
        """Escalate SIGINT -> SIGTERM -> SIGKILL on ``children``; return reap times."""
        reaped: dict[str, float] = {}

        def wait_all(pending: list[_Child], deadline: float) -> list[_Child]:
            while pending:
                still = []
                for c in pending:
                    if c.proc.poll() is None:
                        still.append(c)
                    else:
                        reaped[c.spec.name] = time.monotonic() - t0
                pending = still
                if not pending or time.monotonic() >= deadline:
                    break
                time.sleep(0.005)
            return pending

        pending = [c for c in children if c.proc.poll() is None]
        for sig, grace in (
            (signal.SIGINT, grace_int),
            (signal.SIGTERM, grace_term),
            (signal.SIGKILL, None),
        ):
            if not pending:
                break
            for c in pending:
                self._signal_group(c, sig)
            if grace is None:  # SIGKILL: reaping cannot block for long
                for c in pending:
                    c.proc.wait()
                    reaped[c.spec.name] = time.monotonic() - t0
                pending = []
            else:
                pending = wait_all(pending, time.monotonic() + grace)
        for c in children:
            # Leftover members of the child's group (grandchildren whose leader has
            # exited) are ours too: a group id stays reserved while it has members.
            try:
                os.killpg(c.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        return reaped

    def shutdown(self, grace_int: float = 5.0, grace_term: float = 3.0) -> dict[str, ChildReport]:
        """Stop every child: SIGINT to all, wait up to ``grace_int`` s, SIGTERM to the
        survivors, wait up to ``grace_term`` s, SIGKILL the rest; reap everything.

        Returns (and stores in :attr:`reports`) one :class:`ChildReport` per child.
        Idempotent: a second call returns the first reports.
        """
        if self._closed:
            return self.reports
        self._closed = True
        t0 = time.monotonic()
        children = list(self._children.values())
        for c in children:
            c.signal_sent = None
        try:
            reaped = self._stop(children, grace_int, grace_term, t0)
        finally:
            for c in children:
                if c.proc.returncode is None:  # interrupted: still never leave any
                    try:
                        os.killpg(c.proc.pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                    c.proc.wait()
                c.log.close()
        self.reports = {
            c.spec.name: ChildReport(
                name=c.spec.name,
                pid=c.proc.pid,
                returncode=c.proc.returncode,  # type: ignore[arg-type]
                signal_needed=c.signal_sent,
                restarts=c.restarts,
                elapsed=reaped.get(c.spec.name, 0.0),
            )
            for c in children
        }
        return self.reports

    def __enter__(self) -> Supervisor:
        try:
            self.start_all()
        except BaseException:
            self.shutdown(grace_int=1.0, grace_term=1.0)
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    def __iter__(self) -> Iterator[str]:
        return iter(self._children)


# ---------------------------------------------------------------------------
# Launcher signals
