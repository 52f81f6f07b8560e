"""The recorder node's CPU per tick, fed a recording's messages tick by tick, old and new alternated.

Run::

    python benchmarks/recorder_node.py RUN.mcap --ab OLD_TREE/.venv/bin/python --repeat 3 --period 0.1

A router in this process; a recorder process (``rdlmpc record``, the node ``rdlmpc run`` starts, under the
interpreter of each side, so each with its own rdlmpc); the valid raw messages of ``RUN.mcap`` (a lockstep
run: each tick's messages share a log time) published from the router's own session, one tick's burst every
``--period`` seconds (spread over ``--spread`` seconds, as a run's come in over its tick), in the file's
order, the original recorder's own messages left out, ``--loops`` times over. Its CPU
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


def _cpu(pid: int) -> dict[str, float]:
    """CPU of ``pid`` [s] by thread kind (``main``, ``python`` for its other Python threads, Zenoh's by
    name: ``rx``, ``tx``, ``app``, ...)."""
    out: dict[str, float] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                st = f.read()
        except OSError:
            continue
        comm, fields = st[st.index("(") + 1 : st.rindex(")")], st.rsplit(")", 1)[1].split()
        kind = "main" if int(tid) == pid else "python" if comm.startswith("python") else comm.rstrip("0123456789-")
        out[kind] = out.get(kind, 0.0) + (int(fields[11]) + int(fields[12])) / _CLK
    return out


def one(
    python: str, path: Path, period: float, spread: float, loops: int, tmp: Path
) -> tuple[dict[str, float], int, int]:
    """One recorder under ``python``: (ms of CPU per tick by thread kind, messages published, in its file)."""
    run, cfg, ticks, last = ticks_of(path)
    ticks = ticks * loops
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
                gap = spread / len(burst)
                for key, data in burst:
                    put(key, data)
                    if gap > 0:
                        time.sleep(gap)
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
    per = {k: (v - c0.get(k, 0.0)) / n * 1e3 for k, v in c1.items()}
    return per, published, recorded


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", type=Path, help="a lockstep run's MCAP file")
    ap.add_argument("--ab", metavar="OLD_PYTHON", help="the interpreter of the old tree (its rdlmpc installed)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each side")
    ap.add_argument("--period", type=float, default=0.1, help="seconds between two ticks' bursts")
    ap.add_argument(
        "--spread",
        type=float,
        default=0.0,
        help="seconds over which a tick's messages go out, evenly (as a run's come in over its tick); 0: at once",
    )
    ap.add_argument("--loops", type=int, default=1, help="the recording's ticks sent this many times over")
    args = ap.parse_args()
    sides = {"new": sys.executable} if args.ab is None else {"old": args.ab, "new": sys.executable}
    order = [name for r in range(args.repeat) for name in (list(sides) if r % 2 == 0 else list(sides)[::-1])]
    res: dict[str, list[dict[str, float]]] = {name: [] for name in sides}
    n_ticks = len(ticks_of(args.recording)[2]) * args.loops
    print(f"{args.recording}: {n_ticks} ticks, one every {args.period:g} s, each spread over {args.spread:g} s")
    for name in order:
        with tempfile.TemporaryDirectory() as tmp:
            load = os.getloadavg()[0]
            per, published, recorded = one(sides[name], args.recording, args.period, args.spread, args.loops, Path(tmp))
        per["all"] = sum(per.values())
        res[name].append(per)
        lost = "" if recorded == published else f"  RECORDED {recorded} OF {published}"
        kinds = "  ".join(f"{k} {v:.2f}" for k, v in sorted(per.items(), key=lambda kv: -kv[1]) if k != "all")
        print(f"  {name}: load {load:5.1f}  {per['all']:6.2f} ms of CPU per tick ({kinds}){lost}", flush=True)
    print("medians, ms of the recorder's CPU per tick:")
    kinds = sorted({k for v in res.values() for r in v for k in r}, key=lambda k: (k != "all", k != "main", k))
    for name, v in res.items():
        print(f"  {name}: " + "  ".join(f"{k} {statistics.median(r.get(k, 0.0) for r in v):.2f}" for k in kinds))
    if len(sides) == 2:
        ratio = statistics.median(r["all"] for r in res["new"]) / statistics.median(r["all"] for r in res["old"])
        print(f"  new/old (all threads): {ratio:.2f}")


if __name__ == "__main__":
    main()
