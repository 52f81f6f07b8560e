"""The one typed, validated run configuration, read from TOML; unknown keys are rejected.

Every section is a frozen dataclass defined next to the code it configures (the systems in
``plant``, the controllers in ``agents``); this module only composes them and turns
a TOML table into them, naming the offending field on any error::

    [run]          method, Ts, duration, seed, mode, deadlines
    the system, exactly one of:
      [system] + [[agent]] + [[coupling]]   any system, written out (plant.system)
      [chain]      the paper's link chain (generator; the default)
      [platoon] [grid] [ring]               the other case studies (generators, plant.cases)
    [uncertainty]  kind, value, weights, hold, period, amplitude
    [noise]        process, measurement
    [estimator]    form, sigma0
    [rd_lmpc] [c_mpc] [d_mpc] [l1]   each method's tuning

The cost weights ``M_i``, ``R_i`` are the system's (each agent's), used by every method and
every reported cost.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

from ..agents.cmpc_params import CMPCParams, check_size
from ..agents.dmpc_params import DMPCParams
from ..agents.l1_params import L1Params
from ..agents.methods import Method, MethodParams, check_method, iterations_of
from ..agents.rdlmpc_params import RDLMPCParams
from ..plant.cases import GridSpec, PlatoonSpec, RingSpec
from ..plant.discrete import discretise
from ..plant.model import ChainSpec
from ..plant.plant import Scenario
from ..plant.system import System
from ..plant.topology import Event, TopologySection, events_from_tables
from ..plant.uncertainty import NoiseSpec, UncertaintySpec, check_uncertainty
from ..plant.validate import ConfigError, check_keys, integer
from .limits import LimitsSection, check_counts, generator_agents, precount

#: The generators, by their config table: each has ``system()``, ``as_config()`` and a count.
GENERATORS: dict[str, type] = {"chain": ChainSpec, "platoon": PlatoonSpec, "grid": GridSpec, "ring": RingSpec}
#: The tables of a system written out (``plant.system``).
SYSTEM_TABLES = ("system", "agent", "coupling")

MODES = ("lockstep", "realtime")
#: ``estimator.form``: the DKF's covariance update.
ESTIMATOR_FORMS = ("consistent", "paper")
#: ``run.on_control_failure``: a control failure ends the command with its exit code, or is only reported.
CONTROL_FAILURE = ("fail", "report")


@dataclass(frozen=True)
class RunSection:
    """``[run]``: what to run and how the runtime paces it.

    Parameters
    ----------
    method : str
        ``rd-lmpc``, ``c-mpc``, ``d-mpc`` or ``l1``.
    Ts : float
        Sample time [s] (our assumption: the paper gives none).
    duration : float
        Simulated time of the run [s].
    seed : int
        Seed of ``alpha(t)`` and the noise.
    mode : str
        ``lockstep`` (the plant waits for every input up to ``input_deadline``) or ``realtime``
        (the plant ticks on the wall clock every ``Ts``).
    input_deadline : float
        Lockstep: how long the plant waits for the inputs of a tick before holding the last ones [s]; at tick 0
        (in real time too) five times as long: every controller's first decision is its most expensive.
    neighbour_deadline : float
        How long an agent waits for its neighbours' estimates before using its own prediction [s].
    zero_after : int
        Ticks of held input, once a silent link's last plan has run out, after which the plant
        applies zero to it [ticks].
    input_plans : bool
        Each input goes out with the controller's planned inputs for the next ticks, which the
        plant applies while that link's inputs miss their deadline (packetized predictive
        control, ``plant/policy.py``); false: the plant only holds, then zeroes [-].
    decide_every : int
        Scheduled decisions: agent ``i`` runs its controller (and sends its input, plan and
        certificate) only on ticks ``k`` with ``k % decide_every == i % decide_every``, staggered
        so the decisions' CPU spreads evenly over the ticks; on the others it runs its filter only
        and the plant applies the row of its last plan for the tick (policy ``scheduled``, not a
        miss; ``docs/reliability.md``). 1: every agent decides every tick. Needs ``input_plans``,
        one plan per sample (``rd_lmpc.iterations = 1``), a distributed method and plans of at
        least ``decide_every - 1`` rows (the horizon) [ticks].
    on_control_failure : str
        What a run that completed but failed its control does (an applied input uncertified, the true
        state outside the certified set beyond its confidence, the loop diverged; docs/reliability.md,
        "Control failures"): ``fail`` (its last line says which, and the command exits with that
        failure's code; the Python API raises ``ControlFailed``) or ``report`` (the same line, exit 0,
        no exception: for studying a failing controller).
    preflight : bool
        Refuse, before anything starts, a run whose system fails the checks of docs/modelling.md, "Refusals
        before the run": each agent stabilisable and detectable at every vertex (PBH), the coupled system
        too where it has few vertices, and the method's LMI (rd-lmpc: eq. 20 per agent; c-mpc: KBM's)
        certified at the initial estimate. The refusal is one line naming the agent, what fails and what
        to change. false: run it anyway (a study of a failing controller) [-].
    """

    method: str = Method.RD_LMPC  # read as a string, held as a Method (__post_init__)
    Ts: float = 0.1
    duration: float = 20.0
    seed: int = 0
    mode: str = "lockstep"
    input_deadline: float = 2.0
    neighbour_deadline: float = 1.0
    zero_after: int = 10
    input_plans: bool = True
    decide_every: int = 1
    on_control_failure: str = "fail"
    preflight: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "method", check_method(self.method))  # a Method from here on
        if self.mode not in MODES:
            raise ConfigError(f"run.mode: expected one of {list(MODES)}, got {self.mode!r}")
        for name in ("Ts", "duration", "input_deadline", "neighbour_deadline"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and v < float("inf")):
                raise ConfigError(f"run.{name}: must be a positive number of seconds, got {v!r}")
        if round(self.duration / self.Ts) < 1:
            raise ConfigError(f"run.duration: shorter than one sample ({self.duration} < Ts = {self.Ts})")
        integer("run.seed", self.seed, 0)
        integer("run.zero_after", self.zero_after, 0)
        if not isinstance(self.input_plans, bool):
            raise ConfigError(f"run.input_plans: expected true or false, got {self.input_plans!r}")
        if not isinstance(self.preflight, bool):
            raise ConfigError(f"run.preflight: expected true or false, got {self.preflight!r}")
        d = self.decide_every
        integer("run.decide_every", d, 1)
        if self.on_control_failure not in CONTROL_FAILURE:
            raise ConfigError(
                f"run.on_control_failure: expected one of {list(CONTROL_FAILURE)}, got {self.on_control_failure!r}"
            )


@dataclass(frozen=True)
class EstimatorSection:
    """``[estimator]``: the DKF's covariance form and the initial prior variance.

    Parameters
    ----------
    form : str
        Covariance update of the DKF: ``consistent`` (the neighbour term is the error left after
        the ``L_ij`` correction) or ``paper`` (eq. 28-34, made symmetric); ``docs/modelling.md``.
    sigma0 : float
        Variance of the initial prior, ``Sigma_i(0|-1) = sigma0 I`` around the known ``x(0)`` [state^2].
    """

    form: str = "consistent"
    sigma0: float = 1e-4

    def __post_init__(self) -> None:
        if self.form not in ESTIMATOR_FORMS:
            raise ConfigError(f"estimator.form: expected 'paper' or 'consistent', got {self.form!r}")
        if not self.sigma0 > 0:
            raise ConfigError(f"estimator.sigma0: must be > 0, got {self.sigma0!r}")


@dataclass(frozen=True)
class RunConfig:
    """The whole configuration of a run. Build with :func:`load` or :func:`from_dict`.

    The system comes from exactly one of ``system`` (written out), ``chain``, ``platoon``,
    ``grid`` or ``ring`` (generators); with none given, the paper's chain. :attr:`system_spec`
    is the resulting :class:`~rdlmpc.plant.system.System`.
    """

    run: RunSection = field(default_factory=RunSection)
    chain: ChainSpec | None = None
    platoon: PlatoonSpec | None = None
    grid: GridSpec | None = None
    ring: RingSpec | None = None
    system: System | None = None
    uncertainty: UncertaintySpec = field(default_factory=UncertaintySpec)
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    estimator: EstimatorSection = field(default_factory=EstimatorSection)
    rd_lmpc: RDLMPCParams = field(default_factory=RDLMPCParams)
    c_mpc: CMPCParams = field(default_factory=CMPCParams)
    d_mpc: DMPCParams = field(default_factory=DMPCParams)
    l1: L1Params = field(default_factory=L1Params)
    limits: LimitsSection = field(default_factory=LimitsSection)
    topology: TopologySection = field(default_factory=TopologySection)
    #: the ``[[event]]`` tables: changes of the topology (plug and play, :mod:`~rdlmpc.plant.topology`)
    event: tuple[Event, ...] = ()

    def __post_init__(self) -> None:
        given = [name for name in ("system", *GENERATORS) if getattr(self, name) is not None]
        if len(given) > 1:
            raise ConfigError(
                f"{given[1]}: a config describes one system; it also has [{given[0]}]"
                + (" (the [system] tables)" if "system" in given[:2] else "")
            )
        if not given:
            object.__setattr__(self, "chain", ChainSpec())
        src = getattr(self, self.source)  # its size before it is built: a generator builds every agent
        check_counts(
            self.limits,
            agents=src.n_agents if isinstance(src, System) else generator_agents(src),
            ticks=self.run.duration / self.run.Ts,
        )
        system = self.system_spec
        check_counts(self.limits, vertices=max(a.n_vertices for a in system.agents))
        check_uncertainty(system, self.uncertainty)
        if self.run.method.centralized:
            if self.event or not all(a.present for a in system.agents):
                raise ConfigError(
                    f"run.method: plug and play ([[event]], agents absent at the start) needs a "
                    f"distributed method (one agent per process), not {self.run.method.value}"
                )
            check_size(discretise(system, self.run.Ts), self.c_mpc)
        if self.run.decide_every > 1:
            self._check_schedule()
        if (self.event or not all(a.present for a in system.agents)) and (
            self.run.decide_every > 1 or iterations_of(self.run.method, self.method_params) > 1
        ):
            raise ConfigError(
                "plug and play ([[event]], agents absent at the start) runs with run.decide_every = 1 "
                "and rd_lmpc.iterations = 1 (the scheduled and cooperative steps across a change are "
                "not built)"
            )
        for a in system.agents:  # the noise at every agent's dimensions, named on error
            from ..plant.uncertainty import noise_of

            noise_of(a, self.noise)

    def _check_schedule(self) -> None:
        why = self.schedule_problem(self.run.decide_every)
        if why is not None:
            raise ConfigError(why)

    def schedule_problem(self, d: int) -> str | None:
        """Why this config cannot run with ``run.decide_every = d`` (None: it can). Scheduled decisions need the
        plans, a distributed method, one plan per sample and plans that reach the agent's next decision."""
        if d <= 1:
            return None
        method = self.run.method
        if not self.run.input_plans:
            return (
                f"run.decide_every = {d} needs run.input_plans = true: the plant applies the plans between an "
                "agent's decisions"
            )
        if method.centralized:
            return (
                f"run.decide_every = {d}: scheduled decisions are for the distributed methods (one agent per "
                f"link), not {method.value}"
            )
        if iterations_of(method, self.method_params) > 1:
            return (
                f"run.decide_every = {d} needs rd_lmpc.iterations = 1: an agent between its decisions sends "
                "no iterates for its neighbours' cooperative iterations"
            )
        rows = self.plan_rows
        if rows < d - 1:
            return (
                f"run.decide_every = {d}: {method.value}'s plans have {rows} rows (from its horizon), the "
                f"{d - 1} ticks between two decisions need {d - 1}"
            )
        return None

    @property
    def plan_rows(self) -> int:
        """Rows of the input plan a link's controller sends: RD-LMPC's is its certified law rolled along its H
        predicted states, D-MPC's its QP's inputs after the first; L1 plans nothing."""
        return {Method.RD_LMPC: self.rd_lmpc.horizon, Method.D_MPC: self.d_mpc.horizon - 1}.get(self.run.method, 0)

    @property
    def source(self) -> str:
        """Which table the system comes from: ``system`` or a generator's name."""
        return next(name for name in ("system", *GENERATORS) if getattr(self, name) is not None)

    @cached_property
    def system_spec(self) -> System:
        """The run's :class:`System` (built once per config)."""
        src = getattr(self, self.source)
        return self.topology.apply(src if isinstance(src, System) else src.system())

    @property
    def n_agents(self) -> int:
        return self.system_spec.n_agents

    def with_agents(self, n: int) -> "RunConfig":
        """The same config with the generator scaled to ``n`` agents (``rdlmpc run --agents N``)."""
        src = self.source
        if src == "system":
            raise ConfigError(
                "--agents: this config writes its system out ([[agent]] tables), so it fixes the "
                "number of agents; --agents scales a generator ([chain], [platoon], [grid], [ring])"
            )
        integer("--agents", n, 1)
        gen = getattr(self, src)
        return self.replace(**{src: gen.with_count(n).as_config()})

    @property
    def scenario(self) -> Scenario:
        r = self.run
        return Scenario(
            system=self.system_spec,
            Ts=r.Ts,
            uncertainty=self.uncertainty,
            noise=self.noise,
            duration=r.duration,
            seed=r.seed,
            events=self.event,
        )

    @property
    def plans_per_tick(self) -> int:
        """Plan messages each agent sends per tick besides its estimate (cooperative iterations)."""
        return iterations_of(self.run.method, self.method_params) - 1

    @property
    def method_params(self) -> MethodParams:
        return MethodParams(
            rd_lmpc=self.rd_lmpc,
            c_mpc=self.c_mpc,
            d_mpc=self.d_mpc,
            l1=self.l1,
            dkf_form=self.estimator.form,
            sigma0=self.estimator.sigma0,
        )

    def to_dict(self) -> dict[str, Any]:
        """A plain dict that :func:`from_dict` turns back into an equal config (TOML/JSON-safe).

        Only the table the system comes from is written (a written-out system as its
        ``system``, ``agent`` and ``coupling`` tables).
        """
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "event" and not v:
                continue  # no [[event]] tables: the file form of a run without changes is unchanged
            if f.name in ("system", *GENERATORS):
                if v is None:
                    continue
                if isinstance(v, System):
                    out.update(v.to_dict())
                    continue
            out[f.name] = _to_plain(v)
        return out

    def replace(self, **sections: dict[str, Any]) -> "RunConfig":
        """A copy with some fields of some sections changed, e.g. ``replace(run={"seed": 3})``.

        Naming a generator that is not this config's source switches to it (its other fields
        default): ``replace(grid={"rows": 2})`` runs a 2 x 3 grid whatever the system was.
        """
        d = self.to_dict()
        for name, changes in sections.items():
            if name in GENERATORS and name not in d:
                for other in ("system", "agent", "coupling", *GENERATORS):
                    d.pop(other, None)
                d[name] = dict(changes)
                continue
            if name not in d:
                raise ConfigError(f"{name}: unknown section; expected one of {sorted(d)}")
            d[name] = {**d[name], **changes}
        return from_dict(d)


