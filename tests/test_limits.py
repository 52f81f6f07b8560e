"""Oversized input refused before anything starts, and the plant's causality rule (issue 29); no processes.

Each refusal is one line (a ConfigError: the CLI's exit 2) naming the figure, the limit and the key
that raises it; a 10,000-agent system file is refused before it is parsed at all.
"""

from __future__ import annotations

import pytest

from rdlmpc.launch.admission import check_memory, run_memory_mb
from rdlmpc.launch.cli import main
from rdlmpc.plant.policy import BEFORE_MEASUREMENT, STALE, admit_control
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol import config as config_module
from rdlmpc.protocol.config import load, loads, preset

AGENT = '[[agent]]\nname = "a{i}"\nA = [[[0.9]], [[0.8]]]\nB = [[1.0]]\nu_max = [1.0]\nx0 = [0.1]\n'


def test_a_control_is_taken_only_after_its_links_measurement_is_out() -> None:
    window = 3
    # tick 5 in progress, y_i(5) not published yet: a Control for 5 is refused, as is one for 6
    assert admit_control(5, current=5, measured=4, window=window) == BEFORE_MEASUREMENT
    assert admit_control(6, current=5, measured=4, window=window) == BEFORE_MEASUREMENT
    assert admit_control(5, current=5, measured=5, window=window) is None  # y_i(5) is out
    assert admit_control(2, current=5, measured=5, window=window) is None  # late, still within the plans
    assert admit_control(1, current=5, measured=5, window=window) == STALE


@pytest.mark.parametrize(
    "argv, figure",
    [
        (["--duration", "1e12"], "ticks (run.duration / run.Ts): 10,000,000,000,000 is over the limit of 1,000,000"),
        (["--agents", "5000"], "agents: 5,000 is over the limit of 1,024"),
    ],
)
def test_an_oversized_command_line_is_one_line_and_exit_2(argv, figure, tmp_path, capsys) -> None:
    assert main(["run", *argv, "--out", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    key = figure.split(":")[0].split()[0]
    assert err == [f"rdlmpc: error: {figure} (raise it on purpose with [limits] {key} = ...)"]
    assert not (tmp_path / "x.logs").exists()  # nothing started


def test_a_tiny_sample_time_and_a_raised_limit() -> None:
    with pytest.raises(ConfigError, match=r"^ticks \(run.duration / run.Ts\): 20,000,000,000 is over the limit"):
        loads("[run]\nTs = 1e-9\n")
    cfg = loads("[run]\nduration = 150000.0\n[limits]\nticks = 2000000\n")  # raised on purpose
    assert cfg.scenario.n_ticks == 1_500_000


def test_a_10000_agent_file_is_refused_before_it_is_parsed(tmp_path, monkeypatch) -> None:
    path = tmp_path / "big.toml"
    path.write_text('[system]\ntime = "discrete"\n' + "".join(AGENT.format(i=i) for i in range(10_000)))

    def never(*_a, **_k):
        raise AssertionError("parsed: the count must come first")

    monkeypatch.setattr(config_module.tomllib, "loads", never)
    with pytest.raises(ConfigError, match=rf"^config: {path}: agents: 10,000 is over the limit of 1,024 "):
        load(str(path))


def test_a_file_that_raises_the_limit_is_counted_before_its_agents_are_validated(tmp_path, monkeypatch) -> None:
    """With a [limits] table the file is parsed, and the raw [[agent]] tables counted before any is built."""
    path = tmp_path / "big.toml"
    path.write_text("[limits]\nagents = 2000\n[system]\n" + "".join(AGENT.format(i=i) for i in range(2_500)))

    def never(*_a, **_k):
        raise AssertionError("validated: the count must come first")

    monkeypatch.setattr(config_module.System, "from_dict", never)
    with pytest.raises(ConfigError, match=r"^agents: 2,500 is over the limit of 2,000 "):
        load(str(path))


def test_the_memory_a_run_needs_is_checked_against_its_limit(tmp_path, capsys) -> None:
    cfg = preset("paper")
    need = run_memory_mb(cfg)
    # five node processes (plant, recorder, three agents) and the plant's 200 ticks of weights and noise
    assert need["node processes"] == 5 * 85.0 and 0 < need["plant buffers"] < 1 and 0 < need["recorder"] <= 512
    check_memory(cfg)  # fits this machine
    with pytest.raises(ConfigError, match=r"^memory: the run needs about 426 MB \(.*\), over the limit of 100 MB "):
        check_memory(cfg.replace(limits={"memory": 100.0}))
    f = tmp_path / "small.toml"
    f.write_text("[limits]\nmemory = 100.0\n")
    assert main(["simulate", "--config", str(f)]) == 2
    assert capsys.readouterr().err.count("\n") == 1
