"""The benchmarks' profiling switch (protocol/profiling.py): who is profiled, and where it writes."""

import pstats

import pytest

from rdlmpc.protocol.profiling import PROFILE_ENV, profile_target, profiled


def test_the_variable_names_the_nodes_profiled_and_where_their_profiles_go() -> None:
    assert profile_target("agent-1", None) is None and profile_target("agent-1", "") is None
    assert profile_target("agent-1", "/tmp/p") == "/tmp/p/agent-1.prof"  # no list: every node
    assert profile_target("plant", "/tmp/p:agent-1, plant") == "/tmp/p/plant.prof"
    assert profile_target("agent-2", "/tmp/p:agent-1,plant") is None


@pytest.mark.timeout(30)
def test_a_profiled_node_returns_its_value_and_writes_a_readable_profile(tmp_path, monkeypatch) -> None:
    def node() -> int:
        return sum(range(1000))

    monkeypatch.setenv(PROFILE_ENV, f"{tmp_path}:agent-1")
    assert profiled("agent-2", node) == 499500 and not list(tmp_path.iterdir())
    assert profiled("agent-1", node) == 499500
    stats = pstats.Stats(str(tmp_path / "agent-1.prof"))
    assert any(name == "node" for (_, _, name) in stats.stats)  # type: ignore[attr-defined]
