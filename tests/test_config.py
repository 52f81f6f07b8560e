"""The typed run configuration: TOML in, validated dataclasses out, every error naming its field."""

from __future__ import annotations

import pytest

from rdlmpc.plant.model import ConfigError
from rdlmpc.protocol.config import RunConfig, from_dict, load, loads, preset


def test_paper_preset_file_equals_the_defaults() -> None:
    # The shipped TOML and the dataclass defaults are two spellings of one preset.
    assert preset("paper") == RunConfig()


def test_fast_preset_is_the_paper_with_lmi_reuse_and_headroom() -> None:
    assert preset("fast") == preset("paper").replace(rd_lmpc={"lmi_reuse": True, "lmi_headroom": 1.1})


def test_round_trip_through_a_plain_dict() -> None:
    cfg = loads('[run]\nmethod = "d-mpc"\nseed = 3\n[chain]\nn_links = 5\nJ_L = [1, 1, 1, 1, 2]\n'
                "[rd_lmpc]\nalpha_search = [0.1, 0.2]\n")
    assert cfg.run.method == "d-mpc" and cfg.chain.J_L == (1.0, 1.0, 1.0, 1.0, 2.0)
    assert cfg.rd_lmpc.alpha_search == (0.1, 0.2)
    assert from_dict(cfg.to_dict()) == cfg


def test_uniform_chain_broadcasts_to_another_size() -> None:
    # `rdlmpc run --agents 8` on a 3-link file: per-link values that all agree collapse to one.
    cfg = preset("paper").replace(chain={"n_links": 8})
    assert cfg.chain.n_links == 8 and cfg.chain.J_L == (1.0,) * 8 and len(cfg.chain.x0) == 16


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
        ("[noise]\nprocess = -1", r"^noise\.process: covariance must be positive semidefinite"),
        ("[noise]\nprocess = [[1, 2], [0, 1]]", r"^noise\.process: covariance must be symmetric"),
        ("[noise]\nprocess = [1, 2, 3]", r"^noise\.process: expected a scalar, 2 variances or a 2x2 matrix"),
        ("[chain]\nJ_L = [1, 2]", r"^chain\.J_L: expected 3 values \(one per link\), got 2$"),
        ("[chain]\nJ_L = -1", r"^chain\.J_L: inertia must be > 0"),
        ("[chain]\nx0 = [1, 2, 3]", r"^chain\.x0: expected 2 values"),
        ("[run]\nseed = \"a\"", r"^run\.seed: expected int, got str"),
        ("[run]\nmethod = \"x\"", r"^run\.method: expected one of"),
        ("[run]\nmode = \"fast\"", r"^run\.mode: expected one of"),
        ("[run]\nTs = 0", r"^run\.Ts: must be a positive number of seconds"),
        ("[rd_lmpc]\nhorizon = -1", r"^rd_lmpc\.horizon: expected an integer >= 0"),
        ("[rd_lmpc]\nalpha_beta = 1.5", r"^rd_lmpc\.alpha_beta: alpha\*beta must lie in \(0, 1\)"),
        ("[rd_lmpc]\nbackend = \"gpu\"", r"^rd_lmpc\.backend: expected one of"),
        ("[uncertainty]\nkind = \"wild\"", r"^uncertainty\.kind: expected one of"),
        ("[l1]\nomega_c = -1", r"^l1\.omega_c:"),
        ("run = 3", r"^run: expected a table"),
        ("[run\n", r"^config: not valid TOML"),
    ],
)
def test_bad_config_names_the_field(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        loads(text)
