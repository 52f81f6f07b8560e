"""Integrity over real processes: no orphans when the launcher is SIGKILLed, one run per --out,
unwritable places refused before anything starts, a frozen agent resynchronises instead of
replaying its backlog, a full disk stops the run with one line.

Each test starts ``rdlmpc run`` as a real process (embedded router on a free localhost port,
scouting off, a fresh run id, readiness by liveliness inside the launcher). Waits are bounded
polls of conditions (``wait_until``), never bare sleeps; what the processes printed is printed
by the test (pytest shows it on failure).
"""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rdlmpc.launch.replay import summarise
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.messages import Control, PlantStats, RunEvent

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import wait_until  # noqa: E402

pytestmark = pytest.mark.network
ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "rdlmpc.launch.cli"]


def start(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [*CLI, *args],
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def pids(out: Path) -> dict[str, int]:
    """The node processes of the run writing ``out`` (the supervisor writes ``<node>.pid``)."""
    logs = out.with_name(out.stem + ".logs") / "logs"
    found = {}
    for f in logs.glob("*.pid") if logs.exists() else []:
        try:
            found[f.stem] = int(f.read_text().strip())
        except ValueError:
            continue
    return found


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped by init) is gone for our purpose
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except OSError:
        return False


def finish(p: subprocess.Popen, timeout: float = 120.0) -> tuple[int, str, str]:
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate()
    print(f"--- stdout\n{out}\n--- stderr\n{err[-4000:]}")
    return p.returncode, out, err


def ticking(out: Path, n: int = 5) -> bool:
    """The plant has published at least ``n`` ticks (read from its log's progress is fragile: use pids + file)."""
    return len(pids(out)) >= 5 and out.exists() and out.stat().st_size > 0


#: How long the children of a SIGKILLed launcher may take to go. A liveness bound, not a timing
#: claim: a child killed while still importing (a loaded machine) notices only once its imports are
#: done; one that runs gets SIGTERM from the kernel at once.
ORPHAN_EXIT_BOUND_S = 120.0


def dump_logs(out: Path) -> None:
    logs = out.with_name(out.stem + ".logs") / "logs"
    for f in sorted(logs.glob("*.log")) if logs.exists() else []:
        print(f"--- {f.name}\n{f.read_text()[-3000:]}")


@pytest.mark.timeout(300)
def test_sigkill_of_the_launcher_leaves_no_orphans(tmp_path: Path) -> None:
    out = tmp_path / "orphans.mcap"
    p = start("run", "--duration", "600", "--out", str(out), "--quiet")
    try:
        wait_until(
            lambda: ticking(out) and all(alive(q) for q in pids(out).values()),
            120,
            "the recorder, the plant and 3 agents to run",
        )
        children = pids(out)
        os.kill(p.pid, signal.SIGKILL)
        wait_until(
            lambda: not any(alive(q) for q in children.values()),
            ORPHAN_EXIT_BOUND_S,
            f"every child of the killed launcher to exit: {children}",
        )
    except BaseException:
        dump_logs(out)
        print("still alive:", {name: q for name, q in pids(out).items() if alive(q)})
        raise
    finally:
        finish(p, 10)
        for q in pids(out).values():  # never leave anything behind, whatever failed above
            if alive(q):
                os.kill(q, signal.SIGKILL)


