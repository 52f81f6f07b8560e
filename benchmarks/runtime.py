"""Lockstep tick rate, per-tick latency and MCAP size of real multi-process runs.

Run::

    python benchmarks/runtime.py --agents 3 8 --duration 20

For each N it runs ``rdlmpc run`` (plant, N agents and the recorder as processes over the
embedded Zenoh router) in lockstep and prints: the tick rate (ticks per wall second, from
tick 0 to the last), the per-tick latency measured by the plant (``y(k)`` published to every
``u_i(k)`` received and applied: median and p99), launch to every node ready, the MCAP size per
simulated second, the peak resident memory of an agent process and of all processes, and the
recorder's delivery: messages the nodes say they published against messages in the file
(``lost`` must be 0). The runs are made one after the other in one invocation.

``--repeat K`` runs every N K times (interleaved: all N once, then again) and adds, per N, the
median, min and max of the K tick-latency medians: on a shared machine one run says little.

``--cpu`` also samples, once a second, the CPU time of every thread of the run's processes
(``/proc/<pid>/task/*/stat``) and prints, per role (agent, plant, recorder, and this process,
which hosts the embedded router) and per thread kind (``main``, other Python threads, Zenoh's
``rx``/``tx``/``app``/... runtimes), the CPU per tick over the middle half of the ticks (the CPU
between two snapshots divided by the ticks whose PlantStats the recorder received between them): where
a tick's CPU goes, without instrumenting anything. The sampler thread itself (reading /proc for every
thread of every process: ~1 ms of CPU per tick at N = 32, 2 ms at N = 64) is shown apart and
not counted.

With ``--cpu`` it also prints the recorder's CPU from the first tick to its exit (its samples from the
first tick to its last: the ticks, the backlog it wrote after them, the close-time view pass and the
close; not its start-up) per tick, and the
view pass's own wall and CPU time as the file's ``rdlmpc.views`` metadata gives them, and the messages and
payload bytes an agent sent per tick (its estimate, plans, control and certificate), from the file.

``--pause S --pause-at T`` stops the run's plant (SIGSTOP) for S seconds T seconds after its ticks start, and
prints every other process's CPU per wall second while no tick runs (heartbeats, peer checks, keep-alives),
then a real-time tick's CPU by role at the config's ``Ts``: the run's CPU per tick less that part over the
ticks' mean wall time, plus that part over ``Ts``. The pause disturbs the run (the plant's deadlines pass while
it is stopped): read its per-second figures, not its per-tick ones.

``--agents-per-process K1 K2 ...`` runs every N once per K, alternated (``rdlmpc run
--agents-per-process K``: K agents to a host process; 1 is one process per agent). The CPU rows of
the agents are then per agent (a host's CPU over its agents), and the RSS columns give the largest
agent process and the agents' processes' RSS per agent.

``--startup K`` instead measures one agent process, K times each way: from ``Popen`` to its
liveliness token (ready: problems loaded or compiled, warmed up, subscribed), with the compiled
problems found in the disk cache (what ``rdlmpc run`` gives its agents) and with the disk cache
off (``RDLMPC_CACHE=off``: the agent imports cvxpy and compiles its own), and its peak RSS.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from rdlmpc.launch.replay import summarise
from rdlmpc.launch.run import launch
from rdlmpc.protocol import zenohcfg
from rdlmpc.protocol.cachedir import CACHE_ENV
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.keys import alive_all
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.messages import PlantStats
from rdlmpc.protocol.problemcache import DiskProblemCache, precompile
from rdlmpc.protocol.zenohcfg import CALLBACK_THREAD_ENV, EmbeddedRouter, LivelinessWatcher, client_config

try:
    from rdlmpc.launch.plan import new_run_id, node_env
except ImportError:  # an older checkout (benchmarks/ab_runtime.py), from before launch/plan.py
    from rdlmpc.launch.plan import new_run_id, node_env

#: runtime.py also runs under an older checkout (benchmarks/ab_runtime.py), which may not have the switch
CALLBACK_KEEP_STATE_ENV = getattr(zenohcfg, "CALLBACK_KEEP_STATE_ENV", "RDLMPC_CALLBACK_KEEP_STATE")


def _peak_rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def startup(samples: int) -> None:
    """Popen -> liveliness token of one agent (link 1 of the paper preset), cache on and off."""
    cfg = preset("paper")
    with (
        tempfile.TemporaryDirectory() as tmp,
        EmbeddedRouter() as router,
        zenoh.open(client_config([router.endpoint])) as session,
    ):
        cfg_path = Path(tmp) / "config.json"
        cfg_path.write_text(json.dumps(cfg.to_dict()))
        cache = Path(tmp) / "problems"
        precompile(cfg, DiskProblemCache(cache))
        rows = {}
        for label, cache_env in (
            ("cached problems (rdlmpc run)", str(cache)),
            ("no cache: import cvxpy, compile", "off"),
        ):
            times, rss = [], []
            for _ in range(samples):
                run = new_run_id()
                env = {**os.environ, **node_env(), CACHE_ENV: cache_env}
                with LivelinessWatcher(session, alive_all(run)) as alive:
                    t0 = time.perf_counter()
                    proc = subprocess.Popen(
                        [
                            sys.executable,
                            "-m",
                            "rdlmpc.launch.cli",
                            "agent",
                            "--config",
                            str(cfg_path),
                            "--run",
                            run,
                            "--connect",
                            router.endpoint,
                            "--link",
                            "1",
                        ],
                        env=env,
                        stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL,
                    )
                    try:
                        alive.wait_for({"agent-1"}, timeout=60.0)
                        times.append(time.perf_counter() - t0)
                        rss.append(_peak_rss_mb(proc.pid))
                    finally:
                        proc.terminate()
                        proc.wait(timeout=30)
            rows[label] = (np.median(times), np.percentile(times, 99), np.median(rss))
    print(f"\none agent process, Popen to ready (liveliness token), {samples} starts each")
    print(f"{'variant':34s} {'median s':>9s} {'p99 s':>7s} {'RSS MB':>7s}")
    for label, (med, p99, mb) in rows.items():
        print(f"{label:34s} {med:9.2f} {p99:7.2f} {mb:7.0f}")


_CLK = os.sysconf("SC_CLK_TCK")


def _role(argv: list[str]) -> str | None:
    """``agent``, ``plant``, ``record`` or ``central`` from a node's command line (a host of agents: ``agent``)."""
    for r in ("agent", "plant", "record", "central"):
        if r in argv:
            return r
    return "agent" if "agents" in argv else None


