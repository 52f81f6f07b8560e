"""The rough edges a new user hit (issue 28), each reproduced and pinned: the API's typed errors, the CSV's
numbers, the JSON Schema's enums, bounds and shapes, the help that names every allowed value, one numbering
of agents, the signal path of a run, a closed pipe, ``--version``, misspelt commands, a read-only file
system, the live view's channels at connect and the compile progress line.

Pure tests (no processes) but where a behaviour needs one; those are marked ``network``.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st


# -- the API: typed, keyword-style errors ---------------------------------------------------------------------
def test_api_run_of_a_preset_name_is_a_typed_error_saying_what_to_pass(tmp_path) -> None:
    """Was ``AttributeError: 'str' object has no attribute 'run'`` from deep in the preflight."""
    from rdlmpc.launch import api

    out = tmp_path / "x.mcap"
    with pytest.raises(api.ApiError) as exc:
        api.run("paper", out)
    assert isinstance(exc.value, TypeError) and exc.value.name == "cfg"
    assert str(exc.value) == ("run(cfg=...): expected a RunConfig, got str 'paper'; "
                              "for a preset, run(load_config(preset='paper'), ...)")
    assert not out.exists()  # refused before anything started
    with pytest.raises(api.ApiError, match=r"^simulate\(cfg=\.\.\.\): .*simulate\(load_config\('my.toml'\), \.\.\.\)$"):
        api.simulate("my.toml")
    cfg = api.load_config(preset="fast")
    with pytest.raises(api.ApiError, match=r"^simulate\(cfg=\.\.\.\): expected a RunConfig, got System; .*config_for"):
        api.simulate(cfg.system_spec)
    with pytest.raises(api.ApiError, match=r"^run\(out=\.\.\.\): expected the path .*, got int 3"):
        api.run(cfg, 3)
    with pytest.raises(api.ApiError, match=r"^run\(overwrite=\.\.\.\): expected True or False, got str 'yes'$"):
        api.run(cfg, out, overwrite="yes")
    with pytest.raises(api.ApiError, match=r"^config_for\(system=\.\.\.\): expected a System, got str 'paper'"):
        api.config_for("paper")
    with pytest.raises(api.ApiError, match=r"^config_for\(run=\.\.\.\): expected a dict"):
        api.config_for(cfg.system_spec, run="rd-lmpc")
    with pytest.raises(api.ApiError, match=r"^load_config\(preset=\.\.\.\): expected a preset's name \(str\), got int 3$"):
        api.load_config(preset=3)
    assert not out.exists()


# -- the CSV's numbers: the shortest text that reads back -----------------------------------------------------
def test_csv_numbers_are_the_shortest_that_read_back() -> None:
    from rdlmpc.launch.export import csv_number

    assert csv_number(0.1) == "0.1"  # %.17g: 0.10000000000000001
    assert [csv_number(v) for v in (0.0, 3.0, -0.0, 1e-5, float("nan"), float("inf"), -float("inf"))] == \
        ["0", "3", "-0", "1e-05", "nan", "inf", "-inf"]
    assert math.copysign(1.0, float(csv_number(-0.0))) == -1.0


@given(st.floats(allow_nan=False, width=64))
def test_csv_number_reads_back_bit_for_bit_and_is_never_longer_than_17_digits(v: float) -> None:
    from rdlmpc.launch.export import csv_number

    text = csv_number(v)
    assert float(text) == v and math.copysign(1.0, float(text)) == math.copysign(1.0, v)
    assert len(text) <= len(f"{v:.17g}")
