"""Zenoh launch infrastructure over real processes on localhost."""

from __future__ import annotations

import json
import os
import queue
import signal
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from rdlmpc.launch.supervisor import RequiredProcessDied, Supervisor
from rdlmpc.protocol import zenohcfg
from rdlmpc.protocol.keys import alive_all, alive_key, heartbeat_key
from rdlmpc.protocol.peers import HEARTBEAT_TIMEOUT, PeerChange, PeerMonitor
from rdlmpc.protocol.signals import ShutdownRequested, shutdown_signals
from rdlmpc.protocol.zenohcfg import (
    EmbeddedRouter,
    LivelinessWatcher,
    client_config,
    declare_ready,
    direct,
    free_port,
    key_suffix,
    router_config,
    wait_for_liveliness,
    wait_matching,
)

PING_NODE = Path(__file__).resolve().parent / "_ping_node.py"

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import wait_until  # noqa: E402


def alive(pid: int) -> bool:
    """True if ``pid`` exists and is not a zombie (psutil-free, via /proc)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            state = fh.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def output_lines(sup: Supervisor, name: str) -> list[str]:
    """The child's own output lines (without the supervisor's start headers)."""
    return [ln for ln in sup.tail(name, 500).splitlines() if not ln.startswith("=== ")]


def gone(pid: int) -> bool:
    """Reaped: no /proc entry at all (not even a zombie)."""
    return not os.path.exists(f"/proc/{pid}")


# ---------------------------------------------------------------------------
# zenohcfg: pure parts
# ---------------------------------------------------------------------------


@pytest.mark.timeout(10)
def test_configs_override_only_what_they_must(tmp_path: Path) -> None:
    user = tmp_path / "user.json5"
    user.write_text('{ mode: "peer", transport: { link: { tx: { lease: 12345 } } } }')
    conf = client_config(["tcp/127.0.0.1:1"], zenoh_config_file=str(user))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(conf.get_json("scouting/delay")) == 0
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 12345  # user value kept
    rconf = router_config(["tcp/127.0.0.1:2"])
    assert json.loads(rconf.get_json("mode")) == "router"
    assert json.loads(rconf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:2"]
    assert json.loads(rconf.get_json("scouting/multicast/enabled")) is False
    assert key_suffix("rdlmpc/r/v1/alive/*", "rdlmpc/r/v1/alive/agent0") == "agent0"
    assert key_suffix("rdlmpc/r/v1/alive/**", "rdlmpc/r/v1/alive/a/0") == "a/0"
    p = free_port()
    assert 0 < p < 65536


@pytest.mark.network
@pytest.mark.timeout(20)
def test_session_open_is_fast_and_router_closes(run_id: str) -> None:
    with EmbeddedRouter() as router:
        assert router.endpoint == f"tcp/127.0.0.1:{router.port}"
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            with zenoh.open(client_config([router.endpoint])) as s:
                times.append(time.perf_counter() - t0)
                assert [str(z) for z in s.info.routers_zid()] == [str(router.session.zid())]
        assert min(times) < 0.1, times  # no ~0.5 s scouting delay
        session = router.session
    assert session.is_closed()
    with pytest.raises(zenoh.ZError):  # nothing listens there any more
        zenoh.open(client_config([router.endpoint], connect_timeout=0.2))


# ---------------------------------------------------------------------------
# Echo node in a child process
# ---------------------------------------------------------------------------


@pytest.mark.network
@pytest.mark.timeout(30)
def test_echo_node_roundtrip_and_clean_stop(
    zenoh_router: EmbeddedRouter,
    zenoh_session: zenoh.Session,
    supervisor: Supervisor,
    spawn_python,
    run_id: str,
) -> None:
    ns = f"rdlmpc/{run_id}"
    echoes: queue.Queue[bytes] = queue.Queue()
    zenoh_session.declare_subscriber(f"{ns}/echo", lambda s: echoes.put(s.payload.to_bytes()))
    ping = zenoh_session.declare_publisher(f"{ns}/ping")

    spawn_python("echo", PING_NODE, "--connect", zenoh_router.endpoint, "--ns", ns, "--name", "echo")
    t0 = time.perf_counter()
    assert "echo" in wait_for_liveliness(zenoh_session, f"{ns}/v1/alive/*", {"echo"}, timeout=15.0)
    ready_s = time.perf_counter() - t0
    wait_matching(ping, timeout=5.0)  # liveliness implies it; cheap to check anyway

    n = 50
    for i in range(n):
        ping.put(f"m{i}".encode())
    got = []
    deadline = time.monotonic() + 10.0
    while len(got) < n:
        got.append(echoes.get(timeout=max(0.01, deadline - time.monotonic())))
    assert got == [f"m{i}".encode() for i in range(n)]

    with LivelinessWatcher(zenoh_session, f"{ns}/v1/alive/*") as watcher:
        watcher.wait_for({"echo"}, timeout=5.0)
        ping.put(b"stop")
        watcher.wait_lost("echo", timeout=10.0)
    proc_deadline = time.monotonic() + 10.0
    while supervisor.is_running("echo") and time.monotonic() < proc_deadline:
        time.sleep(0.01)
    assert supervisor.returncode("echo") == 0, supervisor.tail("echo")
    log = supervisor.tail("echo")
    assert "closed=True" in log
    print(
        f"child ready (spawn+import+open+declare) in {ready_s * 1e3:.0f} ms; "
        f"child {[ln for ln in log.splitlines() if ln.startswith('open_ms')]}"
    )
    [event] = supervisor.poll()
    assert event.returncode == 0 and event.signal is None


@pytest.mark.network
@pytest.mark.timeout(20)
def test_wait_for_liveliness_names_missing(
    zenoh_router: EmbeddedRouter, zenoh_session: zenoh.Session, run_id: str
) -> None:
    key = f"rdlmpc/{run_id}/v1/alive"
    with zenoh.open(client_config([zenoh_router.endpoint])) as other:
        token = declare_ready(other, f"{key}/agent0")
        assert wait_for_liveliness(zenoh_session, f"{key}/*", {"agent0"}, 5.0) == {"agent0"}
        t0 = time.monotonic()
        with pytest.raises(TimeoutError, match=r"missing \['agent1', 'plant'\]") as err:
            wait_for_liveliness(zenoh_session, f"{key}/*", {"agent0", "agent1", "plant"}, 0.3)
        assert time.monotonic() - t0 >= 0.25  # it waited for its timeout (no upper bound: the machine may be loaded)
        assert "agent0" in str(err.value)  # listed as alive, not as missing

        lost: list[str] = []
        with LivelinessWatcher(zenoh_session, f"{key}/*", on_lost=lost.append) as w:
            w.wait_for({"agent0"}, 5.0)
            token.undeclare()
            w.wait_lost("agent0", 5.0)
        assert lost == ["agent0"]


#: Seconds between the test's heartbeats: far inside HEARTBEAT_TIMEOUT, even on a loaded machine.
BEAT_PERIOD = 0.05


def beat_until(pub, stop: threading.Event) -> None:
    """Put a heartbeat on ``pub`` every :data:`BEAT_PERIOD` until ``stop`` (the monitor reads no payload)."""
    while not stop.wait(BEAT_PERIOD):
        pub.put(b"beat")


@pytest.mark.network
@pytest.mark.timeout(30)
def test_peer_monitor_counts_a_token_seen_at_declaration_as_a_first_heartbeat(
    zenoh_router: EmbeddedRouter, zenoh_session: zenoh.Session, run_id: str
) -> None:
    """Two tokens are alive before the monitor exists, so they reach it as the liveliness history,
    possibly while its watcher is still being declared. agent-0 never beats: it must go stale
    after the timeout (it once stayed "up" for ever when the history came too early). agent-1
    beats every 50 ms, far inside the timeout, until its token goes: then it is liveliness_lost."""
    changes: queue.Queue[PeerChange] = queue.Queue()
    stop = threading.Event()
    with zenoh.open(client_config([zenoh_router.endpoint])) as other:
        tokens = [declare_ready(other, alive_key(run_id, f"agent-{i}")) for i in (0, 1)]
        wait_for_liveliness(zenoh_session, alive_all(run_id), {"agent-0", "agent-1"}, 5.0)
        pub = other.declare_publisher(heartbeat_key(run_id, "agent-1"))
        beats = threading.Thread(target=beat_until, args=(pub, stop))
        beats.start()
        try:
            with PeerMonitor(
                zenoh_session, run_id, {"agent-0", "agent-1"}, changes.put, timeout=HEARTBEAT_TIMEOUT
            ) as monitor:
                first = changes.get(timeout=10 * HEARTBEAT_TIMEOUT)
                assert (first.node, first.up, first.why) == ("agent-0", False, "heartbeat_stale")
                assert monitor.is_down("agent-0") and not monitor.is_down("agent-1")
                tokens[1].undeclare()
                second = changes.get(timeout=10.0)
                assert (second.node, second.up, second.why) == ("agent-1", False, "liveliness_lost")
        finally:
            stop.set()
            beats.join()


@pytest.mark.network
@pytest.mark.timeout(30)
def test_peer_monitor_takes_a_co_hosted_peers_heartbeats_in_process(
    zenoh_router: EmbeddedRouter, zenoh_session: zenoh.Session, run_id: str
) -> None:
    """A host's agents (--agents-per-process): a co-hosted neighbour's heartbeats reach the monitor over the
    process's bus, with no Zenoh subscription of their key; the neighbour is up while they come, and goes
    stale when they stop, as over Zenoh."""
    from rdlmpc.protocol.localbus import LocalBus
    from rdlmpc.protocol.messages import Heartbeat

    bus = LocalBus({"agent-1"})
    changes: queue.Queue[PeerChange] = queue.Queue()
    stop = threading.Event()
    key = heartbeat_key(run_id, "agent-1")

    def beat() -> None:
        while not stop.wait(BEAT_PERIOD):
            bus.publish(key, Heartbeat(run=run_id, k=0, node="agent-1", seq=0, wall=0.0, stats={}))

    with zenoh.open(client_config([zenoh_router.endpoint])) as other:
        token = declare_ready(other, alive_key(run_id, "agent-1"))
        wait_for_liveliness(zenoh_session, alive_all(run_id), {"agent-1"}, 5.0)
        beats = threading.Thread(target=beat)
        with PeerMonitor(
            zenoh_session, run_id, {"agent-1"}, changes.put, timeout=HEARTBEAT_TIMEOUT, bus=bus
        ) as monitor:
            assert monitor._hb_subs == []  # not over Zenoh
            beats.start()
            try:
                wait_until(lambda: monitor.up("agent-1"), 10.0, "the co-hosted peer to be up")
                assert changes.empty()
            finally:
                stop.set()
                beats.join()
            ch = changes.get(timeout=10 * HEARTBEAT_TIMEOUT)
            assert (ch.node, ch.up, ch.why) == ("agent-1", False, "heartbeat_stale")
        token.undeclare()


@pytest.mark.network
@pytest.mark.timeout(30)
def test_peer_monitor_asks_for_a_token_it_missed_when_the_node_beats(
    zenoh_router: EmbeddedRouter, zenoh_session: zenoh.Session, run_id: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A token the monitor's subscription missed (injected: its watcher declared without history,
    the token already alive) would leave the node "never seen", so never down. Its heartbeats
    make the monitor ask the router for the token; once it has it, the node is up, and when it
    stops beating it goes stale."""
    from rdlmpc.protocol import peers

    monkeypatch.setattr(peers, "LivelinessWatcher", lambda *a, **kw: LivelinessWatcher(*a, **kw, history=False))
    changes: queue.Queue[PeerChange] = queue.Queue()
    stop = threading.Event()
    with zenoh.open(client_config([zenoh_router.endpoint])) as other:
        token = declare_ready(other, alive_key(run_id, "agent-1"))
        wait_for_liveliness(zenoh_session, alive_all(run_id), {"agent-1"}, 5.0)
        pub = other.declare_publisher(heartbeat_key(run_id, "agent-1"))
        beats = threading.Thread(target=beat_until, args=(pub, stop))
        with PeerMonitor(zenoh_session, run_id, {"agent-1"}, changes.put, timeout=HEARTBEAT_TIMEOUT) as monitor:
            assert not monitor.up("agent-1")  # the injected fault: its token was not seen
            beats.start()
            try:
                wait_until(lambda: monitor.up("agent-1"), 10.0, "the monitor to get the missed token")
            finally:
                stop.set()
                beats.join()
            ch = changes.get(timeout=10 * HEARTBEAT_TIMEOUT)
            assert (ch.node, ch.up, ch.why) == ("agent-1", False, "heartbeat_stale")
        token.undeclare()


