"""The launch plan of one run (:func:`describe`): every process to start, its command line, environment,
credentials and restart policy, decided up front and pure (no process started, nothing opened), so a
plan is tested without Zenoh (``tests/test_hosting.py``, ``tests/test_supervision.py``).

Also the checks of a launch's inputs that the plan depends on (``--agents-per-process``, ``--deploy``),
and :func:`yielding_controllers`, admission's change to a plan the machine cannot keep up with.
"""

from __future__ import annotations

import json
import os
import secrets
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from ..agents.node import NICENESS_ENV, REALTIME_NICENESS
from ..plant.validate import ConfigError
from ..protocol.config import RunConfig
from ..protocol.keys import agent_node
from ..protocol.nodes import CENTRAL, PLANT, RECORDER, controllers, run_nodes
from ..protocol.security import LAUNCHER, MONITOR, RunSecurity, process_env
from .provenance import PROVENANCE_ENV
from .supervisor import ProcessSpec

#: The live view's process name (not a node of the run: no token, never waited for).
LIVE = "live"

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
    return groups_of(list(range(n_agents)), per_process)


def groups_of(links: list[int], per_process: int) -> list[tuple[int, ...]]:
    """``links`` in order, ``per_process`` to a group, the last holding what is left (:func:`agent_groups`)."""
    if per_process < 1:
        raise ConfigError(f"--agents-per-process: expected K >= 1, got {per_process}")
    return [tuple(links[s : s + per_process]) for s in range(0, len(links), per_process)]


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


def node_argv(
    role: str, config_path: Path, run: str, connect: str, *extra: str, zenoh_config: str | None = None
) -> list[str]:
    argv = [
        sys.executable,
        "-m",
        "rdlmpc.launch.cli",
        role,
        "--config",
        str(config_path),
        "--run",
        run,
        "--connect",
        connect,
        *extra,
    ]
    if zenoh_config:
        argv += ["--zenoh-config", zenoh_config]
    return argv


def run_dir_of(out: Path) -> Path:
    """Where a run's config, logs and (with the embedded router) credentials live: beside ``out``."""
    return out.with_suffix("").with_name(out.stem + ".logs")


def describe(
    cfg: RunConfig,
    out: Path,
    endpoint: str,
    *,
    run: str | None = None,
    zenoh_config: str | None = None,
    restart_agents: bool = True,
    security: RunSecurity | None = None,
    mode: str = "external",
    node_files: dict[str, str] | None = None,
    origin: dict[str, str] | None = None,
    live: tuple[str, int] | None = None,
    agents_per_process: int = 1,
    links: tuple[int, ...] | None = None,
) -> LaunchPlan:
    """The processes of one run: plant, recorder, and the agents or the central controller.

    ``live``: ``(host, port)`` of the live view (:mod:`~rdlmpc.launch.live`), one more process, logged
    in as the read-only ``monitor`` user; not required (its end does not end the run) and not
    among the expected nodes (it has no liveliness token: the monitor may not declare one).
    Without it nothing of the live view is started (nor imported).

    With ``security`` each process gets its own credentials in a file it reads and removes (``process_env``);
    ``mode`` (what the recording's metadata says of the run's security) otherwise. ``node_files``: a Zenoh
    config per node (``--deploy``), instead of ``zenoh_config`` for all. ``origin``: the launcher's
    :func:`~rdlmpc.launch.provenance.provenance`, which the recorder writes into the metadata.
    ``agents_per_process``: K > 1 runs the agents K to a host process (:func:`agent_groups`), each
    host with every one of its agents' credentials and Zenoh configs. ``links``: the agents started here (default
    all; the others are on hosts, :mod:`~rdlmpc.launch.placement`). Long: one statement per kind of process."""

    def zc(name: str) -> str | None:
        return node_files[name] if node_files else zenoh_config

    run = run or new_run_id()
    run_dir = run_dir_of(out)
    config_path = run_dir / "config.json"
    base = node_env()
    if origin is not None:
        base[PROVENANCE_ENV] = json.dumps(origin)

    def env(name: str) -> dict[str, Any]:
        """The process's environment and what writes its credentials file before each start (security.py)."""
        return process_env(security, (name,), base, mode)

    hosted: dict[str, tuple[str, ...]] = {}
    here = tuple(range(cfg.n_agents)) if links is None else links
    procs = [
        ProcessSpec(
            RECORDER,
            node_argv("record", config_path, run, endpoint, "--out", str(out), zenoh_config=zc(RECORDER)),
            **env(RECORDER),
        ),
        ProcessSpec(PLANT, node_argv("plant", config_path, run, endpoint, zenoh_config=zc(PLANT)), **env(PLANT)),
    ]
    if live is not None:
        host, port = live
        procs.append(
            ProcessSpec(
                LIVE,
                node_argv(
                    "live", config_path, run, endpoint, "--host", host, "--port", str(port), zenoh_config=zc(MONITOR)
                ),
                **env(MONITOR),
                required=False,
            )
        )
    if cfg.run.method.centralized:
        procs.append(
            ProcessSpec(
                CENTRAL, node_argv("central", config_path, run, endpoint, zenoh_config=zc(CENTRAL)), **env(CENTRAL)
            )
        )
    elif agents_per_process == 1:
        procs += [
            ProcessSpec(
                agent_node(i),
                node_argv("agent", config_path, run, endpoint, "--link", str(i), zenoh_config=zc(agent_node(i))),
                restart=restart_agents,
                max_restarts=AGENT_RESTARTS,
                **env(agent_node(i)),
            )
            for i in here
        ]
    else:
        for group in groups_of(list(here), agents_per_process):
            nodes = hosted[host_name(group)] = tuple(map(agent_node, group))
            procs.append(
                _host_spec(
                    host_name(group),
                    node_argv("agents", config_path, run, endpoint, "--links", *map(str, group)),
                    [zc(n) for n in nodes],
                    restart_agents,
                    **process_env(security, nodes, base, mode),
                )
            )
    expected = frozenset(run_nodes(cfg))
    return LaunchPlan(
        run=run,
        config_path=config_path,
        out=out,
        run_dir=run_dir,
        processes=tuple(procs),
        expected=expected,
        hosted=hosted,
    )


