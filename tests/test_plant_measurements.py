"""The plant's measurements on the wire (plant/node.py ``Measurements``): on publishers found once, counted once per
tick, what ``NodeTransport.publish`` of each message would put (the recorder, replay and every agent read it), and
what the message refuses still refused, with its reason. Pure: a stand-in transport, no Zenoh.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from rdlmpc.plant.node import SENT_MEASUREMENT, Measurements
from rdlmpc.protocol.fields import ProtocolError
from rdlmpc.protocol.keys import link_key
from rdlmpc.protocol.messages import Measurement

RUN = "r-meas"


class _Publisher:
    def __init__(self, out: list, key: str) -> None:
        self.out, self.key = out, key

    def put(self, data: bytes) -> None:
        self.out.append((self.key, data))


class _Transport:
    """What ``Measurements`` uses of a NodeTransport: a publisher per key, ``count``, and ``publish`` (the
    messages' path, encoded as the transport encodes them)."""

    def __init__(self) -> None:
        self.out: list[tuple[str, bytes]] = []
        self.counters: Counter = Counter()
        self.bus = None

    def publisher(self, key: str) -> _Publisher:
        return _Publisher(self.out, key)

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    def publish(self, msg: Measurement) -> None:
        self.out.append((link_key(msg.run, msg.link, "measurement"), msg.encode()))
        self.count(SENT_MEASUREMENT)


@pytest.mark.parametrize("ny", [(1, 1, 1), (2, 1, 3)])
def test_the_measurements_are_what_publishing_each_message_puts(ny: tuple[int, ...]) -> None:
    """Outputs of one and of several entries per link, over twenty decades, at ticks up to 10^6: every payload
    equal to the bit to ``Measurement.trusted(...).encode()`` (tolerance 0: the wire format must not change), on
    its link's key, in the order of ``links``, each counted once; ``measured`` set per link."""
    bounds = np.cumsum((0, *ny))
    slices = [slice(int(a), int(b)) for a, b in zip(bounds, bounds[1:])]
    rng = np.random.default_rng(1)
    for k in (0, 1, 7, 10**6):
        tr, measured = _Transport(), [-1] * len(ny)
        Ts = float(rng.choice([0.1, 0.05, 1 / 3]))
        y = rng.standard_normal(int(bounds[-1])) * 10.0 ** rng.uniform(-10, 10, int(bounds[-1]))
        links = [2, 0, 1]
        Measurements(tr, RUN, Ts, slices, measured).publish(k, y, links)
        want = [
            (link_key(RUN, i, "measurement"), Measurement.trusted(run=RUN, k=k, link=i, y=y[slices[i]], t=k * Ts))
            for i in links
        ]
        assert tr.out == [(key, m.encode()) for key, m in want]
        assert tr.counters[SENT_MEASUREMENT] == len(links) and measured == [k] * len(ny)
        for (_, data), (_, m) in zip(tr.out, want):  # and an agent reads back the same values
            got = Measurement.decode(data, run=RUN, n_links=len(ny))
            assert got.y.tobytes() == m.y.tobytes() and got.t == m.t and (got.k, got.link) == (k, m.link)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_measurement_that_is_not_finite_is_refused_as_the_message_refuses_it(bad: float) -> None:
    """A diverged plant: the same ProtocolError, naming the field, as the message's constructor gives; the links
    before the bad one published, as before."""
    tr, measured = _Transport(), [-1, -1]
    y = np.array([0.5, bad])
    with pytest.raises(ProtocolError) as got:
        Measurements(tr, RUN, 0.1, [slice(0, 1), slice(1, 2)], measured).publish(3, y, [0, 1])
    with pytest.raises(ProtocolError) as want:
        Measurement.trusted(run=RUN, k=3, link=1, y=y[1:], t=0.3)
    assert str(got.value) == str(want.value) and "Measurement.y" in str(got.value)
    assert [key for key, _ in tr.out] == [link_key(RUN, 0, "measurement")] and measured == [3, 3]