@pytest.mark.network
@pytest.mark.timeout(10)
def test_wait_matching_times_out_then_matches(
    zenoh_router: EmbeddedRouter, zenoh_session: zenoh.Session, run_id: str
) -> None:
    pub = zenoh_session.declare_publisher(f"rdlmpc/{run_id}/x")
    with pytest.raises(TimeoutError, match="x"):
        wait_matching(pub, 0.2)
    got: queue.Queue[bytes] = queue.Queue()
    with zenoh.open(client_config([zenoh_router.endpoint])) as other:
        other.declare_subscriber(f"rdlmpc/{run_id}/x", lambda s: got.put(s.payload.to_bytes()))
        wait_matching(pub, 5.0)
        pub.put(b"first")  # the first put after matching is not lost
        assert got.get(timeout=5.0) == b"first"


@pytest.mark.network
@pytest.mark.timeout(10)
def test_direct_callbacks_keep_their_python_thread_state(
    zenoh_router: EmbeddedRouter, zenoh_session: zenoh.Session, run_id: str
) -> None:
    """A direct callback runs on a Zenoh thread that keeps its Python thread state (one unmatched
    PyGILState_Ensure per thread), and every sample still reaches it."""
    got: queue.Queue[tuple[bytes, int]] = queue.Queue()
    pub = zenoh_session.declare_publisher(f"rdlmpc/{run_id}/x")
    with zenoh.open(client_config([zenoh_router.endpoint])) as other:
        other.declare_subscriber(
            f"rdlmpc/{run_id}/x", direct(lambda s: got.put((s.payload.to_bytes(), threading.get_native_id())))
        )
        wait_matching(pub, 5.0)
        for i in range(5):
            pub.put(bytes([i]))
        samples = [got.get(timeout=5.0) for _ in range(5)]
    assert [p for p, _ in samples] == [bytes([i]) for i in range(5)]
    threads = {t for _, t in samples}
    assert threading.get_native_id() not in threads and threads <= zenohcfg._KEPT_STATE


