"""Wire messages of one rdlmpc run: one frozen dataclass per type.

Every message type is defined once, here. The field specs attached to the dataclass
fields (``spec_field(spec, doc)``, :mod:`rdlmpc.protocol.fields`) drive construction-time
validation, msgpack encoding, strict decoding, the JSON view and the JSON
Schema (the base class, :mod:`rdlmpc.protocol.wire`), and compile into the msgspec Structs of the
codec (:mod:`rdlmpc.protocol.codec`), so they can never disagree.

Wire format: a msgpack map ``{"schema": <SCHEMA>, "v": <VERSION>, <field>: ...}``
in field order. Floats are msgpack float64 (bit-exact round trip), arrays are
nested lists of float64, lists of ints/strings are msgpack arrays.

Notes
-----
These modules import msgpack and numpy only (no zenoh): they are shared by the
nodes, the recorder and the offline readers.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import operator
from typing import Any, Callable, ClassVar, Mapping

import numpy as np

__all__ = [
    "Measurement",
    "Estimate",
    "Control",
    "Plan",
    "Certificate",
    "PlantTruth",
    "PlantStats",
    "Heartbeat",
    "RunEvent",
    "NodeLog",
    "MESSAGE_TYPES",
    "by_schema",
    "decode_any",
    "system_dims",
    "NO_CERTIFICATE",
]

from ..agents.base import RATE_SOLVE, RATE_TICK, LMICertificate, any_nonzero
from .codec import fast_decode_any
from .fields import (
    ArraySpec,
    BoolSpec,
    CountersSpec,
    FloatSpec,
    IntSpec,
    ListSpec,
    ProtocolError,
    StrSpec,
    spec_field,
)
from .plugplay import TOPOLOGY_TYPES, TopologyReport
from .wire import Message, link_field, links_field, message_type, unpack_payload

# --------------------------------------------------------------------------
# Message types
# --------------------------------------------------------------------------


@message_type("measurement", version=2, dims={"ny": 1})
class Measurement(Message):
    """Output y_i(k) of link i, published by the plant."""

    link: int = link_field()
    y: np.ndarray = spec_field(ArraySpec(("ny",)), "measured output y_i(k), shape (n_y,)")
    t: float = spec_field(FloatSpec(), "simulation time [s]")


def _estimate_v2(payload: dict) -> dict:
    """A version-2 Estimate payload as version 3: before the model-error bound no agent sent one,
    which is the shape 0 (the filter without it)."""
    if "pi" in payload:
        raise ProtocolError("Estimate.pi", "unknown field in version 2")
    x = payload.get("x_prior")
    n = len(x) if isinstance(x, (list, tuple)) else 0
    return {**payload, "v": Estimate.VERSION, "pi": [[0.0] * n for _ in range(n)]}


# version 3: the model-error ellipsoid's shape Pi_i(k|k-1) (docs/modelling.md)
@message_type("estimate", version=3, dims={"n": 1, "ny": 1}, upgrades={2: _estimate_v2})
class Estimate(Message):
    """What a neighbour needs from agent i for the distributed Kalman filter (eq. 28-30)."""

    link: int = link_field()
    x_prior: np.ndarray = spec_field(ArraySpec(("n",)), "prior state estimate x_i(k|k-1), shape (n_x,)")
    innovation: np.ndarray = spec_field(ArraySpec(("ny",)), "innovation y_i - C x_i(k|k-1), shape (n_y,)")
    sigma: np.ndarray = spec_field(ArraySpec(("n", "n")), "prior covariance (symmetric), shape (n_x, n_x)")
    q_lmax: float = spec_field(FloatSpec(nan_ok=True), "lambda_max(Q_i); NaN if unknown")
    plan: np.ndarray = spec_field(ArraySpec((None, "n")), "predicted state trajectory, shape (H, n_x)")
    pi: np.ndarray = spec_field(
        ArraySpec(("n", "n")),
        "model-error ellipsoid shape Pi_i(k|k-1) (symmetric PSD): the prior error's part from the "
        "polytopic model error lies in {Pi^1/2 w : ||w|| <= 1}, shape (n_x, n_x); zeros: none",
    )

    #: relative tolerance of the symmetry check: a filter update in floating
    #: point is symmetric only up to rounding unless the sender symmetrises.
    SYM_RTOL: ClassVar[float] = 1e-9

    def _check(self) -> None:
        self._symmetric("Estimate.sigma", self.sigma)
        if any_nonzero(self.pi):  # zeros (every certain system): nothing to check
            self._symmetric("Estimate.pi", self.pi)

    def _symmetric(self, where: str, s: np.ndarray) -> None:
        if s.shape == (2, 2):
            # max|s| and max|s - s.T| of a (2, 2) sigma in Python floats: the
            # same IEEE operations as numpy's (s is finite and |b - c| == |c - b|)
            # at a fraction of the cost of four ufunc calls
            (a, b), (c, d) = s.tolist()
            scale = max(1.0, abs(a), abs(b), abs(c), abs(d))
            asym = abs(b - c)
        else:
            scale = max(1.0, float(np.abs(s).max()))
            asym = float(np.abs(s - s.T).max())
        if asym > self.SYM_RTOL * scale:
            raise ProtocolError(where, "expected a symmetric matrix")


#: How each field of the certificate (:class:`~rdlmpc.agents.base.LMICertificate`, which names, orders, documents
#: and rates them) is checked on the wire. Rate ``solve``: the :class:`Certificate` message (sent when it changes);
#: rate ``tick``: the tick's :class:`Control`, with the value a Control without a certificate part carries (the
#: baselines, C-MPC's links, old recordings) as its default. ``c``, ``q``: the part's ``n`` and ``p``, 0 when it
#: has no arrays (:meth:`Control.check_dims`).
SOLVE_SPECS: dict[str, Any] = {
    "gamma": FloatSpec(),
    "Q": ArraySpec(("n", "n")),
    "F": ArraySpec(("m", "n")),
    "K": ArraySpec(("m", "p")),
    "lmi_names": ListSpec(StrSpec(), length="L"),
    "containment_multiplier": FloatSpec(nan_ok=True),
}
_NAN = math.nan
TICK_SPECS: dict[str, tuple[Any, Any]] = {
    "alpha": (FloatSpec(nan_ok=True), _NAN),
    "beta": (FloatSpec(nan_ok=True), _NAN),
    "fallback": (BoolSpec(), False),
    "solver_status": (StrSpec(), ""),
    "lmi_min_eig": (ArraySpec(("L",), nan_ok=True), lambda: np.zeros(0)),
    "solve_time": (FloatSpec(minimum=0.0), 0.0),
    "detail": (StrSpec(), ""),
    "applied": (StrSpec(), ""),
    "margin": (FloatSpec(nan_ok=True), _NAN),
    "x_hat": (ArraySpec(("c",), nan_ok=True), lambda: np.zeros(0)),
    "z_hat": (ArraySpec(("q",)), lambda: np.zeros(0)),
    "chi2": (FloatSpec(minimum=0.0), 0.0),
    "error_shape": (ArraySpec(("c", "c"), nan_ok=True), lambda: np.zeros((0, 0))),
    "z_radius": (FloatSpec(minimum=0.0), 0.0),
    "ball": (StrSpec(), ""),
}
#: The certificate's status is the Control's own ``status``: one field, not two.
_OWN_STATUS = "status"


@functools.cache  # two rates, asked for on every tick's messages
def _rated(rate: str) -> tuple[dataclasses.Field, ...]:
    return tuple(f for f in dataclasses.fields(LMICertificate) if f.metadata["rate"] == rate and f.name != _OWN_STATUS)


@functools.cache
def _rated_names(rate: str) -> tuple[str, ...]:
    return tuple(f.name for f in _rated(rate))


@functools.cache
def _rated_getter(rate: str) -> Callable[[Any], tuple[Any, ...]]:
    """A certificate's fields of one rate as a tuple, in :func:`_rated_names`'s order (one C call per message)."""
    return operator.attrgetter(*_rated_names(rate))


def _certificate_fields(rate: str) -> Callable[[type], type]:
    """Give a wire type the certificate's fields of one rate, in its order, with its docs and the specs above."""
    specs = SOLVE_SPECS if rate == RATE_SOLVE else TICK_SPECS

    def add(cls: type) -> type:
        fs = _rated(rate)
        if {f.name for f in fs} != set(specs):  # pragma: no cover - a field added on one side only
            raise TypeError(f"{cls.__name__}: the wire specs do not match LMICertificate's {rate} fields")
        for f in fs:
            cls.__annotations__[f.name] = f.type
            if rate == RATE_SOLVE:
                setattr(cls, f.name, spec_field(specs[f.name], f.metadata["doc"]))
                continue
            spec, default = specs[f.name]
            extra = {"default_factory": default} if callable(default) else {"default": default}
            setattr(cls, f.name, spec_field(spec, f.metadata["doc"], **extra))
        return cls

    return add