def _agents_in(argv: list[str]) -> int:
    """How many agents a node's command line runs: those after ``--links`` of a host, else 1."""
    if "--links" not in argv:
        return 1
    rest = argv[argv.index("--links") + 1 :]
    return next((i for i, a in enumerate(rest) if not a.isdigit()), len(rest))


class CpuSampler:
    """Per-thread CPU of this process and of every process whose command line holds ``run``.

    Snapshots once a second in a thread; :meth:`per_tick` turns the middle of the run into
    milliseconds of CPU per tick by role and thread kind.
    """

    def __init__(self, run: str, period: float = 1.0) -> None:
        self.run, self.period = run, period
        self.snaps: list[tuple[float, dict[tuple[str, str], float], dict[str, int]]] = []
        self._stop = threading.Event()
        self.own_tid = -1
        self._thread = threading.Thread(target=self._loop, name="cpu-sampler", daemon=True)

    def __enter__(self) -> "CpuSampler":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _loop(self) -> None:
        self.own_tid = threading.get_native_id()  # this sampler: not part of the run's CPU
        while not self._stop.wait(self.period):
            self.snaps.append(self._snap())

    def _snap(self) -> tuple[float, dict[tuple[str, str], float], dict[str, int]]:
        cpu: dict[tuple[str, str], float] = {}
        procs: dict[str, int] = {}
        me = os.getpid()
        for pid in os.listdir("/proc"):
            if not pid.isdigit():
                continue
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    argv = [a.decode(errors="replace") for a in f.read().split(b"\0")]
                role = "launcher+router" if int(pid) == me else (_role(argv) if self.run in argv else None)
                if role is None:
                    continue
                procs[role] = procs.get(role, 0) + (_agents_in(argv) if role == "agent" else 1)
                for tid in os.listdir(f"/proc/{pid}/task"):
                    with open(f"/proc/{pid}/task/{tid}/stat") as f:
                        st = f.read()
                    comm = st[st.index("(") + 1 : st.rindex(")")]
                    fields = st.rsplit(")", 1)[1].split()
                    if int(tid) == self.own_tid:
                        kind = "sampler"  # reading /proc for every thread: reported apart
                    else:
                        named = "python" if comm.startswith("python") else comm.rstrip("0123456789-")
                        kind = "main" if tid == pid else named
                    key = (role, kind)
                    cpu[key] = cpu.get(key, 0.0) + (int(fields[11]) + int(fields[12])) / _CLK
            except (OSError, ValueError):
                continue  # a process or thread that ended between listdir and open
        return time.time(), cpu, procs  # wall clock: the recorder's receive times are

    def per_tick(self, tick_ends: list[float]) -> tuple[list[tuple[str, str, int, float]], float, int]:
        """``[(role, thread kind, processes, ms of CPU per tick)]`` between the first and the last snapshot
        inside the middle half of the ticks, the window's length [s] and the ticks that ended in it.

        ``tick_ends`` are the wall times the recorder received each tick's PlantStats (the tick's end): the
        CPU of the window is divided by the ticks counted in it, so a run whose ticks stall now and then on
        a loaded machine is not charged a tick rate it did not have."""
        ends = sorted(tick_ends)
        if len(ends) < 4:
            return [], 0.0, 0
        lo, hi = ends[len(ends) // 4], ends[3 * len(ends) // 4]
        inside = [sn for sn in self.snaps if lo <= sn[0] <= hi]
        if len(inside) < 2:
            return [], 0.0, 0
        a, b = inside[0], inside[-1]
        ticks = sum(1 for t in ends if a[0] < t <= b[0])
        if ticks == 0:
            return [], 0.0, 0
        rows = [
            (role, kind, b[2].get(role, 0), (v - a[1].get((role, kind), 0.0)) / ticks * 1e3)
            for (role, kind), v in b[1].items()
        ]
        return sorted(rows, key=lambda r: (r[0], -r[3])), b[0] - a[0], ticks

    def idle(
        self, window: tuple[float, float] | None, settle: float = 2.0
    ) -> tuple[list[tuple[str, str, int, float]], float]:
        """``[(role, thread kind, processes, ms of CPU per wall second)]`` between the first snapshot ``settle``
        seconds into ``window`` (the plant stopped: :class:`PlantPause`) and the last inside it, and its length."""
        if window is None:
            return [], 0.0
        inside = [sn for sn in self.snaps if window[0] + settle <= sn[0] <= window[1]]
        if len(inside) < 2:
            return [], 0.0
        a, b = inside[0], inside[-1]
        dt = b[0] - a[0]
        rows = [
            (role, kind, b[2].get(role, 0), (v - a[1].get((role, kind), 0.0)) / dt * 1e3)
            for (role, kind), v in b[1].items()
            if kind != "sampler" and role != "plant"
        ]
        return sorted(rows, key=lambda r: (r[0], -r[3])), dt

    def whole(self, role: str, start: float) -> tuple[float, float, float]:
        """``role``'s CPU [s] (every thread) from its first snapshot at or after ``start`` to
        its last, and their times: for the recorder from the first tick, the run and its close, but the
        last second before it exits. ``start`` is wall-clock seconds, like the snapshots."""
        seen = [
            (t, sum(v for (r, _k), v in cpu.items() if r == role))
            for t, cpu, procs in self.snaps
            if procs.get(role) and t >= start
        ]
        if len(seen) < 2:
            return float("nan"), float("nan"), float("nan")
        return seen[-1][1] - seen[0][1], seen[0][0], seen[-1][0]


def _print_recorder(sampler: CpuSampler, ticks: int, out: Path, start: float) -> None:
    """The recorder's CPU from the first tick (``start``) to its exit (ticking, backlog, views, close) per tick,
    and what the file says of its view pass (``rdlmpc.views``, absent before issue 15)."""
    cpu, first, last = sampler.whole("record", start)
    views: dict[str, str] = {}
    try:
        from mcap.reader import make_reader

        with out.open("rb") as f:
            views = next((dict(m.metadata) for m in make_reader(f).iter_metadata() if m.name == "rdlmpc.views"), {})
    except Exception:  # noqa: BLE001 - no file, no summary: nothing to say
        pass
    print(
        f"recorder, first tick to exit: {cpu / max(ticks, 1) * 1e3:.3f} ms of CPU per tick ({cpu:.2f} s over "
        f"{last - first:.1f} s "
        f"sampled, {ticks} ticks); view pass: "
        + (
            f"{views.get('seconds', '?')} s wall, {views.get('cpu_seconds', '?')} s CPU, {views.get('made')}"
            if views
            else "none (views made live)"
        )
    )


class PlantPause:
    """SIGSTOP the run's plant ``at`` seconds after its first tick for ``length`` seconds, then SIGCONT: no tick
    runs meanwhile, so every other process's CPU in the pause is what it spends per wall second (heartbeats,
    peer checks, keep-alives), apart from its work per tick (:meth:`CpuSampler.idle`)."""

    def __init__(self, run: str, at: float, length: float) -> None:
        self.run, self.at, self.length = run, at, length
        self.window: tuple[float, float] | None = None  #: (stopped, continued), wall clock
        self._thread = threading.Thread(target=self._loop, name="plant-pause", daemon=True)

    def __enter__(self) -> "PlantPause":
        if self.length > 0:
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.length > 0:
            self._thread.join(timeout=self.at + self.length + READY_WAIT_S)

    def _plant(self) -> int | None:
        for pid in os.listdir("/proc"):
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    argv = [a.decode(errors="replace") for a in f.read().split(b"\0")]
            except OSError:
                continue
            if self.run in argv and _role(argv) == "plant":
                return int(pid)
        return None

    def _loop(self) -> None:
        import signal

        end = time.monotonic() + READY_WAIT_S
        pid = None
        while pid is None and time.monotonic() < end:
            pid, _ = self._plant(), time.sleep(0.5)
        if pid is None:
            return
        ticking = self._ticking(pid, end)
        if not ticking:
            return
        time.sleep(self.at)
        try:
            os.kill(pid, signal.SIGSTOP)
            t0 = time.time()
            time.sleep(self.length)
            os.kill(pid, signal.SIGCONT)
            self.window = (t0, time.time())
        except ProcessLookupError:
            return

    def _ticking(self, pid: int, end: float) -> bool:
        """Wait until the plant burns CPU steadily (its ticks have started), up to ``end``."""
        last, busy = None, 0
        while time.monotonic() < end:
            try:
                with open(f"/proc/{pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                return False
            cpu = int(fields[11]) + int(fields[12])
            busy = busy + 1 if last is not None and cpu - last >= TICKING_TICKS else 0
            if busy >= 3:
                return True
            last = cpu
            time.sleep(1.0)
        return False


#: how long :class:`PlantPause` waits for the plant to appear and tick [s]
READY_WAIT_S = 300.0
#: clock ticks of CPU per second from which the plant counts as ticking (its start-up is one burst)
TICKING_TICKS = 5


def _print_idle(rows: list[tuple[str, str, int, float]], seconds: float, procs: dict[str, int], Ts: float) -> None:
    """Each role's CPU per wall second while no tick ran, and what that adds to a real-time tick of ``Ts``."""
    if not rows:
        print("\nno pause sampled (the run ended first, or its plant never ticked)")
        return
    print(
        f"\nCPU per wall second with the plant stopped ({seconds:.1f} s sampled; agents: per agent), and its "
        f"share of a real-time tick of Ts = {Ts:g} s"
    )
    print(f"{'role':>16s} {'thread':>8s} {'ms/s':>8s} {'ms/tick':>8s}")
    total: dict[str, float] = {}
    for role, kind, _, ms in rows:
        n = procs.get(role, 1) if role == "agent" else 1
        total[role] = total.get(role, 0.0) + ms
        if ms / n >= 0.05:
            print(f"{role:>16s} {kind:>8s} {ms / n:8.2f} {ms / n * Ts:8.3f}")
    for role, v in total.items():
        n = procs.get(role, 1) if role == "agent" else 1
        print(f"{role:>16s} {'all':>8s} {v / n:8.2f} {v / n * Ts:8.3f}" + (f"  ({v:.1f} for all {n})" if n > 1 else ""))
    print(f"{'all processes':>16s} {'':>8s} {sum(total.values()):8.1f} {sum(total.values()) * Ts:8.2f}")


def _print_floor(
    rows: list[tuple[str, str, int, float]],
    wall: float,
    ticks: int,
    idle: list[tuple[str, str, int, float]],
    procs: dict[str, int],
    Ts: float,
) -> None:
    """A real-time tick's CPU by role: the lockstep run's CPU per tick less its clock's part over the ticks'
    mean wall time (``idle`` per second times ``wall / ticks``), plus the clock's part over ``Ts``."""
    if not rows or not idle or not ticks:
        return
    rate = {(r, k): ms for r, k, _, ms in idle}
    work: dict[str, float] = {}
    clock: dict[str, float] = {}
    for role, kind, _, ms in rows:
        if kind == "sampler" or role == "plant" and (role, kind) not in rate:
            work[role] = work.get(role, 0.0) + (ms if kind != "sampler" else 0.0)
            continue
        b = rate.get((role, kind), 0.0)
        work[role] = work.get(role, 0.0) + max(ms - b * wall / ticks, 0.0)
        clock[role] = clock.get(role, 0.0) + b * Ts
    print(
        f"\nA real-time tick of Ts = {Ts:g} s by this run (ms of CPU: the work of a tick, the clock's part "
        f"over Ts; the plant's clock part is in its work; agents per agent)"
    )
    print(f"{'role':>16s} {'work':>8s} {'clock':>8s} {'tick':>8s}")
    for role in sorted(work):
        n = procs.get(role, 1) if role == "agent" else 1
        w, c = work[role] / n, clock.get(role, 0.0) / n
        print(f"{role:>16s} {w:8.3f} {c:8.3f} {w + c:8.3f}" + (f"  ({(w + c) * n:.1f} for all {n})" if n > 1 else ""))
    total = sum(work.values()) + sum(clock.values())
    cores = os.cpu_count() or 1
    print(
        f"{'all processes':>16s} {sum(work.values()):8.1f} {sum(clock.values()):8.1f} {total:8.1f}  of "
        f"{cores * Ts * 1e3:.0f} ms that {cores} cores offer"
    )


def _print_cpu(rows: list[tuple[str, str, int, float]], wall: float, ticks: int, n: int | str) -> None:
    if not rows:
        print(f"\nCPU per tick, N = {n}: the run is too short to sample (make --duration longer)")
        return
    tick_ms = wall / ticks * 1e3
    print(
        f"\nCPU per tick, N = {n}, over {wall:.1f} s and {ticks} ticks in the middle of the ticks "
        "(ms per tick; for the agents, per agent; procs: agents for them)"
    )
    print(f"{'role':>16s} {'thread':>8s} {'procs':>6s} {'ms/tick':>9s}")
    total = 0.0
    for role, kind, procs, ms in rows:
        if kind == "sampler":
            print(f"{'(this sampler)':>16s} {'':>8s} {'':>6s} {ms:9.3f}  not counted below")
            continue
        total += ms
        per = ms / procs if role == "agent" and procs else ms
        if per >= 0.005:
            print(f"{role:>16s} {kind:>8s} {procs:6d} {per:9.3f}")
    cores = os.cpu_count() or 1
    print(
        f"{'all processes':>16s} {'':>8s} {'':>6s} {total:9.1f}  of {cores * tick_ms:.1f} ms that {cores} cores "
        f"offer in a {tick_ms:.1f} ms tick"
    )


#: the agents' own messages: what an agent sends per tick (its heartbeats and events are not per tick)
AGENT_TOPICS = ("estimate", "plan", "control", "certificate")


def _print_wire(out: Path, n: int, ticks: int) -> None:
    """Messages and payload bytes per agent-tick an agent sent, from the recording's raw records (every
    message as it travelled), in all and by topic."""
    from rdlmpc.protocol.mcapread import raw_records

    count: dict[str, int] = {}
    size: dict[str, int] = {}
    for key, _, _, payload in raw_records(out)[1]:
        topic = key.rsplit("/", 1)[-1]
        if "/link/" in key and topic in AGENT_TOPICS:
            count[topic] = count.get(topic, 0) + 1
            size[topic] = size.get(topic, 0) + len(payload)
    per = max(n * ticks, 1)
    parts = ", ".join(f"{t} {count[t] / per:.2f} / {size[t] / per:.0f} B" for t in AGENT_TOPICS if t in count)
    print(
        f"wire per agent-tick: {sum(count.values()) / per:.3f} messages, {sum(size.values()) / per:.0f} bytes ({parts})"
    )


def _neighbours_missed(out: Path) -> int:
    """The agents' ``neighbour_missing`` counters in their ``stopped`` events, summed."""
    from rdlmpc.protocol.mcapread import read_run
    from rdlmpc.protocol.messages import RunEvent

    return sum(
        m.counters.get("neighbour_missing", 0)
        for _, _, m in read_run(str(out)).of_type(RunEvent)
        if m.event == "stopped"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[3, 8])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--method", default="rd-lmpc")
    ap.add_argument(
        "--preset",
        choices=["paper", "fast"],
        default="paper",
        help="paper: eq. 20 every step; fast: lmi_reuse + lmi_headroom (docs/performance.md)",
    )
    ap.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    ap.add_argument(
        "--startup",
        type=int,
        default=0,
        metavar="K",
        help="measure one agent's start-up K times (cache on/off) instead of runs",
    )
    ap.add_argument("--repeat", type=int, default=1, metavar="K", help="run every N K times, interleaved")
    ap.add_argument("--cpu", action="store_true", help="print each run's CPU per tick by process role and thread")
    ap.add_argument(
        "--input-plans",
        nargs="+",
        choices=["on", "off"],
        default=["on"],
        help="run.input_plans, alternated per N: `--input-plans on off` compares packetized "
        "predictive control with hold-then-zero under the same load",
    )
    ap.add_argument(
        "--agents-per-process",
        type=int,
        nargs="+",
        default=[1],
        metavar="K",
        help="rdlmpc run --agents-per-process, alternated per N: `1 4` compares one process per agent with hosts of 4",
    )
    ap.add_argument(
        "--callbacks",
        nargs="+",
        choices=["direct", "unpinned", "thread"],
        default=["direct"],
        help="where the nodes' Zenoh callbacks run, alternated per N: on the receiving Zenoh thread "
        "(direct, the default), the same making a Python thread state per callback (unpinned), "
        "or on zenoh-python's own Python thread",
    )
    ap.add_argument(
        "--pause",
        type=float,
        default=0.0,
        metavar="S",
        help="stop the plant (SIGSTOP) for S seconds mid-run and print every other process's CPU per "
        "wall second meanwhile: what a tick of the clock costs apart from the ticks' work",
    )
    ap.add_argument(
        "--pause-at",
        type=float,
        default=5.0,
        metavar="T",
        help="seconds after the plant starts ticking at which --pause stops it",
    )
    args = ap.parse_args()
    if args.startup:
        startup(args.startup)
        return
    if args.repeat < 1:
        ap.error(f"--repeat: expected K >= 1, got {args.repeat}")
    rows = []
    costs: list[tuple[int, str, float, int, dict[str, int]]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for n, plans, cb, per in [
            (n, p, c, k)
            for _ in range(args.repeat)
            for n in args.agents
            for p in args.input_plans
            for c in args.callbacks
            for k in args.agents_per_process
        ]:
            # inherited by every node the launcher starts
            os.environ.pop(CALLBACK_THREAD_ENV, None)
            os.environ.pop(CALLBACK_KEEP_STATE_ENV, None)
            if cb == "thread":
                os.environ[CALLBACK_THREAD_ENV] = "1"
            elif cb == "unpinned":
                os.environ[CALLBACK_KEEP_STATE_ENV] = "0"
            cfg = preset(args.preset).replace(
                run={"duration": args.duration, "method": args.method, "mode": args.mode, "input_plans": plans == "on"},
                chain={"n_links": n},
            )
            out = Path(tmp) / f"n{n}.mcap"
            run = new_run_id()
            with CpuSampler(run) as sampler, PlantPause(run, args.pause_at, args.pause) as pause:
                res = launch(
                    cfg,
                    out,
                    progress=False,
                    run=run,
                    overwrite=True,  # --repeat reuses n<N>.mcap
                    agents_per_process=per,
                )
            tw = np.array(res.tick_walls)
            if args.cpu and out.exists():
                ends = [t / 1e9 for _, t, m in read_run(out).messages if isinstance(m, PlantStats)]
                _print_cpu(*sampler.per_tick(ends), f"{n}, K = {per}")
                if args.pause > 0:
                    procs = sampler.snaps[len(sampler.snaps) // 2][2] if sampler.snaps else {}
                    idle, idle_s = sampler.idle(pause.window)
                    _print_idle(idle, idle_s, procs, cfg.run.Ts)
                    _print_floor(*sampler.per_tick(ends), idle, procs, cfg.run.Ts)
                if ends:
                    _print_recorder(sampler, res.ticks, out, min(ends))
                _print_wire(out, n, res.ticks)
            size = out.stat().st_size if out.exists() else 0
            agents = [v for k, v in res.peak_rss_mb.items() if k.startswith("agent")]  # agent-i, agents-i-j
            summ = summarise(str(out)) if out.exists() else None
            pub = sum(summ.published.values()) if summ else 0
            lost = summ.lost_messages if summ else -1
            # in real time a tick's wall is the period: the latency is first y(k) to last u(k) (receipt times)
            lat = np.array(summ.input_latency) if args.mode == "realtime" and summ and summ.input_latency else tw
            rows.append(
                (
                    n,
                    per,
                    sum(agents) / n if agents else float("nan"),
                    res.completed,
                    res.ticks,
                    res.ticks / max(tw.sum(), 1e-9),
                    np.median(lat) * 1e3,
                    np.percentile(lat, 99) * 1e3,
                    res.ready_s,
                    size / args.duration / 1024,
                    res.deadline_misses,
                    max(agents) if agents else float("nan"),
                    sum(res.peak_rss_mb.values()),
                    pub,
                    lost,
                )
            )
            if summ is not None:
                costs.append(
                    (n, per, plans, summ.cost, res.deadline_misses, dict(summ.missed_inputs), _neighbours_missed(out))
                )
            print(
                f"  done N={n} K={per} input plans {plans}, callbacks {cb}: {res.reason or 'completed'} "
                f"(load {os.getloadavg()[0]:.1f})",
                flush=True,
            )
    print(f"\n{args.method}, preset {args.preset}, {args.mode}, {args.duration:g} s simulated per run")
    print(
        f"{'N':>4s} {'K':>3s} {'ok':>3s} {'ticks':>6s} {'ticks/s':>8s} {'lat med ms':>11s} {'p99 ms':>8s} "
        f"{'ready s':>8s} {'MCAP KiB/sim s':>15s} {'misses':>7s} {'agent RSS MB':>13s} {'total RSS MB':>13s} "
        f"{'RSS/agent MB':>13s} {'published':>10s} {'lost':>5s}"
    )
    for n, per, rss_agent, ok, ticks, rate, med, p99, ready, kib, misses, rss, total, pub, lost in rows:
        print(
            f"{n:4d} {per:3d} {'y' if ok else 'n':>3s} {ticks:6d} {rate:8.1f} {med:11.2f} {p99:8.2f} {ready:8.1f} "
            f"{kib:15.1f} {misses:7d} {rss:13.0f} {total:13.0f} {rss_agent:13.1f} {pub:10d} {lost:5d}"
        )
    print(
        f"\n{'N':>4s} {'K':>3s} {'plans':>6s} {'cost':>17s} {'misses':>7s} {'nbr late':>8s}  missed inputs replaced by"
    )
    for n, per, plans, cost, misses, by, late in costs:
        print(
            f"{n:4d} {per:3d} {plans:>6s} {cost!r:>17s} {misses:7d} {late:8d}  "
            + ", ".join(f"{v} {k}" for k, v in by.items())
        )
    print(
        "(nbr late: neighbour estimates that missed neighbour_deadline, the agents' counters; a lockstep run with "
        "none is deterministic, one with some decided those ticks on its own predictions)"
    )
    if args.repeat > 1:
        print(f"\ntick latency median ms over {args.repeat} runs per N")
        print(f"{'N':>4s} {'K':5s} {'median':>8s} {'min':>8s} {'max':>8s}")
        for n in args.agents:
            for per in args.agents_per_process:
                meds = [r[6] for r in rows if r[0] == n and r[1] == per]
                print(f"{n:4d} K={per:<3d} {np.median(meds):8.2f} {min(meds):8.2f} {max(meds):8.2f}")


if __name__ == "__main__":
    main()