@pytest.mark.network
@pytest.mark.timeout(20)
def test_two_routers_are_isolated() -> None:
    ra, rb = "t" + os.urandom(6).hex(), "t" + os.urandom(6).hex()
    with EmbeddedRouter() as a, EmbeddedRouter() as b:
        assert a.port != b.port
        with zenoh.open(client_config([a.endpoint])) as sa, zenoh.open(client_config([b.endpoint])) as sb:
            got_a: queue.Queue[str] = queue.Queue()
            got_b: queue.Queue[str] = queue.Queue()
            sa.declare_subscriber("rdlmpc/**", lambda s: got_a.put(str(s.key_expr)))
            sb.declare_subscriber("rdlmpc/**", lambda s: got_b.put(str(s.key_expr)))
            tok_b = declare_ready(sb, f"rdlmpc/{rb}/v1/alive/nodeb")
            pub_a = sa.declare_publisher(f"rdlmpc/{ra}/data")
            pub_b = sb.declare_publisher(f"rdlmpc/{rb}/data")
            wait_matching(pub_a, 5.0)
            wait_matching(pub_b, 5.0)
            # even a key in A's namespace, published on B, must not reach A
            pub_b_into_a = sb.declare_publisher(f"rdlmpc/{ra}/data")
            for _ in range(5):
                pub_b.put(b"b")
                pub_b_into_a.put(b"b")
                pub_a.put(b"a")
            # positive control: each side hears its own traffic (callbacks are in order)
            seen_a = [got_a.get(timeout=5.0) for _ in range(5)]
            assert seen_a == [f"rdlmpc/{ra}/data"] * 5
            seen_b = [got_b.get(timeout=5.0) for _ in range(10)]
            assert sorted(set(seen_b)) == sorted({f"rdlmpc/{rb}/data", f"rdlmpc/{ra}/data"})
            with pytest.raises(TimeoutError, match="nodeb"):
                wait_for_liveliness(sa, f"rdlmpc/{rb}/v1/alive/*", {"nodeb"}, 0.3)
            assert got_a.empty(), list(got_a.queue)
            assert str(b.session.zid()) not in {str(z) for z in sa.info.routers_zid()}
            assert str(b.session.zid()) not in {str(z) for z in a.session.info.routers_zid()}
            tok_b.undeclare()