#: Keys that moved from the method tables to the system, with where they went.
_MOVED = {
    "M": "the cost weights are the system's: set M and R in [chain] (or the generator's table), or in each [[agent]]",
    "R": None,
}


def _to_plain(obj: Any) -> Any:
    if hasattr(obj, "as_config"):
        return obj.as_config()
    if isinstance(obj, Method):
        return obj.value
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [_to_plain(v) for v in obj]
    return obj


def _build(cls: type, data: Any, path: str) -> Any:
    names = sorted(f.name for f in dataclasses.fields(cls))
    moved = sorted(set(data) - set(names)) if isinstance(data, dict) else []
    if moved and path in ("rd_lmpc", "c_mpc", "d_mpc") and moved[0] in _MOVED:
        raise ConfigError(f"{path}.{moved[0]}: no longer a method setting; {_MOVED['M']}")
    check_keys(path, data, tuple(names))
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        hint = hints[key]
        where = f"{path}.{key}" if path else key
        if typing.get_origin(hint) in (typing.Union, types.UnionType):  # `Spec | None`: a table, or absent
            inner = [h for h in typing.get_args(hint) if h is not type(None)]
            if len(inner) == 1 and dataclasses.is_dataclass(inner[0]):
                hint = inner[0]
        if dataclasses.is_dataclass(hint):
            kwargs[key] = _build(hint, value, where)
        else:
            kwargs[key] = _coerce(hint, value, where)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{path or 'config'}: {exc}") from exc


