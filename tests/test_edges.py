"""The rough edges a new user hit (issue 28), each reproduced and pinned: the API's typed errors, the CSV's
numbers, the JSON Schema's enums, bounds and shapes, the help that names every allowed value, one numbering
of agents, the signal path of a run, a closed pipe, ``--version``, misspelt commands, a read-only file
system, the live view's channels at connect and the compile progress line.

Pure tests (no processes) but where a behaviour needs one; those are marked ``network``.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st


# -- the API: typed, keyword-style errors ---------------------------------------------------------------------
def test_api_run_of_a_preset_name_is_a_typed_error_saying_what_to_pass(tmp_path) -> None:
    """Was ``AttributeError: 'str' object has no attribute 'run'`` from deep in the preflight."""
    from rdlmpc.launch import api

    out = tmp_path / "x.mcap"
    with pytest.raises(api.ApiError) as exc:
        api.run("paper", out)
    assert isinstance(exc.value, TypeError) and exc.value.name == "cfg"
    assert str(exc.value) == (
        "run(cfg=...): expected a RunConfig, got str 'paper'; for a preset, run(load_config(preset='paper'), ...)"
    )
    assert not out.exists()  # refused before anything started
    with pytest.raises(api.ApiError, match=r"^simulate\(cfg=\.\.\.\): .*simulate\(load_config\('my.toml'\), \.\.\.\)$"):
        api.simulate("my.toml")
    cfg = api.load_config(preset="fast")
    with pytest.raises(api.ApiError, match=r"^simulate\(cfg=\.\.\.\): expected a RunConfig, got System; .*config_for"):
        api.simulate(cfg.system_spec)
    with pytest.raises(api.ApiError, match=r"^run\(out=\.\.\.\): expected the path .*, got int 3"):
        api.run(cfg, 3)
    with pytest.raises(api.ApiError, match=r"^run\(overwrite=\.\.\.\): expected True or False, got str 'yes'$"):
        api.run(cfg, out, overwrite="yes")
    with pytest.raises(api.ApiError, match=r"^config_for\(system=\.\.\.\): expected a System, got str 'paper'"):
        api.config_for("paper")
    with pytest.raises(api.ApiError, match=r"^config_for\(run=\.\.\.\): expected a dict"):
        api.config_for(cfg.system_spec, run="rd-lmpc")
    with pytest.raises(api.ApiError, match=r"^load_config\(preset=\.\.\.\): expected a preset's name \(str\), got int"):
        api.load_config(preset=3)
    assert not out.exists()


def test_api_run_takes_the_many_machine_options_and_checks_them_before_anything_starts(tmp_path) -> None:
    """``run(listen=, deploy=, hosts=, agents_per_process=, strict_realtime=, router_per_host=)``: ``rdlmpc run``'s
    options, the wrong type an ApiError, a wrong placement or a missing deployment a one-line ConfigError, no file
    written."""
    from rdlmpc.launch import api

    cfg, out = api.load_config(preset="fast"), tmp_path / "x.mcap"
    for kw, match in (
        ({"listen": 7447}, r"^run\(listen=\.\.\.\): expected a Zenoh endpoint"),
        ({"deploy": 3}, r"^run\(deploy=\.\.\.\): expected the folder `rdlmpc deploy` wrote"),
        ({"agents_per_process": 0}, r"^run\(agents_per_process=\.\.\.\): expected an int >= 1, got int 0$"),
        ({"strict_realtime": 1}, r"^run\(strict_realtime=\.\.\.\): expected True or False"),
        ({"router_per_host": "yes"}, r"^run\(router_per_host=\.\.\.\): expected True or False"),
        ({"hosts": {"b": "1,2"}}, r"^run\(hosts=\.\.\.\): expected a hosts file's path or \{name: \[link, \.\.\.\]\}"),
    ):
        with pytest.raises(api.ApiError, match=match):
            api.run(cfg, out, **kw)
    for kw, match in (
        ({"hosts": {"b": [1, 99]}}, r"^--hosts: host b: link 99 is not a link of this run \(0\.\.2\)$"),
        ({"hosts": {"b c": [1]}}, r"^run\(hosts=\.\.\.\): host name 'b c': expected letters"),
        ({"hosts": tmp_path / "none.toml"}, r"^--hosts: cannot read .*none\.toml"),
        ({"hosts": {"b": [1]}}, r"^--hosts: needs --deploy DIR and a router the hosts reach"),
        ({"router_per_host": True}, r"^--router-per-host: needs --hosts \(or --host\) and --deploy DIR"),
    ):
        with pytest.raises(api.ConfigError, match=match):
            api.run(cfg, out, **kw)
    assert not out.exists()


# -- the CSV's numbers: the shortest text that reads back -----------------------------------------------------
def test_csv_numbers_are_the_shortest_that_read_back() -> None:
    from rdlmpc.launch.export import csv_number

    assert csv_number(0.1) == "0.1"  # %.17g: 0.10000000000000001
    assert [csv_number(v) for v in (0.0, 3.0, -0.0, 1e-5, float("nan"), float("inf"), -float("inf"))] == [
        "0",
        "3",
        "-0",
        "1e-05",
        "nan",
        "inf",
        "-inf",
    ]
    assert math.copysign(1.0, float(csv_number(-0.0))) == -1.0


@given(st.floats(allow_nan=False, width=64))
def test_csv_number_reads_back_bit_for_bit_and_is_never_longer_than_17_digits(v: float) -> None:
    from rdlmpc.launch.export import csv_number

    text = csv_number(v)
    assert float(text) == v and math.copysign(1.0, float(text)) == math.copysign(1.0, v)
    assert len(text) <= len(f"{v:.17g}")


# -- the JSON Schema: enums, bounds, matrix shapes; the help names every allowed value --------------------------
def _with(table: str, key: str, value) -> dict:
    """The paper preset's config (the KBM system's for ``[system]``) as a dict, ``table.key = value``."""
    from rdlmpc.protocol.config import preset

    d = preset("kbm" if table == "system" else "paper").to_dict()
    d[table] = {**d[table], key: value}
    return d


def test_every_enum_of_the_schema_is_what_the_loader_takes_and_the_help_names_each() -> None:
    from rdlmpc.plant.validate import ConfigError
    from rdlmpc.protocol.config import from_dict
    from rdlmpc.protocol.configref import ENUMS, field_docs, json_schema, section_classes

    schema = json_schema()
    assert {"method", "mode"} <= {k for t, k in ENUMS if t == "run"}
    for (table, key), values in ENUMS.items():
        assert schema["properties"][table]["properties"][key]["enum"] == list(values)
        for v in values:
            from_dict(_with(table, key, v))  # each is taken
        with pytest.raises(ConfigError, match=rf"{key}: expected"):
            from_dict(_with(table, key, "no-such-value"))
        help_ = field_docs(section_classes()[table])[key].help  # what `config show` prints
        assert [v for v in values if v not in help_] == [], (table, key, help_)
    assert "off" in field_docs(section_classes()["rd_lmpc"])["certify_input"].help  # was missing (issue 28)


def test_every_bound_of_the_schema_is_the_loaders() -> None:
    from rdlmpc.plant.validate import ConfigError
    from rdlmpc.protocol.config import from_dict
    from rdlmpc.protocol.configref import BOUNDS, json_schema

    schema = json_schema()
    assert schema["properties"]["run"]["properties"]["Ts"]["exclusiveMinimum"] == 0
    for (table, key), bound in BOUNDS.items():
        assert {k: schema["properties"][table]["properties"][key][k] for k in bound} == bound
        ((kind, edge),) = bound.items()
        integer = schema["properties"][table]["properties"][key]["type"] == "integer"
        if kind == "minimum":  # inclusive: the bound is taken, one below is not
            from_dict(_with(table, key, edge))
            with pytest.raises(ConfigError, match=key):
                from_dict(_with(table, key, edge - 1))
        else:
            assert not integer
            with pytest.raises(ConfigError, match=key):
                from_dict(_with(table, key, edge))


def test_the_schema_gives_every_matrix_its_shape_and_takes_a_generated_and_a_written_system() -> None:
    import dataclasses
    import json
    import typing

    jsonschema = pytest.importorskip("jsonschema")
    from rdlmpc.plant.validate import Array
    from rdlmpc.protocol.config import preset
    from rdlmpc.protocol.configref import SHAPES, SYSTEM_CLASSES, json_schema

    schema = json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    text = json.dumps(schema)
    assert '"items": {}' not in text and "{}" not in text  # was: matrices as `items: {}`, any JSON
    for table in ("agent", "coupling"):  # every array field of a written-out system has a shape
        cls = SYSTEM_CLASSES[table]
        hints = typing.get_type_hints(cls)
        arrays = {f.name for f in dataclasses.fields(cls) if "ndarray" in str(hints[f.name]) or hints[f.name] is Array}
        assert arrays == {k for t, k in SHAPES if t == table}, table
    validator = jsonschema.Draft202012Validator(schema)
    for name in ("paper", "kbm"):  # a generator's table; a written-out system (test_config_reference: the others' keys)
        validator.validate(json.loads(json.dumps(preset(name).to_dict())))
    bad = preset("kbm").to_dict()
    for key, value in (("A", [1.0, 0.1]), ("x0", [[0.05, 0.0]]), ("M", "I")):
        assert not validator.is_valid({**bad, "agent": [{**bad["agent"][0], key: value}]}), key
    assert not validator.is_valid(_with("run", "Ts", 0.0))


def test_the_known_run_keys_in_docs_reliability_are_the_loaders() -> None:
    """docs/reliability.md quotes the line an unknown ``[run]`` key gets; it had lost keys as ``[run]`` grew."""
    import re
    from pathlib import Path

    from rdlmpc.plant.validate import ConfigError
    from rdlmpc.protocol.config import loads

    with pytest.raises(ConfigError) as exc:
        loads("[run]\nspeed = 1\n")
    doc = (Path(__file__).resolve().parent.parent / "docs" / "reliability.md").read_text()
    quoted = re.findall(r"run\.speed: unknown key \(known: [^)]*\)", doc)
    assert quoted and set(quoted) == {str(exc.value)}
    assert "decide_every" in str(exc.value)


# -- the live view: every channel at connect, the first message to a client that came first ------------------------
def _live_client(port: int, subprotocols: list[str]):
    from websockets.sync.client import connect

    return connect(f"ws://127.0.0.1:{port}", subprotocols=subprotocols, max_size=None, open_timeout=30)


def _server(foxglove, context, listener=None):
    return foxglove.start_server(
        name="edges", host="127.0.0.1", port=0, capabilities=[], context=context, server_listener=listener
    )


def test_the_live_view_advertises_every_channel_at_connect_and_serves_the_first_message() -> None:
    """Was: a channel made with its first message, which therefore reached no client (issue 28)."""
    import json
    import struct
    import threading

    import numpy as np

    foxglove = pytest.importorskip("foxglove", reason="foxglove-sdk is not installed (pip install '.[test]')")
    pytest.importorskip("websockets", reason="websockets is not installed (pip install '.[test]')")
    from rdlmpc.launch.live import LiveView, run_channels
    from rdlmpc.protocol.config import preset
    from rdlmpc.protocol.keys import key_for
    from rdlmpc.protocol.mcapview import view_topic
    from rdlmpc.protocol.messages import PlantTruth

    cfg, run = preset("paper"), "edges-live"
    context = foxglove.Context()
    view = LiveView(foxglove, run, cfg.n_agents, None, context=context)
    topics = view.advertise(run_channels(cfg, run))
    assert {"/plant/truth", "/link/2/estimate", "/link/0/control", "/node/launcher/events", "/log"} <= set(topics)
    subscribed = threading.Event()

    class Listener:  # the server's word that a subscription holds (the protocol has no acknowledgement)
        def on_subscribe(self, client, channel) -> None:
            subscribed.set()

    server = _server(foxglove, context, Listener())
    try:
        with _live_client(server.port, ["foxglove.sdk.v1"]) as ws:
            advertised: dict[str, int] = {}
            while set(advertised) != set(topics):  # serverInfo, then the advertisement(s) of every channel
                op = json.loads(ws.recv(timeout=30))
                if op["op"] == "advertise":
                    advertised.update({ch["topic"]: ch["id"] for ch in op["channels"]})
            assert set(advertised) == set(topics)  # every channel, before any message
            sub = {"id": 1, "channelId": advertised["/plant/truth"]}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
            n = cfg.system_spec.n_states
            first = PlantTruth(
                run=run,
                k=0,
                x=np.arange(n, dtype=float),
                weights=np.full(cfg.n_agents * 2, 0.5),
                w=np.zeros(n),
                v_noise=np.zeros(cfg.n_agents),
                t=0.0,
            )
            assert view_topic(key_for(first)) == "/plant/truth"
            assert subscribed.wait(timeout=30)
            view.publish(key_for(first), first.encode(), received_ns=1)  # the run's first message, sent once
            frame = ws.recv(timeout=30)
            while not isinstance(frame, bytes):  # a status or another text op first
                frame = ws.recv(timeout=30)
            opcode, sid, _stamp = struct.unpack_from("<BIQ", frame)
            assert (opcode, sid) == (1, 1) and json.loads(frame[13:])["k"] == 0
    finally:
        server.stop()


def test_the_older_subprotocol_is_refused_by_the_sdk_as_the_docs_say() -> None:
    """foxglove-sdk 0.30 takes ``foxglove.sdk.v1`` only and has no option for ``foxglove.websocket.v1``:
    launch/live.py and docs/foxglove/README.md say so. If an SDK accepts it, this fails: say it then."""
    foxglove = pytest.importorskip("foxglove", reason="foxglove-sdk is not installed (pip install '.[test]')")
    # the submodule itself: ``websockets.exceptions`` is an attribute only once something imported it
    errors = pytest.importorskip("websockets.exceptions", reason="websockets is not installed (pip install '.[test]')")
    server = _server(foxglove, foxglove.Context())
    try:
        with pytest.raises(errors.InvalidStatus) as exc:
            _live_client(server.port, ["foxglove.websocket.v1"]).close()
        assert exc.value.response.status_code == 400
        with _live_client(server.port, ["foxglove.websocket.v1", "foxglove.sdk.v1"]) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
    finally:
        server.stop()


# -- the signal path: 130 on SIGINT; after the last tick the run has completed and the recorder finishes ----------
class _Recorder:
    """A supervisor whose recorder runs for ``polls`` more polls, then exits by itself."""

    names: list[str] = []

    def __init__(self, polls: int) -> None:
        self.polls = polls

    def is_running(self, name: str) -> bool:
        self.polls -= 1
        return self.polls >= 0


class _Signals:
    """A shutdown flag that gets a signal (SIGINT) at each poll listed in ``at`` (0: before the phase)."""

    def __init__(self, at: tuple[int, ...]) -> None:
        import signal

        self.at, self.polls, self.count, self.signum = at, 0, 0, None
        self.SIGINT = signal.SIGINT
        self._deliver()

    def _deliver(self) -> None:
        n = self.at.count(self.polls)
        if n:
            self.count += n
            self.signum = self.SIGINT

    def is_set(self) -> bool:
        return self.count > 0

    def wait(self, timeout: float) -> bool:
        self.polls += 1
        self._deliver()
        return self.is_set()

    def wait_next(self, seen: int, timeout: float) -> bool:
        self.wait(timeout)
        return self.count > seen


def _finish(monkeypatch, polls: int, at: tuple[int, ...], every_tick: bool):
    from pathlib import Path

    from rdlmpc.launch import phases
    from rdlmpc.launch.phases import LaunchResult, Phases
    from rdlmpc.launch.plan import LaunchPlan

    monkeypatch.setattr(phases, "POLL", 0.0)
    res = LaunchResult(completed=False, run="r", out=Path("o.mcap"))
    alive = type("Alive", (), {"alive": set(), "lost": []})()
    plan = LaunchPlan(
        run="r", config_path=Path("c.json"), out=Path("o.mcap"), run_dir=Path("."), processes=(), expected=frozenset()
    )
    stop = _Signals(at)
    sup = _Recorder(polls)
    ph = Phases(plan, res, sup, alive, stop, lambda e, d: None, False, 60.0)
    ph.let_recorder_finish(every_tick=every_tick)
    return res, sup, stop


def test_a_sigint_after_the_last_tick_lets_the_recorder_finish_and_the_run_has_completed(monkeypatch, capsys) -> None:
    """Was: "200/200 ticks", then "did not complete" with 2,079 of 2,847 views missing (issue 28)."""
    res, sup, _ = _finish(monkeypatch, polls=20, at=(0, 3), every_tick=True)  # two at once count as one pass + one
    assert res.reason == "" and sup.polls < 20  # the second signal stopped the views
    res, sup, _ = _finish(monkeypatch, polls=20, at=(2,), every_tick=True)
    assert res.reason == "" and sup.polls == -1  # the recorder ran to its end, views and all
    err = capsys.readouterr().err
    assert err.count("SIGINT after the last tick: the run has completed") == 2
    assert err.count("the views stopped; `rdlmpc views` makes the rest") == 1
    from rdlmpc.launch.phases import verdict

    res.died = []
    assert verdict(res, [object()] * 0, 0, {}).completed and res.exit_code == 0


def test_a_sigint_before_the_last_tick_is_an_interrupted_run_with_exit_130(monkeypatch) -> None:
    from rdlmpc.launch.phases import INTERRUPTED

    res, sup, _ = _finish(monkeypatch, polls=20, at=(0,), every_tick=False)
    assert res.reason == INTERRUPTED and res.interrupted and sup.polls == 19  # nothing waited for
    assert res.exit_code == 130  # 128 + SIGINT, as a shell reports it (was 1)
    res.signum = 15
    assert res.exit_code == 143
    res.reason = "a node died: plant (exit 1)"
    assert res.exit_code == 1


def test_the_shutdown_flag_counts_signals_and_wait_next_ends_at_the_next() -> None:
    import os
    import signal

    from rdlmpc.protocol.signals import shutdown_signals

    with shutdown_signals(raise_on_repeat=False) as stop:
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.wait(10) and stop.signum == signal.SIGINT
        assert stop.count == 1 and stop.wait(0)  # set: wait returns at once from here on
        assert stop.wait_next(0, 10) and not stop.wait_next(1, 0.01)
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.wait_next(1, 10)
        for _ in range(1000):  # the Python-level handler runs at the main thread's next bytecodes
            if stop.count == 2:
                break
        assert stop.count == 2


# -- progress while compiling: one line before the first compile, with the last compile's time --------------------
def test_a_first_compile_is_announced_once_with_how_long_the_last_one_took(tmp_path, monkeypatch) -> None:
    """Was: ``rdlmpc run --preset grid`` silent for ~18 s while it compiled (issue 28)."""
    from rdlmpc.launch.progress import COMPILE_TIMES, CompileNotice
    from rdlmpc.protocol.problemcache import DiskProblemCache

    class Problem:  # what the cache stores: bytes
        def to_bytes(self) -> bytes:
            return b"compiled"

    said: list[str] = []
    cache = CompileNotice(tmp_path, "grid (9 agents, rd-lmpc)", said.append)
    assert cache.get("lmi-a", Problem) is not None and cache.get("lmi-b", Problem) is not None
    assert cache.get("lmi-a", Problem) is not None  # found: nothing compiled, nothing said
    assert cache.compiled == 2 and len(said) == 1
    assert said[0] == (
        f"compiling the optimisation problems of grid (9 agents, rd-lmpc) (its first run on this "
        f"machine; then cached in {tmp_path}) ..."
    )
    assert (tmp_path / COMPILE_TIMES).exists() and cache.last_compile()[0] == 2
    again: list[str] = []
    CompileNotice(tmp_path, "ring (4 agents, rd-lmpc)", again.append).get("lmi-c", Problem)
    assert len(again) == 1 and "; the last compile here took " in again[0] and "for 2 problem(s), about " in again[0]
    quiet: list[str] = []
    monkeypatch.setattr(DiskProblemCache, "load", lambda self, key: Problem())  # every problem on disk already
    found = CompileNotice(tmp_path, "grid", quiet.append)
    found.get("lmi-a", Problem)
    assert quiet == [] and found.compiled == 0  # a run that compiles nothing says nothing


# -- the command line: exit 130, a closed pipe, --version, misspelt commands, a read-only file system --------------
def test_rdlmpc_run_stopped_by_sigint_exits_130(tmp_path, monkeypatch, capsys) -> None:
    """Was exit 1, the code of a failed run (issue 28); the launcher's result says which signal stopped it."""
    import signal

    from rdlmpc.launch import run as runmod
    from rdlmpc.launch.cli import main
    from rdlmpc.launch.phases import INTERRUPTED, LaunchResult

    out = tmp_path / "r.mcap"
    monkeypatch.setattr(
        runmod,
        "launch",
        lambda cfg, out, **kw: LaunchResult(
            completed=False, run="r", out=out, reason=INTERRUPTED, signum=signal.SIGINT
        ),
    )
    assert main(["run", "--duration", "1", "--out", str(out), "--quiet"]) == 130
    assert capsys.readouterr().err == "rdlmpc: run did not complete: interrupted\n"