# ---------------------------------------------------------------------------
# Supervisor
# ---------------------------------------------------------------------------

IGNORE_INT = """
import signal, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
print("ready", flush=True)
time.sleep(60)
"""

IGNORE_INT_TERM = """
import signal, subprocess, sys, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
g = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
print(f"grandchild={g.pid}", flush=True)
print("ready", flush=True)
time.sleep(60)
"""

POLITE = """
import signal, sys, time
signal.signal(signal.SIGINT, lambda *a: sys.exit(0))
print("ready", flush=True)
time.sleep(60)
"""


@pytest.mark.network
@pytest.mark.timeout(30)
def test_shutdown_escalates_and_reaps(supervisor: Supervisor, spawn_python) -> None:
    pids = {
        "polite": spawn_python("polite", POLITE),
        "stubborn": spawn_python("stubborn", IGNORE_INT),
        "deaf": spawn_python("deaf", IGNORE_INT_TERM),
        "done": spawn_python("done", "print('bye')"),
    }
    for name in ("polite", "stubborn", "deaf"):
        supervisor.wait_for_log(name, "ready", timeout=10.0)
    [line] = [ln for ln in output_lines(supervisor, "deaf") if ln.startswith("grandchild=")]
    grandchild = int(line.split("=")[1])
    assert alive(grandchild)
    deadline = time.monotonic() + 10.0
    while supervisor.is_running("done") and time.monotonic() < deadline:
        time.sleep(0.01)

    t0 = time.monotonic()
    reports = supervisor.shutdown(grace_int=0.5, grace_term=0.5)
    took = time.monotonic() - t0
    assert reports["polite"].signal_needed == "SIGINT"
    assert reports["polite"].returncode == 0
    assert reports["stubborn"].signal_needed == "SIGTERM"
    assert reports["stubborn"].exit_signal == "SIGTERM"
    assert reports["deaf"].signal_needed == "SIGKILL"
    assert reports["deaf"].exit_signal == "SIGKILL"
    assert reports["done"].signal_needed is None and reports["done"].returncode == 0
    # the stubborn child got its SIGINT grace before SIGTERM (an upper bound would be wall clock)
    assert took >= 0.5, took
    for name, pid in pids.items():
        assert gone(pid), f"{name} (pid {pid}) not reaped"
    # the grandchild was in deaf's process group: it got SIGINT and died with it
    deadline = time.monotonic() + 5.0
    while alive(grandchild) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not alive(grandchild)
    assert supervisor.shutdown() is reports  # idempotent
    print({n: r.describe() for n, r in reports.items()})