def _coerce(hint: Any, value: Any, where: str) -> Any:
    """Check a TOML value against a field's type; lists become tuples for tuple fields."""
    options = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    if value is None and type(None) in options:
        return None
    for opt in options:
        origin = typing.get_origin(opt) or opt
        if origin is tuple and isinstance(value, list):
            return tuple(tuple(v) if isinstance(v, list) else v for v in value)
        if opt is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if opt is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if opt is bool and isinstance(value, bool):
            return value
        if opt is str and isinstance(value, str):
            return value
    raise ConfigError(f"{where}: expected {_type_name(hint)}, got {type(value).__name__} {value!r}")


def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def from_dict(data: dict[str, Any]) -> RunConfig:
    """Validate a nested dict (e.g. parsed TOML) into a :class:`RunConfig`."""
    if not isinstance(data, dict):
        raise ConfigError(f"config: expected a table, got {type(data).__name__}")
    data = dict(data)
    events = data.pop("event", None)
    tables = {k: data.pop(k) for k in SYSTEM_TABLES if k in data}
    system = None
    if tables:
        if "agent" not in tables:
            raise ConfigError("agent: a [system] needs at least one [[agent]] table")
        # counted before any agent is validated (each costs milliseconds): protocol/limits.py
        check_counts(
            _build(LimitsSection, data.get("limits", {}), "limits"),
            agents=len(tables["agent"]) if isinstance(tables["agent"], list) else None,
        )
        system = System.from_dict(tables)
    cfg = _build(RunConfig, data, "")
    if system is not None:
        if cfg.source != "chain" or "chain" in data:
            raise ConfigError(f"{cfg.source}: a config describes one system; it also has the [system] tables")
        cfg = dataclasses.replace(cfg, chain=None, system=system)
    if events is not None:
        cfg = dataclasses.replace(
            cfg, event=events_from_tables(cfg.system_spec, events, cfg.run.Ts, cfg.scenario.n_ticks)
        )
    return cfg


