"""Where the recorder's CPU per message goes, replaying the raw messages of a recording in one process.

    python benchmarks/recorder.py RUN.mcap [--reps 3] [--writers]

Each repetition writes every raw (msgpack) message of ``RUN.mcap`` through ``McapRecorder.write`` into a
scratch file, as the recorder node does with what it receives, both ways, alternated:

* ``views="live"`` (the recorder before issue 15): decode and validation, the raw record, the JSON view
  and its record, flushes and compression, all in ``write``;
* ``views="close"`` (the recorder now): ``write`` is the raw path (the receipt check, one raw record),
  timed apart from the close-time pass (``make_views``: the strict decode, the views, their records)
  and from ``close`` (summary and index);

then times the pieces alone on the same messages: the strict decode, the JSON view, msgpack's unpack by
itself, the receipt check's envelope comparison. CPU time (``time.process_time``) per message, median
over the repetitions; no Zenoh. ``--writers`` also times the message records alone, mcap's
``Writer.add_message`` against the recorder's ``Appender``, per compression, with the file's size.
docs/performance.md.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import msgpack
import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from rdlmpc.protocol.mcaplog import McapRecorder
from rdlmpc.protocol.mcapraw import Appender
from rdlmpc.protocol.mcapview import decode_checked, view_json

MSGPACK = "msgpack"  # the raw channels' message encoding (protocol/mcaplog.py)


def raw_messages(path: Path) -> list[tuple[str, bytes, int]]:
    with path.open("rb") as f:
        return [
            (ch.topic, msg.data, msg.log_time)
            for _, ch, msg in make_reader(f).iter_messages()
            if ch.message_encoding == MSGPACK
        ]


def writers(raw: list[tuple[str, bytes, int]], reps: int, tmp: Path) -> None:
    """The message records alone: one channel per key, every raw message, finished file; both ways alternated."""
    print(f"\nmessage records alone, {len(raw)} messages, 256 KiB chunks; CPU per message [us], median of {reps}")
    for comp in (CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE):
        per: dict[str, list[float]] = {"Writer.add_message": [], "Appender": []}
        size = 0
        for _ in range(reps):
            for name in per:
                with (tmp / "w.mcap").open("wb") as f:
                    w = Writer(f, chunk_size=256 * 1024, compression=comp)
                    app = Appender(w, 256 * 1024)
                    assert app.ok
                    w.start()
                    schema = w.register_schema("x", "jsonschema", b"{}")
                    chans: dict[str, int] = {}
                    t0 = time.process_time()
                    for key, data, t in raw:
                        cid = chans.get(key) or chans.setdefault(key, w.register_channel(key, MSGPACK, schema))
                        if name == "Appender":
                            app.add(cid, 0, t, t, data)
                        else:
                            w.add_message(cid, t, data, t)
                    w.finish()
                    per[name].append(time.process_time() - t0)
                size = (tmp / "w.mcap").stat().st_size
        print(
            f"  {comp.name.lower():5s} "
            + "  ".join(f"{n} {np.median(v) / len(raw) * 1e6:6.2f}" for n, v in per.items())
            + f"  file {size / 1024:.0f} KiB"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", type=Path)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--writers", action="store_true", help="also time the message records alone, both ways")
    args = ap.parse_args()
    if not args.recording.is_file():
        ap.error(f"{args.recording}: no such recording")
    raw = raw_messages(args.recording)
    if not raw:
        ap.error(f"{args.recording}: no raw (msgpack) messages in it")
    run = msgpack.unpackb(raw[0][1]).get("run")
    n_links = 1 + max((msgpack.unpackb(d).get("link", 0) for _, d, _ in raw), default=0)
    per: dict[str, list[float]] = {
        "live: write (all of it)": [],
        "close: write (raw path)": [],
        "close: view pass": [],
        "close: summary, index": [],
        "decode + validation": [],
        "JSON view": [],
        "msgpack unpack alone": [],
        "envelope compare alone": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.reps):
            rec = McapRecorder(Path(tmp) / "live.mcap", metadata={}, run=run, n_links=n_links, views="live")
            t0 = time.process_time()
            for key, data, t in raw:
                rec.write(key, data, t)
            rec.close()
            per["live: write (all of it)"].append(time.process_time() - t0)
            rec = McapRecorder(Path(tmp) / "close.mcap", metadata={}, run=run, n_links=n_links, views="close")
            t0 = time.process_time()
            for key, data, t in raw:
                rec.write(key, data, t)
            t1 = time.process_time()
            rec.make_views()
            t2 = time.process_time()
            rec.close()
            per["close: write (raw path)"].append(t1 - t0)
            per["close: view pass"].append(t2 - t1)
            per["close: summary, index"].append(time.process_time() - t2)
            assert rec.views == len(raw), (rec.views, len(raw))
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
            heads = [type(m).wire_head(run) for m in msgs]
            t0 = time.process_time()
            for (_, data, _), head in zip(raw, heads):
                data.startswith(head)
            per["envelope compare alone"].append(time.process_time() - t0)
    print(f"{len(raw)} raw messages of {args.recording}, {args.reps} repetitions; CPU per message [us]")
    print(f"{'piece':>26s} {'median':>8s} {'min':>8s} {'max':>8s}")
    for name, v in per.items():
        us = np.array(v) / len(raw) * 1e6
        print(f"{name:>26s} {np.median(us):8.1f} {us.min():8.1f} {us.max():8.1f}")
    if args.writers:
        with tempfile.TemporaryDirectory() as tmp:
            writers(raw, args.reps, Path(tmp))


if __name__ == "__main__":
    main()
