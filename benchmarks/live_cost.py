"""What a live view would cost the recorder, in the recorder or beside it.

Run::

    rdlmpc run --duration 20 --out /tmp/r.mcap --overwrite   # any recording: its samples are replayed here
    python benchmarks/live_cost.py /tmp/r.mcap

Replays every sample of a recording, in this one process and thread, through

* ``record``: :meth:`McapRecorder.write` alone: the recorder's work per sample today;
* ``+ log in the recorder``: the same, plus what serving the live view from the recorder would add
  to its main thread: one ``foxglove.Channel.log`` of the JSON view the recorder already has
  (and of the ``/log`` record for an event), with a WebSocket client subscribed to every channel;
* ``live node``: :meth:`LiveView.publish` (decode, JSON view, log): the separate live process's
  work per sample, which the recorder does not do.

and prints microseconds per sample (best of ``--repeat``). The client is another process
(``websockets``), so its reading does not share this GIL; the SDK's own Tokio threads that send
the frames do run in this process, and their CPU time is printed too (process CPU minus thread CPU).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import foxglove

from rdlmpc.launch.live import LiveView
from rdlmpc.protocol.mcaplog import McapRecorder
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.mcapview import LOG_SCHEMA, decode_checked, log_json, view_json, view_topic
from rdlmpc.protocol.messages import RunEvent

CLIENT = """
import json, sys
from websockets.sync.client import connect
with connect(f"ws://127.0.0.1:{sys.argv[1]}", subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
    n = 0
    print("connected", flush=True)
    while True:
        f = ws.recv()
        if isinstance(f, str):
            op = json.loads(f)
            if op["op"] == "advertise":
                ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": c["id"], "channelId": c["id"]} for c in op["channels"]]}))
        else:
            n += 1
"""


def samples(path: str) -> list[tuple[str, bytes]]:
    return [(key, msg.encode()) for key, _t, msg in read_run(path).messages]


def timed(fn, items, repeat: int) -> tuple[float, float]:
    """Best wall time per item [us] and the CPU of other threads of this process [us per item]."""
    best, other = float("inf"), 0.0
    for _ in range(repeat):
        p0, t0, w0 = time.process_time(), time.thread_time(), time.perf_counter()
        fn(items)
        w, p, t = time.perf_counter() - w0, time.process_time() - p0, time.thread_time() - t0
        if w < best:
            best, other = w, p - t
    return 1e6 * best / len(items), 1e6 * other / len(items)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("recording")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--port", type=int, default=18766)
    args = ap.parse_args()
    items = samples(args.recording)
    run = read_run(args.recording).metadata["rdlmpc.config"]["run"]
    tmp = tempfile.mkdtemp()
    server = foxglove.start_server(host="127.0.0.1", port=args.port, capabilities=[])
    chans: dict[str, foxglove.Channel] = {}

    def channel(topic: str, name: str, schema: dict) -> foxglove.Channel:
        if topic not in chans:
            chans[topic] = foxglove.Channel(
                topic,
                schema=foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode()),
                message_encoding="json",
            )
        return chans[topic]

    # the channels first, so the client subscribes to all of them before the timing starts
    for key, payload in items:
        msg = decode_checked(key, payload)
        channel(view_topic(key), type(msg).SCHEMA + ".json", type(msg).json_schema(view=True))
    channel("/log", "foxglove.Log", LOG_SCHEMA)
    client = subprocess.Popen([sys.executable, "-c", CLIENT, str(args.port)], stdout=subprocess.PIPE, text=True)
    assert client.stdout is not None and client.stdout.readline().strip() == "connected"
    while not all(c.has_sinks() for c in chans.values()):
        time.sleep(0.05)  # the client's subscribe is on its way (benchmark set-up, not a readiness test)

    def record(batch):
        with McapRecorder(os.path.join(tmp, "a.mcap"), metadata={}, fsync=False) as rec:
            for i, (key, payload) in enumerate(batch):
                rec.write(key, payload, i)

    logging_s = [float("inf")]  # the log calls alone, best pass

    def record_and_log(batch):
        spent = 0.0
        with McapRecorder(os.path.join(tmp, "b.mcap"), metadata={}, fsync=False) as rec:
            for i, (key, payload) in enumerate(batch):
                rec.write(key, payload, i)
                # what an in-recorder live view adds: the recorder has the message and its view already
                # (decoded again here, outside the timed part), so only the SDK's log calls are new
                msg = decode_checked(key, payload)
                view = view_json(msg)
                t0 = time.perf_counter()
                chans[view_topic(key)].log(view, log_time=i)
                if isinstance(msg, RunEvent):
                    chans["/log"].log(log_json(msg, i), log_time=i)
                spent += time.perf_counter() - t0
        logging_s[0] = min(logging_s[0], spent)

    # the live node's own server and client (a context of its own: its channels have the same topics)
    ctx = foxglove.Context()
    server2 = foxglove.start_server(host="127.0.0.1", port=args.port + 1, capabilities=[], context=ctx)
    live = LiveView(
        foxglove, run, int(read_run(args.recording).metadata["rdlmpc.model"]["n_agents"]), None, context=ctx
    )
    for i, (key, payload) in enumerate(items):
        live.publish(key, payload, i)  # creates its channels; the client below subscribes to them all
    client2 = subprocess.Popen([sys.executable, "-c", CLIENT, str(args.port + 1)], stdout=subprocess.PIPE, text=True)
    assert client2.stdout is not None and client2.stdout.readline().strip() == "connected"
    while not all(c.has_sinks() for c in live._channels.values()):
        time.sleep(0.05)

    def live_node(batch):
        for i, (key, payload) in enumerate(batch):
            live.publish(key, payload, i)

    r, _ = timed(record, items, args.repeat)
    _, rl_other = timed(record_and_log, items, args.repeat)
    ln, ln_other = timed(live_node, items, args.repeat)
    print(f"{len(items)} samples of {args.recording}; microseconds per sample (best of {args.repeat}):")
    print(f"  record (the recorder today)         {r:7.1f}")
    print(
        f"  + log in the recorder               {r + 1e6 * logging_s[0] / len(items):7.1f}  "
        f"(+{1e6 * logging_s[0] / len(items):.1f} on its main thread, "
        f"+{rl_other:.1f} CPU on the SDK's threads in its process)"
    )
    print(
        f"  live node (a process of its own)    {ln:7.1f}  (+{ln_other:.1f} CPU on the SDK's threads); the recorder: +0"
    )
    for c in (client, client2):
        c.kill()
    server.stop()
    server2.stop()


if __name__ == "__main__":
    main()