def loads(text: str) -> RunConfig:
    """Parse TOML text."""
    precount(text.encode(), "config")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config: not valid TOML: {exc}") from exc
    return from_dict(data)


def load(path: str) -> RunConfig:
    """Read a TOML file."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
        precount(raw, f"config: {path}")
        data = tomllib.loads(raw.decode("utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"config: no such file: {path}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config: {path} is not valid TOML: not UTF-8 ({exc.reason})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config: {path} is not valid TOML: {exc}") from exc
    return from_dict(data)


PRESETS = ("paper", "fast", "platoon", "grid", "ring", "kbm", "platoon_merge", "formation")


def preset(name: str) -> RunConfig:
    """A named preset, shipped as TOML in ``rdlmpc.protocol/presets`` (beside the config that reads them).

    ``paper``: the 3-link case of eq. 37 with the paper's weights and bounds (equal to the
    defaults of every section; a test keeps the two in step). ``fast``: the same with
    ``rd_lmpc.lmi_reuse = true`` (eq. 20 solved only when the last solution stops certifying)
    and ``rd_lmpc.lmi_headroom = 1.1`` (solved with room to keep certifying). ``platoon``,
    ``grid``, ``ring``: the other case studies (``docs/cases.md``); ``kbm``: Kothare,
    Balakrishnan and Morari's single-system benchmark, written out as a ``[system]``.
    """
    if name not in PRESETS:
        raise ConfigError(f"preset: unknown preset {name!r}; known: {list(PRESETS)}")
    from importlib.resources import files

    return loads(files("rdlmpc.protocol").joinpath("presets", f"{name}.toml").read_text())


__all__ = ["RunConfig", "RunSection", "EstimatorSection", "load", "loads", "from_dict", "preset", "MODES"]