def _tick_wire_defaults() -> dict[str, Any]:
    """The certificate part of a Control without one, as a payload has it (NaN stays a float)."""
    out: dict[str, Any] = {}
    for name, (_, default) in TICK_SPECS.items():
        v = default() if callable(default) else default
        out[name] = v.tolist() if isinstance(v, np.ndarray) else v
    return out


def _control_v2(payload: dict) -> dict:
    """A version-2 Control payload as version 3: no certificate part (before version 3 it was the tick's
    Certificate message; reading an old recording joins the two, :mod:`~rdlmpc.protocol.legacy`)."""
    for name in ("certificate", "neighbours_missing", *TICK_SPECS):
        if name in payload:
            raise ProtocolError(f"Control.{name}", "unknown field in version 2")
    return {
        **payload,
        "v": Control.VERSION,
        "certificate": NO_CERTIFICATE,
        "neighbours_missing": [],
        **_tick_wire_defaults(),
    }


#: ``Control.certificate`` of a tick with no certificate in force.
NO_CERTIFICATE = -1


# version 3: the certificate's per-tick part (the applied input's check) and the id of the certificate in force
@message_type("control", version=3, dims={"m": 1}, upgrades={2: _control_v2})
@_certificate_fields(RATE_TICK)
class Control(Message):
    """Input u_i(k) computed by agent i, and the check of it against the certificate in force.

    After the input and its plan: ``certificate``, the tick ``k`` of the :class:`Certificate` in force at
    this tick (-1: none), then the per-tick fields of :class:`~rdlmpc.agents.base.LMICertificate` (its rate
    ``tick``); with ``status`` they and the Certificate are the tick's certificate
    (:meth:`Certificate.joined`). A method without certificates sends them empty (the defaults)."""

    link: int = link_field()
    u: np.ndarray = spec_field(ArraySpec(("m",)), "control input, shape (m,)")
    status: str = spec_field(
        StrSpec(),
        "controller status ('' allowed); with a certificate part the certificate's "
        "status: 'optimal', 'reused' (re-checked at this step's data), 'fallback' "
        "(last certified gains) or 'none' (no certificate: u = 0)",
    )
    step_time: float = spec_field(FloatSpec(minimum=0.0), "wall time of the agent's step that produced u [s]")
    plan: np.ndarray = spec_field(
        ArraySpec((None, "m")),
        "planned inputs u_i(k+1..k+H | k), shape (H, m), saturated; "
        "what the plant applies if the next inputs miss (H = 0: none)",
    )
    certificate: int = spec_field(
        IntSpec(minimum=NO_CERTIFICATE),
        "tick k of the Certificate in force at this tick, its id with the link (C-MPC: link -1's); -1: none",
        default=NO_CERTIFICATE,
    )
    neighbours_missing: tuple[int, ...] = spec_field(
        ListSpec(IntSpec(minimum=0, link=True), unique=True),
        "neighbours whose estimate was missing at the deadline",
        default_factory=tuple,
    )

    def _check(self) -> None:
        if self.certificate == NO_CERTIFICATE:
            return
        for fname in ("alpha", "beta"):
            if math.isnan(getattr(self, fname)):
                raise ProtocolError(f"Control.{fname}", "NaN allowed only without a certificate in force")

    def check_dims(self, expected: Mapping[str, int]) -> Control:
        """:meth:`Message.check_dims`, and the certificate part's ``c``, ``q`` as the system's ``n``, ``p`` (0: no
        arrays in the part)."""
        super().check_dims(expected)
        dims = self._dims  # type: ignore[attr-defined]
        for sym, of, fname in (("c", "n", "x_hat"), ("q", "p", "z_hat")):
            got = dims.get(sym, 0)
            if got and of in expected and got != expected[of]:
                raise ProtocolError(f"Control.{fname}", f"expected {of} = {expected[of]} for this system, got {got}")
        return self

    @classmethod
    def of(
        cls,
        run: str,
        k: int,
        link: int,
        u: np.ndarray,
        *,
        step_time: float,
        plan: np.ndarray,
        status: str | None = None,
        cert: LMICertificate | None = None,
        certificate: int = NO_CERTIFICATE,
        neighbours_missing: tuple[int, ...] | list[int] = (),
        detail: str | None = None,
        arrays: bool = True,
    ) -> Control:
        """The tick's Control: ``u``, its plan and, with ``cert``, the certificate's per-tick part (its ``status``
        unless ``status`` is given; ``detail`` in place of its own; ``arrays`` False: without its arrays, C-MPC's
        links). A field the controller leaves empty is sent with the shape of its system: ``x_hat`` as NaN (not
        known), ``z_hat`` as zeros, ``error_shape`` as NaN (not recorded); ``z_radius`` as 0 unless finite and
        >= 0. Raises ProtocolError when a value cannot go on the wire."""
        if cert is None:
            return cls.trusted(
                run=run,
                k=k,
                link=link,
                u=u,
                status="" if status is None else status,
                step_time=step_time,
                plan=plan,
                certificate=certificate,
                neighbours_missing=tuple(neighbours_missing),
            )
        names = _rated_names(RATE_TICK)
        values = dict(zip(names, _rated_getter(RATE_TICK)(cert)))
        n, p = cert.Q.shape[0], cert.K.shape[1]
        if not arrays:
            for name in ("x_hat", "z_hat", "error_shape"):
                values[name] = TICK_SPECS[name][1]()
        else:
            if cert.x_hat.shape != (n,):
                values["x_hat"] = np.full(n, np.nan)
            if cert.z_hat.shape != (p,):
                values["z_hat"] = np.zeros(p)
            if cert.error_shape.shape != cert.Q.shape:
                values["error_shape"] = np.full(cert.Q.shape, np.nan)
        z_radius = float(cert.z_radius)
        values["z_radius"] = z_radius if math.isfinite(z_radius) and z_radius >= 0 else 0.0
        values["lmi_min_eig"] = np.array(cert.lmi_min_eig, dtype=float)
        if detail is not None:
            values["detail"] = detail
        values.update(
            run=run,
            k=k,
            link=link,
            u=u,
            status=cert.status if status is None else status,
            step_time=step_time,
            plan=plan,
            certificate=certificate,
            neighbours_missing=tuple(neighbours_missing),
        )
        return cls._trusted(values)


