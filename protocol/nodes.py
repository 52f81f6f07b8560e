"""The one place that says which nodes a run has, and their names.

A run is the plant, the recorder and its controllers: one ``agent-<i>`` per link, or the one
``central`` of a centralized method (:attr:`~rdlmpc.agents.methods.Method.centralized`). The
launcher starts these, the router's users are these, the plant waits for the controllers and
the recorder, the recorder for the plant and the controllers. Pure string handling.
"""

from __future__ import annotations

from typing import Any

from .keys import agent_node

PLANT = "plant"
RECORDER = "recorder"
CENTRAL = "central"


def controller_of(link: int, central: bool) -> str:
    """The node that sends ``link``'s input: its agent, or ``central``."""
    return CENTRAL if central else agent_node(link)


def controllers(n_agents: int, central: bool) -> tuple[str, ...]:
    """The controller nodes of a run: ``("central",)``, or ``agent-0`` ... ``agent-<n_agents-1>``."""
    return (CENTRAL,) if central else tuple(agent_node(i) for i in range(n_agents))


def node_names(n_agents: int, central: bool) -> tuple[str, ...]:
    """Every node of a run (the launcher is not one: it is the router)."""
    return (PLANT, RECORDER, *controllers(n_agents, central))


def run_nodes(cfg: Any) -> tuple[str, ...]:
    """:func:`node_names` of the run ``cfg`` (a :class:`~rdlmpc.protocol.config.RunConfig`)."""
    return node_names(cfg.n_agents, cfg.run.method.centralized)


def waited_for(cfg: Any, node: str, with_recorder: bool = True) -> set[str]:
    """The nodes ``node`` waits for before the run starts: every node of the run but itself
    (and but the recorder when the run has none, ``with_recorder=False``)."""
    return {n for n in run_nodes(cfg) if n != node and (with_recorder or n != RECORDER)}


__all__ = ["CENTRAL", "PLANT", "RECORDER", "controller_of", "controllers", "node_names", "run_nodes", "waited_for"]
