"""What an agent publishes and reads, built from what its maths returns: its Estimate (and a neighbour's as the
agent reads it), its cooperative iterates, and the tick's Control with the Certificate in force (protocol v3: a
Certificate goes out only when the gains change; the Control names it and carries the tick's check).

A node module (it builds protocol messages); the agent's main loop is :mod:`~rdlmpc.agents.node`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from operator import attrgetter

import numpy as np

from ..protocol.fields import ProtocolError
from ..protocol.messages import NO_CERTIFICATE, Certificate, Control, Estimate, Plan
from .agent import Outgoing, PlanIterate
from .base import STATUS_NONE, ControlDecision, LMICertificate

_OUTGOING_FIELDS = tuple(f.name for f in fields(Outgoing))
#: an Estimate's fields that are its Outgoing's, in Outgoing's order (one C call, not a getattr per field)
_OUTGOING_OF = attrgetter(*_OUTGOING_FIELDS)


def plan_iterate(msg: Plan) -> PlanIterate:
    return PlanIterate(k=msg.k, q=msg.iteration, plan=np.array(msg.plan), P=np.array(msg.terminal_weight))


def outgoing(msg: Estimate) -> Outgoing:
    """A neighbour's Estimate as the agent reads it.

    The arrays are the message's own: the decoder made them read-only copies of the payload, nothing
    else holds them, and the agent only reads a neighbour's estimate (as in the reference loop, where
    neighbours share one Outgoing), so a further copy per tick would buy nothing.

    With :func:`estimate_message`, the one conversion point between the two: field by name, so
    a field added to both needs no edit here (``Outgoing``'s fields are the Estimate's but the
    run and the link).
    """
    return Outgoing(*_OUTGOING_OF(msg))


def estimate_message(run: str, link: int, out: Outgoing) -> Estimate:
    """What an agent publishes to its neighbours: ``out`` as its Estimate."""
    return Estimate.trusted(run=run, link=link, **dict(zip(_OUTGOING_FIELDS, _OUTGOING_OF(out))))


@dataclass
class CertificateIssuer:
    """The last certificate a node published for its link: a new one goes out only when the gains change."""

    last: Certificate | None = None

    def in_force(self, run: str, k: int, link: int, cert: LMICertificate) -> tuple[int, Certificate | None]:
        """``(id of the certificate in force at tick k, the Certificate to publish or None)``: -1 without gains
        (status ``none``); the last one's id while its gains are ``cert``'s; else a new one, issued at ``k``.
        Raises ProtocolError when the gains cannot go on the wire (the last one stays)."""
        if cert.status == STATUS_NONE:
            return NO_CERTIFICATE, None
        if self.last is not None and self.last.link == link and self.last.same_gains(cert):
            return self.last.k, None
        msg = Certificate.of(run, k, link, cert)
        self.last = msg
        return k, msg


def decision_messages(
    issuer: CertificateIssuer,
    run: str,
    k: int,
    link: int,
    d: ControlDecision,
    u: np.ndarray,
    status: str,
    step_time: float,
    plan: np.ndarray,
    missing: list[int],
    note: str = "",
    owner: int | None = None,
    arrays: bool = True,
) -> tuple[Control, Certificate | None]:
    """The tick's Control with its certificate part, and the Certificate to publish with it when the gains changed
    (None: the one in force is unchanged, or the decision has none). The QP's status and the cooperation's note
    are added to the detail; ``owner``: the certificate's link (C-MPC: -1). Raises ProtocolError when a value
    cannot go on the wire."""
    c = d.certificate
    if c is None:
        return Control.of(run, k, link, u, status=status, step_time=step_time, plan=plan), None
    detail = (
        c.detail + (f" qp={d.qp_status}" if d.qp_status not in ("", "optimal") else "") + (f" {note}" if note else "")
    ).strip()
    before = issuer.last
    cid, new = issuer.in_force(run, k, link if owner is None else owner, c)
    try:
        ctl = Control.of(
            run,
            k,
            link,
            u,
            status=status,
            step_time=step_time,
            plan=plan,
            cert=c,
            certificate=cid,
            neighbours_missing=missing,
            detail=detail,
            arrays=arrays,
        )
    except ProtocolError:
        issuer.last = before  # the new certificate is not sent: a later tick must not name it
        raise
    return ctl, new


def uncertified_control(
    run: str,
    k: int,
    link: int,
    d: ControlDecision,
    u: np.ndarray,
    step_time: float,
    plan: np.ndarray,
    missing: list[int],
    why: str,
    arrays: bool = True,
) -> Control:
    """The tick's Control with its certificate as status ``none`` (NaN gains, nothing certified, no certificate in
    force), for a certificate whose fields cannot go on the wire: the replay counts its input as not certified
    instead of missing it."""
    c = d.certificate.uncertified(why) if d.certificate is not None else None
    return Control.of(
        run,
        k,
        link,
        u,
        status=STATUS_NONE,
        step_time=step_time,
        plan=plan,
        cert=c,
        neighbours_missing=missing,
        arrays=arrays,
    )


__all__ = [
    "CertificateIssuer",
    "decision_messages",
    "estimate_message",
    "outgoing",
    "plan_iterate",
    "uncertified_control",
]
