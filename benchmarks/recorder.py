"""Where the recorder's CPU per message goes, replaying the raw messages of a recording in one process.

    python benchmarks/recorder.py RUN.mcap [--reps 3] [--writers]

Each repetition writes every raw (msgpack) message of ``RUN.mcap`` into a scratch file, as the recorder
node does with what it receives, both ways, alternated:

* ``views="live"`` (the recorder before issue 15): decode and validation, the raw record, the JSON view
  and its record, flushes and compression, all in ``write``;
* ``views="close"`` (the recorder now): ``write_many``, a tick's messages at a time as the recorder's
  drain hands them over, is the raw path (the receipt check, the raw records), timed apart from the
  close-time pass (``make_views``: the strict decode, the views, their records) and from ``close``
  (summary and index);

then times the pieces alone on the same messages: the strict decode, the JSON view, msgpack's unpack by
itself, the receipt check's envelope comparison. CPU time (``time.process_time``) per message, median
over the repetitions; no Zenoh. ``--writers`` also times the message records alone, mcap's
``Writer.add_message`` against the recorder's ``Appender``, per compression, with the file's size.
``--bursts-ab OLD_TREE`` times only the raw path, the old tree's against this one's, tick by tick
(:func:`bursts_ab`). docs/performance.md.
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


def bursts_ab(path: Path, old_tree: Path, gap: float, loops: int) -> None:
    """The raw path of the old tree's ``McapRecorder`` (its ``protocol/mcaplog.py`` on this tree's other
    modules, ``write`` one sample at a time) against this one's (``write_many``), alternated tick by tick in
    one process, ``gap`` seconds of sleep before each (the recorder's caches are as cold as between two
    ticks), a lockstep recording's ticks ``loops`` times over; the thread's CPU per tick."""
    import importlib.util
    import statistics
    import sys

    spec = importlib.util.spec_from_file_location("rdlmpc.protocol._old_mcaplog", old_tree / "protocol" / "mcaplog.py")
    assert spec is not None and spec.loader is not None
    old = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = old
    spec.loader.exec_module(old)
    raw = raw_messages(path)
    run = msgpack.unpackb(raw[0][1]).get("run")
    n_links = 1 + max((msgpack.unpackb(d).get("link", 0) for _, d, _ in raw), default=0)
    by_time: dict[int, list[tuple[str, bytes, int, int]]] = {}
    for key, data, t in raw:
        by_time.setdefault(t, []).append((key, data, t, t))
    ticks = list(by_time.values()) * loops
    per: dict[str, list[float]] = {"old": [], "new": []}
    with tempfile.TemporaryDirectory() as tmp:
        recs = {
            name: cls(Path(tmp) / f"{name}.mcap", metadata={}, run=run, n_links=n_links, sim_clock=(0, 0.1))
            for name, cls in (("old", old.McapRecorder), ("new", McapRecorder))
        }
        for i, burst in enumerate(ticks):
            for name in ("old", "new") if i % 2 == 0 else ("new", "old"):
                time.sleep(gap)
                t0 = time.thread_time()
                if name == "old":
                    for sample in burst:
                        recs[name].write(*sample)
                else:
                    recs[name].write_many(burst)
                per[name].append((time.thread_time() - t0) * 1e3)
        for name, rec in recs.items():
            assert rec.written == sum(map(len, ticks)) and rec.io_errors == 0, (name, rec.written, rec.io_errors)
            rec.make_views(should_stop=lambda: True)  # the views are not what is timed
            rec.close()
    print(f"{len(ticks)} ticks of {len(raw) / len(by_time):.0f} messages, {gap:g} s apart; ms of CPU per tick")
    for name, v in per.items():
        v = sorted(v)
        p99 = v[min(len(v) - 1, int(0.99 * len(v)))]
        print(f"  {name}: mean {statistics.mean(v):.3f}  median {statistics.median(v):.3f}  p99 {p99:.3f}")
    mean = {name: statistics.mean(v) for name, v in per.items()}
    median = {name: statistics.median(v) for name, v in per.items()}
    print(f"  new/old: mean {mean['new'] / mean['old']:.2f}  median {median['new'] / median['old']:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", type=Path)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--writers", action="store_true", help="also time the message records alone, both ways")
    ap.add_argument("--bursts-ab", type=Path, metavar="OLD_TREE", help="only the raw path, old tree against this one")
    ap.add_argument("--gap", type=float, default=0.05, help="--bursts-ab: seconds of sleep before each tick")
    ap.add_argument("--loops", type=int, default=2, help="--bursts-ab: the recording's ticks this many times over")
    args = ap.parse_args()
    if not args.recording.is_file():
        ap.error(f"{args.recording}: no such recording")
    if args.bursts_ab is not None:
        bursts_ab(args.recording, args.bursts_ab, args.gap, args.loops)
        return
    raw = raw_messages(args.recording)
    if not raw:
        ap.error(f"{args.recording}: no raw (msgpack) messages in it")
    run = msgpack.unpackb(raw[0][1]).get("run")
    n_links = 1 + max((msgpack.unpackb(d).get("link", 0) for _, d, _ in raw), default=0)
    # a tick's messages (one log time in a lockstep recording) at once, as the recorder's drain hands them over
    by_time: dict[int, list[tuple[str, bytes, int, int]]] = {}
    for key, data, t in raw:
        by_time.setdefault(t, []).append((key, data, t, t))
    bursts = list(by_time.values())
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
            for burst in bursts:
                rec.write_many(burst)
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
