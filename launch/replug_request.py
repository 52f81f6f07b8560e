"""``rdlmpc join RUN --agent NAME --connect EP`` / ``rdlmpc leave ...``: a change of a running run's topology over a
router of your own.

The request goes, as the launcher (the one identity whose requests the plant obeys: the router's access-control
list lets only the launcher put on its key, :func:`~rdlmpc.protocol.keys.request_key`), to the run's plant, which
checks it, asks the reporters and decides it (:class:`~rdlmpc.plant.pnpnode.PlantTopology`); the command waits for
the plant's decision and prints it in one line. The run must allow changes (an ``[[event]]`` or an agent absent at
the start: its agents then follow the plant's decisions). A run on the launcher's embedded router takes requests on
its socket instead (:mod:`~rdlmpc.launch.replug_socket`: the launcher's password never leaves the launcher).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np
import zenoh

from ..plant.validate import ConfigError
from ..protocol.fields import ProtocolError
from ..protocol.keys import LAUNCHER_SOURCE, plant_key, request_key
from ..protocol.plugplay import KINDS, TopologyDecision, TopologyRequest
from ..protocol.security import LAUNCHER, client_extra, credentials_from_env
from ..protocol.zenohcfg import client_config, wait_matching

#: How long to wait for the plant to subscribe to the request, and for its decision [s].
MATCH_TIMEOUT = 10.0
DECISION_TIMEOUT = 60.0


def request_change(
    run: str,
    connect: str,
    kind: str,
    agent: str,
    x0: Sequence[float] | None = None,
    *,
    zenoh_config: str | None = None,
    credentials: tuple[str, str] | None = None,
    timeout: float = DECISION_TIMEOUT,
) -> TopologyDecision:
    """Ask run ``run``'s plant at ``connect`` for ``kind`` (``join`` / ``leave``) of ``agent``; the plant's decision.

    ``credentials``: the launcher's (user, password); default from the environment
    (:func:`~rdlmpc.protocol.security.credentials_from_env`), else none (a router without authentication).
    Raises ConfigError (one line) when no plant of that run listens, or no decision comes within ``timeout``.
    """
    if kind not in KINDS:
        raise ConfigError(f"change: expected one of {list(KINDS)}, got {kind!r}")
    creds = credentials or credentials_from_env()
    extra = client_extra(*creds) if creds else None
    msg = TopologyRequest(
        run=run,
        k=0,
        kind=kind,
        agent=agent,
        x0=np.zeros(0) if x0 is None else np.asarray(x0, float),
        source=LAUNCHER_SOURCE,
    )
    got: list[TopologyDecision] = []
    done = threading.Event()

    def on_decision(sample: zenoh.Sample) -> None:
        try:
            d = TopologyDecision.decode(sample.payload.to_bytes(), run=run)
        except ProtocolError:
            return
        if (d.kind, d.agent) == (kind, agent):
            got.append(d)
            done.set()

    with zenoh.open(client_config([connect], zenoh_config_file=zenoh_config, extra=extra)) as s:
        sub = s.declare_subscriber(plant_key(run, TopologyDecision.TOPIC), on_decision)
        pub = s.declare_publisher(request_key(run, LAUNCHER))
        try:
            wait_matching(pub, MATCH_TIMEOUT)
        except TimeoutError:
            raise ConfigError(
                f"run {run!r}: no plant is listening for topology requests at {connect} (is the run "
                "going, does its config allow changes, are these the launcher's credentials?)"
            ) from None
        pub.put(msg.encode())
        if not done.wait(timeout):
            raise ConfigError(f"run {run!r}: no decision on {kind} of {agent!r} within {timeout:g} s")
        sub.undeclare()
    return got[0]


__all__ = ["DECISION_TIMEOUT", "MATCH_TIMEOUT", "request_change"]
