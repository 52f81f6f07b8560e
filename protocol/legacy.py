"""Reading recordings of protocol versions 2 and 3, where a Certificate carried everything, every tick.

Since Certificate version 4 the certificate is split by rate: what a solve of eq. 20 proved (the
:class:`~rdlmpc.protocol.messages.Certificate`, sent when it changes) and each tick's check (on the
:class:`~rdlmpc.protocol.messages.Control`). An old recording has a whole certificate per decision and
Controls without the check. :func:`~rdlmpc.protocol.mcapread.read_run` reads each old certificate here,
strictly, with the reasons of its own day (:class:`LegacyCertificate`), and :class:`LegacyJoin` turns the
file into today's messages: a Certificate where its link's gains changed (as the nodes send them), and
each tick's part on that tick's Control. Replay then reads one format.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from ..agents.base import RATE_SOLVER, LMICertificate
from .fields import ArraySpec, FloatSpec, ProtocolError, StrSpec, spec_field
from .messages import NO_CERTIFICATE, SOLVE_SPECS, TICK_SPECS, Certificate, Control
from .wire import Message, link_field, links_field, message_type, unpack_payload

__all__ = ["LegacyCertificate", "LegacyJoin", "legacy_certificate"]

#: The certificate versions read here.
LEGACY_VERSIONS = (2, 3)
#: The fields version 3 had with a default (built without them)
_DEFAULTS = ("z_radius", "ball")
# NaN where eq. 20 has no solution (status 'none'); the version-3 rule
_NAN_ONLY_IF_NONE = ("gamma", "Q", "F", "K", "alpha", "beta")


def _certificate_v2(payload: dict) -> dict:
    """A version-2 Certificate payload as version 3: the error shape and the containment multiplier were not
    recorded (NaN: replay re-checks the containment only where they are)."""
    for name in ("error_shape", "containment_multiplier"):
        if name in payload:
            raise ProtocolError(f"Certificate.{name}", "unknown field in version 2")
    Q = payload.get("Q")
    n = len(Q) if isinstance(Q, (list, tuple)) else 0
    return {**payload, "v": 3, "error_shape": [[math.nan] * n for _ in range(n)], "containment_multiplier": math.nan}


def _v3_specs() -> dict[str, Any]:
    """Version 3's spec of each certificate field: today's, NaN allowed in the gains (status 'none' sent them)."""
    specs = {name: spec for name, (spec, _) in TICK_SPECS.items()}
    specs.update(SOLVE_SPECS)
    specs.update(
        {
            "gamma": FloatSpec(nan_ok=True),
            "Q": ArraySpec(("n", "n"), nan_ok=True),
            "F": ArraySpec(("m", "n"), nan_ok=True),
            "K": ArraySpec(("m", "p"), nan_ok=True),
            "x_hat": ArraySpec(("n",), nan_ok=True),
            "z_hat": ArraySpec(("p",)),
            "error_shape": ArraySpec(("n", "n"), nan_ok=True),
            "status": StrSpec(),
        }
    )
    return specs


#: the certificate's fields version 3 sent (all but the solver's own)
_WIRE_FIELDS = tuple(f for f in dataclasses.fields(LMICertificate) if f.metadata["rate"] != RATE_SOLVER)


def _legacy_fields(cls: type) -> type:
    specs = _v3_specs()
    for f in _WIRE_FIELDS:
        cls.__annotations__[f.name] = f.type
        extra = {"default": f.default} if f.name in _DEFAULTS else {}
        setattr(cls, f.name, spec_field(specs[f.name], f.metadata["doc"], **extra))
    return cls


@message_type("certificate", version=3, dims={"n": 1, "m": 1}, upgrades={2: _certificate_v2})
@_legacy_fields
class LegacyCertificate(Message):
    """A Certificate of version 3 (or 2, upgraded): the link, the step time, the missing neighbours, then every
    field of :class:`~rdlmpc.agents.base.LMICertificate`. For reading old recordings only: never sent."""

    link: int = link_field("link index, -1 for the central controller", minimum=-1)
    step_time: float = spec_field(FloatSpec(minimum=0.0), "wall time of the whole agent step [s]")
    neighbours_missing: tuple[int, ...] = links_field("neighbours whose estimate was missing at the deadline")

    @classmethod
    def _name(cls) -> str:
        return "Certificate"  # its reasons name the type the file says

    def _check(self) -> None:
        if self.status == "none":
            return
        for fname in _NAN_ONLY_IF_NONE:
            value = getattr(self, fname)
            if bool(np.isnan(value).any()) if isinstance(value, np.ndarray) else math.isnan(value):
                raise ProtocolError(f"Certificate.{fname}", "NaN allowed only when status is 'none'")

    @property
    def certificate(self) -> LMICertificate:
        values = {f.name: getattr(self, f.name) for f in _WIRE_FIELDS}
        values["lmi_min_eig"] = tuple(self.lmi_min_eig.tolist())
        return LMICertificate(**values)


LegacyCertificate.SCHEMA = Certificate.SCHEMA


def legacy_certificate(data: bytes) -> LegacyCertificate | None:
    """``data`` as an old Certificate (version 2 or 3), strictly; None when it is not one (the caller's decode
    said why). Raises ProtocolError, with the one-line reason, for an old certificate that is not well formed."""
    try:
        payload = unpack_payload("Certificate", data)
    except ProtocolError:
        return None
    if payload.get("schema") != Certificate.SCHEMA or payload.get("v") not in LEGACY_VERSIONS:
        return None
    return LegacyCertificate._from_payload(payload, run=None, n_links=None)


class LegacyJoin:
    """An old recording's certificates as today's messages (module docstring): :meth:`add` each old certificate
    in file order, then :meth:`control` each Control."""

    def __init__(self) -> None:
        self._last: dict[int, Certificate] = {}
        self._ticks: dict[tuple[int, int], tuple[int, LegacyCertificate]] = {}

    def __bool__(self) -> bool:
        return bool(self._ticks)

    def add(self, old: LegacyCertificate) -> Certificate | None:
        """The Certificate ``old`` starts (None: its gains are its link's last, or it has none)."""
        key = (old.link, old.k)
        if key in self._ticks:
            return None  # a duplicate: the first counts, as for the nodes
        cert = old.certificate
        last = self._last.get(old.link)
        if cert.status == "none":
            self._ticks[key] = (NO_CERTIFICATE, old)
            return None
        if last is not None and last.same_gains(cert):
            self._ticks[key] = (last.k, old)
            return None
        new = Certificate.of(old.run, old.k, old.link, cert)
        self._last[old.link] = new
        self._ticks[key] = (new.k, old)
        return new

    def control(self, msg: Control) -> Control:
        """``msg`` with its tick's certificate part (C-MPC's: the central certificate's, without its arrays)."""
        hit = self._ticks.get((msg.link, msg.k))
        arrays = hit is not None
        if hit is None:
            hit = self._ticks.get((-1, msg.k))
        if hit is None:
            return msg
        seq, old = hit
        # the certificate's status (the Control's was the same but for a zeroed non-finite input)
        return Control.of(
            msg.run,
            msg.k,
            msg.link,
            msg.u,
            step_time=msg.step_time,
            plan=msg.plan,
            cert=old.certificate,
            certificate=seq,
            neighbours_missing=old.neighbours_missing,
            arrays=arrays,
        )