@message_type("plan", version=1, dims={"n": 1})
class Plan(Message):
    """Agent i's plan after cooperative iterate q of tick k (``rd_lmpc.iterations > 1``).

    Iterate 0 is the tick's first plan; its neighbours answer with iterate 1 from it, and so on.
    The estimate of tick k carries the plan of tick k-1's last iterate; this message carries the
    iterates within tick k, told apart by ``iteration``.
    """

    link: int = link_field()
    iteration: int = spec_field(IntSpec(minimum=0), "cooperative iterate q of tick k this plan is (0: the first plan)")
    plan: np.ndarray = spec_field(
        ArraySpec((None, "n")), "predicted states x_i(k+1..k+H | k) of the iterate, shape (H, n_x)"
    )
    terminal_weight: np.ndarray = spec_field(
        ArraySpec(("n", "n"), nan_ok=True),
        "terminal weight P = gamma Q^-1 of the tick's certificate, shape (n_x, n_x); NaN: no certificate",
    )


# version 4: the part of the certificate that changes only when eq. 20 is solved again, sent when it changes;
# the per-tick part rides on the Control (version 3). Versions 2 and 3 (everything, every tick): protocol/legacy.py
@message_type("certificate", version=4, dims={"n": 1, "m": 1})
@_certificate_fields(RATE_SOLVE)
class Certificate(Message):
    """A certificate of agent i (link -1: the central controller): what a solve of eq. 20 proved.

    Published when the gains in force change (a new solve; not while a solution is re-checked and kept), at the
    tick ``k`` it is first in force: ``(link, k)`` is its id, and each Control names the one in force at its tick
    by that ``k`` (``Control.certificate``; a node decides once per tick, so it issues at most one per tick).
    The fields of :class:`~rdlmpc.agents.base.LMICertificate` of rate ``solve`` (finite: a tick without a
    solution has no certificate in force)."""

    link: int = link_field("link index, -1 for the central controller", minimum=-1)

    @classmethod
    def of(cls, run: str, k: int, link: int, cert: LMICertificate) -> Certificate:
        """The message of a controller's certificate, first in force at tick ``k``. Raises ProtocolError when a
        value cannot go on the wire (NaN, inf from a solver)."""
        return cls.trusted(run=run, k=k, link=link, **{name: getattr(cert, name) for name in _rated_names(RATE_SOLVE)})

    def same_gains(self, cert: LMICertificate) -> bool:
        """Whether ``cert``'s fields of rate ``solve`` are this message's, bit for bit (then no new one is sent)."""
        return all(_same(getattr(self, name), getattr(cert, name)) for name in _rated_names(RATE_SOLVE))

    def joined(self, control: Control) -> LMICertificate:
        """The tick's certificate: this message's fields and ``control``'s per-tick part, as the controller
        returned it (the one certificate type)."""
        values = {name: getattr(self, name) for name in _rated_names(RATE_SOLVE)}
        values.update({name: getattr(control, name) for name in _rated_names(RATE_TICK)})
        values["lmi_min_eig"] = tuple(control.lmi_min_eig.tolist())
        return LMICertificate(status=control.status, **values)