CRASH = """
import os, sys
print("starting", os.getpid(), flush=True)
sys.exit(3)
"""


@pytest.mark.network
@pytest.mark.timeout(30)
def test_poll_reports_death_and_restart_is_bounded(supervisor: Supervisor, spawn_python) -> None:
    first = spawn_python("crash", CRASH, restart=True, max_restarts=2, required=True)
    events = []
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        events += supervisor.poll()
        if len(events) == 3:
            break
        time.sleep(0.01)
    assert [e.returncode for e in events] == [3, 3, 3]
    assert [e.restarted for e in events] == [True, True, False]
    assert [e.restarts for e in events] == [1, 2, 2]
    assert events[0].pid == first and len({e.pid for e in events}) == 3
    assert sum(ln.startswith("starting") for ln in output_lines(supervisor, "crash")) == 3
    assert supervisor.poll() == []  # reported once

    # manual restart of a running process; a required death raises with the log tail
    spawn_python("sleeper", IGNORE_INT)
    supervisor.wait_for_log("sleeper", "ready", 10.0)
    old = supervisor.pid("sleeper")
    new = supervisor.restart("sleeper", grace_int=0.2, grace_term=0.5)
    assert new != old and gone(old) and alive(new)
    supervisor.wait_for_log("sleeper", "ready", 10.0)
    assert "start #1" in supervisor.tail("sleeper") and supervisor.restarts("sleeper") == 1

    spawn_python("fatal", "import sys; print('boom', flush=True); sys.exit(7)", required=True)
    deadline = time.monotonic() + 10.0
    with pytest.raises(RequiredProcessDied, match="exit 7") as err:
        while time.monotonic() < deadline:
            supervisor.poll(raise_on_required=True)
            time.sleep(0.01)
    assert "boom" in str(err.value)


@pytest.mark.timeout(10)
def test_shutdown_flag_turns_signals_into_a_flag() -> None:
    before = signal.getsignal(signal.SIGINT)
    with shutdown_signals() as flag:
        assert not flag.is_set()
        signal.raise_signal(signal.SIGTERM)
        assert flag.wait(1.0) and flag.signum == signal.SIGTERM
        with pytest.raises(ShutdownRequested):
            signal.raise_signal(signal.SIGINT)  # second signal: get out now
    assert signal.getsignal(signal.SIGINT) is before


