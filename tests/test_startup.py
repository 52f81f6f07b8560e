"""A node's start-up: the modules a node command imports, and the recorder's model metadata cache
(launch/modelcache.py): found to the bit, never trusted when wrong."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rdlmpc.launch.modelcache import cached_model_metadata, model_key
from rdlmpc.launch.recorder import model_metadata
from rdlmpc.protocol.cachedir import CACHE_ENV, cache_dir
from rdlmpc.protocol.config import preset


def test_the_plant_and_recorder_commands_import_no_solver() -> None:
    """What ``rdlmpc plant`` and ``rdlmpc record`` import before they run (the CLI, the node's module) holds no
    solver and no scipy (docs/performance.md, "Problem cache"): scipy's array layer alone is about 0.2 s of CPU
    per process; the plant imports scipy.linalg only to discretise a continuous-time system, and a recorder
    that finds its model metadata cached none at all. An agent's command imports scipy.sparse and Clarabel
    (DAQP with its first QP)."""
    code = (
        "import sys\n"
        "import rdlmpc.launch.cli, rdlmpc.plant.node, rdlmpc.launch.recorder\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'clarabel', 'cvxpy', 'daqp', 'matplotlib'}))\n"
        "import rdlmpc.agents.node\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'clarabel', 'cvxpy', 'daqp', 'matplotlib'}))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert r.stdout.splitlines() == ["[]", "['clarabel', 'scipy']"]


class Counting:
    """``model_metadata``, counting its calls."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, system, Ts: float) -> dict[str, str]:
        self.calls += 1
        return model_metadata(system, Ts)


@pytest.fixture(scope="module")
def paper():
    cfg = preset("paper")
    return cfg.system_spec, cfg.run.Ts, model_metadata(cfg.system_spec, cfg.run.Ts)


def test_a_second_start_reads_what_the_first_computed_to_the_bit(tmp_path: Path, paper) -> None:
    system, Ts, computed = paper
    compute = Counting()
    first = cached_model_metadata(system, Ts, compute, tmp_path)
    again = cached_model_metadata(system, Ts, compute, tmp_path)
    assert compute.calls == 1
    assert first == again == computed  # the strings the recording gets, equal as strings
    assert [p.name for p in tmp_path.iterdir()] == [f"{model_key(json.dumps(system.to_dict()), Ts)}.json"]


def test_another_sample_time_or_system_is_another_entry(tmp_path: Path, paper) -> None:
    system, Ts, _ = paper
    other = preset("platoon").system_spec
    compute = Counting()
    cached_model_metadata(system, Ts, compute, tmp_path)
    assert cached_model_metadata(system, 2 * Ts, compute, tmp_path) == model_metadata(system, 2 * Ts)
    assert cached_model_metadata(other, Ts, compute, tmp_path) == model_metadata(other, Ts)
    assert compute.calls == 3 and len(list(tmp_path.iterdir())) == 3


@pytest.mark.parametrize("content", ["{ cut", '["a list"]', '{"Ts": 0.1}', "FOREIGN"])
def test_a_corrupt_or_foreign_entry_is_computed_again_and_replaced(
    tmp_path: Path, paper, content: str, caplog: pytest.LogCaptureFixture
) -> None:
    system, Ts, computed = paper
    path = tmp_path / f"{model_key(json.dumps(system.to_dict()), Ts)}.json"
    if content == "FOREIGN":  # well formed, but another system's: never returned for this one
        other = preset("platoon").system_spec
        content = json.dumps(model_metadata(other, Ts))
    path.write_text(content)
    compute = Counting()
    assert cached_model_metadata(system, Ts, compute, tmp_path) == computed
    assert compute.calls == 1
    assert "computing it again" in caplog.text
    assert json.loads(path.read_text()) == computed  # replaced: the next start finds it
    assert cached_model_metadata(system, Ts, compute, tmp_path) == computed and compute.calls == 1


def test_no_disk_cache_computes_every_time(monkeypatch: pytest.MonkeyPatch, paper) -> None:
    system, Ts, computed = paper
    monkeypatch.setenv(CACHE_ENV, "off")
    assert cache_dir() is None
    compute = Counting()
    assert cached_model_metadata(system, Ts, compute) == cached_model_metadata(system, Ts, compute) == computed
    assert compute.calls == 2


def test_an_unwritable_directory_only_loses_the_reuse(tmp_path: Path, paper, caplog: pytest.LogCaptureFixture) -> None:
    system, Ts, computed = paper
    blocked = tmp_path / "file"
    blocked.write_text("a file where the directory would be")
    compute = Counting()
    assert cached_model_metadata(system, Ts, compute, blocked / "cache") == computed
    assert "cannot store model metadata" in caplog.text