def _same(a: Any, b: Any) -> bool:
    """Bit for bit: arrays by shape and bytes, NaN equal to NaN."""
    if isinstance(a, np.ndarray):
        b = np.asarray(b, dtype=float)
        return a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, tuple):
        return a == tuple(b)
    return a == b or (a != a and b != b)


@message_type("truth", version=2, dims={"X": 1, "W": 1, "Y": 1})
class PlantTruth(Message):
    """True plant state and noises at tick k (analysis only)."""

    x: np.ndarray = spec_field(ArraySpec(("X",)), "true state of every agent, stacked, shape (n_states,)")
    weights: np.ndarray = spec_field(ArraySpec(("W",)), "uncertainty weights lambda_i(k) of every agent, stacked")
    w: np.ndarray = spec_field(ArraySpec(("X",)), "process noise applied")
    # not `v`: that key carries the message version on the wire
    v_noise: np.ndarray = spec_field(ArraySpec(("Y",)), "measurement noise applied, shape (n_outputs,)")
    t: float = spec_field(FloatSpec(), "simulation time [s]")


def _plant_stats_v3(payload: dict) -> dict:
    """A version-3 PlantStats payload as version 4: before scheduled decisions no link was ``scheduled``."""
    if "scheduled" in payload:
        raise ProtocolError("PlantStats.scheduled", "unknown field in version 3")
    return {**payload, "scheduled": []}


