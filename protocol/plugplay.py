"""The messages of a change of the topology (plug and play): a request, the agents' reports, its decision, the
change applied.

Each is defined once, here. The plant publishes the request, decision and change on ``plant/topology_*`` (the only
node the router's access-control list lets put there, :mod:`~rdlmpc.protocol.security`: no other node can change a
run's topology); each agent publishes its report on its own ``node/agent-i/topology_report``. All are recorded like
every message and read back by the replay. The maths is
:mod:`~rdlmpc.plant.topology` and :mod:`~rdlmpc.agents.replug`; these are its records on the wire.
"""

from __future__ import annotations

import numpy as np

from .fields import ArraySpec, BoolSpec, FloatSpec, IntSpec, ListSpec, StrSpec, spec_field
from .wire import Message, message_type

#: What changes: the kinds of :class:`~rdlmpc.plant.topology.Change`.
KINDS = ("join", "leave")


def _kind_field() -> object:
    return spec_field(StrSpec(), "the change: 'join' or 'leave'")


@message_type("topology_request")
class TopologyRequest(Message):
    """A change of the topology asked at tick k: from the run's schedule ([[event]]) or from outside."""

    kind: str = _kind_field()
    agent: str = spec_field(StrSpec(), "the agent's name (as the system file writes it)")
    x0: np.ndarray = spec_field(ArraySpec((None,)), "the joiner's state as it joins, shape (n_x,); (0,): its x0")
    source: str = spec_field(
        StrSpec(),
        "who asked: 'schedule' (the run's [[event]]), 'launcher' (rdlmpc join/leave, "
        "on the launcher's key) or 'request' (the plant announcing the launcher's)",
    )


@message_type("topology_decision")
class TopologyDecision(Message):
    """The decision on the request of tick k: applied at tick k, or refused with its one-line reason."""

    kind: str = _kind_field()
    agent: str = spec_field(StrSpec(), "the agent's name")
    accepted: bool = spec_field(BoolSpec(), "every affected agent certified: the change applies at tick k")
    reason: str = spec_field(StrSpec(), "one line: which agents redesigned, or the agent and what failed")
    affected: tuple[int, ...] = spec_field(
        ListSpec(IntSpec(minimum=0, link=True), unique=True),
        "links that redesigned (their neighbours change, and the joiner)",
    )
    certified: tuple[int, ...] = spec_field(
        ListSpec(IntSpec(minimum=0, link=True), unique=True), "of those, the links that certified"
    )
    decide_time: float = spec_field(FloatSpec(minimum=0.0), "wall time the redesign and decision took [s]")
    source: str = spec_field(
        StrSpec(),
        "what was decided: 'schedule' or 'request' (a change decided at its tick k, "
        "which the agents follow), 'launcher' (a request from outside refused as it "
        "came, at tick k: nothing to follow)",
    )


@message_type("topology_applied")
class TopologyApplied(Message):
    """The topology in force from tick k on, after an accepted change."""

    kind: str = _kind_field()
    agent: str = spec_field(StrSpec(), "the agent's name")
    present: tuple[int, ...] = spec_field(
        ListSpec(IntSpec(minimum=0, link=True), unique=True), "links present from tick k on"
    )


@message_type("topology_report")
class TopologyReport(Message):
    """An agent's report on the change that applies at tick k (:func:`~rdlmpc.agents.replug.report`), on its own
    key (:func:`~rdlmpc.protocol.keys.report_key`): the plant decides when every report is in."""

    #: first after the tick, as every message on a node's key has it (the recorder's raw path reads it there)
    node: str = spec_field(StrSpec(), "the reporting agent's node, agent-<i> (its key's: the ACL makes it true)")
    kind: str = _kind_field()
    agent: str = spec_field(StrSpec(), "the changing agent's name")
    redesigned: bool = spec_field(BoolSpec(), "its neighbours change (or it joins); else it checks its cover only")
    certified: bool = spec_field(BoolSpec(), "eq. 20 certified at its data for the system after the change")
    what: str = spec_field(StrSpec(), "one clause: what failed (empty when certified)")
    q_lmax: float = spec_field(FloatSpec(minimum=0.0), "lambda_max(Q) of its new certified set [state units^2]")
    beta: float = spec_field(FloatSpec(minimum=0.0), "the interaction bound it certified with [state units^2]")
    capacity: float = spec_field(
        FloatSpec(minimum=0.0),
        "the largest interaction bound it certified at; 0: no bound to cover (a method without an LMI)",
    )
    report_time: float = spec_field(FloatSpec(minimum=0.0), "wall time of its redesign [s]")


TOPOLOGY_TYPES = (TopologyRequest, TopologyDecision, TopologyApplied)

__all__ = ["KINDS", "TOPOLOGY_TYPES", "TopologyApplied", "TopologyDecision", "TopologyReport", "TopologyRequest"]
