"""``rdlmpc run --live PORT``: a real run served over the Foxglove WebSocket protocol, read by a real client.

The client speaks the protocol itself (``websockets``; subprotocol ``foxglove.sdk.v1``, the name
foxglove-sdk 0.30 accepts, or ``foxglove.websocket.v1``, the older name of the same messages):
it reads ``serverInfo`` and ``advertise``, subscribes to ``/plant/truth``, ``/link/0/estimate``
and ``/log``, and decodes the binary ``messageData`` frames (opcode 0x01, uint32 subscription
id, uint64 timestamp, the JSON payload). Readiness is the server accepting a WebSocket handshake, polled
while the launcher lives (each poll waits on the launcher's exit, never a bare sleep).

The cheap cases: a bad port is one line; a run without ``--live`` imports no ``foxglove`` and
starts no live process; the recorder never imports it, even with ``--live``.
"""

from __future__ import annotations

import ast
import contextlib
import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "rdlmpc.launch.cli"]
#: offered in this order; foxglove-sdk 0.30 refuses a handshake without the first (HTTP 400)
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
#: messageData: opcode, subscription id (uint32 LE), timestamp (uint64 LE), then the payload
MESSAGE_DATA = 0x01
HEADER = struct.Struct("<BIQ")
#: Messages per topic the client waits for before it hangs up (the run sends 30 of each).
ENOUGH = 5
#: The exit codes of a run that completed: 0; 4, an input held (a late agent in real time); 5, then the true
#: state outside the certified set (on a loaded machine, where nearly every input is late and held).
#: The control of a real-time run is tests/test_runtime.py's; these tests are about the live view.
COMPLETED = (0, 4, 5)
#: Seconds one readiness poll waits on the launcher's exit before trying the port again.
POLL = 0.1
WANTED = ("/plant/truth", "/link/0/estimate", "/log")
FIELDS = {
    "/plant/truth": {"k", "x", "t", "run"},
    "/link/0/estimate": {"k", "link", "x_prior", "sigma", "run"},
    "/log": {"timestamp", "level", "message", "name"},
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_live(proc: subprocess.Popen, port: int):
    """A WebSocket connection to the live view, once it accepts one; fails if the launcher ends first.

    The handshake itself is the readiness test (a bare TCP probe would show in the live node's log
    as a failed handshake)."""
    from websockets.sync.client import connect

    while True:
        try:
            return connect(f"ws://127.0.0.1:{port}", subprotocols=list(SUBPROTOCOLS), max_size=None)
        except ConnectionRefusedError:
            pass
        try:
            proc.wait(timeout=POLL)
        except subprocess.TimeoutExpired:
            continue
        pytest.fail(f"the launcher exited ({proc.returncode}) before the live view listened")


#: The SDK's status text for a subscription to a channel id it does not know (yet).
UNKNOWN_CHANNEL = re.compile(r"Unknown channel ID: (\d+)")


def unknown_channel(op: dict) -> int | None:
    """The channel id a ``status`` error refused, or None for any other status."""
    m = UNKNOWN_CHANNEL.fullmatch(str(op.get("message", "")))
    return int(m.group(1)) if m else None


def read_live(ws) -> tuple[dict, dict[str, dict], dict[str, list[tuple[int, dict]]]]:
    """serverInfo, the advertised channels by topic and ``(timestamp, JSON)`` per wanted topic."""
    from websockets.exceptions import ConnectionClosed

    info: dict = {}
    channels: dict[str, dict] = {}
    got: dict[str, list[tuple[int, dict]]] = {t: [] for t in WANTED}
    topic_of: dict[int, str] = {}  # subscription id -> topic
    channel_of: dict[int, int] = {}  # channel id -> subscription id
    with ws:
        assert ws.subprotocol in SUBPROTOCOLS
        try:
            while min(len(got[t]) for t in ("/plant/truth", "/link/0/estimate")) < ENOUGH:
                frame = ws.recv()  # the server closes at the end of the run: ConnectionClosed
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "serverInfo":
                        info = op
                    elif op["op"] == "advertise":
                        subs = []
                        for ch in op["channels"]:
                            channels[ch["topic"]] = ch
                            if ch["topic"] in WANTED:
                                sid = len(topic_of) + 1
                                topic_of[sid] = ch["topic"]
                                channel_of[ch["id"]] = sid
                                subs.append({"id": sid, "channelId": ch["id"]})
                        if subs:
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    elif op["op"] == "status" and (cid := unknown_channel(op)) in channel_of:
                        # foxglove-sdk sends an advertisement before it adds the channel to the
                        # client's map (ConnectedClient::advertise_channels): a subscription that
                        # comes back in between is refused. A client can only ask again.
                        ws.send(
                            json.dumps(
                                {"op": "subscribe", "subscriptions": [{"id": channel_of[cid], "channelId": cid}]}
                            )
                        )
                    continue
                info.setdefault("advertised_before_data", set(channels))
                opcode, sid, stamp = HEADER.unpack_from(frame)
                assert opcode == MESSAGE_DATA, f"unexpected binary opcode {opcode:#x}"
                got[topic_of[sid]].append((stamp, json.loads(frame[HEADER.size :])))
        except ConnectionClosed:
            pass
    return info, channels, got


@contextlib.contextmanager
def killed_on_failure(proc: subprocess.Popen):
    """On any failure inside: kill the run's process group and print what it said, then re-raise."""
    try:
        yield
    except BaseException:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        print(f"--- stdout\n{stdout}\n--- stderr\n{stderr[-4000:]}")
        raise


def start_live_run(tmp_path: Path) -> tuple[int, Path, subprocess.Popen]:
    """A 3 s real-time ``rdlmpc run --live <free port>`` (skipped without foxglove-sdk or websockets).

    Real time, so the 3 s of the run are 3 s on the clock (lockstep would be over before a client looks).
    """
    pytest.importorskip("foxglove", reason="foxglove-sdk is not installed (pip install '.[test]' or '.[live]')")
    pytest.importorskip("websockets", reason="websockets is not installed (pip install '.[test]')")
    port = free_port()
    out = tmp_path / "run.mcap"
    proc = subprocess.Popen(
        [*CLI, "run", "--live", str(port), "--duration", "3", "--mode", "realtime", "--out", str(out), "--quiet"],
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    return port, out, proc


@pytest.mark.network
@pytest.mark.timeout(240)
def test_live_view_serves_the_run(tmp_path: Path) -> None:
    port, out, proc = start_live_run(tmp_path)
    with killed_on_failure(proc):
        info, channels, got = read_live(open_live(proc, port))
        stdout, stderr = proc.communicate()
    live_log = (tmp_path / "run.logs" / "logs" / "live.log").read_text()
    print(f"--- stdout\n{stdout}\n--- stderr\n{stderr[-4000:]}\n--- live.log\n{live_log[-2000:]}")
    assert proc.returncode in COMPLETED, "the run did not complete"

    # read-only: the server offers nothing but subscribing
    assert info["op"] == "serverInfo" and info.get("capabilities", []) == []
    for topic in ("/plant/truth", "/link/0/estimate"):
        ch = channels[topic]
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        assert json.loads(ch["schema"])["type"] == "object"
    assert channels["/plant/truth"]["schemaName"] == "rdlmpc.PlantTruth.json"
    for topic in ("/plant/truth", "/link/0/estimate"):
        msgs = got[topic]
        assert len(msgs) >= ENOUGH, f"{topic}: {len(msgs)} messages"
        for stamp, body in msgs:
            assert FIELDS[topic] <= set(body), f"{topic}: {sorted(body)}"
            assert stamp > 0
        ks = [body["k"] for _, body in msgs]
        assert ks == sorted(ks), f"{topic}: ticks out of order {ks}"
    assert got["/link/0/estimate"][0][1]["link"] == 0
    # run events as foxglove.Log (the first ones may come before the client subscribes: checked if any came)
    assert channels["/log"]["schemaName"] == "foxglove.Log"
    assert all(FIELDS["/log"] <= set(body) for _, body in got["/log"])
    # the same views as the recording's (the run completed, so the recording holds every tick)
    from rdlmpc.protocol.mcapread import read_run
    from rdlmpc.protocol.mcapview import view_json, view_topic

    messages = read_run(out).messages
    recorded = {(view_topic(key), msg.k): json.loads(view_json(msg)) for key, _t, msg in messages}
    # every topic of the recording was advertised before the first message reached the client
    assert {view_topic(key) for key, _t, _msg in messages} <= info["advertised_before_data"]
    for topic in ("/plant/truth", "/link/0/estimate"):
        for _stamp, body in got[topic]:
            assert body == recorded[(topic, body["k"])], f"{topic} k={body['k']}: live view differs from the recording"
    assert "live view stopped" in live_log  # it was stopped, cleanly, by the launcher


@pytest.mark.network
@pytest.mark.timeout(240)
def test_run_goes_on_when_the_live_view_dies(tmp_path: Path) -> None:
    """A viewer's trouble never ends a run: the live process SIGKILLed mid-run, the run completes."""
    port, out, proc = start_live_run(tmp_path)
    with killed_on_failure(proc):
        with open_live(proc, port):
            pass  # the live view listens (and has a client): now it dies
        os.kill(int((tmp_path / "run.logs" / "logs" / "live.pid").read_text()), signal.SIGKILL)
        stdout, stderr = proc.communicate()
    print(f"--- stdout\n{stdout}\n--- stderr\n{stderr[-4000:]}")
    assert proc.returncode in COMPLETED, "the run did not complete"
    assert "killed by SIGKILL; the run goes on without it" in stderr


def test_bad_live_port_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    from rdlmpc.launch.cli import main
    from rdlmpc.launch.inputs import EXIT_USAGE

    for bad in ("70000", "0", "http"):
        assert main(["run", "--live", bad, "--duration", "1"]) == EXIT_USAGE
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("rdlmpc run: error: argument --live: expected a port "), err


def test_busy_live_port_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from rdlmpc.launch.cli import main
    from rdlmpc.launch.inputs import EXIT_USAGE

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["run", "--live", str(port), "--duration", "1", "--out", str(tmp_path / "r.mcap")]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err == f"rdlmpc: error: --live: 127.0.0.1:{port} is already in use; choose another port (--live PORT)\n"
    assert not (tmp_path / "r.mcap").exists()  # refused before anything started


def test_live_without_foxglove_sdk_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import importlib.util

    from rdlmpc.launch.cli import main
    from rdlmpc.launch.inputs import EXIT_USAGE

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "foxglove" else real(name, *a))
    assert main(["run", "--live", str(free_port()), "--duration", "1", "--out", str(tmp_path / "r.mcap")]) == EXIT_USAGE
    assert capsys.readouterr().err == (
        "rdlmpc: error: --live: needs foxglove-sdk, which is not installed (pip install 'rdlmpc[live]')\n"
    )
    assert not (tmp_path / "r.mcap").exists()


def test_no_live_no_foxglove(tmp_path: Path) -> None:
    """Without --live: no live process, and neither the launcher's modules nor the recorder's import foxglove."""
    code = (
        "import sys\n"
        "from pathlib import Path\n"
        "from rdlmpc.launch import cli, run, recorder\n"
        "from rdlmpc.protocol.config import preset\n"
        "plan = run.describe(preset('paper'), Path(sys.argv[1]), 'tcp/127.0.0.1:1', run='r')\n"
        "assert 'live' not in [p.name for p in plan.processes], plan.processes\n"
        "cli.parser().parse_args(['run'])\n"
        "assert 'foxglove' not in sys.modules, 'foxglove imported without --live'\n"
        "plan = run.describe(preset('paper'), Path(sys.argv[1]), 'tcp/127.0.0.1:1', run='r', live=('127.0.0.1', 1))\n"
        "assert [p.required for p in plan.processes if p.name == 'live'] == [False]\n"
        "assert 'foxglove' not in sys.modules, 'describe(live=...) imported foxglove in the launcher'\n"
    )
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "r.mcap")], check=True, cwd=ROOT)


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add("." * node.level + node.module)
    return names


def test_only_the_live_node_imports_foxglove() -> None:
    """The recorder (and every other module) never imports foxglove nor the live node, with or without --live."""
    importers = sorted(
        str(p.relative_to(ROOT))
        for d in ("agents", "plant", "protocol", "launch")
        for p in (ROOT / d).glob("*.py")
        if any(n.split(".")[0] == "foxglove" for n in _imports(p))
    )
    assert importers == ["launch/live.py"]
    assert not {n for n in _imports(ROOT / "launch" / "recorder.py") if "live" in n}