# version 4: the links whose input came from their plan by the schedule (run.decide_every)
@message_type("stats", version=4, dims={"U": 1}, upgrades={3: _plant_stats_v3})
class PlantStats(Message):
    """What the plant applied at tick k and its deadline bookkeeping."""

    u_applied: np.ndarray = spec_field(ArraySpec(("U",)), "inputs applied, every agent's stacked, shape (n_inputs,)")
    held: tuple[int, ...] = links_field("links whose input was held")
    zeroed: tuple[int, ...] = links_field("links whose input was zeroed")
    planned: tuple[int, ...] = links_field("links whose input missed and came from their last plan (Control.plan)")
    deadline_misses_total: int = spec_field(IntSpec(minimum=0), "deadline misses so far")
    tick_wall: float = spec_field(FloatSpec(), "wall time of the tick [s]")
    stage_cost: float = spec_field(FloatSpec(), "stage cost at tick k")
    # last: the one field with a default (built without it, no link was scheduled)
    scheduled: tuple[int, ...] = spec_field(
        ListSpec(IntSpec(minimum=0, link=True), unique=True),
        "links off their decision schedule (run.decide_every), their input the row of their last plan: not a miss",
        default_factory=tuple,
    )


@message_type("heartbeat")
class Heartbeat(Message):
    """Periodic liveness and counters of one node."""

    node: str = spec_field(StrSpec(name=True), "node name, e.g. 'agent-0'")
    seq: int = spec_field(IntSpec(minimum=0), "heartbeat sequence number")
    wall: float = spec_field(FloatSpec(), "wall clock [s]")
    stats: dict[str, int] = spec_field(CountersSpec(), "counters, e.g. rejected messages")


