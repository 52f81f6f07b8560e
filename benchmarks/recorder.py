"""Where the recorder's CPU per message goes, replaying the raw messages of a recording in one process.

    python benchmarks/recorder.py RUN.mcap [--reps 3]

Each repetition writes every raw (msgpack) message of ``RUN.mcap`` through ``McapRecorder.write`` into a
scratch file, as the recorder node does with what it receives (decode and validation, the raw record,
the JSON view and its record, flushes and compression), then times the pieces alone on the same
messages: the strict decode, the JSON view, and msgpack's unpack by itself. CPU time
(``time.process_time``) per message, median over the repetitions; no Zenoh. docs/performance.md.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import msgpack
import numpy as np
from mcap.reader import make_reader

from rdlmpc.protocol.mcaplog import McapRecorder, decode_checked, view_json

MSGPACK = "msgpack"  # the raw channels' message encoding (protocol/mcaplog.py)


def raw_messages(path: Path) -> list[tuple[str, bytes, int]]:
    with path.open("rb") as f:
        return [(ch.topic, msg.data, msg.log_time) for _, ch, msg in make_reader(f).iter_messages()
                if ch.message_encoding == MSGPACK]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", type=Path)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    if not args.recording.is_file():
        ap.error(f"{args.recording}: no such recording")
    raw = raw_messages(args.recording)
    if not raw:
        ap.error(f"{args.recording}: no raw (msgpack) messages in it")
    run = msgpack.unpackb(raw[0][1]).get("run")
    n_links = 1 + max((msgpack.unpackb(d).get("link", 0) for _, d, _ in raw), default=0)
    per: dict[str, list[float]] = {"write (all of it)": [], "decode + validation": [], "JSON view": [],
                                   "msgpack unpack alone": []}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.reps):
            rec = McapRecorder(Path(tmp) / "scratch.mcap", metadata={}, run=run, n_links=n_links)
            t0 = time.process_time()
            for key, data, t in raw:
                rec.write(key, data, t)
            rec.close()
            per["write (all of it)"].append(time.process_time() - t0)
            t0 = time.process_time()
            msgs = [decode_checked(key, data, run=run, n_links=n_links) for key, data, _ in raw]
            per["decode + validation"].append(time.process_time() - t0)
            t0 = time.process_time()
            for m in msgs:
                view_json(m)
            per["JSON view"].append(time.process_time() - t0)
            t0 = time.process_time()
            for _, data, _ in raw:
                msgpack.unpackb(data)
            per["msgpack unpack alone"].append(time.process_time() - t0)
    print(f"{len(raw)} raw messages of {args.recording}, {args.reps} repetitions; CPU per message [us]")
    print(f"{'piece':>22s} {'median':>8s} {'min':>8s} {'max':>8s}")
    for name, v in per.items():
        us = np.array(v) / len(raw) * 1e6
        print(f"{name:>22s} {np.median(us):8.1f} {us.min():8.1f} {us.max():8.1f}")


if __name__ == "__main__":
    main()