@pytest.mark.timeout(240)
def test_a_second_run_on_the_same_out_is_refused_and_the_first_completes(tmp_path: Path) -> None:
    out = tmp_path / "shared.mcap"
    first = start("run", "--duration", "6", "--out", str(out), "--quiet")
    try:
        wait_until(lambda: len(pids(out)) >= 2, 120, "the first run's nodes")
        second = subprocess.run(
            [*CLI, "run", "--duration", "1", "--out", str(out), "--quiet"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
            stdin=subprocess.DEVNULL,
        )
        print(second.stderr)
        assert second.returncode == 2
        assert second.stderr.strip().splitlines() == [
            f"rdlmpc: error: --out: another run is writing {out} now (it holds shared.mcap.lock); "
            "choose another path or wait for it"
        ]
    finally:
        rc, _, _ = finish(first, 180)
    assert rc == 0
    s = summarise(str(out))
    assert s.ticks == s.config.scenario.n_ticks == 60 and s.lost_messages == 0


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    "where, message",
    [
        (
            "/proc/rdlmpc-test/run.mcap",
            "rdlmpc: error: --out: cannot write in /proc/rdlmpc-test: No such file or directory",
        ),
        ("{tmp}", "rdlmpc: error: --out: {tmp} is a directory; give a file path such as {tmp}/run.mcap"),
    ],
)
def test_an_unwritable_out_is_one_line_and_starts_nothing(tmp_path: Path, where: str, message: str) -> None:
    target = where.format(tmp=tmp_path)
    p = subprocess.run(
        [*CLI, "run", "--duration", "1", "--out", target],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        stdin=subprocess.DEVNULL,
    )
    print(p.stdout, p.stderr)
    assert p.returncode == 2 and p.stderr.strip().splitlines() == [message.format(tmp=tmp_path)]
    assert not list(tmp_path.glob("*.logs"))  # nothing started


@pytest.mark.timeout(240)
def test_an_agent_resumed_after_sigstop_resynchronises_instead_of_replaying_its_backlog(tmp_path: Path) -> None:
    """Real time, Ts = 0.1 s: agent 1 frozen for 3 s (about 30 ticks). Once resumed it must adopt the
    newest measurement (a ``synchronised`` event, 'ticks behind') and publish inputs for at most a few of
    the ticks it missed, not for all of them late."""
    out = tmp_path / "stop.mcap"
    p = start("run", "--mode", "realtime", "--preset", "fast", "--duration", "12", "--out", str(out), "--quiet")
    try:
        wait_until(lambda: "agent-1" in pids(out) and alive(pids(out)["agent-1"]), 120, "agent 1")
        wait_until(lambda: out.exists() and out.stat().st_size > 50_000, 120, "the run to be ticking")
        agent = pids(out)["agent-1"]
        os.kill(agent, signal.SIGSTOP)
        try:
            t0 = __import__("time").monotonic()
            wait_until(lambda: __import__("time").monotonic() - t0 >= 3.0, 10, "3 s frozen")  # the freeze itself
        finally:
            os.kill(agent, signal.SIGCONT)
    finally:
        rc, _, _ = finish(p, 180)
    log = read_run(str(out))
    sync = [m for _, _, m in log.of_type(RunEvent) if m.node == "agent-1" and m.event == "synchronised"]
    assert sync and "ticks behind" in sync[0].detail, [m.event for _, _, m in log.of_type(RunEvent)]
    resumed_at = sync[0].k
    stats = {m.k: m for _, _, m in log.of_type(PlantStats)}
    missed = sorted(k for k, m in stats.items() if 1 in m.held or 1 in m.zeroed)
    late = [m.k for _, _, m in log.of_type(Control) if m.link == 1 and missed and missed[0] <= m.k < resumed_at]
    print(f"agent 1 missed ticks {missed[:1]}..{missed[-1:]}, resynchronised at {resumed_at}, late inputs {late}")
    assert len(late) <= 6  # RESYNC_LAG (5) + the tick in progress when it froze, not the whole backlog
    # real time on a loaded machine may miss deadlines elsewhere (1); the frozen agent's held and zeroed inputs are
    # applied uncertified, which the run reports with its own code (4, docs/reliability.md); the run itself ends
    assert rc in (0, 1, 4)