@pytest.mark.timeout(20)
def test_a_signal_while_the_flag_is_locked_does_not_deadlock_the_main_thread() -> None:
    """The handler takes no lock: a SIGTERM that lands while the main thread holds the lock of
    the flag's own event (the window inside ``Event.set()`` or ``wait()``; a recorder hung
    there for ever on its second SIGTERM) returns at once, and the watcher thread sets the
    event once the lock is free. With the old handler (``Event.set()``) this test hangs
    until its timeout."""
    with shutdown_signals(raise_on_repeat=False) as flag:
        lock = flag._event._cond  # the Condition whose Lock Event.set() takes
        with lock:
            signal.raise_signal(signal.SIGTERM)  # the handler runs here, on this thread
            signal.raise_signal(signal.SIGTERM)  # and a second one, as the recorder got
            assert flag.is_set() and flag.signum == signal.SIGTERM
        assert flag._event.wait(10.0)  # set by the watcher thread, which waited for the lock


@pytest.mark.timeout(20)
def test_a_signal_wakes_a_wait_on_another_thread() -> None:
    """A thread blocked in ``flag.wait()`` returns when the signal comes, not at its timeout:
    the watcher thread reads the signal's byte from the wakeup socket and sets the event."""
    woke: queue.Queue[float] = queue.Queue()
    with shutdown_signals(raise_on_repeat=False) as flag:
        waiter = threading.Thread(target=lambda: woke.put(flag.wait(60.0)), daemon=True)
        waiter.start()
        signal.raise_signal(signal.SIGINT)
        assert woke.get(timeout=10.0) is True
        waiter.join(10.0)


LAUNCHER = """
import sys
from rdlmpc.launch.supervisor import ProcessSpec, Supervisor
from rdlmpc.protocol.signals import shutdown_signals
from rdlmpc.protocol.zenohcfg import EmbeddedRouter, wait_for_liveliness
run_dir, node, ns = sys.argv[1:4]
with shutdown_signals() as flag, EmbeddedRouter() as router:
    router.session.declare_subscriber(f"{ns}/echo", lambda s: None)
    names = ["n0", "n1", "n2"]
    specs = [ProcessSpec(n, [sys.executable, node, "--connect", router.endpoint,
                             "--ns", ns, "--name", n]) for n in names]
    with Supervisor(specs, run_dir=run_dir) as sup:   # Popen with the router open
        wait_for_liveliness(router.session, f"{ns}/v1/alive/*", set(names), 15.0)
        print("pids", *[sup.pid(n) for n in names], flush=True)
        while not flag.wait(0.05):
            sup.poll(raise_on_required=True)
    for r in sup.reports.values():
        print("report", r.name, r.signal_needed, r.returncode, flush=True)
"""


@pytest.mark.network
@pytest.mark.timeout(30)
def test_launcher_sigint_propagates(supervisor: Supervisor, spawn_python, tmp_path: Path, run_id: str) -> None:
    """A launcher holding an open router session starts Zenoh nodes with Popen (they
    connect and become alive), and a SIGINT to the launcher alone (as a terminal
    Ctrl-C would: the children are in their own process groups) stops everything:
    each node gets SIGINT from the launcher, closes its session and exits 0."""
    launcher = spawn_python("launcher", LAUNCHER, str(tmp_path / "inner"), str(PING_NODE), f"rdlmpc/{run_id}")
    supervisor.wait_for_log("launcher", "pids", 15.0)
    [line] = [ln for ln in output_lines(supervisor, "launcher") if ln.startswith("pids")]
    kids = [int(p) for p in line.split()[1:]]
    assert all(alive(p) for p in kids)
    os.kill(launcher, signal.SIGINT)
    deadline = time.monotonic() + 15.0
    while supervisor.is_running("launcher") and time.monotonic() < deadline:
        time.sleep(0.01)
    assert supervisor.returncode("launcher") == 0, supervisor.tail("launcher")
    reports = [ln for ln in output_lines(supervisor, "launcher") if ln.startswith("report")]
    assert reports == [f"report n{i} SIGINT 0" for i in range(3)]
    for i in range(3):
        inner = (tmp_path / "inner" / "logs" / f"n{i}.log").read_text()
        assert "closed=True" in inner, inner
    assert not any(alive(p) for p in kids)
