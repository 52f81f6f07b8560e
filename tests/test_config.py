"""The typed run configuration: TOML in, validated dataclasses out, every error naming its field."""

from __future__ import annotations

import numpy as np
import pytest

from rdlmpc.agents.methods import METHODS, Method
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol.config import RunConfig, from_dict, load, loads, preset


def test_paper_preset_file_equals_the_defaults() -> None:
    # The shipped TOML and the dataclass defaults are two spellings of one preset.
    assert preset("paper") == RunConfig()


def test_fast_preset_is_the_paper_with_lmi_reuse_and_headroom() -> None:
    assert preset("fast") == preset("paper").replace(rd_lmpc={"lmi_reuse": True, "lmi_headroom": 1.1})


def test_the_method_is_read_as_a_string_and_held_as_a_method() -> None:
    for name in METHODS:
        cfg = from_dict({"run": {"method": name}})
        assert cfg.run.method is Method(name) and cfg.run.method == name
        assert type(cfg.to_dict()["run"]["method"]) is str  # the dict and the TOML stay plain
    assert [m for m in Method if m.centralized] == [Method.C_MPC]
    assert [m for m in Method if m.certified] == [Method.RD_LMPC, Method.C_MPC]
    assert [m for m in Method if m.link_certificates] == [Method.RD_LMPC]


def test_round_trip_through_a_plain_dict() -> None:
    cfg = loads(
        '[run]\nmethod = "d-mpc"\nseed = 3\n[chain]\nn_links = 5\nJ_L = [1, 1, 1, 1, 2]\n'
        "[rd_lmpc]\nalpha_search = [0.1, 0.2]\n"
    )
    assert cfg.run.method == "d-mpc" and cfg.chain.J_L == (1.0, 1.0, 1.0, 1.0, 2.0)
    assert cfg.rd_lmpc.alpha_search == (0.1, 0.2)
    assert from_dict(cfg.to_dict()) == cfg


def test_uniform_chain_broadcasts_to_another_size() -> None:
    # `rdlmpc run --agents 8` on a 3-link file: per-link values that all agree collapse to one.
    cfg = preset("paper").replace(chain={"n_links": 8})
    assert cfg.chain.n_links == 8 and cfg.chain.J_L == (1.0,) * 8 and len(cfg.chain.x0) == 16


def test_the_default_system_is_the_paper_chain() -> None:
    cfg = preset("paper")
    assert cfg.source == "chain" and cfg.n_agents == 3
    assert cfg.system_spec.n_agents == 3 and cfg.system_spec.name == "chain"
    assert cfg.replace(chain={"n_links": 8}).n_agents == 8


def test_with_agents_scales_the_generator() -> None:
    # The general spelling of `--agents N`: the same as replacing the chain's n_links.
    cfg = preset("paper")
    assert cfg.with_agents(8) == cfg.replace(chain={"n_links": 8})
    assert cfg.with_agents(8).n_agents == 8


def test_with_agents_scales_every_generator_and_refuses_a_written_out_system() -> None:
    assert preset("grid").with_agents(6).system_spec.name == "grid" and preset("grid").with_agents(6).n_agents == 6
    assert preset("platoon").with_agents(7).n_agents == 7 and preset("ring").with_agents(5).n_agents == 5
    with pytest.raises(ConfigError, match=r"^--agents: this config writes its system out"):
        preset("kbm").with_agents(2)


def test_a_written_out_system_round_trips_and_compares_equal() -> None:
    cfg = preset("kbm")
    assert from_dict(cfg.to_dict()) == cfg
    assert from_dict(cfg.to_dict()) != cfg.replace(run={"seed": 1})


def test_cost_weights_are_the_systems() -> None:
    cfg = loads("[chain]\nM = 2.0\nR = 0.5\n")
    for a in cfg.system_spec.agents:
        assert (a.M == 2.0 * np.eye(2)).all() and (a.R == 0.5).all()
    assert from_dict(cfg.to_dict()) == cfg


def test_cli_agents_option_scales_the_chain() -> None:
    # `rdlmpc run --agents 8` on the default (paper) config, parsed as the CLI does, no process started
    from rdlmpc.launch.inputs import config_from_args as _config
    from rdlmpc.launch.parser import parser

    cfg = _config(parser().parse_args(["run", "--agents", "8", "--duration", "1"]))
    assert cfg == preset("paper").replace(chain={"n_links": 8}, run={"duration": 1.0})


