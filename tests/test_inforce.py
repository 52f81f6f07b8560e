"""Protocol v3 without processes: a node sends its certificate when the gains change, each Control names the
one in force, and replay joins them into the one certificate type or refuses, in one line, what does not fit
(launch/inforce.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rdlmpc.agents.base import ControlDecision, LMICertificate
from rdlmpc.agents.outbox import CertificateIssuer, decision_messages
from rdlmpc.launch.inforce import decisions
from rdlmpc.protocol.mcapread import RunLog
from rdlmpc.protocol.messages import NO_CERTIFICATE, Certificate, Control

RUN = "r1"
PLAN = np.zeros((0, 1))


def _cert(gamma: float, status: str = "reused", x: float = 0.5) -> LMICertificate:
    return LMICertificate(
        gamma=gamma,
        Q=np.array([[2.0, 0.1], [0.1, 1.0]]),
        F=np.array([[-0.3, -0.2]]),
        K=np.array([[0.01, 0.02]]),
        alpha=0.7,
        beta=0.04,
        status=status,
        fallback=status == "fallback",
        solver_status=status,
        lmi_min_eig=(1e-3, 2e-3),
        lmi_names=("x", "decrease"),
        solve_time=0.0,
        applied="qp",
        margin=1e-3,
        x_hat=np.array([x, 0.0]),
        z_hat=np.array([0.1, 0.2]),
        chi2=9.21,
        error_shape=0.01 * np.eye(2),
        containment_multiplier=0.25,
        z_radius=0.1,
        ball="error",
    )


def _decide(issuer: CertificateIssuer, k: int, cert: LMICertificate) -> tuple[Control, Certificate | None]:
    d = ControlDecision(u=np.array([0.1 * k]), certificate=cert)
    return decision_messages(issuer, RUN, k, 0, d, d.u, cert.status, 1e-3, PLAN, [])


def _log(*messages) -> RunLog:
    return RunLog(messages=[("key", t, m) for t, m in enumerate(messages)])


@pytest.mark.timeout(30)
def test_a_certificate_goes_out_when_its_gains_change_and_the_join_gives_the_controllers_back() -> None:
    issuer = CertificateIssuer()
    sent, certs = [], []
    for k, cert in enumerate([_cert(3.0, "optimal"), _cert(3.0, x=0.4), _cert(3.0, "fallback"), _cert(2.0, "optimal")]):
        ctl, new = _decide(issuer, k, cert)
        sent.append((ctl, new))
        certs.append(cert)
    assert [c.certificate for c, _ in sent] == [0, 0, 0, 3]  # kept while the gains are the same
    assert [new is not None for _, new in sent] == [True, False, False, True]
    ds = decisions(_log(*(m for pair in sent for m in pair if m is not None)), centralized=False)
    assert ds.issued == 2 and ds.refused == 0 and ds.missing == 0
    for k, want in enumerate(certs):
        got = ds.by_tick[(0, k)].certificate
        for f in dataclasses.fields(LMICertificate):
            a, b = getattr(got, f.name), getattr(want, f.name)
            assert (np.asarray(a).tobytes() == np.asarray(b).tobytes()) if isinstance(b, np.ndarray) else a == b, f.name


@pytest.mark.timeout(30)
def test_an_input_whose_certificate_id_does_not_fit_is_refused_in_one_line_and_counted() -> None:
    issuer = CertificateIssuer()
    c0, m0 = _decide(issuer, 0, _cert(3.0, "optimal"))
    c1, m1 = _decide(issuer, 1, _cert(2.0, "optimal"))
    cases = {
        "after": (dataclasses.replace(c0, k=0, certificate=1), "names certificate k=1, issued after its tick"),
        "stale": (dataclasses.replace(c1, k=2, certificate=0), "names certificate k=0, not its link's last (1)"),
        "none": (
            dataclasses.replace(c1, k=2, certificate=NO_CERTIFICATE),
            "status 'optimal' without a certificate in force",
        ),
    }
    for name, (forged, why) in cases.items():
        ds = decisions(_log(m0, m1, forged), centralized=False)
        d = ds.by_tick[(0, forged.k)]
        assert d.certificate is None and ds.refused == 1, name
        assert ds.reasons == [f"Control link 0 k={forged.k}: {why}"], name
    # a second, different Certificate under an id already seen: refused; the first counts
    twin = dataclasses.replace(m1, gamma=9.0)
    ds = decisions(_log(m0, m1, twin, c1), centralized=False)
    assert ds.refused == 1 and "a second, different certificate under the same id" in ds.reasons[0]
    assert ds.by_tick[(0, 1)].certificate.gamma == 2.0
    # the certificate named is not in the file (lost): no certificate, reported as missing, not refused
    ds = decisions(_log(m0, c1), centralized=False)
    assert ds.by_tick[(0, 1)].certificate is None and ds.missing == 1 and ds.refused == 0


@pytest.mark.timeout(30)
def test_a_tick_whose_check_cannot_go_on_the_wire_leaves_the_certificate_in_force_unchanged() -> None:
    """inf in a tick's margin: no Control with that part can be built, so the new certificate is not sent either,
    and the next tick with its gains issues it afresh (no Control names a certificate never published)."""
    from rdlmpc.protocol.fields import ProtocolError

    issuer = CertificateIssuer()
    _decide(issuer, 0, _cert(3.0, "optimal"))
    with pytest.raises(ProtocolError, match="Control.margin"):
        _decide(issuer, 1, dataclasses.replace(_cert(2.0, "optimal"), margin=float("inf")))
    assert issuer.last.k == 0
    ctl, new = _decide(issuer, 2, _cert(2.0))
    assert new is not None and new.k == 2 and ctl.certificate == 2
