"""The recorder node's CPU per tick, fed a recording's messages tick by tick, old and new alternated.

Run::

    python benchmarks/recorder_node.py RUN.mcap --ab OLD_TREE/.venv/bin/python --repeat 3 --period 0.1

A router in this process; a recorder process (``rdlmpc record``, the node ``rdlmpc run`` starts, under the
interpreter of each side, so each with its own rdlmpc); the valid raw messages of ``RUN.mcap`` (a lockstep
run: each tick's messages share a log time) published from the router's own session, one tick's burst every
``--period`` seconds, in the file's order, the original recorder's own messages left out. Its CPU
(``/proc/<pid>/task/*/stat``: every thread, and the main thread apart) is read before the first tick and
``SETTLE_S`` after the last, and divided by the ticks; then the run's last events (the plant's ``finished``,
the nodes' ``stopped``) go out, and the recorder makes its views, closes its file and exits, which must
hold every message published. Nothing else runs: no agents, no plant, so the figure is the recorder's alone.
The sides alternate old, new, new, old, ...; it prints each run with the load average, then the medians.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack
from mcap.reader import make_reader

from rdlmpc.protocol.keys import alive_all
from rdlmpc.protocol.zenohcfg import EmbeddedRouter, LivelinessWatcher

#: seconds after the last tick's burst at which the recorder's CPU is read (it has written them by then)
SETTLE_S = 1.0
#: how long the recorder may take to be ready, and to finish after the last events [s]
READY_S, FINISH_S = 60.0, 120.0
_CLK = os.sysconf("SC_CLK_TCK")


def ticks_of(path: Path) -> tuple[str, dict, list[list[tuple[str, bytes]]], list[tuple[str, bytes]]]:
    """The run id, its config, each tick's (key, payload) in file order, and the last events held back."""
    with path.open("rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        with path.open("rb") as g:
            records = [
                (ch.topic, msg.log_time, msg.data)
                for _, ch, msg in make_reader(g).iter_messages(log_time_order=False)
                if ch.message_encoding == "msgpack" and ch.metadata.get("valid") == "true"
            ]
    cfg = json.loads(meta["rdlmpc.config"]["json"])
    run = meta["rdlmpc.config"]["run"]
    ticks: dict[int, list[tuple[str, bytes]]] = {}
    last: list[tuple[str, bytes]] = []
    for key, t, data in records:
        if "/recorder/" in key:
            continue  # the original recorder's own: the recorder under test publishes its own
        if key.endswith("/events"):
            ev = msgpack.unpackb(data)
            if ev.get("event") in ("finished", "stopped"):
                last.append((key, data))
                continue
        ticks.setdefault(t, []).append((key, data))
    return run, cfg, [ticks[t] for t in sorted(ticks)], last


def _cpu(pid: int) -> tuple[float, float]:
    """(every thread, the main thread) CPU of ``pid`` [s]."""
    total = main = 0.0
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        s = (int(fields[11]) + int(fields[12])) / _CLK
        total += s
        main += s if int(tid) == pid else 0.0
    return total, main


def one(python: str, path: Path, period: float, tmp: Path) -> tuple[float, float, int, int]:
    """One recorder under ``python``: (ms of CPU per tick, of it the main thread's, messages published, in its file)."""
    run, cfg, ticks, last = ticks_of(path)
    conf = tmp / "config.json"
    conf.write_text(json.dumps(cfg))
    out = tmp / "rec.mcap"
    with EmbeddedRouter() as router:
        s = router.session
        argv = [python, "-m", "rdlmpc.launch.cli", "record", "--config", str(conf), "--run", run]
        argv += ["--connect", router.endpoint, "--out", str(out)]
        env = {k: v for k, v in os.environ.items() if not k.startswith("RDLMPC_")}
        with open(tmp / "recorder.log", "w") as log:
            proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env)
        try:
            with LivelinessWatcher(s, alive_all(run)) as alive:
                alive.wait_for({"recorder"}, READY_S)
            pubs: dict[str, object] = {}

            def put(key: str, data: bytes) -> None:
                pub = pubs.get(key) or pubs.setdefault(key, s.declare_publisher(key))
                pub.put(data)  # type: ignore[attr-defined]

            time.sleep(0.5)  # the recorder's subscription reaches the router's publishers
            c0 = _cpu(proc.pid)
            t_next = time.monotonic()
            for burst in ticks:
                for key, data in burst:
                    put(key, data)
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))
            time.sleep(SETTLE_S)
            c1 = _cpu(proc.pid)
            for key, data in last:
                put(key, data)
            proc.wait(FINISH_S)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    if proc.returncode != 0:
        raise SystemExit(f"recorder under {python} exited {proc.returncode}: {(tmp / 'recorder.log').read_text()}")
    published = sum(len(b) for b in ticks) + len(last)
    with out.open("rb") as f:
        recorded = sum(
            1
            for _, ch, _m in make_reader(f).iter_messages(log_time_order=False)
            if ch.message_encoding == "msgpack" and "/recorder/" not in ch.topic
        )
    n = len(ticks)
    return (c1[0] - c0[0]) / n * 1e3, (c1[1] - c0[1]) / n * 1e3, published, recorded


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", type=Path, help="a lockstep run's MCAP file")
    ap.add_argument("--ab", metavar="OLD_PYTHON", help="the interpreter of the old tree (its rdlmpc installed)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each side")
    ap.add_argument("--period", type=float, default=0.1, help="seconds between two ticks' bursts")
    args = ap.parse_args()
    sides = {"new": sys.executable} if args.ab is None else {"old": args.ab, "new": sys.executable}
    order = [name for r in range(args.repeat) for name in (list(sides) if r % 2 == 0 else list(sides)[::-1])]
    res: dict[str, list[tuple[float, float]]] = {name: [] for name in sides}
    n_ticks = len(ticks_of(args.recording)[2])
    print(f"{args.recording}: {n_ticks} ticks, one every {args.period:g} s")
    for name in order:
        with tempfile.TemporaryDirectory() as tmp:
            load = os.getloadavg()[0]
            total, main_, published, recorded = one(sides[name], args.recording, args.period, Path(tmp))
        res[name].append((total, main_))
        lost = "" if recorded == published else f"  RECORDED {recorded} OF {published}"
        print(
            f"  {name}: load {load:5.1f}  {total:6.2f} ms of CPU per tick (main thread {main_:5.2f}){lost}", flush=True
        )
    print("medians, ms of the recorder's CPU per tick (all threads / main thread):")
    for name, v in res.items():
        print(f"  {name}: {statistics.median(t for t, _ in v):6.2f} / {statistics.median(m for _, m in v):5.2f}")
    if len(sides) == 2:
        ratio = statistics.median(t for t, _ in res["new"]) / statistics.median(t for t, _ in res["old"])
        print(f"  new/old: {ratio:.2f}")


if __name__ == "__main__":
    main()
