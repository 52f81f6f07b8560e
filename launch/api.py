"""The library's front door for scripts and notebooks: a system, a config, a run, its arrays.

::

    from rdlmpc.launch.api import System, load_config, run, simulate

    cfg = load_config(preset="grid")                  # or load_config("my_system.toml")
    tr = run(cfg, "runs/grid.mcap")                   # real processes over Zenoh, recorded
    tr.t, tr.x, tr.u                                  # time [s], true states, applied inputs
    rec = load("runs/grid.mcap")                      # and the estimates, gamma, V, deadline misses
    ref = simulate(cfg)                               # the same run in this process

``run`` is :func:`rdlmpc.launch.run.launch` (every node its own OS process, the embedded
router, the MCAP recorder) followed by :func:`rdlmpc.launch.recording.load_trajectory`: the
arrays come from the recording, so they are what a replay of the file gives.

Control failures (docs/reliability.md, "Control failures"): both ``run`` and ``simulate`` judge the
run (``Trajectory.verdict``: ``ok``, ``kinds``, ``line()``, ``exit_code``, ``counts``) and raise
:class:`ControlFailed` (a RuntimeError; ``.verdict``, ``.trajectory``) when it failed, unless
``run.on_control_failure = "report"``, which returns the trajectory with its verdict all the same::

    try:
        tr = simulate(cfg)
    except ControlFailed as exc:
        print(exc.verdict.kinds, exc.trajectory.cost())

An argument of the wrong type is an :class:`ApiError` (a TypeError) naming the function, the argument as a
keyword and what to pass instead (``run(cfg='paper')`` is ``run(load_config(preset='paper'), ...)``), before
anything runs; a value that is wrong is a ConfigError, as from a file.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from ..agents.reference import Trajectory
from ..agents.verdict import ControlFailed, Verdict
from ..plant.plant import Scenario
from ..plant.system import Agent, Coupling, System
from ..plant.validate import ConfigError
from ..protocol.config import RunConfig, from_dict
from ..protocol.config import load as _load_toml
from ..protocol.config import preset as _named_preset
from ..protocol.hosting import check_host_name
from ..protocol.mcapread import read_run
from .admission import Refused
from .outcome import REPORT, guarded_simulate
from .placement import HostSpec, check_placement, read_hosts_file
from .recording import Recording, load, load_trajectory, trajectory_of
from .replay import summary_of
from .run import launch


class ApiError(TypeError):
    """An argument of the wrong type: ``fn(name=...)``, what it got and what to pass instead."""

    def __init__(self, fn: str, name: str, value: object, expected: str, hint: str = "") -> None:
        self.fn, self.name, self.value = fn, name, value
        got = f"{type(value).__name__} {value!r}" if isinstance(value, (str, int, float)) else type(value).__name__
        super().__init__(f"{fn}({name}=...): expected {expected}, got {got}" + (f"; {hint}" if hint else ""))


def _cfg_arg(fn: str, cfg: object) -> RunConfig:
    """``cfg`` if it is a RunConfig, else :class:`ApiError` saying how to make one from what was given."""
    if isinstance(cfg, RunConfig):
        return cfg
    if isinstance(cfg, str):
        how = (
            f"for a TOML file, {fn}(load_config({cfg!r}), ...)"
            if cfg.endswith(".toml")
            else f"for a preset, {fn}(load_config(preset={cfg!r}), ...)"
        )
    elif isinstance(cfg, Path):
        how = f"for a TOML file, {fn}(load_config({str(cfg)!r}), ...)"
    elif isinstance(cfg, System):
        how = f"around a system, {fn}(config_for(system), ...)"
    else:
        how = "make one with load_config(PATH), load_config(preset=NAME) or config_for(system)"
    raise ApiError(fn, "cfg", cfg, "a RunConfig", how)


def load_config(path: str | Path | None = None, *, preset: str | None = None) -> RunConfig:
    """A run configuration from a TOML file, or a named preset (``paper``, ``fast``, ``grid``, ...)."""
    if path is not None and not isinstance(path, (str, Path)):
        raise ApiError("load_config", "path", path, "the path of a TOML file (str or Path)")
    if preset is not None and not isinstance(preset, str):
        raise ApiError("load_config", "preset", preset, "a preset's name (str)")
    if (path is None) == (preset is None):
        raise ConfigError("load_config: give a TOML path or a preset name, not both or neither")
    return _load_toml(str(path)) if path is not None else _named_preset(preset)


def config_for(system: System, **sections: dict) -> RunConfig:
    """A run configuration around ``system`` (the other tables at their defaults, or as given)."""
    if not isinstance(system, System):
        raise ApiError(
            "config_for", "system", system, "a System", "System(agents=(Agent(...), ...)) or System.from_toml(PATH)"
        )
    for name, table in sections.items():
        if not isinstance(table, dict):
            raise ApiError(
                "config_for", name, table, f"a dict, the [{name}] table's keys and values", f"e.g. {name}={{...}}"
            )
    d = {**system.to_dict(), **sections}
    return from_dict(d)


def simulate(cfg: RunConfig) -> Trajectory:
    """The in-process reference loop of ``cfg`` (no network); the lockstep run reproduces it.

    Compiled problems come from, and go to, the same disk cache as the runtime's nodes use; Rust's panic
    text stays off stderr (a solver panic is a failed solve). Raises :class:`ControlFailed` when the run
    failed its control (module docstring), unless ``run.on_control_failure = "report"``; refuses a config that
    fails the checks before a run (:func:`~rdlmpc.launch.admission.preflight`: :class:`Refused`, a ConfigError)."""
    tr, _, _ = guarded_simulate(_cfg_arg("simulate", cfg))
    return _judged(tr, tr.verdict, cfg)


def _judged(tr: Trajectory, verdict: Verdict | None, cfg: RunConfig) -> Trajectory:
    """``tr`` with its ``verdict``, or :class:`ControlFailed` if the verdict failed and failures are not only
    reported."""
    tr.verdict = verdict
    if verdict is not None and not verdict.ok and cfg.run.on_control_failure != REPORT:
        raise ControlFailed(verdict, tr)
    return tr


def run(
    cfg: RunConfig,
    out: str | Path,
    *,
    connect: str | None = None,
    listen: str | None = None,
    deploy: str | Path | None = None,
    hosts: str | Path | Mapping[str, Sequence[int]] | None = None,
    agents_per_process: int = 1,
    strict_realtime: bool = False,
    router_per_host: bool = False,
    progress: bool = False,
    overwrite: bool = False,
) -> Trajectory:
    """``cfg`` as a real multi-process run recorded to ``out``; the recorded trajectory.

    ``cfg``: a RunConfig (:func:`load_config`, :func:`config_for`); anything else is an :class:`ApiError`.
    An existing ``out`` is refused (ConfigError) unless ``overwrite``. The rest are ``rdlmpc run``'s options
    (docs/many-machines.md): ``connect`` a router's endpoint, or ``listen`` where to open the deployment's router
    (both with ``deploy``, the folder ``rdlmpc deploy`` wrote); ``hosts`` the agents on other machines, a hosts
    file (``hosts.toml``) or ``{"b": [4, 5, 6, 7], ...}``, checked against ``cfg`` before anything starts;
    ``agents_per_process`` K agents to a process; ``strict_realtime`` refuses a real-time run this machine
    cannot keep instead of warning; ``router_per_host`` each host opens a router of its own (the deployment's
    host routers, docs/tutorials/many-machines.md). Raises RuntimeError (with the launcher's reason) when the run
    did not complete, and :class:`ControlFailed` when it completed but failed its control (judged from the
    recording, as ``rdlmpc replay`` does; module docstring).
    """
    cfg = _cfg_arg("run", cfg)
    if not isinstance(out, (str, Path)):
        raise ApiError("run", "out", out, "the path of the recording to write (str or Path)", "e.g. 'runs/mine.mcap'")
    for name, endpoint in (("connect", connect), ("listen", listen)):
        if endpoint is not None and not isinstance(endpoint, str):
            raise ApiError("run", name, endpoint, "a Zenoh endpoint (str) or None", "e.g. 'tcp/HOST:7447'")
    if deploy is not None and not isinstance(deploy, (str, Path)):
        raise ApiError("run", "deploy", deploy, "the folder `rdlmpc deploy` wrote (str or Path) or None")
    if not isinstance(agents_per_process, int) or isinstance(agents_per_process, bool) or agents_per_process < 1:
        raise ApiError("run", "agents_per_process", agents_per_process, "an int >= 1")
    flags = (("progress", progress), ("overwrite", overwrite), ("strict_realtime", strict_realtime))
    for name, flag in (*flags, ("router_per_host", router_per_host)):
        if not isinstance(flag, bool):
            raise ApiError("run", name, flag, "True or False")
    res = launch(
        cfg,
        Path(out),
        connect=connect,
        listen=listen,
        deploy=Path(deploy) if deploy is not None else None,
        hosts=_hosts_arg(cfg, hosts),
        agents_per_process=agents_per_process,
        strict_realtime=strict_realtime,
        router_per_host=router_per_host,
        progress=progress,
        overwrite=overwrite,
    )
    if not res.completed:
        raise RuntimeError(f"run did not complete: {res.reason} (recording: {res.out})")
    log = read_run(res.out)  # read once: the trajectory and the verdict from the same records
    return _judged(trajectory_of(log), summary_of(log).verdict, cfg)


def _hosts_arg(cfg: RunConfig, hosts: object) -> dict[str, HostSpec] | None:
    """``run(hosts=...)``: a hosts file or ``{name: links}`` as the launcher takes it, checked against ``cfg``
    (:func:`~rdlmpc.launch.placement.check_placement`: a one-line ConfigError), or None."""
    if hosts is None:
        return None
    if isinstance(hosts, (str, Path)):
        specs = read_hosts_file(Path(hosts))
    elif isinstance(hosts, Mapping) and all(
        isinstance(name, str)
        and isinstance(links, Sequence)
        and not isinstance(links, str)
        and all(isinstance(i, int) and not isinstance(i, bool) for i in links)
        for name, links in hosts.items()
    ):
        try:
            specs = {check_host_name(name): HostSpec(tuple(links)) for name, links in hosts.items()}
        except ValueError as exc:
            raise ConfigError(f"run(hosts=...): {exc}") from None
    else:
        raise ApiError("run", "hosts", hosts, "a hosts file's path or {name: [link, ...]}", "e.g. {'b': [4, 5, 6, 7]}")
    check_placement(cfg, specs)
    return specs


def request_change(run: str, connect: str | None, kind: str, agent: str, x0=None, **kw):
    """Plug and play from outside a running run: ask its plant for ``kind`` (``"join"`` / ``"leave"``) of
    ``agent`` as the launcher, and return the plant's :class:`~rdlmpc.protocol.plugplay.TopologyDecision`
    (``accepted``, ``reason``, ``k``): :func:`rdlmpc.launch.replug_request.request_change`, what ``rdlmpc join`` and
    ``rdlmpc leave`` call. ``connect`` None: ``run`` is the run's recording (``RUN.mcap``) and the request goes to its
    launcher's socket (:func:`rdlmpc.launch.replug_socket.ask_launcher`), which returns ``{"accepted", "k",
    "reason"}``."""
    from .replug_request import request_change as ask
    from .replug_socket import ask_launcher

    if connect is None:  # ``run``: the recording of a run on its launcher's embedded router (its socket)
        return ask_launcher(run, kind, agent, x0)
    return ask(run, connect, kind, agent, x0, **kw)


__all__ = [
    "Agent",
    "ApiError",
    "ConfigError",
    "ControlFailed",
    "Coupling",
    "Recording",
    "Refused",
    "RunConfig",
    "Scenario",
    "System",
    "Trajectory",
    "config_for",
    "load",
    "load_config",
    "load_trajectory",
    "request_change",
    "run",
    "simulate",
    "Verdict",
]