@pytest.mark.timeout(60)
def test_replay_counts_undecodable_samples_per_key_and_exact_copies(tmp_path: Path) -> None:
    """A recording with two copies of one Control and junk on one key: replay says which and how many."""
    import json

    from rdlmpc.protocol.config import preset
    from rdlmpc.protocol.keys import link_key, plant_key
    from rdlmpc.protocol.mcaplog import McapRecorder
    from rdlmpc.protocol.messages import Control, PlantStats

    cfg, run = preset("paper"), "t0integrity"
    path = tmp_path / "copies.mcap"
    meta = {"rdlmpc.config": {"json": json.dumps(cfg.to_dict()), "run": run}}
    ctl = Control(run=run, k=0, link=1, u=[0.5], status="optimal", step_time=0.0, plan=np.zeros((0, 1)))
    stats = PlantStats(
        run=run,
        k=0,
        u_applied=[0.0, 0.5, 0.0],
        held=(),
        zeroed=(),
        planned=(),
        deadline_misses_total=0,
        tick_wall=0.0,
        stage_cost=0.0,
    )
    with McapRecorder(path, metadata=meta, run=run, n_links=3) as rec:
        for t, (key, data) in enumerate(
            [
                (link_key(run, 1, "control"), ctl.encode()),
                (link_key(run, 1, "control"), ctl.encode()),
                (link_key(run, 2, "control"), b"\x00junk"),
                (link_key(run, 2, "control"), b"\xc1"),
                (plant_key(run, "stats"), stats.encode()),
            ]
        ):
            rec.write(key, data, 1_000 + t)
    s = summarise(str(path))
    assert s.extra_copies == {"Control": 1}
    assert s.undecodable_by_key == {link_key(run, 2, "control"): 2}
    text = __import__("rdlmpc.launch.summary_text", fromlist=["format_summary"]).format_summary(s)
    assert f"undecodable samples: 2 on 1 keys (most: {link_key(run, 2, 'control')} 2)" in text
    assert "exact copies recorded: Control 1" in text


@pytest.mark.timeout(180)
def test_losing_the_router_ends_the_run_and_says_so(tmp_path: Path) -> None:
    """An external router (``--connect``) closed mid-run: the launcher stops with "lost the router", every
    node ends itself (no open-loop plant, no agent waiting forever), and the recording keeps its ticks."""
    import zenoh
    from _fault_helpers import Background, dump_run_logs  # noqa: E402

    from rdlmpc.launch.run import launch
    from rdlmpc.protocol.config import preset
    from rdlmpc.protocol.keys import plant_key
    from rdlmpc.protocol.zenohcfg import EmbeddedRouter, client_config

    cfg = preset("paper").replace(run={"duration": 60.0})
    out = tmp_path / "lost.mcap"
    router = EmbeddedRouter().open()
    seen: dict[str, object] = {}

    def cut() -> None:
        with zenoh.open(client_config([router.endpoint])) as s:
            ticks: list[int] = []
            sub = s.declare_subscriber(plant_key(run, "stats"), lambda _smp: ticks.append(1))
            wait_until(lambda: len(ticks) >= 20, 120, "tick 20")
            seen["children"] = pids(out)
            sub.undeclare()
        router.close()
        seen["cut"] = True

    run = "t0lostrouter"
    helper = Background(cut)
    try:
        res = launch(cfg, out, connect=router.endpoint, run=run, progress=False)
        helper.join(30)
    finally:
        router.close()
        dump_run_logs(out)
    print(res.reason, res.died)
    assert seen.get("cut") and not res.completed and "lost the router" in res.reason
    children = seen["children"]
    wait_until(lambda: not any(alive(q) for q in children.values()), 20, f"every node to end: {children}")
    assert 20 <= res.ticks < cfg.scenario.n_ticks


FILE_LIMIT = 200_000  #: bytes the run may write per file: the recording passes it after ~20 ticks


def _limit_file_size() -> None:
    # The kernel's per-process file-size limit, inherited by every node: a write past it fails
    # with EFBIG (Python ignores SIGXFSZ), as a full disk fails with ENOSPC: the same code path
    # (an OSError from the file), on any machine and without filling a real disk.
    resource.setrlimit(resource.RLIMIT_FSIZE, (FILE_LIMIT, FILE_LIMIT))