def _run_event_v1(payload: dict) -> dict:
    """A version-1 RunEvent payload as version 2. Version 1 had no ``counters``: a ``stopped`` event
    carried them as a JSON object in its ``detail`` (``{"sent.Control": 30, ...}``); they are parsed
    here, once, strictly (a detail that is not such an object is a ProtocolError naming it)."""
    if "counters" in payload:
        raise ProtocolError("RunEvent.counters", "unknown field in version 1")
    detail = payload.get("detail")
    out = {**payload, "v": RunEvent.VERSION, "counters": {}}
    if payload.get("event") == "stopped" and isinstance(detail, str) and detail.startswith("{"):
        where = "RunEvent.detail"
        try:
            counters = json.loads(detail)
        except json.JSONDecodeError as exc:
            raise ProtocolError(where, f"version 1 counters are not valid JSON ({exc.msg} at {exc.pos})") from None
        except (ValueError, RecursionError) as exc:  # a number too long to convert; nesting too deep
            raise ProtocolError(where, f"version 1 counters are not valid JSON ({type(exc).__name__})") from None
        # the entries checked as the field's own (non-empty names, 64-bit ints >= 0), named as the detail
        out["counters"] = CountersSpec().coerce(where, counters, {})
        out["detail"] = ""
    return out


# version 2: the counters as their own field, not JSON in the detail
@message_type("events", version=2, upgrades={1: _run_event_v1})
class RunEvent(Message):
    """Life-cycle event of a node (started, ready, died, liveliness_lost, stopped)."""

    node: str = spec_field(StrSpec(name=True), "node name")
    event: str = spec_field(StrSpec(), "event name")
    detail: str = spec_field(StrSpec(), "free text")
    counters: dict[str, int] = spec_field(
        CountersSpec(), "the node's counters in its last event, 'stopped'; else empty", default_factory=dict
    )

    def sent(self) -> dict[str, int]:
        """What the node says it published, by message type (its ``sent.<Type>`` counters)."""
        return {name[len("sent.") :]: int(n) for name, n in self.counters.items() if name.startswith("sent.")}


