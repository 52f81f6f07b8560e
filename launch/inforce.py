"""Each decision of a recording with the certificate in force at its tick (protocol v3: Control 3, Certificate 4).

A Certificate is sent when its link's gains change; each tick's Control carries the check of its input and
names the certificate in force by the tick it was issued at (``Control.certificate``). :func:`decisions`
joins the two into the one certificate type (:class:`~rdlmpc.agents.base.LMICertificate`), as the controller
returned it, and refuses, in one line each and counted, what does not fit: a Control naming a certificate
issued after its tick, or not the one its link issued last before it, a certified status without a
certificate, and a second, different Certificate under an id already seen. A named certificate that is not
in the file (lost) leaves its decision without one: the replay reports its input as not certified
(``missing``). Old recordings read as this format (:mod:`~rdlmpc.protocol.legacy`).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

from ..agents.base import CERTIFIED_STATUSES, STATUS_NONE, LMICertificate
from ..protocol.mcapread import RunLog
from ..protocol.messages import NO_CERTIFICATE, Certificate, Control

__all__ = ["Decision", "Decisions", "decisions"]

#: Refusals whose text a replay keeps (the rest are counted).
KEPT_REASONS = 5


@dataclass(frozen=True)
class Decision:
    """One decision in the file: the certificate's owner (a link; C-MPC: -1), its tick, the Control that
    carried it and the tick's certificate (None: the certificate it names is not in the file, or was refused)."""

    link: int
    k: int
    control: Control
    certificate: LMICertificate | None

    @property
    def step_time(self) -> float:
        return self.control.step_time


@dataclass
class Decisions:
    """:func:`decisions`' answer."""

    by_tick: dict[tuple[int, int], Decision] = field(default_factory=dict)
    #: Certificates in the file (one per id)
    issued: int = 0
    #: refused Controls and Certificates, and the first reasons (one line each)
    refused: int = 0
    reasons: list[str] = field(default_factory=list)
    #: decisions whose named certificate is not in the file
    missing: int = 0

    def refuse(self, why: str) -> None:
        self.refused += 1
        if len(self.reasons) < KEPT_REASONS:
            self.reasons.append(why)


def _no_gains(control: Control) -> LMICertificate:
    """The certificate of a tick without one in force (status ``none``): NaN gains of the part's shapes."""
    n, p, m = control.x_hat.size, control.z_hat.size, control.u.size
    nan = float("nan")
    return LMICertificate(
        gamma=nan,
        Q=np.full((n, n), nan),
        F=np.full((m, n), nan),
        K=np.full((m, p), nan),
        alpha=control.alpha,
        beta=control.beta,
        status=STATUS_NONE,
        fallback=True,
        solver_status=control.solver_status,
        lmi_min_eig=tuple(control.lmi_min_eig.tolist()),
        lmi_names=(),
        solve_time=control.solve_time,
        detail=control.detail,
        applied=control.applied,
        margin=control.margin,
        x_hat=control.x_hat,
        z_hat=control.z_hat,
        chi2=control.chi2,
        error_shape=control.error_shape,
        containment_multiplier=nan,
        z_radius=control.z_radius,
        ball=control.ball,
    )


def decisions(log: RunLog, centralized: bool) -> Decisions:
    """Every decision of ``log`` (the first Control of each link and tick; C-MPC: of each tick) with its
    certificate (module docstring)."""
    out = Decisions()
    certs: dict[tuple[int, int], Certificate] = {}
    for _, _, c in log.of_type(Certificate):
        first = certs.get((c.link, c.k))
        if first is None:
            certs[(c.link, c.k)] = c
        elif first != c:
            out.refuse(f"Certificate link {c.link} k={c.k}: a second, different certificate under the same id")
    out.issued = len(certs)
    ids: dict[int, list[int]] = {}
    for link, k in sorted(certs):
        ids.setdefault(link, []).append(k)
    for _, _, m in log.of_type(Control):
        owner = -1 if centralized else m.link
        if (owner, m.k) in out.by_tick:
            continue  # a duplicate: the first counts, as for the nodes
        out.by_tick[(owner, m.k)] = Decision(owner, m.k, m, _certificate_of(out, m, owner, certs, ids))
    return out


def _certificate_of(
    out: Decisions, m: Control, owner: int, certs: dict[tuple[int, int], Certificate], ids: dict[int, list[int]]
) -> LMICertificate | None:
    cid = m.certificate
    where = f"Control link {m.link} k={m.k}"
    if cid == NO_CERTIFICATE:
        if m.status in CERTIFIED_STATUSES:
            out.refuse(f"{where}: status {m.status!r} without a certificate in force")
            return None
        return _no_gains(m)
    if cid > m.k:
        out.refuse(f"{where}: names certificate k={cid}, issued after its tick")
        return None
    known = ids.get(owner, [])
    at = bisect.bisect_right(known, m.k)
    latest = known[at - 1] if at else None
    c = certs.get((owner, cid))
    if c is None:
        if latest is not None and latest > cid:
            out.refuse(f"{where}: names certificate k={cid}, not its link's last ({latest})")
        else:
            out.missing += 1
        return None
    if latest != cid:
        out.refuse(f"{where}: names certificate k={cid}, not its link's last ({latest})")
        return None
    return c.joined(m)
