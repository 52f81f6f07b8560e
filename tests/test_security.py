"""The run's own router: per-run credentials and an access-control list (Zenoh's usrpwd and ACL).

An outsider without credentials cannot even open a session; a holder of one agent's credentials
can publish on that agent's keys only, so copied inputs for another link, a forged "plant
finished" and forged plant stats change nothing: the run completes and equals the undisturbed
reference loop bit for bit. The launcher runs in-process (it owns the main thread for its
signal handlers) on a free localhost port, with a fresh run id; the attacker is a helper thread.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from rdlmpc.launch.replay import summarise
from rdlmpc.launch.run import launch
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.keys import events_key, link_key, plant_key
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.messages import Control, Estimate, Measurement, PlantStats, RunEvent
from rdlmpc.protocol.security import RunSecurity, access_control, client_extra, deployment_files
from rdlmpc.protocol.zenohcfg import client_config, free_port

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import (  # noqa: E402
    Background,
    assert_matches_reference,
    dump_run_logs,
    stopped_counters,
    wait_until,
)

ATTEMPTS = 10  #: forged messages of each kind, one per tick


def test_the_acl_is_generated_for_any_system() -> None:
    """Each agent's rule lists exactly its own link's keys; N = 40 agents: 40 agent rules, no hand list."""
    acl = access_control("r1", 40, central=False)
    rules = {r["id"]: r for r in acl["rules"]}
    assert acl["default_permission"] == "deny" and len([r for r in rules if r.startswith("agent-")]) == 40
    assert "rdlmpc/r1/v1/link/17/control" in rules["agent-17"]["key_exprs"]
    assert not any("link/18/" in k for k in rules["agent-17"]["key_exprs"])
    assert "rdlmpc/r1/v1/link/*/measurement" in rules["plant"]["key_exprs"]
    central = {r["id"] for r in access_control("r1", 5, central=True)["rules"]}
    assert "central" in central and not any(r.startswith("agent-") for r in central)


def test_deployment_files_are_private_and_complete(tmp_path: Path) -> None:
    files = deployment_files(tmp_path / "deploy", 4, central=False)
    names = {f.name for f in files}
    assert {"router.json5", "users.txt", "plant.json5", "recorder.json5", "monitor.json5"} <= names
    assert {f"agent-{i}.json5" for i in range(4)} <= names
    for f in files:
        assert f.stat().st_mode & 0o077 == 0, f"{f.name} readable by others"
    users = dict(line.split(":", 1) for line in (tmp_path / "deploy" / "users.txt").read_text().split())
    assert len(set(users.values())) == len(users)  # a password per user


def secured_run(cfg, tmp_path: Path, attack) -> tuple:
    """``cfg`` through the launcher's secured router on a free port, with ``attack(run, endpoint,
    sec)`` in a helper thread; returns the launch result, the recording and the run id."""
    run, port = "t" + np.random.default_rng().bytes(6).hex(), free_port()
    out = tmp_path / "run.mcap"
    sec = RunSecurity.generate(run, cfg.n_agents, False, tmp_path / "run.logs")
    helper = Background(lambda: attack(run, f"tcp/127.0.0.1:{port}", sec))
    try:
        res = launch(cfg, out, run=run, progress=False, security=sec, port=port)
    finally:
        helper.join(120)
        dump_run_logs(out)
    return res, out, run


@pytest.mark.network
@pytest.mark.timeout(300)
def test_without_credentials_nobody_connects_and_one_agents_credentials_steer_nothing(tmp_path: Path) -> None:
    cfg = preset("paper").replace(run={"duration": 3.0, "seed": 4})
    seen: dict[str, object] = {}

    def attack(run: str, endpoint: str, sec: RunSecurity) -> None:
        # An outsider: the handshake refuses it (its open retries until its timeout, then fails).
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_config([endpoint], connect_timeout=1.0)).close()
        seen["outsider_refused"] = True
        # An insider with agent-0's credentials (sessions retry until the router is up).
        with zenoh.open(
            client_config([endpoint], connect_timeout=60.0, extra=client_extra(*sec.credentials("agent-0")))
        ) as s:
            ticks: list[int] = []
            sub = s.declare_subscriber(plant_key(run, "stats"), lambda smp: ticks.append(len(ticks)))
            wait_until(lambda: len(ticks) >= 2, 120, "tick 2")
            pubs = {
                k: s.declare_publisher(k)
                for k in (link_key(run, 1, "control"), events_key(run, "plant"), plant_key(run, "stats"))
            }
            for n in range(ATTEMPTS):
                k = len(ticks)
                pubs[link_key(run, 1, "control")].put(
                    Control(
                        run=run, k=k, link=1, u=[1e9], status="optimal", step_time=0.0, plan=np.zeros((0, 1))
                    ).encode()
                )
                pubs[plant_key(run, "stats")].put(
                    PlantStats(
                        run=run,
                        k=k,
                        u_applied=[1e9, 1e9, 1e9],
                        held=(),
                        zeroed=(),
                        planned=(),
                        deadline_misses_total=0,
                        tick_wall=0.0,
                        stage_cost=1e18,
                    ).encode()
                )
                if n == 0:
                    pubs[events_key(run, "plant")].put(
                        RunEvent(run=run, k=k, node="plant", event="finished", detail="forged").encode()
                    )
                wait_until(lambda: len(ticks) > k or len(ticks) >= 30, 60, f"tick {k + 1}")
            seen["forged"] = ATTEMPTS
            sub.undeclare()

    res, out, run = secured_run(cfg, tmp_path, attack)
    assert seen.get("outsider_refused") and seen.get("forged") == ATTEMPTS
    assert res.completed, res.reason
    s = summarise(str(out))
    assert s.ticks == 30 and s.duplicated.get("Control", 0) == 0 and s.bound_violations == 0
    assert_matches_reference(out, tol=0.0)  # bit for bit: the forgeries never reached anybody
    log = read_run(str(out))
    assert not [m for _, _, m in log.of_type(RunEvent) if m.detail == "forged"]
    assert log.metadata["rdlmpc.security"]["mode"] == "acl"


FLOOD = 20_000  #: stale estimates in the flood, at about 10,000 a second (the issue's rate)
#: [s] The flood test's neighbour and input deadlines (lockstep): its point is what is dropped, not when it came.
FLOOD_DEADLINE_S = 10.0


@pytest.mark.network
@pytest.mark.timeout(300)
def test_a_flood_on_an_agents_own_key_and_a_forged_future_measurement_change_nothing(tmp_path: Path) -> None:
    """A holder of agent 0's credentials floods agent 0's own estimate key with stale copies and
    tries a measurement for tick k + 60. The per-key rate limit and its triage drop the flood
    before decoding, the real estimate of every tick still gets through (the run equals the
    undisturbed reference loop bit for bit), the recorder keeps every real message, and the
    ACL drops the measurement (only the plant may publish measurements)."""
    # 80 ticks: k + 60 is inside the run. Deadlines of 10 s: a loaded machine delays the real estimates under the
    # flood past the default 1 s (the agent would then decide on its prediction, and the run differ from the
    # reference) without the limiter dropping any; one the limiter dropped is still missed, and the run differs.
    cfg = preset("paper").replace(
        run={"duration": 8.0, "seed": 4, "neighbour_deadline": FLOOD_DEADLINE_S, "input_deadline": FLOOD_DEADLINE_S}
    )
    seen: dict[str, object] = {}

    def attack(run: str, endpoint: str, sec: RunSecurity) -> None:
        with zenoh.open(
            client_config([endpoint], connect_timeout=60.0, extra=client_extra(*sec.credentials("agent-0")))
        ) as s:
            ticks: list[int] = []
            sub = s.declare_subscriber(
                plant_key(run, "stats"),
                lambda smp: ticks.append(len(ticks)) or seen.setdefault("encoding", str(smp.encoding)),
            )
            wait_until(lambda: len(ticks) >= 3, 120, "tick 3")
            est = s.declare_publisher(link_key(run, 0, "estimate"), congestion_control=zenoh.CongestionControl.BLOCK)
            meas = s.declare_publisher(link_key(run, 0, "measurement"))
            stale = Estimate(
                run=run,
                k=0,
                link=0,
                x_prior=[0.1, 0.0],
                innovation=[0.0],
                sigma=np.eye(2) * 1e-4,
                q_lmax=1.0,
                plan=np.zeros((3, 2)),
                pi=np.zeros((2, 2)),
            ).encode()
            k = len(ticks)
            meas.put(Measurement(run=run, k=k + 60, link=0, y=[0.5], t=0.1 * (k + 60)).encode())
            start = time.monotonic()
            for n in range(FLOOD):
                est.put(stale)
                if n % 500 == 499:  # paced at about 10,000 a second
                    time.sleep(max(0.0, start + (n + 1) / 10_000 - time.monotonic()))
            seen["flooded"] = FLOOD
            sub.undeclare()

    res, out, _ = secured_run(cfg, tmp_path, attack)
    assert seen.get("flooded") == FLOOD
    assert seen.get("encoding") == "application/msgpack;rdlmpc.PlantStats"  # Zenoh's encoding on every put
    assert res.completed, res.reason
    assert_matches_reference(out, tol=0.0)  # bit for bit: the real estimates got through
    s = summarise(str(out))
    assert s.ticks == cfg.scenario.n_ticks and s.deadline_misses == 0
    for kind, n in s.published.items():  # every real message is in the file
        assert s.recorded.get(kind, 0) >= n, (kind, n, s.recorded)
    log = read_run(str(out))
    real = {(m.link, m.k) for _, _, m in log.of_type(Estimate) if m.k > 0 or m.link != 0}
    assert len(real) == cfg.n_agents * cfg.scenario.n_ticks - 1  # every (link, tick) but the flood's (0, 0)
    assert not [m for _, _, m in log.of_type(Measurement) if m.k >= cfg.scenario.n_ticks or m.y[0] == 0.5]
    counters = stopped_counters(out)
    # the flood was refused before decoding by agent 0's neighbour and by the recorder, mostly
    assert counters["agent-1"]["rate_limited.agent-0"] > FLOOD // 2
    assert counters["recorder"]["rate_limited.agent-0"] > FLOOD // 2
    assert "rejected" not in counters["agent-0"]  # agent 0 never saw the measurement


@pytest.mark.network
@pytest.mark.timeout(240)
def test_run_against_a_router_of_your_own_with_the_deploy_folder(tmp_path: Path) -> None:
    """``rdlmpc deploy`` then ``rdlmpc router --zenoh-config router.json5`` then ``rdlmpc run
    --connect ... --deploy DIR``: each node logs in as itself, the ACL admits exactly that, and
    the run completes. A folder without some node's file is refused in one line first."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    cli = [sys.executable, "-m", "rdlmpc.launch.cli"]
    deploy = tmp_path / "deploy"
    subprocess.run(
        [*cli, "deploy", "--preset", "paper", "--out", str(deploy)],
        check=True,
        cwd=root,
        capture_output=True,
        timeout=60,
    )
    port = free_port()
    router = subprocess.Popen(
        [*cli, "router", "--port", str(port), "--zenoh-config", str(deploy / "router.json5")],
        cwd=root,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert router.stdout is not None
        line = router.stdout.readline()  # blocks until the router has opened its session and listens
        assert "router listening" in line, line
        (deploy / "agent-2.json5").rename(tmp_path / "agent-2.json5")
        bad = subprocess.run(
            [
                *cli,
                "run",
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--deploy",
                str(deploy),
                "--duration",
                "1",
                "--out",
                str(tmp_path / "bad.mcap"),
            ],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert bad.returncode == 2 and bad.stderr.strip().splitlines() == [
            f"rdlmpc: error: --deploy: {deploy} has no agent-2.json5 (rdlmpc deploy writes one per node of the "
            "config it is given)"
        ]
        (tmp_path / "agent-2.json5").rename(deploy / "agent-2.json5")
        out = tmp_path / "own.mcap"
        ok = subprocess.run(
            [
                *cli,
                "run",
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--deploy",
                str(deploy),
                "--duration",
                "2",
                "--out",
                str(out),
                "--quiet",
            ],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=180,
        )
        print(ok.stdout, ok.stderr)
        assert ok.returncode == 0
    finally:
        router.terminate()
        try:
            _, err = router.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            router.kill()
            _, err = router.communicate()
        print("router:", err[-2000:])
    log = read_run(str(out))
    assert log.metadata["rdlmpc.security"]["mode"] == "external"
    assert summarise(str(out)).ticks == 20
