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
"""

from __future__ import annotations

from pathlib import Path

from ..agents.reference import Trajectory
from ..agents.verdict import ControlFailed, Verdict
from ..plant.plant import Scenario
from ..plant.system import Agent, ConfigError, Coupling, System
from ..protocol.config import RunConfig, from_dict
from ..protocol.config import load as _load_toml
from ..protocol.config import preset as _named_preset
from ..protocol.mcapread import read_run
from .admission import Refused
from .outcome import REPORT, guarded_simulate
from .recording import Recording, load, load_trajectory, trajectory_of
from .replay import summary_of
from .run import launch


def load_config(path: str | None = None, *, preset: str | None = None) -> RunConfig:
    """A run configuration from a TOML file, or a named preset (``paper``, ``fast``, ``grid``, ...)."""
    if (path is None) == (preset is None):
        raise ConfigError("load_config: give a TOML path or a preset name, not both or neither")
    return _load_toml(path) if path is not None else _named_preset(preset)


def config_for(system: System, **sections: dict) -> RunConfig:
    """A run configuration around ``system`` (the other tables at their defaults, or as given)."""
    d = {**system.to_dict(), **sections}
    return from_dict(d)


def simulate(cfg: RunConfig) -> Trajectory:
    """The in-process reference loop of ``cfg`` (no network); the lockstep run reproduces it.

    Compiled problems come from, and go to, the same disk cache as the runtime's nodes use; Rust's panic
    text stays off stderr (a solver panic is a failed solve). Raises :class:`ControlFailed` when the run
    failed its control (module docstring), unless ``run.on_control_failure = "report"``; refuses a config that
    fails the checks before a run (:func:`~rdlmpc.launch.admission.preflight`: :class:`Refused`, a ConfigError)."""
    tr, _, _ = guarded_simulate(cfg)
    return _judged(tr, tr.verdict, cfg)


def _judged(tr: Trajectory, verdict: Verdict | None, cfg: RunConfig) -> Trajectory:
    """``tr`` with its ``verdict``, or :class:`ControlFailed` if the verdict failed and failures are not only
    reported."""
    tr.verdict = verdict
    if verdict is not None and not verdict.ok and cfg.run.on_control_failure != REPORT:
        raise ControlFailed(verdict, tr)
    return tr


def run(cfg: RunConfig, out: str | Path, *, connect: str | None = None, progress: bool = False,
        overwrite: bool = False) -> Trajectory:
    """``cfg`` as a real multi-process run recorded to ``out``; the recorded trajectory.

    An existing ``out`` is refused (ConfigError) unless ``overwrite``. Raises RuntimeError (with
    the launcher's reason) when the run did not complete, and :class:`ControlFailed` when it completed
    but failed its control (judged from the recording, as ``rdlmpc replay`` does; module docstring).
    """
    res = launch(cfg, Path(out), connect=connect, progress=progress, overwrite=overwrite)
    if not res.completed:
        raise RuntimeError(f"run did not complete: {res.reason} (recording: {res.out})")
    log = read_run(res.out)  # read once: the trajectory and the verdict from the same records
    return _judged(trajectory_of(log), summary_of(log).verdict, cfg)


__all__ = ["Agent", "ConfigError", "ControlFailed", "Coupling", "Recording", "Refused", "RunConfig", "Scenario",
           "System", "Trajectory", "config_for", "load", "load_config", "load_trajectory", "run", "simulate", "Verdict"]
