"""The configuration reference: every key documented with its help (and a unit for every number),
``rdlmpc config show`` printing the effective config, and the committed schema and reference current."""

from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path

import pytest

from rdlmpc.launch.cli import main
from rdlmpc.protocol.config import PRESETS, loads, preset
from rdlmpc.protocol.configref import (
    SYSTEM_CLASSES,
    field_docs,
    json_schema,
    markdown,
    reference,
    section_classes,
    to_toml,
)

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _is_number(hint) -> bool:
    """float, or a tuple of floats, or either or None: the fields that need a unit."""
    return "float" in str(hint)


def test_every_key_of_every_table_has_help_and_every_number_a_unit() -> None:
    missing, unitless = [], []
    for table, cls in section_classes().items():
        docs = field_docs(cls)
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            d = docs.get(f.name)
            if d is None or not d.help:
                missing.append(f"{table}.{f.name}")
            # a written-out system's matrices are in the units its file chooses (docs/config.md says so)
            elif table not in SYSTEM_CLASSES and _is_number(hints[f.name]) and not d.unit:
                unitless.append(f"{table}.{f.name}")
    assert missing == [] and unitless == []


def test_a_shared_docstring_entry_gives_each_name_its_own_unit() -> None:
    from rdlmpc.plant.model import ChainSpec

    docs = field_docs(ChainSpec)
    assert (docs["J_L"].unit, docs["K_s"].unit, docs["B_L"].unit) == ("kg m^2", "N m/rad", "N m s/rad")
    assert docs["M"].unit == "1/state^2" and docs["R"].unit == "1/(N m)^2"


@pytest.mark.parametrize("name", PRESETS)
def test_config_show_prints_every_key_of_the_effective_config(capsys, name: str) -> None:
    assert main(["config", "show", "--preset", name]) == 0
    lines = capsys.readouterr().out.splitlines()
    cfg = preset(name)
    entries = reference(cfg)
    assert (
        len(lines)
        == len(entries)
        == sum(len(r) for body in cfg.to_dict().values() for r in (body if isinstance(body, list) else [body]))
    )
    for line, e in zip(lines, entries):
        assert line.startswith(e.key + " ") and "(undocumented)" not in line
        assert e.help in line and (not e.unit or f"[{e.unit}]" in line)


def test_config_show_of_a_file_applies_the_file_and_the_agents_option(tmp_path: Path, capsys) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[run]\nTs = 0.05\n")
    assert main(["config", "show", "--config", str(f), "--agents", "5"]) == 0
    out = capsys.readouterr().out
    assert any(ln.startswith("run.Ts ") and "0.05" in ln and "[s]" in ln for ln in out.splitlines())
    assert any(ln.startswith("chain.n_links ") and "= 5 " in ln for ln in out.splitlines())


@pytest.mark.parametrize("name", PRESETS)
def test_config_show_toml_reads_back_to_the_same_config(tmp_path: Path, capsys, name: str) -> None:
    assert main(["config", "show", "--preset", name, "--toml"]) == 0
    text = capsys.readouterr().out
    assert loads(text) == preset(name) and loads(to_toml(preset(name))) == preset(name)


def test_the_schema_knows_every_key_the_presets_use_and_refuses_others() -> None:
    schema = json_schema()
    assert schema["additionalProperties"] is False
    for name in PRESETS:
        for table, body in preset(name).to_dict().items():
            node = schema["properties"][table]
            node = node["items"] if node.get("type") == "array" else node
            assert node["additionalProperties"] is False
            for row in body if isinstance(body, list) else [body]:
                assert set(row) <= set(node["properties"]), (name, table, set(row) - set(node["properties"]))
    assert schema["properties"]["run"]["properties"]["Ts"] == {
        "type": "number",
        "exclusiveMinimum": 0,
        "description": "Sample time (our assumption: the paper gives none) [s]",
        "default": 0.1,
    }
    assert schema["properties"]["agent"]["items"]["required"] == ["name", "A", "B", "u_max", "x0"]


def test_committed_schema_and_reference_are_up_to_date() -> None:
    # regenerate with: rdlmpc config schema --out docs/config.schema.json; rdlmpc config show --markdown >
    # docs/config.md
    assert json.loads((DOCS / "config.schema.json").read_text()) == json_schema()
    assert (DOCS / "config.md").read_text() == markdown() + "\n"