def _host_spec(
    name: str,
    argv: list[str],
    zenoh_configs: list[str | None],
    restart: bool,
    *,
    env: dict[str, str],
    prepare: Callable[[], None] | None,
) -> ProcessSpec:
    """The process of a host of agents: ``argv`` with their Zenoh configs (each its own, ``--deploy``; or the
    one they share, given once), ``env`` with their credentials; restarted as a whole, like an agent."""
    files = [f for f in zenoh_configs if f]
    if files:
        argv = [*argv, "--zenoh-config", *(files if len(set(files)) > 1 else files[:1])]
    return ProcessSpec(name, argv, restart=restart, max_restarts=AGENT_RESTARTS, env=env, prepare=prepare)


def check_agents_per_process(cfg: RunConfig, k: int) -> None:
    """``--agents-per-process``: K >= 1, and 1 with C-MPC (one controller); a one-line ConfigError otherwise."""
    if k < 1:
        raise ConfigError(f"--agents-per-process: expected K >= 1, got {k}")
    if k > 1 and cfg.run.method.centralized:
        raise ConfigError(f"--agents-per-process: {cfg.run.method} has one controller process; give 1 (got {k})")


def deploy_files(cfg: RunConfig, deploy: Path, connect: str | None, *, live: bool = False) -> dict[str, str]:
    """Each node's (and the launcher's; with ``live`` the monitor's) Zenoh config in ``deploy``, checked:
    one line if any is missing."""
    if not connect:
        raise ConfigError("--deploy: only with --connect or --listen (the embedded router makes its own credentials)")
    deploy = Path(deploy)
    if not deploy.is_dir():
        raise ConfigError(f"--deploy: {deploy} is not a directory (write one with: rdlmpc deploy --out {deploy})")
    names = (*run_nodes(cfg), LAUNCHER, *((MONITOR,) if live else ()))
    # a node's file in DIR, or in the folder of the host `deploy --host` gave it (DIR/hosts/<host>/)
    files = {
        n: next(
            (f for f in (deploy / f"{n}.json5", *sorted(deploy.glob(f"hosts/*/{n}.json5"))) if f.is_file()),
            deploy / f"{n}.json5",
        )
        for n in names
    }
    missing = sorted(n for n, f in files.items() if not f.is_file())
    if missing:
        raise ConfigError(
            f"--deploy: {deploy} has no {', '.join(f'{n}.json5' for n in missing)} "
            f"(rdlmpc deploy writes one per node of the config it is given)"
        )
    return {n: str(f.resolve()) for n, f in files.items()}


def yielding_controllers(plan: LaunchPlan, cfg: RunConfig) -> LaunchPlan:
    """``plan`` with every controller process told to lower its CPU priority (:data:`NICENESS_ENV`): a real-time
    run the machine cannot keep up with must slow its controllers, all alike, not the plant, which is
    the run's clock, nor the recorder (agents/node.py, ``REALTIME_NICENESS``)."""
    ours = set(controllers(cfg.n_agents, cfg.run.method.centralized))
    return replace(
        plan,
        processes=tuple(
            replace(p, env={**p.env, NICENESS_ENV: str(REALTIME_NICENESS)})
            if set(plan.hosted.get(p.name, (p.name,))) <= ours
            else p
            for p in plan.processes
        ),
    )
