"""A damaged recording is found and named, never read as the run (issue 29, "Checked recordings").

One small recording is written once for the module, in-process, with the recorder's own writer
(:class:`~rdlmpc.protocol.mcaplog.McapRecorder`, small chunks so that it has many, the lockstep clock):
the bytes are what a run writes, without the run. Each test flips bytes of a copy at many offsets
(every record kind: header, chunks, message indexes, metadata, data end, summary, footer, magic)
and checks that the reader, replay's summary, its exit code, ``views`` and ``load`` say so.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.opcode import Opcode

from rdlmpc.launch.replay import summarise
from rdlmpc.launch.summary_text import format_summary
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.keys import events_key, link_key, plant_key
from rdlmpc.protocol.mcapcheck import DAMAGED, EXIT_CODES, INTACT, TRUNCATED, check
from rdlmpc.protocol.mcaplog import McapRecorder
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.messages import Control, Measurement, PlantStats, PlantTruth, RunEvent

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "rdlmpc.launch.cli"]
TICKS, N, TS = 60, 3, 0.1
CHUNK = 2048  #: bytes: a few ticks per chunk, so that a flipped byte costs a few ticks, not the file


def _messages(run: str, silent: tuple[str, ...] = ()):
    """(key, payload, k) of a lockstep run of ``TICKS`` ticks of the paper's chain (values made up), with each
    node's ``stopped`` event and its counts but those of the ``silent`` nodes (killed before they reported)."""
    rng = np.random.default_rng(0)
    sent = {"plant": {"sent.PlantTruth": 0, "sent.Measurement": 0, "sent.PlantStats": 0}}
    for i in range(N):
        sent[f"agent-{i}"] = {"sent.Control": 0}
    for k in range(TICKS):
        x = rng.normal(size=2 * N) * 0.1
        yield (
            plant_key(run, "truth"),
            PlantTruth(
                run=run, k=k, x=x, weights=np.full(2 * N, 0.5), w=np.zeros(2 * N), v_noise=np.zeros(N), t=k * TS
            ).encode(),
            k,
        )
        sent["plant"]["sent.PlantTruth"] += 1
        for i in range(N):
            yield (
                link_key(run, i, "measurement"),
                Measurement(run=run, k=k, link=i, y=x[2 * i : 2 * i + 1], t=k * TS).encode(),
                k,
            )
            sent["plant"]["sent.Measurement"] += 1
        for i in range(N):
            yield (
                link_key(run, i, "control"),
                Control(
                    run=run, k=k, link=i, u=[0.1 * i], status="optimal", step_time=0.0, plan=np.zeros((0, 1))
                ).encode(),
                k,
            )
            sent[f"agent-{i}"]["sent.Control"] += 1
        yield (
            plant_key(run, "stats"),
            PlantStats(
                run=run,
                k=k,
                u_applied=[0.0, 0.1, 0.2],
                held=(),
                zeroed=(),
                planned=(),
                deadline_misses_total=0,
                tick_wall=0.0,
                stage_cost=0.0,
            ).encode(),
            k,
        )
        sent["plant"]["sent.PlantStats"] += 1
    sent["recorder"] = {}
    for node, counters in sent.items():
        if node in silent:
            continue
        counters = {**counters, "sent.RunEvent": 1}
        yield (
            events_key(run, node),
            RunEvent(run=run, k=TICKS, node=node, event="stopped", detail="", counters=counters).encode(),
            TICKS,
        )


def record(path: Path, silent: tuple[str, ...] = ()) -> Path:
    cfg, run = preset("paper").replace(run={"duration": TICKS * TS, "Ts": TS, "method": "d-mpc"}), "t0flips"
    meta = {"rdlmpc.config": {"json": json.dumps(cfg.to_dict()), "run": run}}
    with McapRecorder(path, metadata=meta, run=run, n_links=N, chunk_size=CHUNK, sim_clock=(0, TS)) as rec:
        for key, payload, k in _messages(run, silent):
            rec.write(key, payload, round(k * TS * 1e9))
    return path


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record(tmp_path_factory.mktemp("flips") / "good.mcap")


def flipped(good: Path, tmp_path: Path, offset: int, name: str = "bad.mcap") -> Path:
    data = bytearray(good.read_bytes())
    data[offset] ^= 0xFF
    out = tmp_path / name
    out.write_bytes(bytes(data))
    return out


def spans(data: bytes) -> dict[str, list[tuple[int, int]]]:
    """``(offset, end)`` of every top-level record of an intact file by kind, and of its summary and footer."""
    assert check(data).status == INTACT
    out: dict[str, list[tuple[int, int]]] = {}
    footer = len(data) - 8 - 29
    summary_start = int.from_bytes(data[footer + 9 : footer + 17], "little")
    pos = 8
    while pos < summary_start:  # the data section's records, framed by their opcode and length
        end = pos + 9 + int.from_bytes(data[pos + 1 : pos + 9], "little")
        out.setdefault(Opcode(data[pos]).name, []).append((pos, end))
        pos = end
    out["summary"] = [(summary_start, footer)]
    out["footer"] = [(footer, footer + 29)]
    out["closing magic"] = [(len(data) - 8, len(data))]
    return out