def test_load_reads_a_file(tmp_path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[run]\nduration = 3.5\n")
    assert load(str(f)).run.duration == 3.5
    with pytest.raises(ConfigError, match="config: no such file"):
        load(str(tmp_path / "missing.toml"))


@pytest.mark.parametrize(
    "text, message",
    [
        ("[chain]\nn_links = 1", r"^chain\.n_links: a chain needs at least 2 links, got 1$"),
        ("[chain]\nfoo = 1", r"^chain\.foo: unknown key"),
        ("[bar]\nx = 1", r"^bar: unknown key"),
        ("[noise]\nprocess = -1", r"^noise\.process: a variance must be >= 0, got -1\.0$"),
        ("[noise]\nprocess = [[1, 2], [0, 1]]", r"^noise\.process: must be symmetric$"),
        ("[noise]\nprocess = [[1, 0], [0, -1]]", r"^noise\.process: must be positive semidefinite"),
        (
            "[noise]\nprocess = [1, 2, 3]",
            r"^noise\.process \(agent 'link0', n_x = 2\): expected a number, 2 variances or a 2x2 matrix, "
            r"got shape \(3,\)$",
        ),
        ("[rd_lmpc]\nM = 2", r"^rd_lmpc\.M: no longer a method setting; the cost weights are the system's"),
        ("[c_mpc]\nR = 2", r"^c_mpc\.R: no longer a method setting; the cost weights are the system's"),
        ("[chain]\nM = 0", r"^chain\.M: weight must be a number > 0"),
        ("[chain]\nJ_L = [1, 2]", r"^chain\.J_L: expected 3 values \(one per link\), got 2$"),
        ("[chain]\nJ_L = -1", r"^chain\.J_L: inertia must be > 0"),
        ("[chain]\nx0 = [1, 2, 3]", r"^chain\.x0: expected 2 values"),
        ('[run]\nseed = "a"', r"^run\.seed: expected int, got str"),
        ('[run]\nmethod = "x"', r"^run\.method: expected one of"),
        ('[run]\nmode = "fast"', r"^run\.mode: expected one of"),
        ("[run]\nTs = 0", r"^run\.Ts: must be a positive number of seconds"),
        ("[rd_lmpc]\nhorizon = -1", r"^rd_lmpc\.horizon: expected an integer >= 0"),
        ("[rd_lmpc]\nalpha_beta = 1.5", r"^rd_lmpc\.alpha_beta: alpha\*beta must lie in \(0, 1\)"),
        ('[rd_lmpc]\nbackend = "gpu"', r"^rd_lmpc\.backend: expected one of"),
        ('[uncertainty]\nkind = "wild"', r"^uncertainty\.kind: expected one of"),
        ("[l1]\nomega_c = -1", r"^l1\.omega_c:"),
        ("run = 3", r"^run: expected a table"),
        ("[run\n", r"^config: not valid TOML"),
    ],
)
def test_bad_config_names_the_field(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        loads(text)


def test_one_place_says_which_nodes_a_run_has() -> None:
    from rdlmpc.protocol.nodes import controllers, run_nodes, waited_for

    cfg = RunConfig()
    assert run_nodes(cfg) == ("plant", "recorder", "agent-0", "agent-1", "agent-2")
    assert waited_for(cfg, "plant") == {"recorder", "agent-0", "agent-1", "agent-2"}
    assert waited_for(cfg, "plant", with_recorder=False) == {"agent-0", "agent-1", "agent-2"}
    assert waited_for(cfg, "recorder") == {"plant", "agent-0", "agent-1", "agent-2"}
    central = cfg.replace(run={"method": "c-mpc"})
    assert run_nodes(central) == ("plant", "recorder", "central") and controllers(3, True) == ("central",)


def test_the_api_loads_a_config_file_and_a_preset_and_refuses_both_or_neither(tmp_path) -> None:
    """``rdlmpc.launch.api.load_config``: a TOML path is a run configuration (api.py once imported the
    recording loader under the same name, so a path went to the MCAP reader), a name is a preset."""
    from rdlmpc.launch.api import load_config

    path = tmp_path / "run.toml"
    path.write_text("[run]\nduration = 3.0\n")
    assert load_config(str(path)).run.duration == 3.0
    assert load_config(preset="fast").rd_lmpc.lmi_reuse is True
    for args, kw in (((str(path),), {"preset": "fast"}), ((), {})):
        with pytest.raises(ConfigError, match="give a TOML path or a preset name"):
            load_config(*args, **kw)