@message_type("log")
class NodeLog(Message):
    """A log record of a node (WARNING and above), forwarded by its handler (protocol/nodelog.py)."""

    node: str = spec_field(StrSpec(name=True), "node name")
    level: int = spec_field(IntSpec(minimum=0), "Python logging level (30 WARNING, 40 ERROR, 50 CRITICAL)")
    logger: str = spec_field(StrSpec(), "name of the logger")
    text: str = spec_field(StrSpec(), "the record's message")
    file: str = spec_field(StrSpec(), "source file of the log call ('' if unknown)")
    line: int = spec_field(IntSpec(minimum=0), "line of the log call (0 if unknown)")
    wall: float = spec_field(FloatSpec(), "sender's wall clock when logged [s]")
    dropped: int = spec_field(IntSpec(minimum=0), "records the sender dropped over its rate cap just before this one")


MESSAGE_TYPES: tuple[type[Message], ...] = (
    Measurement,
    Estimate,
    Control,
    Certificate,
    PlantTruth,
    PlantStats,
    Heartbeat,
    RunEvent,
    NodeLog,
    Plan,
    *TOPOLOGY_TYPES,
    TopologyReport,
)
_BY_SCHEMA: dict[str, type[Message]] = {t.SCHEMA: t for t in MESSAGE_TYPES}


def system_dims(system: Any, neighbours: Callable[[int], Any] | None = None) -> Callable[[Message], dict[str, int]]:
    """What a receiver expects of a message's dimension symbols, from the run's system.

    ``system`` is a :class:`rdlmpc.plant.system.System` (duck-typed: ``agents`` with ``n_x``,
    ``n_u``, ``n_y``; totals ``n_states``, ``n_inputs``, ``n_outputs``, ``n_weights``). Use with
    :meth:`Message.check_dims`: a well-formed message of the wrong size for its agent is
    rejected like any other bad input. ``neighbours(i)``: agent ``i``'s neighbours now, where they change while
    the run goes (plug and play: a link's ``p``, its neighbours' stacked states, is that of the topology in
    force); default: the system's.
    """
    agents = system.agents
    whole = {"X": system.n_states, "U": system.n_inputs, "Y": system.n_outputs, "W": system.n_weights}
    central = {"n": system.n_states, "m": system.n_inputs, "p": 0}
    per_agent = [
        {"n": a.n_x, "ny": a.n_y, "m": a.n_u, "p": sum(agents[j].n_x for j in system.neighbours(i))}
        for i, a in enumerate(agents)
    ]

    def dims(msg: Message) -> dict[str, int]:
        link = getattr(msg, "link", None)
        if link is None:
            return whole
        if link >= len(per_agent):
            return {}  # an index past the system is the link check's to reject (decode with n_links)
        if link < 0:
            return central
        if neighbours is None:
            return per_agent[link]
        return {**per_agent[link], "p": sum(agents[j].n_x for j in neighbours(link))}

    return dims


def by_schema(name: str) -> type[Message]:
    """Message type of a schema name, e.g. ``"rdlmpc.Estimate"``.

    Raises
    ------
    ProtocolError
        Unknown schema name.
    """
    try:
        return _BY_SCHEMA[name]
    except (KeyError, TypeError):
        raise ProtocolError("schema", f"unknown schema {name!r}") from None


def decode_any(data: bytes, *, run: str | None = None, n_links: int | None = None) -> Message:
    """Decode a payload of any type, dispatching on its ``"schema"`` key.

    Parameters
    ----------
    data : bytes
    run, n_links : optional
        As in :meth:`Message.decode`.

    Returns
    -------
    Message
    """
    msg = fast_decode_any(MESSAGE_TYPES, data)
    if msg is not None:
        return msg.check_context(run=run, n_links=n_links)
    payload = unpack_payload("Message", data)
    if "schema" not in payload:
        raise ProtocolError("Message.schema", "missing field")
    schema = payload["schema"]
    if not isinstance(schema, str) or schema not in _BY_SCHEMA:
        raise ProtocolError("Message.schema", f"unknown schema {schema!r}")
    return _BY_SCHEMA[schema]._from_payload(payload, run=run, n_links=n_links)
