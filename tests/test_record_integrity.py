"""A damaged recording is found and named, never read as the run (issue 29, "Checked recordings").

One small recording is written once for the module, in-process, with the recorder's own writer
(:class:`~rdlmpc.protocol.mcaplog.McapRecorder`, small chunks so that it has many, the lockstep clock):
the bytes are what a run writes, without the run. Each test flips bytes of a copy at many offsets
(every record kind: header, chunks, message indexes, metadata, data end, summary, footer, magic)
and checks that the reader, replay's summary, its exit code, ``views`` and ``load`` say so.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rdlmpc.launch.replay import format_summary, summarise
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.keys import events_key, link_key, plant_key
from rdlmpc.protocol.mcapcheck import DAMAGED, EXIT_CODES, INTACT, TRUNCATED, check
from rdlmpc.protocol.mcaplog import McapRecorder, read_run
from rdlmpc.protocol.messages import Control, Measurement, PlantStats, PlantTruth, RunEvent

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "rdlmpc.launch.cli"]
TICKS, N, TS = 60, 3, 0.1
CHUNK = 2048  #: bytes: a few ticks per chunk, so that a flipped byte costs a few ticks, not the file


def _messages(run: str):
    """(key, payload, k) of a lockstep run of ``TICKS`` ticks of the paper's chain (values made up)."""
    rng = np.random.default_rng(0)
    sent = {"plant": {"sent.PlantTruth": 0, "sent.Measurement": 0, "sent.PlantStats": 0}}
    for i in range(N):
        sent[f"agent-{i}"] = {"sent.Control": 0}
    for k in range(TICKS):
        x = rng.normal(size=2 * N) * 0.1
        yield plant_key(run, "truth"), PlantTruth(run=run, k=k, x=x, weights=np.full(2 * N, 0.5), w=np.zeros(2 * N),
                                                   v_noise=np.zeros(N), t=k * TS).encode(), k
        sent["plant"]["sent.PlantTruth"] += 1
        for i in range(N):
            yield link_key(run, i, "measurement"), Measurement(run=run, k=k, link=i, y=x[2 * i:2 * i + 1],
                                                               t=k * TS).encode(), k
            sent["plant"]["sent.Measurement"] += 1
        for i in range(N):
            yield link_key(run, i, "control"), Control(run=run, k=k, link=i, u=[0.1 * i], status="optimal",
                                                       step_time=0.0, plan=np.zeros((0, 1))).encode(), k
            sent[f"agent-{i}"]["sent.Control"] += 1
        yield plant_key(run, "stats"), PlantStats(run=run, k=k, u_applied=[0.0, 0.1, 0.2], held=(), zeroed=(),
                                                   planned=(), deadline_misses_total=0, tick_wall=0.0,
                                                   stage_cost=0.0).encode(), k
        sent["plant"]["sent.PlantStats"] += 1
    for node, counters in sent.items():
        counters = {**counters, "sent.RunEvent": 1}
        yield events_key(run, node), RunEvent(run=run, k=TICKS, node=node, event="stopped", detail="",
                                              counters=counters).encode(), TICKS


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg, run = preset("paper").replace(run={"duration": TICKS * TS, "Ts": TS}), "t0flips"
    path = tmp_path_factory.mktemp("flips") / "good.mcap"
    meta = {"rdlmpc.config": {"json": json.dumps(cfg.to_dict()), "run": run}}
    with McapRecorder(path, metadata=meta, run=run, n_links=N, chunk_size=CHUNK, sim_clock=(0, TS)) as rec:
        for key, payload, k in _messages(run):
            rec.write(key, payload, round(k * TS * 1e9))
    return path
