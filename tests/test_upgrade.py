"""Old recordings replay with today's code: ``tests/data/v2-paper.mcap`` was recorded with protocol v2, the
code before the one certificate type and the compiled codec (``rdlmpc run --preset paper --duration 2``,
lockstep, seed 0: 20 ticks, 3 agents; messages Certificate 3, Control 2, Estimate 3, a certificate per
decision), and is replayed here from the file alone.

The pinned figures are what the code that wrote the file printed for it (``rdlmpc replay``); the cost is
the same sum over the same recorded states, so it is compared to the printed 6 digits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rdlmpc.launch.recording import load
from rdlmpc.launch.replay import summarise
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.messages import Certificate, Control

V2 = Path(__file__).parent / "data" / "v2-paper.mcap"
TICKS, AGENTS = 20, 3
#: the total cost the v2 code printed for this file (6 significant digits)
V2_COST, COST_RTOL = 0.994763, 5e-7


@pytest.mark.timeout(60)
def test_a_v2_recording_replays_with_every_certificate_rechecked() -> None:
    s = summarise(str(V2))
    assert s.ticks == TICKS
    assert (s.certificates, s.certificates_ok, s.certificates_unchecked, s.fallbacks) == (60, 60, 0, 0)
    # every applied input re-checked against the certificate in force at its tick
    assert (s.inputs_certified, s.inputs_applied) == (TICKS * AGENTS, TICKS * AGENTS)
    assert s.worst_margin >= 0.0
    assert (s.contained, s.contained_total) == (60, 60)
    assert s.verdict.ok
    assert s.cost == pytest.approx(V2_COST, rel=COST_RTOL)


@pytest.mark.timeout(60)
def test_a_v2_certificate_reads_as_the_one_certificate_type() -> None:
    log = read_run(str(V2))
    certs = [m for _, _, m in log.of_type(Certificate)]
    assert len(certs) == TICKS * AGENTS
    assert len([m for _, _, m in log.of_type(Control)]) == TICKS * AGENTS
    c = certs[0]
    back = Certificate.of(c.run, c.k, c.link, c.certificate, step_time=c.step_time,
                          neighbours_missing=c.neighbours_missing)
    assert back == c  # bit-exact: the message is the certificate under its run, tick and link
    rec = load(str(V2))
    assert rec.gamma.shape == (TICKS, AGENTS) and np.all(np.isfinite(rec.gamma))