def test_a_closed_standard_output_ends_the_command_quietly(tmp_path) -> None:
    """``rdlmpc config show | true`` printed ``rdlmpc: error: Broken pipe``."""
    import os
    import subprocess
    import sys

    read, write = os.pipe()
    os.close(read)  # the reader has gone before the command writes a byte: its first write is EPIPE
    try:
        p = subprocess.run(
            [sys.executable, "-m", "rdlmpc.launch.cli", "config", "show"],
            stdout=write,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
            cwd=tmp_path,
        )
    finally:
        os.close(write)
    assert (p.returncode, p.stderr) == (1, "")  # Python's documented recipe for SIGPIPE: quiet, exit 1


def test_version_and_a_suggestion_for_a_misspelt_command(capsys) -> None:
    from importlib import metadata

    from rdlmpc.launch.cli import main
    from rdlmpc.launch.inputs import EXIT_USAGE
    from rdlmpc.launch.parser import did_you_mean

    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"rdlmpc {metadata.version('rdlmpc')}\n"
    assert main(["replya", "x.mcap"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.endswith("; did you mean 'replay'? (see rdlmpc --help)\n"), err
    assert main(["run", "--method", "rd-lmcp"]) == EXIT_USAGE
    assert "did you mean 'rd-lmpc'?" in capsys.readouterr().err
    nothing_close = "argument cmd: invalid choice: 'zzzz' (choose from 'run', 'replay')"
    assert did_you_mean(nothing_close) == nothing_close


def test_a_read_only_file_system_is_named_as_such(tmp_path, monkeypatch) -> None:
    """Was "permission denied" for any directory it could not write (issue 28). A read-only file system
    is injected (a real one needs a mount: `mount -t tmpfs -o ro` gives the same line)."""
    import errno
    import os

    from rdlmpc.launch import inputs
    from rdlmpc.plant.validate import ConfigError

    def read_only(*a, **kw):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(inputs.tempfile, "TemporaryFile", read_only)
    with pytest.raises(ConfigError) as exc:
        inputs.output_dir(str(tmp_path), "--export")
    assert str(exc.value) == f"--export: cannot write in {tmp_path}: Read-only file system"
