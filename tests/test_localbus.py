"""The bus of a host's co-hosted agents (protocol/localbus.py), without Zenoh: which keys it carries, that a
message it shares is immutable and holds what the decode of the sent bytes would give, and that the
receiver's window refuses and counts a stale message as over Zenoh. The network half (hosts of two, every
co-hosted estimate in process, the run equal to the reference loop bit for bit) is in test_hosting."""

from __future__ import annotations

import numpy as np
import pytest

from rdlmpc.protocol.faults import FAULTS_ENV
from rdlmpc.protocol.keys import link_key
from rdlmpc.protocol.localbus import LocalBus, sender_of
from rdlmpc.protocol.messages import Estimate
from rdlmpc.protocol.transport import NodeTransport

RUN = "r1"


def _estimate(k: int, link: int = 1, x_prior: np.ndarray | None = None) -> Estimate:
    s = np.array([[2.0, 0.1 + 1e-17], [0.1 + 1e-17, 1.0 / 3.0]])
    x_prior = np.array([np.pi, -0.0]) if x_prior is None else x_prior
    return Estimate(
        run=RUN,
        k=k,
        link=link,
        x_prior=x_prior,
        innovation=np.array([5e-324]),
        sigma=s,
        q_lmax=float("nan"),
        plan=np.arange(6.0).reshape(3, 2) / 7.0,
        pi=0.5 * s,
    )


@pytest.mark.timeout(30)
def test_a_link_key_is_its_agents_the_measurement_the_plants_a_wildcard_nobodys() -> None:
    assert sender_of(link_key(RUN, 3, "estimate")) == "agent-3"
    assert sender_of(link_key(RUN, 0, "plan")) == "agent-0"
    assert sender_of(link_key(RUN, 3, "measurement")) is None  # the plant publishes it
    assert sender_of(f"rdlmpc/{RUN}/v1/link/*/estimate") is None
    assert sender_of("other/x") is None
    bus = LocalBus({"agent-0", "agent-1"})
    assert bus.carries(link_key(RUN, 1, "estimate")) and not bus.carries(link_key(RUN, 2, "estimate"))


@pytest.mark.timeout(30)
def test_a_shared_message_is_immutable_and_holds_what_the_decode_of_its_bytes_would() -> None:
    """Why the bus hands over the sender's object: built messages copy their arrays and make them read-only,
    and their values are the wire's bit for bit (msgpack float64), awkward values included."""
    source = np.array([np.pi, -0.0])
    sent = _estimate(4, x_prior=source)
    source[0] = 0.0  # the sender reuses its buffer on the next tick: the message keeps its copy
    assert sent.x_prior[0] == np.pi
    wire = Estimate.decode(sent.encode(), run=RUN)
    for name in ("x_prior", "innovation", "sigma", "plan", "pi"):
        a, b = getattr(sent, name), getattr(wire, name)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), name  # bit for bit
        with pytest.raises(ValueError, match="read-only"):
            a[(0,) * a.ndim] = 1.0
    assert np.isnan(sent.q_lmax) and (sent.run, sent.k, sent.link) == (wire.run, wire.k, wire.link)


@pytest.mark.timeout(30)
def test_every_co_hosted_subscriber_of_a_key_gets_it_and_a_key_nobody_wants_goes_nowhere() -> None:
    bus = LocalBus({"agent-1"})
    got: list[list[Estimate]] = [[], []]
    key = link_key(RUN, 1, "estimate")
    bus.subscribe(key, got[0].append)
    bus.subscribe(key, got[1].append)
    assert bus.publish(key, _estimate(0)) == 2
    assert bus.publish(link_key(RUN, 1, "plan"), _estimate(0)) == 0
    assert [len(g) for g in got] == [1, 1]


@pytest.mark.timeout(30)
def test_the_receivers_window_refuses_and_counts_a_stale_co_hosted_message_as_over_zenoh(monkeypatch) -> None:
    """The transport's local path (no session needed: nothing goes over Zenoh for this key)."""
    monkeypatch.delenv(FAULTS_ENV, raising=False)
    bus = LocalBus({"agent-0", "agent-1"})
    tr = NodeTransport("agent-0", RUN, ["tcp/127.0.0.1:1"], 2, hosted=True, bus=bus)
    key = link_key(RUN, 1, "estimate")
    tr.subscribe(key, Estimate, window=lambda k: "stale_tick" if k < 5 else None)
    bus.publish(key, _estimate(3))
    bus.publish(key, _estimate(5))
    assert tr.counters["rejected.stale_tick"] == 1 and tr.counters["rejected"] == 1
    assert tr.counters["in_process.Estimate"] == 1
    assert tr.inbox.get_nowait().k == 5 and tr.inbox.empty()


@pytest.mark.timeout(30)
def test_a_process_with_injected_faults_keeps_every_message_on_the_wire_path(monkeypatch) -> None:
    monkeypatch.setenv(FAULTS_ENV, '{"drop": 0.5, "keys": "estimate", "seed": 1}')
    assert NodeTransport("agent-0", RUN, ["tcp/127.0.0.1:1"], 2, hosted=True, bus=LocalBus({"agent-1"})).bus is None
