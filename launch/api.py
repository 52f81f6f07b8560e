"""The library's front door for scripts and notebooks: a system, a config, a run, its arrays.

::

    from rdlmpc.launch.api import System, load_config, run, simulate

    cfg = load_config(preset="grid")                  # or load_config("my_system.toml")
    tr = run(cfg, "runs/grid.mcap")                   # real processes over Zenoh, recorded
    tr.t, tr.x, tr.u                                  # time [s], true states, applied inputs
    rec = load("runs/grid.mcap")                      # and the estimates, gamma, V, deadline misses
    ref = simulate(cfg)                               # the same run in this process

``run`` is :func:`rdlmpc.launch.run.launch` (every node its own OS process, the embedded
router, the MCAP recorder) followed by :func:`rdlmpc.launch.replay.load_trajectory`: the
arrays come from the recording, so they are what a replay of the file gives.
"""

from __future__ import annotations

from pathlib import Path

from ..agents.reference import Trajectory
from ..agents.reference import simulate as _simulate
from ..plant.plant import Scenario
from ..plant.system import Agent, ConfigError, Coupling, System
from ..protocol.config import RunConfig, from_dict
from ..protocol.config import load as _load_toml
from ..protocol.config import preset as _named_preset
from ..protocol.problemcache import DiskProblemCache, cache_dir
from .admission import Refused, preflight
from .replay import Recording, load, load_trajectory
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

    Compiled problems come from, and go to, the same disk cache as the runtime's nodes use. A config that fails
    the checks before a run is refused (:func:`~rdlmpc.launch.admission.preflight`: ``Refused``, a ConfigError)."""
    problems = DiskProblemCache(cache_dir())
    preflight(cfg, problems)
    return _simulate(cfg.scenario, cfg.run.method, cfg.method_params, problems=problems)


def run(cfg: RunConfig, out: str | Path, *, connect: str | None = None, progress: bool = False,
        overwrite: bool = False) -> Trajectory:
    """``cfg`` as a real multi-process run recorded to ``out``; the recorded trajectory.

    An existing ``out`` is refused (ConfigError) unless ``overwrite``. Raises RuntimeError (with
    the launcher's reason) when the run did not complete.
    """
    res = launch(cfg, Path(out), connect=connect, progress=progress, overwrite=overwrite)
    if not res.completed:
        raise RuntimeError(f"run did not complete: {res.reason} (recording: {res.out})")
    return load_trajectory(str(res.out))


__all__ = ["Agent", "ConfigError", "Coupling", "Recording", "Refused", "RunConfig", "Scenario", "System", "Trajectory",
           "config_for", "load", "load_config", "load_trajectory", "run", "simulate"]
