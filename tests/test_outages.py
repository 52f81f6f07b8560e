"""The launcher's outage report (launch/outages.py): each peer change printed with its time and tick, and
at the end one line per outage with the ticks it spanned and what covered its link. Pure: stand-ins for the
plant's stats and the peer monitor's changes, no Zenoh."""

from __future__ import annotations

import queue
from pathlib import Path
from types import SimpleNamespace

import pytest

from rdlmpc.launch.outages import PeerMark, clock, outage_lines, outages, recorded_marks
from rdlmpc.launch.phases import LaunchResult, _peer_changes
from rdlmpc.protocol.peers import PeerChange

T0 = 1_800_000_000.0  #: the launcher's wall clock at launch in these runs [s since the epoch]


def stats(n: int, misses_at: set[int], planned: dict[int, tuple[int, ...]], held: dict[int, tuple[int, ...]]):
    """``n`` ticks of PlantStats stand-ins: one deadline miss at each tick of ``misses_at``."""
    total, out = 0, []
    for k in range(n):
        total += k in misses_at
        out.append(
            SimpleNamespace(
                k=k, deadline_misses_total=total, planned=planned.get(k, ()), held=held.get(k, ()), zeroed=()
            )
        )
    return out


def mark(t: float, node: str, event: str, tick: int) -> PeerMark:
    return PeerMark(t, T0 + t, node, event, tick)


@pytest.mark.timeout(10)
def test_each_outage_spans_its_ticks_and_counts_what_covered_its_link() -> None:
    ticks = stats(15, misses_at={3, 5, 6, 7, 12}, planned={k: (1,) for k in (5, 6, 7, 8)}, held={9: (1, 2)})
    marks = [
        mark(2.0, "agent-1", "heartbeat_stale", 5),
        mark(2.5, "agent-1", "liveliness_lost", 7),
        mark(3.0, "agent-1", "up", 10),
        mark(4.0, "plant", "heartbeat_stale", 12),
    ]
    a, p = outages(marks, ticks, n_links=3)
    # agent-1: one outage from its stall to its up (the lost token inside it is the same outage)
    assert (a.node, a.link, a.why, a.ticks, a.end) == ("agent-1", 1, "heartbeat_stale", (5, 10), marks[2])
    assert (a.misses, a.planned, a.held, a.zeroed) == (3, 4, 1, 0)  # misses at 5, 6, 7; planned 5..8; held 9
    # the plant never came back: until the last tick reported; no link of its own
    assert (p.node, p.link, p.ticks, p.end, p.misses, p.planned) == ("plant", None, (12, 15), None, 1, 0)
    assert outage_lines([a, p], Ts=0.1) == [
        f"outage: agent-1 heartbeat_stale from {clock(T0 + 2)} (2.0 s after launch) to {clock(T0 + 3)} (3.0 s): "
        "ticks 5..9 (t = 0.5..1.0 s), 3 deadline misses run-wide; link 1: 4 ticks on its last plan, 1 held, 0 zeroed",
        f"outage: plant heartbeat_stale from {clock(T0 + 4)} (4.0 s after launch) to the end of the run: "
        "ticks 12..14 (t = 1.2..1.5 s), 1 deadline misses run-wide",
    ]
    assert outages([], ticks, 3) == [] and outage_lines([], 0.1) == []


@pytest.mark.timeout(10)
def test_the_launchers_line_for_a_change_has_its_time_and_tick(capsys: pytest.CaptureFixture[str]) -> None:
    changes: queue.Queue[PeerChange] = queue.Queue()
    changes.put(PeerChange("agent-2", False, "heartbeat_stale"))
    changes.put(PeerChange("agent-2", True, "up"))
    res = LaunchResult(completed=False, run="r", out=Path("o.mcap"))
    published = []
    _peer_changes(changes, res, lambda e, d, k: published.append((e, d, k)), False, 0.0, stats(8, set(), {}, {}))
    down, up = res.peer_marks
    assert (down.node, down.event, down.tick, up.event, up.tick) == ("agent-2", "heartbeat_stale", 8, "up", 8)
    assert published == [("heartbeat_stale", "agent-2", 8), ("up", "agent-2", 8)]  # each with its mark's tick
    assert res.peer_events == [(down.t, "agent-2", "heartbeat_stale"), (up.t, "agent-2", "up")]
    # without progress only the down is said (as before), now with its wall time, time since launch and tick
    assert capsys.readouterr().err.splitlines() == [
        f"agent-2: heartbeat_stale at {clock(down.wall)} ({down.t:.1f} s after launch, tick 8)"
    ]


@pytest.mark.timeout(10)
def test_a_replay_pairs_the_launchers_recorded_changes_into_the_same_outages() -> None:
    """What the launcher published (its RunEvents: the peer as detail, the mark's tick as k), as the recorder
    received them: the same marks, with the recorder's clock, counted from the recording's first message;
    other nodes' events and the launcher's other events are not marks."""
    from rdlmpc.protocol.messages import RunEvent

    t0 = int(T0 * 1e9)

    def ev(node: str, event: str, detail: str, k: int) -> RunEvent:
        return RunEvent(run="r", k=k, node=node, event=event, detail=detail)

    events = [
        (t0 + 2_000_000_000, ev("launcher", "heartbeat_stale", "agent-1", 5)),
        (t0 + 2_100_000_000, ev("agent-1", "rejoining", "restart 1", 6)),
        (t0 + 2_500_000_000, ev("launcher", "restarted", "agent-1 restarted (1 of 1)", 7)),
        (t0 + 3_000_000_000, ev("launcher", "up", "agent-1", 10)),
    ]
    marks = recorded_marks(events, t0)
    assert marks == [mark(2.0, "agent-1", "heartbeat_stale", 5), mark(3.0, "agent-1", "up", 10)]
    ticks = stats(15, misses_at={5, 6}, planned={k: (1,) for k in (5, 6, 7, 8, 9)}, held={})
    (o,) = outages(marks, ticks, n_links=3)
    assert (o.ticks, o.misses, o.planned) == ((5, 10), 2, 5)
    assert outage_lines([o], 0.1, since="the recording began")[0].startswith(
        f"outage: agent-1 heartbeat_stale from {clock(T0 + 2)} (2.0 s after the recording began) to "
    )
