"""The configuration reference, generated: every key with its value, type, unit and one line of help,
and a JSON Schema for editors.

One source of truth: the ``Parameters`` section of each section's dataclass docstring (the class
next to the code it configures). A field's help is the first sentence of its entry there; its unit
is the first ``[unit]`` of that entry outside code spans (``[s]``, ``[kN s/m]``, ``[-]`` for a
dimensionless number); a field whose values carry the system's own units says ``[system units]``.
A test checks that every key of every table is documented there and every number has a unit, so
a new field without them fails the suite rather than drifting from this reference.

Pure: no I/O (the CLI prints and writes).
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import types
import typing
from dataclasses import dataclass
from typing import Any

from ..agents.base import BACKENDS
from ..agents.methods import METHODS
from ..agents.rdlmpc_params import BETA_RULES, CERTIFY_BALLS, CERTIFY_MODES
from ..plant.system import TIME_DOMAINS, Agent, Coupling, System
from ..plant.topology import Event
from ..plant.uncertainty import UNCERTAINTY_KINDS, UncertaintySpec
from .config import CONTROL_FAILURE, ESTIMATOR_FORMS, GENERATORS, MODES, RunConfig

#: The tables of a written-out system, each documented by its class; ``[[coupling]]`` spells
#: ``src``/``dst`` as ``from``/``to`` in a file.
SYSTEM_CLASSES: dict[str, type] = {"system": System, "agent": Agent, "coupling": Coupling, "event": Event}
#: The tables that are arrays of tables (``[[agent]]``).
ARRAY_TABLES = ("agent", "coupling", "event")
COUPLING_KEYS = {"from": "src", "to": "dst"}

#: JSON Schema draft the generated schema declares.
SCHEMA_DRAFT = "https://json-schema.org/draft/2020-12/schema"


#: A unit in a docstring: ``[-]``, or ``[...]`` starting with a letter or ``1/`` (not an interval like ``[0, 1)``).
_UNIT = r"\s*\[(-|1/[^\]\[]+|[A-Za-z][^\]\[]*)\]"


@dataclass(frozen=True)
class FieldDoc:
    """What a docstring says of one field."""

    type: str
    text: str
    own_unit: str | None = None  #: this name's unit, for an entry that documents several names

    @property
    def help(self) -> str:
        """The first sentence, code spans unquoted."""
        parts = re.split(r"(``.*?``)", self.text)  # units are stripped outside code spans only (they have a column)
        text = "".join(p[2:-2] if p.startswith("``") else re.sub(_UNIT, "", p) for p in parts)
        text = " ".join(text.split())
        m = re.match(r"(.+?)(?<!\beq)(?<!e\.g)(?<!i\.e)(?<!\.)\.(?=\s|$)", text)  # "eq. 35" ends no sentence
        return m.group(1) if m else text

    @property
    def units(self) -> tuple[str, ...]:
        """Every ``[unit]`` outside code spans: ``[-]``, or text starting with a letter or ``1/``
        (so an interval such as ``[0, 1)`` is not one)."""
        plain = re.sub(r"``.*?``", "", self.text)
        return tuple(m.group(1) for m in re.finditer(_UNIT, plain))

    @property
    def unit(self) -> str | None:
        return self.own_unit or (self.units[0] if self.units else None)


def section_classes() -> dict[str, type]:
    """Every table of a config file and the dataclass that documents it."""
    hints = typing.get_type_hints(RunConfig)
    out: dict[str, type] = {}
    for f in dataclasses.fields(RunConfig):
        if f.name in ("system", "event"):
            continue
        hint = hints[f.name]
        if typing.get_origin(hint) in (typing.Union, types.UnionType):
            hint = next(h for h in typing.get_args(hint) if h is not type(None))
        out[f.name] = hint
    out.update(SYSTEM_CLASSES)
    return out


def field_docs(cls: type) -> dict[str, FieldDoc]:
    """The numpydoc ``Parameters`` entries of ``cls``'s docstring, one per field name.

    ``a, b : float`` documents both ``a`` and ``b``.
    """
    doc = inspect.cleandoc(cls.__doc__ or "")
    m = re.search(r"^Parameters\n-+\n(.*?)(?=^\S[^\n]*\n-+\n|\Z)", doc, re.S | re.M)
    out: dict[str, FieldDoc] = {}
    if not m:
        return out
    entries = re.findall(r"^(\S[^\n:]*?) : ([^\n]*)\n((?:[ \t]+[^\n]*\n?|\n)*)", m.group(1), re.M)
    for names, typ, body in entries:
        text = " ".join(body.split())
        names = [n.strip() for n in names.split(",")]
        doc = FieldDoc(typ.strip(), text)
        for n, name in enumerate(names):
            # "a, b : float" with one unit per name ("inertia [kg m^2] and damping [N m s/rad]"): in order
            out[name] = FieldDoc(doc.type, text, doc.units[n]) if len(doc.units) == len(names) > 1 else doc
    return out


def _doc(table: str, key: str) -> FieldDoc | None:
    cls = section_classes()[table]
    return field_docs(cls).get(COUPLING_KEYS.get(key, key) if table == "coupling" else key)


@dataclass(frozen=True)
class Entry:
    """One key of the effective config."""

    key: str  #: dotted: ``run.Ts``, ``agent[0].A``
    value: Any
    type: str
    unit: str
    help: str


def reference(cfg: RunConfig) -> list[Entry]:
    """Every key of ``cfg`` (as :meth:`RunConfig.to_dict` writes it), in file order, documented."""
    out: list[Entry] = []
    for table, body in cfg.to_dict().items():
        rows = body if isinstance(body, list) else [body]
        for n, row in enumerate(rows):
            prefix = f"{table}[{n}]" if isinstance(body, list) else table
            for key, value in row.items():
                d = _doc(table, key)
                out.append(
                    Entry(
                        f"{prefix}.{key}",
                        value,
                        d.type if d else "?",
                        (d.unit if d else None) or "",
                        d.help if d else "(undocumented)",
                    )
                )
    return out


def _value_text(v: Any) -> str:
    import json

    return json.dumps(v, separators=(", ", ": "))


def format_reference(entries: list[Entry], width: int = 48) -> str:
    """One line per key: ``key = value  [unit]  help`` (long values cut, the full ones in ``--toml``)."""
    lines = []
    kw = max((len(e.key) for e in entries), default=0)
    for e in entries:
        v = _value_text(e.value)
        v = v if len(v) <= width else v[: width - 3] + "..."
        unit = f"[{e.unit}]" if e.unit else ""
        lines.append(f"{e.key:<{kw}} = {v:<{min(width, 24)}} {unit:<10} {e.help}")
    return "\n".join(lines)


def to_toml(cfg: RunConfig) -> str:
    """``cfg`` as a TOML file that :func:`~rdlmpc.protocol.config.loads` reads back to an equal config.

    Keys without a value (``None``) are left out (absent means the same); each key has its unit and
    help as a comment.
    """
    lines: list[str] = []
    for table, body in cfg.to_dict().items():
        rows = body if isinstance(body, list) else [body]
        for row in rows:
            lines.append(f"[[{table}]]" if isinstance(body, list) else f"[{table}]")
            for key, value in row.items():
                if value is None:
                    continue
                d = _doc(table, key)
                note = f"  # {'[' + d.unit + '] ' if d and d.unit else ''}{d.help if d else ''}".rstrip()
                lines.append(f"{_toml_key(key)} = {_toml_value(value)}{note if note.strip() != '#' else ''}")
            lines.append("")
    return "\n".join(lines)


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else _toml_value(key)


def _toml_value(v: Any) -> str:
    import json
    import math

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items() if x is not None) + "}"
    return json.dumps(v)  # str and int: TOML's basic strings are JSON's


# -- JSON Schema ---------------------------------------------------------------------------------
#: The values a string key takes: the very tuples its check refuses others with (``(table, key)``;
#: ``agent`` also for an agent's own ``uncertainty`` table). A test checks each against the loader.
ENUMS: dict[tuple[str, str], tuple[str, ...]] = {
    ("run", "method"): METHODS,
    ("run", "mode"): MODES,
    ("run", "on_control_failure"): CONTROL_FAILURE,
    ("uncertainty", "kind"): UNCERTAINTY_KINDS,
    ("estimator", "form"): ESTIMATOR_FORMS,
    ("rd_lmpc", "beta_rule"): BETA_RULES,
    ("rd_lmpc", "backend"): BACKENDS,
    ("rd_lmpc", "certify_input"): CERTIFY_MODES,
    ("rd_lmpc", "certify_ball"): CERTIFY_BALLS,
    ("c_mpc", "backend"): BACKENDS,
    ("system", "time"): TIME_DOMAINS,
}
#: The bounds of the numbers that ``[run]`` and ``[estimator]`` check (JSON Schema keywords); a test
#: checks that the loader refuses a value just past each and takes the bound itself where it is inclusive.
BOUNDS: dict[tuple[str, str], dict[str, float]] = {
    **{("run", k): {"exclusiveMinimum": 0} for k in ("Ts", "duration", "input_deadline", "neighbour_deadline")},
    ("run", "seed"): {"minimum": 0},
    ("run", "zero_after"): {"minimum": 0},
    ("run", "decide_every"): {"minimum": 1},
    ("estimator", "sigma0"): {"exclusiveMinimum": 0},
}
#: The matrices and vectors of a written-out system, by the forms their loader takes (plant/validate.py):
#: ``vertices``, one matrix or one per vertex; ``covariance``, a number (times I), the variances or the
#: matrix; ``vector_or_number``, a scalar is broadcast. A test checks every array field has one.
SHAPES: dict[tuple[str, str], str] = {
    ("agent", "A"): "vertices",
    ("agent", "B"): "vertices",
    ("coupling", "A"): "vertices",
    ("agent", "C"): "matrix",
    ("agent", "S"): "matrix",
    ("agent", "x0"): "vector",
    ("agent", "u_max"): "vector_or_number",
    **{("agent", k): "covariance" for k in ("M", "R", "process_noise", "measurement_noise")},
}
#: The shapes' schemas, under ``$defs`` (a matrix: a non-empty list of non-empty rows of numbers).
SHAPE_DEFS: dict[str, dict[str, Any]] = {
    "vector": {"type": "array", "items": {"type": "number"}, "minItems": 1},
    "matrix": {
        "type": "array",
        "items": {"$ref": "#/$defs/vector"},
        "minItems": 1,
        "description": "a matrix: a list of rows, each a list of numbers",
    },
    "vertices": {
        "anyOf": [{"$ref": "#/$defs/matrix"}, {"type": "array", "items": {"$ref": "#/$defs/matrix"}, "minItems": 1}],
        "description": "one matrix for every vertex, or a list of matrices (one per vertex)",
    },
    "covariance": {
        "anyOf": [{"type": "number"}, {"$ref": "#/$defs/vector"}, {"$ref": "#/$defs/matrix"}],
        "description": "a number (times I), the variances (a diagonal) or the matrix",
    },
    "vector_or_number": {
        "anyOf": [{"$ref": "#/$defs/vector"}, {"type": "number"}],
        "description": "a list of numbers, or one number for every entry",
    },
}


def _schema_of_key(table: str, key: str, hint: Any) -> dict[str, Any]:
    """The schema of one field: its shape (:data:`SHAPES`) or its type, with its enum and bounds."""
    if (table, key) in SHAPES:
        s: dict[str, Any] = {"$ref": f"#/$defs/{SHAPES[table, key]}"}
        optional = type(None) in typing.get_args(hint)
        return {"anyOf": [s, {"type": "null"}]} if optional else s
    s = _schema_of_hint(hint)
    if (table, key) in ENUMS:
        s["enum"] = list(ENUMS[table, key])
    s.update(BOUNDS.get((table, key), {}))
    return s


def _schema_of_hint(hint: Any) -> dict[str, Any]:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        opts = [_schema_of_hint(h) for h in typing.get_args(hint) if h is not type(None)]
        s = opts[0] if len(opts) == 1 else {"anyOf": opts}
        return {"anyOf": [s, {"type": "null"}]} if type(None) in typing.get_args(hint) else s
    if hint is bool:
        return {"type": "boolean"}
    if hint is int:
        return {"type": "integer"}
    if hint is float:
        return {"type": "number"}
    if hint is str:
        return {"type": "string"}
    if origin is tuple or hint is tuple:
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        return {"type": "array", "items": _schema_of_hint(args[0])} if args else {"type": "array"}
    if hint is complex:
        return {"type": ["number", "string"]}
    return {}  # a matrix, a nested table: checked on load, any JSON here


def _table_schema(table: str, cls: type, defaults: dict[str, Any] | None) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    props: dict[str, Any] = {}
    required = []
    for f in dataclasses.fields(cls):
        key = {v: k for k, v in COUPLING_KEYS.items()}.get(f.name, f.name) if table == "coupling" else f.name
        if table == "system" and f.name == "agents" or table == "system" and f.name == "couplings":
            continue
        if table == "agent" and f.name == "uncertainty":  # its own [uncertainty] table (None: the run's)
            s = _table_schema("uncertainty", UncertaintySpec, None)
        else:
            s = _schema_of_key(table, f.name, hints[f.name])
        d = docs.get(f.name)
        if d:
            s["description"] = d.help + (f" [{d.unit}]" if d.unit else "")
        if defaults is not None and f.name in defaults:
            s["default"] = defaults[f.name]
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            required.append(key)
        props[key] = s
    out: dict[str, Any] = {"type": "object", "additionalProperties": False, "properties": props}
    doc = inspect.cleandoc(cls.__doc__ or "").split("\n\n")[0]
    if doc:
        out["description"] = " ".join(doc.split()).replace("``", "")
    if required:
        out["required"] = required
    return out


def json_schema() -> dict[str, Any]:
    """A JSON Schema (draft 2020-12) of a run's TOML file, for editors (e.g. Taplo, VS Code's Even Better TOML).

    Every table and key with its type, default and documentation; unknown keys are refused as the
    loader refuses them; the allowed values of string keys (:data:`ENUMS`), the bounds of ``[run]``'s
    numbers (:data:`BOUNDS`) and the nesting of the system's matrices (:data:`SHAPES`). The loader
    remains the judge: the dimensions that must agree and the other ranges are checked there.
    """
    defaults = RunConfig().to_dict()
    props: dict[str, Any] = {}
    for table, cls in section_classes().items():
        if table in GENERATORS:
            d = cls().as_config()
        else:
            d = defaults.get(table) if table not in SYSTEM_CLASSES else None
        s = _table_schema(table, cls, d)
        props[table] = {"type": "array", "items": s} if table in ARRAY_TABLES else s
    return {
        "$schema": SCHEMA_DRAFT,
        "title": "rdlmpc run configuration",
        "type": "object",
        "additionalProperties": False,
        "properties": props,
        "$defs": SHAPE_DEFS,
    }


def markdown() -> str:
    """``docs/config.md``: every table and key with its default, unit and help (generated; a test keeps it current)."""
    defaults = RunConfig().to_dict()
    out = [
        "# Configuration reference",
        "",
        "Generated by `rdlmpc config show --markdown` from the docstrings of the configuration's dataclasses "
        "(`protocol/configref.py`); `tests/test_config_reference.py` fails when it is out of date. "
        "`rdlmpc config show [--preset P | --config F]` prints the effective value of every key of a run, "
        "`rdlmpc config schema` the JSON Schema ([config.schema.json](config.schema.json)).",
        "",
        "Units: SI unless the table says otherwise; `[-]` is dimensionless; `state`, `input`, `output` "
        "stand for the units of the system's states, inputs and outputs (the chain: rad and rad/s, N m, rad). "
        "The matrices of a written-out system (`[system]`, `[[agent]]`, `[[coupling]]`) are in the units "
        "the file chooses.",
        "",
    ]
    for table, cls in section_classes().items():
        if table in GENERATORS:
            d = cls().as_config()
        else:
            d = defaults.get(table, {}) if table not in SYSTEM_CLASSES else {}
        head = f"[[{table}]]" if table in ARRAY_TABLES else f"[{table}]"
        first = " ".join(inspect.cleandoc(cls.__doc__ or "").split("\n\n")[0].split()).replace("``", "`")
        out += [f"## `{head}`", "", first, "", "| key | default | unit | meaning |", "|---|---|---|---|"]
        docs = field_docs(cls)
        for f in dataclasses.fields(cls):
            if table == "system" and f.name in ("agents", "couplings"):
                continue
            key = {v: k for k, v in COUPLING_KEYS.items()}.get(f.name, f.name) if table == "coupling" else f.name
            doc = docs.get(f.name)
            dv = (
                _value_text(d[f.name])
                if f.name in d
                else (
                    "(required)"
                    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
                    else ""
                )
            )
            unit = doc.unit if doc and doc.unit else ""
            helptext = (doc.help if doc else "").replace("|", "\\|")
            out.append(f"| `{key}` | `{dv}` | {unit} | {helptext} |" if dv else f"| `{key}` | | {unit} | {helptext} |")
        out.append("")
    return "\n".join(out)


__all__ = [
    "BOUNDS",
    "ENUMS",
    "SHAPES",
    "markdown",
    "Entry",
    "FieldDoc",
    "field_docs",
    "format_reference",
    "json_schema",
    "reference",
    "section_classes",
    "to_toml",
]
