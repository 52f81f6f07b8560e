"""``rdlmpc agents --links I J ...``: the agents of several links in this one process (``agents/host.py``), as
``rdlmpc run --agents-per-process K`` starts them: the command's checks, its logging, its signals as a flag."""

from __future__ import annotations

from ..agents.host import run_host
from ..plant.validate import ConfigError
from ..protocol.config import RunConfig
from ..protocol.keys import agent_node
from ..protocol.signals import shutdown_signals
from ..protocol.transport import setup_logging


def run_hosts(cfg: RunConfig, links: list[int], run: str, connect: list[str], zenoh_configs: list[str] | None) -> int:
    """Check ``links`` (distinct links of the system) and ``zenoh_configs`` (none, one for all, or one per link),
    then :func:`~rdlmpc.agents.host.run_host` with SIGINT/SIGTERM turned into its stop flag; its exit code."""
    files = zenoh_configs or [None]
    if len(set(links)) != len(links) or not all(0 <= i < cfg.n_agents for i in links):
        raise ConfigError(f"--links: expected distinct links of 0..{cfg.n_agents - 1}, got {links}")
    if len(files) not in (1, len(links)):
        raise ConfigError(
            f"--zenoh-config: give one file for all the links or one per link, got {len(files)} for {len(links)}"
        )
    setup_logging(f"agents-{links[0]}-{links[-1]}" if len(links) > 1 else agent_node(links[0]), hosted=True)
    with shutdown_signals(raise_on_repeat=False) as stop:
        return run_host(cfg, links, run, connect, files * len(links) if len(files) == 1 else files, stop)