def test_the_recorders_file_is_intact_with_every_crc_there(good: Path) -> None:
    integ = check(good.read_bytes())
    assert integ.status == INTACT and not integ.damage and integ.summary_ok and integ.data_crc_checked
    assert len(spans(good.read_bytes())["CHUNK"]) >= 10  # many chunks: damage is local
    s = summarise(str(good))
    assert s.integrity == INTACT and s.exit_code == 0 and s.ticks == TICKS and s.lost_messages == 0


@pytest.mark.timeout(120)
def test_a_byte_flipped_in_any_record_kind_is_found(good: Path) -> None:
    """The first, a length, a middle and the last byte of the first, a middle and the last record of each kind
    (header, metadata, schemas and channels where outside chunks, chunks, message indexes, data end), and of the
    summary, the footer and the closing magic: each flip makes the file damaged, never intact or truncated."""
    data = good.read_bytes()
    offsets: dict[int, str] = {}
    for kind, where in spans(data).items():
        for start, end in {where[0], where[len(where) // 2], where[-1]}:
            for off in (start, start + 1, (start + end) // 2, end - 1):
                offsets.setdefault(off, kind)
    kinds = set(offsets.values())
    assert {"HEADER", "METADATA", "CHUNK", "MESSAGE_INDEX", "DATA_END", "summary", "footer", "closing magic"} <= kinds
    missed = {}
    for off, kind in sorted(offsets.items()):
        bad = bytearray(data)
        bad[off] ^= 0xFF
        integ = check(bytes(bad))
        if integ.status != DAMAGED:
            missed[off] = (kind, integ.status)
    assert not missed, missed


def _chunk_data_offset(good: Path) -> tuple[int, int]:
    """A byte in the compressed data of a chunk of raw messages (the first half of the file; the views the
    recorder writes at close are the second), and that chunk's offset."""
    data = good.read_bytes()
    chunks = spans(data)["CHUNK"]
    start, end = chunks[len(chunks) // 4]
    return (start + end) // 2, start


@pytest.mark.timeout(120)
def test_a_damaged_chunk_is_named_lost_in_the_file_and_replay_exits_8(good: Path, tmp_path: Path, capsys) -> None:
    from rdlmpc.launch.cli import main
    from rdlmpc.launch.recording import load
    from rdlmpc.protocol.mcapcheck import DamagedRecording

    off, chunk = _chunk_data_offset(good)
    bad = flipped(good, tmp_path, off)
    whole, log = read_run(str(good)), read_run(str(bad))
    (d,) = log.integrity.damage
    assert (d.what, d.offset) == ("chunk", chunk)
    assert d.ticks is not None and 0 < d.ticks[0] <= d.ticks[1] < TICKS - 1
    lost = {(key, m.k) for key, _, m in whole.messages} - {(key, m.k) for key, _, m in log.messages}
    assert lost and {k for _, k in lost} <= set(range(d.ticks[0], d.ticks[1] + 1))
    assert sum(d.topics.values()) == len(lost) and set(d.topics) == {key for key, _ in lost}
    s = summarise(str(bad))
    assert s.integrity == DAMAGED and s.exit_code == EXIT_CODES[DAMAGED] == 8
    assert s.lost_messages == 0  # nothing lost in transit
    assert sum(s.lost_in_file.values()) == len(lost)
    for kind, n in s.published.items():
        assert s.recorded.get(kind, 0) + s.lost_in_file.get(kind, 0) == n, kind
    text = format_summary(s)
    assert f"chunk at offset {chunk}" in text and f"ticks {d.ticks[0]}..{d.ticks[1]}" in text
    assert f"lost in transit 0, lost in the file {len(lost)}" in text
    assert main(["replay", str(bad)]) == 8
    assert f"rdlmpc: the recording {bad} is damaged" in capsys.readouterr().err
    with pytest.raises(DamagedRecording, match=f"chunk at offset {chunk}"):
        load(str(bad))
    assert len(load(str(bad), allow_damaged=True).u) < TICKS
    copy = tmp_path / "copy.mcap"
    assert main(["views", str(bad), "--out", str(copy)]) == 8
    assert check(copy.read_bytes()).status == INTACT and len(read_run(str(copy)).messages) == len(log.messages)


def test_a_truncated_file_replays_with_exit_7_and_an_intact_one_with_0(good: Path, tmp_path: Path, capsys) -> None:
    from rdlmpc.launch.cli import main

    cut = tmp_path / "cut.mcap"
    data = good.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert check(cut.read_bytes()).status == TRUNCATED
    assert main(["replay", str(cut)]) == 7
    out, err = capsys.readouterr()
    assert "TRUNCATED recording" in out and f"rdlmpc: the recording {cut} is truncated" in err
    assert main(["replay", str(good)]) == 0


def test_counts_of_only_some_nodes_are_compared_with_their_own_messages(tmp_path: Path) -> None:
    """Issue 29: the plant killed before it reported its counts made replay print "published 11, recorded 770,
    lost 0". Only the reporting nodes' messages are compared with their counts, and the line says whose."""
    s = summarise(str(record(tmp_path / "silent.mcap", silent=("plant",))))
    assert s.nodes_reporting == ("agent-0", "agent-1", "agent-2", "recorder")
    assert s.published == {"Control": N * TICKS, "RunEvent": N + 1}
    assert s.recorded == s.published and s.lost_messages == 0
    assert (
        "delivery: published 184, recorded 184, lost in transit 0, lost in the file 0 (only 4 of 5 nodes "
        "reported their counts, these are theirs (not reported: plant))"
    ) in format_summary(s)