@pytest.mark.timeout(180)
def test_a_full_disk_stops_the_run_with_one_line_and_keeps_every_complete_chunk(tmp_path: Path) -> None:
    out = tmp_path / "full.mcap"
    p = subprocess.Popen(
        [*CLI, "run", "--duration", "20", "--out", str(out), "--quiet"],
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=_limit_file_size,
    )
    rc, _, err = finish(p, 150)
    assert rc == 1
    assert err.strip().splitlines()[-1] == (
        f"rdlmpc: run did not complete: the recorder stopped the run: cannot write {out}: File too large"
    )
    logs = out.with_name(out.stem + ".logs") / "logs"
    for f in [*logs.glob("*.log")]:
        assert "Traceback" not in f.read_text(), f.name
    assert "Traceback" not in err
    assert out.stat().st_size <= FILE_LIMIT
    s = summarise(str(out))  # every complete chunk, read back linearly
    assert s.truncated and 0 < s.ticks < s.config.scenario.n_ticks
    ticks = sorted(m.k for _, _, m in read_run(str(out)).of_type(PlantStats))
    assert ticks == list(range(len(ticks)))  # a gap-free prefix of the run
    assert not any(alive(q) for q in pids(out).values())


EARLY_RATE = 2_000  #: forged Controls a second in the causality drill


@pytest.mark.timeout(240)
def test_a_control_for_a_tick_whose_measurement_is_not_out_is_refused(tmp_path: Path) -> None:
    """Issue 29, "a control can win by arriving early": with agent 1's own credentials, Controls for ticks
    2 to 4 ahead of the plant's last finished tick (u = 1e9) arrive before the plant publishes those ticks'
    measurements. Each is refused at receipt (``rejected.before_measurement``, one log line a second), none
    is queued for its tick, and the run completes. And "credentials a same-user process cannot simply read":
    while the run goes, no node's password is in any node's ``/proc/<pid>/environ`` nor its credentials file
    on disk; after it, the users file is gone and the run's folder and config are this user's only."""
    import time

    import zenoh
    from _fault_helpers import stopped_counters
    from test_security import secured_run

    from rdlmpc.protocol.config import preset
    from rdlmpc.protocol.keys import link_key, plant_key
    from rdlmpc.protocol.security import RunSecurity, client_extra
    from rdlmpc.protocol.zenohcfg import client_config

    cfg = preset("paper").replace(run={"duration": 2.0, "seed": 1})
    sent: list[int] = []
    leaks: dict[str, list[str]] = {}

    def attack(run: str, endpoint: str, sec: RunSecurity) -> None:
        with zenoh.open(
            client_config([endpoint], connect_timeout=60.0, extra=client_extra(*sec.credentials("agent-1")))
        ) as s:
            last: list[int] = []
            sub = s.declare_subscriber(plant_key(run, "stats"), lambda smp: last.append(len(last)))
            wait_until(lambda: len(last) >= 2, 120, "tick 2")
            logs = tmp_path / "run.logs"
            for node in sec.passwords:
                pid_file = logs / "logs" / f"{node}.pid"
                if pid_file.exists():
                    env = Path(f"/proc/{pid_file.read_text().strip()}/environ").read_bytes()
                    leaks[node] = [n for n, pw in sec.passwords.items() if pw.encode() in env]
            leaks["files on disk"] = [f.name for f in logs.glob(".credentials-*")]
            pub = s.declare_publisher(link_key(run, 1, "control"))
            start = time.monotonic()
            while len(last) < cfg.scenario.n_ticks - 5:
                k = len(last) - 1 + 2 + len(sent) % 3  # 2..4 ticks after the last finished one
                pub.put(
                    Control(
                        run=run, k=k, link=1, u=[1e9], status="optimal", step_time=0.0, plan=np.zeros((0, 1))
                    ).encode()
                )
                sent.append(k)
                time.sleep(max(0.0, start + len(sent) / EARLY_RATE - time.monotonic()))
            sub.undeclare()

    res, out, _ = secured_run(cfg, tmp_path, attack)
    assert res.completed, res.reason
    assert len(sent) > 100
    assert {"plant", "recorder", "agent-0", "agent-1", "agent-2"} <= leaks.keys()
    assert not any(leaks.values()), leaks
    run_dir = out.with_name(out.stem + ".logs")
    assert not (run_dir / "zenoh-users.txt").exists()
    assert run_dir.stat().st_mode & 0o777 == 0o700 and (run_dir / "config.json").stat().st_mode & 0o777 == 0o600
    plant = stopped_counters(out)["plant"]
    assert plant.get("rejected.before_measurement", 0) > 0, plant
    log = (out.with_name(out.stem + ".logs") / "logs" / "plant.log").read_text()
    assert "before_measurement" in log
