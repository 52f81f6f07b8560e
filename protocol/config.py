"""The one typed, validated run configuration, read from TOML; unknown keys are rejected.

Every section is a frozen dataclass defined next to the code it configures (the chain in
``plant.model``, the controllers in ``agents``); this module only composes them and turns
a TOML table into them, naming the offending field on any error::

    [run]          method, Ts, duration, seed, mode, deadlines
    [chain]        n_links, J_L, K_s, B_L, coupling, uncertainty, x0, u_max
    [uncertainty]  kind, value, hold, period, amplitude
    [noise]        process, measurement
    [estimator]    form, sigma0
    [rd_lmpc] [c_mpc] [d_mpc] [l1]   each method's tuning
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from ..agents.cmpc import CMPCParams
from ..agents.dmpc import DMPCParams
from ..agents.l1 import L1Params
from ..agents.methods import METHODS, MethodParams, check_method
from ..agents.rdlmpc import RDLMPCParams
from ..agents.reference import Scenario
from ..plant.model import ChainSpec, ConfigError
from ..plant.uncertainty import AlphaSignal, NoiseSpec

MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class RunSection:
    """``[run]``: what to run and how the runtime paces it.

    Parameters
    ----------
    method : str
        ``rd-lmpc``, ``c-mpc``, ``d-mpc`` or ``l1``.
    Ts : float
        Sample time in seconds (our assumption: the paper gives none).
    duration : float
        Simulated seconds.
    seed : int
        Seed of ``alpha(t)`` and the noise.
    mode : str
        ``lockstep`` (the plant waits for every input up to ``input_deadline``) or ``realtime``
        (the plant ticks on the wall clock every ``Ts``).
    input_deadline : float
        Lockstep: seconds the plant waits for the inputs of a tick before holding the last ones.
    neighbour_deadline : float
        Seconds an agent waits for its neighbours' estimates before using its own prediction.
    zero_after : int
        Ticks of held input after which the plant applies zero to a silent link.
    """

    method: str = "rd-lmpc"
    Ts: float = 0.1
    duration: float = 20.0
    seed: int = 0
    mode: str = "lockstep"
    input_deadline: float = 2.0
    neighbour_deadline: float = 1.0
    zero_after: int = 10

    def __post_init__(self) -> None:
        check_method(self.method)
        if self.mode not in MODES:
            raise ConfigError(f"run.mode: expected one of {list(MODES)}, got {self.mode!r}")
        for name in ("Ts", "duration", "input_deadline", "neighbour_deadline"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and v < float("inf")):
                raise ConfigError(f"run.{name}: must be a positive number of seconds, got {v!r}")
        if round(self.duration / self.Ts) < 1:
            raise ConfigError(f"run.duration: shorter than one sample ({self.duration} < Ts = {self.Ts})")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"run.seed: expected an integer >= 0, got {self.seed!r}")
        if not isinstance(self.zero_after, int) or self.zero_after < 0:
            raise ConfigError(f"run.zero_after: expected an integer >= 0, got {self.zero_after!r}")


@dataclass(frozen=True)
class EstimatorSection:
    """``[estimator]``: the DKF's covariance form and the initial prior variance."""

    form: str = "consistent"
    sigma0: float = 1e-4

    def __post_init__(self) -> None:
        if self.form not in ("paper", "consistent"):
            raise ConfigError(f"estimator.form: expected 'paper' or 'consistent', got {self.form!r}")
        if not self.sigma0 > 0:
            raise ConfigError(f"estimator.sigma0: must be > 0, got {self.sigma0!r}")


@dataclass(frozen=True)
class RunConfig:
    """The whole configuration of a run. Build with :func:`load` or :func:`from_dict`."""

    run: RunSection = field(default_factory=RunSection)
    chain: ChainSpec = field(default_factory=ChainSpec)
    uncertainty: AlphaSignal = field(default_factory=AlphaSignal)
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    estimator: EstimatorSection = field(default_factory=EstimatorSection)
    rd_lmpc: RDLMPCParams = field(default_factory=RDLMPCParams)
    c_mpc: CMPCParams = field(default_factory=CMPCParams)
    d_mpc: DMPCParams = field(default_factory=DMPCParams)
    l1: L1Params = field(default_factory=L1Params)

    @property
    def scenario(self) -> Scenario:
        r = self.run
        return Scenario(chain=self.chain, Ts=r.Ts, uncertainty=self.uncertainty, noise=self.noise,
                        duration=r.duration, seed=r.seed)

    @property
    def method_params(self) -> MethodParams:
        return MethodParams(rd_lmpc=self.rd_lmpc, c_mpc=self.c_mpc, d_mpc=self.d_mpc, l1=self.l1,
                            dkf_form=self.estimator.form, sigma0=self.estimator.sigma0)

    def to_dict(self) -> dict[str, Any]:
        """A plain dict that :func:`from_dict` turns back into an equal config (TOML/JSON-safe)."""
        return _to_plain(self)

    def replace(self, **sections: dict[str, Any]) -> "RunConfig":
        """A copy with some fields of some sections changed, e.g. ``replace(run={"seed": 3})``."""
        d = self.to_dict()
        for name, changes in sections.items():
            if name not in d:
                raise ConfigError(f"{name}: unknown section; expected one of {sorted(d)}")
            d[name] = {**d[name], **changes}
        return from_dict(d)


def _to_plain(obj: Any) -> Any:
    if hasattr(obj, "as_config"):
        return obj.as_config()
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [_to_plain(v) for v in obj]
    return obj


def _build(cls: type, data: Any, path: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'config'}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f"{path}.{unknown[0]}" if path else unknown[0]
        raise ConfigError(f"{where}: unknown key (known: {', '.join(sorted(names))})")
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        hint = hints[key]
        where = f"{path}.{key}" if path else key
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
    return _build(RunConfig, data, "")


def loads(text: str) -> RunConfig:
    """Parse TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config: not valid TOML: {exc}") from exc
    return from_dict(data)


def load(path: str) -> RunConfig:
    """Read a TOML file."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError as exc:
        raise ConfigError(f"config: no such file: {path}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config: {path} is not valid TOML: {exc}") from exc
    return from_dict(data)


PRESETS = ("paper", "fast")


def preset(name: str) -> RunConfig:
    """A named preset, shipped as TOML in ``rdlmpc.launch/presets``.

    ``paper``: the 3-link case of eq. 37 with the paper's weights and bounds (equal to the
    defaults of every section; a test keeps the two in step). ``fast``: the same with
    ``rd_lmpc.lmi_reuse = true`` (eq. 20 solved only when the last solution stops certifying)
    and ``rd_lmpc.lmi_headroom = 1.1`` (solved with room to keep certifying).
    """
    if name not in PRESETS:
        raise ConfigError(f"preset: unknown preset {name!r}; known: {list(PRESETS)}")
    from importlib.resources import files

    return loads(files("rdlmpc.launch").joinpath("presets", f"{name}.toml").read_text())


__all__ = ["RunConfig", "RunSection", "EstimatorSection", "load", "loads", "from_dict", "preset", "METHODS", "MODES"]
