"""Old recordings replay with today's code, from the file alone, every applied input re-checked.

``tests/data/v2-paper.mcap`` was recorded with protocol v2, before the one certificate type and the compiled
codec; ``tests/data/v3-paper.mcap`` with the last code whose Certificate (version 3) carried everything every
tick (main at d11c196, before protocol v3 split it by rate). Both: ``rdlmpc run --preset paper --duration 2``,
lockstep, seed 0, 20 ticks, 3 agents, a certificate per decision. They read as today's messages
(:mod:`~rdlmpc.protocol.legacy`): a Certificate where a link's gains changed (every tick here: the paper
preset solves eq. 20 every step) and each tick's check on its Control.

The pinned figures are what the code that wrote each file printed for it (``rdlmpc replay``); the cost is
the same sum over the same recorded states, so it is compared to the printed 6 digits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rdlmpc.launch.inforce import decisions
from rdlmpc.launch.recording import load
from rdlmpc.launch.replay import summarise
from rdlmpc.protocol.legacy import LegacyCertificate, legacy_certificate
from rdlmpc.protocol.mcapread import raw_records, read_run
from rdlmpc.protocol.messages import Certificate, Control

DATA = Path(__file__).parent / "data"
TICKS, AGENTS = 20, 3
#: each file and the total cost its code printed (6 significant digits)
OLD = {"v2-paper.mcap": 0.994763, "v3-paper.mcap": 0.994973}
COST_RTOL = 5e-7


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", sorted(OLD))
def test_an_old_recording_replays_with_every_certificate_rechecked(name: str) -> None:
    s = summarise(str(DATA / name))
    assert s.ticks == TICKS
    assert (s.certificates, s.certificates_ok, s.certificates_unchecked, s.fallbacks) == (60, 60, 0, 0)
    assert s.certificates_issued == 60 and s.certificates_refused == 0 and s.missing["Certificate"] == 0
    # every applied input re-checked against the certificate in force at its tick
    assert (s.inputs_certified, s.inputs_applied) == (TICKS * AGENTS, TICKS * AGENTS)
    assert s.worst_margin >= 0.0
    assert (s.contained, s.contained_total) == (60, 60)
    assert s.verdict.ok
    assert s.cost == pytest.approx(OLD[name], rel=COST_RTOL)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", sorted(OLD))
def test_an_old_certificate_reads_as_the_one_certificate_type(name: str) -> None:
    """Each old certificate's whole content comes back bit for bit from today's two messages."""
    path = str(DATA / name)
    log = read_run(path)
    assert len(log.of_type(Certificate)) == TICKS * AGENTS and len(log.of_type(Control)) == TICKS * AGENTS
    olds = {
        (m.link, m.k): m
        for m in (legacy_certificate(p) for key, _, _, p in raw_records(path)[1] if key.endswith("/certificate"))
    }
    assert len(olds) == TICKS * AGENTS and all(type(m) is LegacyCertificate for m in olds.values())
    ds = decisions(log, centralized=False)
    assert len(ds.by_tick) == TICKS * AGENTS and ds.refused == 0
    for key, d in ds.by_tick.items():
        old = olds[key].certificate
        assert d.control.certificate == d.k  # a new solution every tick: issued at its own tick
        for f in (
            "gamma",
            "Q",
            "F",
            "K",
            "alpha",
            "beta",
            "margin",
            "x_hat",
            "z_hat",
            "error_shape",
            "containment_multiplier",
            "status",
            "applied",
            "lmi_names",
        ):
            a, b = getattr(d.certificate, f), getattr(old, f)
            assert (
                np.asarray(a).tobytes() == np.asarray(b).tobytes()
                if isinstance(a, np.ndarray)
                else a == b or (a != a and b != b)
            ), (key, f)
    rec = load(path)
    assert rec.gamma.shape == (TICKS, AGENTS) and np.all(np.isfinite(rec.gamma))
