"""The distributed runtime over localhost Zenoh: real processes, real router, real MCAP files.

Each test starts ``rdlmpc`` as a subprocess. The launcher picks a free port for its
embedded router and a fresh run id, so tests never see each other. Readiness is by
liveliness tokens inside the launcher and the plant (no sleeps). Everything a test's
processes printed is printed by the test (pytest shows it when the test fails).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from rdlmpc.agents.reference import simulate
from rdlmpc.launch.replay import summarise
from rdlmpc.launch.summary_text import format_summary
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.fields import ProtocolError
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.messages import PlantStats
from rdlmpc.protocol.zenohcfg import EmbeddedRouter, client_config, free_port

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import assert_matches_reference  # noqa: E402

pytestmark = pytest.mark.network
ROOT = Path(__file__).resolve().parent.parent


def rdlmpc(*args: str, timeout: float = 240.0, check: bool = True) -> subprocess.CompletedProcess:
    """Run the CLI as a real process; print its output (shown by pytest on failure)."""
    p = subprocess.run(
        [sys.executable, "-m", "rdlmpc.launch.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
    )
    print(f"$ rdlmpc {' '.join(args)}\n--- stdout\n{p.stdout}\n--- stderr\n{p.stderr[-6000:]}")
    if check and p.returncode != 0:
        dump_logs(next((Path(a) for a in args if a.endswith(".mcap")), None))
        pytest.fail(f"rdlmpc {' '.join(args)} exited {p.returncode}")
    return p


def dump_logs(mcap: Path | None) -> None:
    if mcap is None:
        return
    logs = mcap.with_name(mcap.stem + ".logs") / "logs"
    for f in sorted(logs.glob("*.log")) if logs.exists() else []:
        print(f"--- {f.name}\n{f.read_text()[-3000:]}")


def check_model_metadata(out: Path, model: dict[str, str], s) -> None:
    """What the recorder wrote about the system is the run's system, and the replay reads it back.

    ``system``: the System's file form (equal to the config's system); ``agent<i>.vertex<l>``
    each agent's L discrete vertex models, bit-equal to ``discretise`` (JSON keeps float64);
    ``whole_vertices`` the 2^N whole-chain vertices; ``held_input_error`` the math notes' ~5e-3.
    The recorded certificates re-check against them with the system's M_i, R_i, u_max_i; the
    recording loads as a Trajectory equal to the reference loop.
    """
    from rdlmpc.agents.reference import simulate
    from rdlmpc.launch.inforce import decisions
    from rdlmpc.launch.recording import load_trajectory
    from rdlmpc.launch.replay import recheck, vertices_of, whole_vertices_of
    from rdlmpc.plant.discrete import discretise
    from rdlmpc.plant.system import System
    from rdlmpc.protocol.mcapread import read_run

    cfg = s.config
    system = cfg.system_spec
    assert System.from_dict(json.loads(model["system"])).to_dict() == system.to_dict()
    assert model["n_agents"] == "3" and model["time"] == "continuous"
    assert "vertex_minus" not in "".join(model) and "chain_vertices" not in model
    assert abs(float(model["held_input_error"]) - 5e-3) <= 0.01 * 5e-3
    log = read_run(str(out))
    dc = discretise(system, cfg.run.Ts)
    for i in range(3):
        verts = vertices_of(log, i)
        assert len(verts) == 2 and f"agent{i}.vertex2" not in model
        for got, want in zip(verts, dc.vertices[i]):
            for name in ("A", "B", "D", "C"):
                assert np.array_equal(getattr(got, name), getattr(want, name)), (i, name)
            assert got.neighbours == want.neighbours and got.neighbour_dims == want.neighbour_dims
    whole = whole_vertices_of(log)
    assert len(whole) == 8
    for (P, G), (Pw, Gw) in zip(whole, dc.whole_vertices()):
        assert np.array_equal(P, Pw) and np.array_equal(G, Gw)
    first = next(iter(decisions(log, False).by_tick.values()))
    a = system.agents[first.link]
    assert recheck(first.certificate, vertices_of(log, first.link), a.M, a.R, a.u_max) >= -1e-6
    tr = load_trajectory(str(out))
    ref = simulate(cfg.scenario, cfg.run.method, cfg.method_params)
    T = s.ticks
    assert tr.x.shape == (T + 1, 6) and tr.u.shape == (T, 3) and tr.y.shape == (T, 3) and tr.weights.shape == (T, 6)
    assert np.array_equal(tr.x, ref.x) and np.array_equal(tr.u, ref.u)
    assert np.array_equal(tr.y, ref.y) and np.array_equal(tr.weights, ref.weights)
    assert np.array_equal(tr.t, ref.t) and tr.cost() == ref.cost()


def check_applied_inputs(out: Path, s) -> None:
    """Replay's applied-input, inside-set and interaction-bound counts, recomputed here from the file:
    (*) at each agent's Control.u evaluated at 4,000 sampled z of its beta-ball per vertex (it must not
    exceed 1e-12 of the terms' size where replay says certified), x'Q^-1 x and ||z||^2 of the true state.
    Seed 4 for 3 s: every input certified (measured 600/600 over 20 s); the true state inside on at
    least 90 % (measured 99.8 % over 20 s; more than 9 misses of 90 at a 1 % rate has probability 1e-7)."""
    from rdlmpc.launch.inforce import decisions
    from rdlmpc.launch.replay import vertices_of
    from rdlmpc.protocol.mcapread import read_run
    from rdlmpc.protocol.messages import Control, PlantTruth

    log = read_run(str(out))
    system = s.config.system_spec
    xs = {m.k: np.array(m.x) for _, _, m in log.of_type(PlantTruth)}
    us = {(m.link, m.k): np.array(m.u) for _, _, m in log.of_type(Control)}
    rng = np.random.default_rng(0)
    inside = held = 0
    certs = list(decisions(log, False).by_tick.values())
    for d in certs:
        c = d.certificate
        a, verts = system.agents[d.link], vertices_of(log, d.link)
        P, x, u = c.gamma * np.linalg.inv(np.array(c.Q)), np.array(c.x_hat), us[(d.link, d.k)]
        Z = rng.normal(size=(4000, c.K.shape[1]))
        # the ball the agent certified on (the certificate's `ball`): ||z - z_hat|| <= z_radius, or ||z||^2 <= beta
        centre, radius = (np.array(c.z_hat), c.z_radius) if c.ball == "error" else (0.0, np.sqrt(c.beta))
        Z *= radius * rng.uniform(size=(4000, 1)) ** 0.25 / np.linalg.norm(Z, axis=1)[:, None]
        Z += centre
        for v in verts:
            xp = (v.A @ x + v.B @ u)[None, :] + Z @ v.D.T
            g = (
                np.einsum("ki,ij,kj->k", xp, P, xp)
                - x @ P @ x
                + x @ a.M @ x
                + u @ a.R @ u
                - c.alpha * (c.gamma * np.sum(Z**2, axis=1) - c.beta * x @ P @ x)
            )
            assert g.max() <= 1e-12 * (x @ P @ x + c.alpha * c.gamma * c.beta + float(np.max(np.sum(xp * (xp @ P), 1))))
        xt = xs[d.k]
        xi = xt[system.state_slices[d.link]]
        inside += float(xi @ np.linalg.solve(np.array(c.Q), xi)) <= 1.0 + 1e-9
        z2 = sum(float(xt[system.state_slices[j]] @ xt[system.state_slices[j]]) for j in verts[0].neighbours)
        held += z2 <= c.beta
    assert s.inputs_applied == s.inputs_certified == len(certs)
    assert s.inside == inside and s.inside_total == len(certs) and inside >= 0.9 * len(certs)
    assert s.bound_held == held and s.bound_total == len(certs)
    text = format_summary(s)
    assert f"applied inputs certified: {len(certs)}/{len(certs)}" in text
    assert "true state inside certified set: " in text and "interaction bound held: " in text


@pytest.mark.timeout(240)
def test_lockstep_n3_every_message_once_and_equal_to_reference(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    p = rdlmpc("run", "--duration", "3", "--seed", "4", "--out", str(out), "--quiet")
    assert "total" in p.stdout  # the cost table is printed at the end
    s = summarise(str(out))
    T = s.config.scenario.n_ticks
    assert s.ticks == T == 30
    for name in ("Measurement", "Estimate", "Control", "Certificate"):
        assert s.missing[name] == 0, name
        assert s.duplicated[name] == 0, name
    assert s.certificates == 3 * T and s.certificates_ok == 3 * T
    assert s.deadline_misses == 0 and s.bound_violations == 0
    assert_matches_reference(out)
    check_applied_inputs(out, s)

    # The official reader opens it; the JSON view topics decode as JSON; raw ones are msgpack.
    encodings: dict[str, str] = {}
    n_json = 0
    with open(out, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            encodings[channel.topic] = channel.message_encoding
            if channel.message_encoding == "json":
                json.loads(message.data)
                n_json += 1
            assert schema is None or schema.encoding == "jsonschema"
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert n_json > 0
    assert "/plant/truth" in encodings and "/link/0/estimate" in encodings  # stable view topics: no run id
    assert {e for t, e in encodings.items() if not t.startswith("/")} == {"msgpack"}
    assert {"rdlmpc.config", "rdlmpc.model", "rdlmpc.versions"} <= set(meta)
    check_model_metadata(out, meta["rdlmpc.model"], s)

    # Replay reproduces the summary.
    r = rdlmpc("replay", str(out))
    assert format_summary(s) in r.stdout

    # --republish puts every raw sample back on Zenoh, on its recorded key.
    raw_total = sum(v for k, v in s.counts.items() if not k.startswith("/"))
    got: list[str] = []
    with EmbeddedRouter() as router, zenoh.open(client_config([router.endpoint])) as session:
        sub = session.declare_subscriber(f"rdlmpc/{s.run}/v1/**", lambda smp: got.append(str(smp.key_expr)))
        r = rdlmpc("replay", str(out), "--republish", "--speed", "0", "--connect", router.endpoint)
        deadline = time.monotonic() + 10
        while len(got) < raw_total and time.monotonic() < deadline:
            time.sleep(0.05)  # delivery is asynchronous; bounded wait for the last samples
        sub.undeclare()
    assert f"republished {raw_total} samples" in r.stdout
    assert len(got) == raw_total


@pytest.mark.timeout(240)
def test_cooperative_iterations_over_zenoh_equal_the_reference(tmp_path: Path) -> None:
    """``rd_lmpc.iterations = 2``, lockstep, 1 s: each agent sends one Plan per tick (iteration 0, with its
    terminal weight), none missed, and the processes reproduce the reference loop's iterations (bound 1e-9,
    the issue's; in practice 0: the same float64 operations on bit-identical inputs)."""
    from _fault_helpers import stopped_counters

    from rdlmpc.protocol.configref import to_toml
    from rdlmpc.protocol.mcapread import read_run
    from rdlmpc.protocol.messages import Plan

    cfg_path = tmp_path / "iterations.toml"
    cfg_path.write_text(to_toml(preset("paper").replace(rd_lmpc={"iterations": 2}, run={"duration": 1.0})))
    out = tmp_path / "iterations.mcap"
    rdlmpc("run", "--config", str(cfg_path), "--out", str(out), "--quiet")
    s = summarise(str(out))
    assert s.ticks == 10 and s.certificates == 30 and s.certificates_ok == 30 and s.deadline_misses == 0
    plans = [m for _, _, m in read_run(str(out)).of_type(Plan)]
    assert sorted((m.link, m.k, m.iteration) for m in plans) == [(i, k, 0) for i in range(3) for k in range(10)]
    assert all(m.plan.shape == (20, 2) and np.all(np.isfinite(m.terminal_weight)) for m in plans)
    counters = stopped_counters(out)
    assert all(c.get("iteration_missed", 0) == 0 for c in counters.values()), counters
    assert_matches_reference(out)


@pytest.mark.timeout(240)
def test_fast_preset_reuses_the_warm_up_certificate_and_equals_the_reference(tmp_path: Path) -> None:
    """``--preset fast`` (lmi_reuse + lmi_headroom): the processes reproduce the reference loop bit
    for bit, every certificate re-checks offline, and no agent solves eq. 20 during the run (its
    warm-up solution, made with headroom, certifies every step of this case): each agent sends its
    Certificate once, at tick 0, and every Control names it."""
    out = tmp_path / "fast.mcap"
    rdlmpc("run", "--preset", "fast", "--duration", "3", "--seed", "4", "--out", str(out), "--quiet")
    s = summarise(str(out))
    assert s.ticks == 30 and s.certificates == 90 and s.certificates_ok == 90
    assert s.certificates_issued == 3 and s.certificates_refused == 0
    assert_matches_reference(out)
    statuses: dict[tuple[str, int], int] = {}
    with open(out, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "json" and channel.topic.endswith("/control"):
                view = json.loads(message.data)
                key = (view["status"], view["certificate"])
                statuses[key] = statuses.get(key, 0) + 1
    assert statuses == {("reused", 0): 90}, statuses


@pytest.mark.timeout(240)
def test_central_mpc_runs_through_the_same_protocol(tmp_path: Path) -> None:
    out = tmp_path / "c.mcap"
    rdlmpc("run", "--method", "c-mpc", "--duration", "1.5", "--out", str(out), "--quiet")
    s = summarise(str(out))
    assert s.ticks == 15 and s.missing["Control"] == 0 and s.missing["Certificate"] == 0
    # KBM certificates re-checked offline from the recorded gains and the 2^N vertex matrices.
    assert s.certificates == 15 and s.certificates_ok == 15 and s.certificates_unchecked == 0
    assert_matches_reference(out)


@pytest.mark.timeout(240)
def test_realtime_n3_ten_seconds_keeps_every_link_under_control(tmp_path: Path) -> None:
    """Real time, 10 s. On a quiet machine no input misses its deadline (docs/performance.md); a
    loaded one may delay a few past 100 ms, which is timing, not behaviour, so it is not asserted.
    What is: every tick is recorded, every missed input was replaced by the link's late input or
    its plan (never zeroed), and the closed loop costs about what the same seed costs in lockstep
    (the reference loop): within 3x, a bound that inputs applied some samples late or from a plan
    stay inside (an overloaded N = 32 run, nearly every input late, cost 3.4x: docs/performance.md,
    so a 3-link run is far inside) and a link left uncontrolled does not (the chain is open-loop
    unstable: such runs cost 1e10 and more)."""
    out = tmp_path / "rt.mcap"
    p = rdlmpc("run", "--mode", "realtime", "--duration", "10", "--out", str(out), "--quiet", check=False)
    # a late or planned input is applied uncertified: then the run says so, exit 4 (docs/reliability.md)
    assert p.returncode in (0, 4), p.returncode
    s = summarise(str(out))
    assert (p.returncode == 4) == (s.inputs_certified < s.inputs_applied)
    print(f"deadline misses {s.deadline_misses}, replaced by {s.missed_inputs}")
    assert s.ticks == 100
    assert s.bound_violations == 0
    assert s.missed_inputs["zeroed"] == 0
    cfg = preset("paper").replace(run={"duration": 10.0})
    lockstep = simulate(cfg.scenario, cfg.run.method, cfg.method_params).cost()
    assert s.cost <= 3.0 * lockstep, (s.cost, lockstep)
    # informational (the recorder's clock, itself delayed under load): one per tick with any input recorded for
    # it; a loaded machine can leave a tick with every agent coasting, so fewer than 100
    assert 0 < len(s.input_latency) <= s.ticks and all(v > 0 for v in s.input_latency)


@pytest.mark.timeout(300)
def test_n16_run_completes_and_records_everything(tmp_path: Path) -> None:
    """18 processes on 2 cores: the run matches the reference, and the recorder, short of CPU,
    still has every message the nodes say they published (its queue, not the router's, absorbs
    the backlog)."""
    out = tmp_path / "n16.mcap"
    # The 16-link chain from a config file: `--agents 16` (RunConfig.with_agents) is the same config
    # but fails on a chain (ChainSpec has no with_count; test_config.py's xfails track it).
    conf = tmp_path / "n16.toml"
    conf.write_text("[chain]\nn_links = 16\n")  # every other value the paper preset's (the defaults)
    rdlmpc("run", "--config", str(conf), "--duration", "2", "--out", str(out), "--quiet", timeout=280)
    s = summarise(str(out))
    assert s.config.n_agents == 16 and s.ticks == 20 and s.missing["Control"] == 0
    assert len(s.nodes_reporting) == 16 + 2 and sum(s.published.values()) > 16 * 20 * 4
    assert s.lost_messages == 0
    # every type as published; RunEvent may have more: the launcher's own (e.g. a peer it saw
    # stall on the loaded machine) are recorded but in no node's count
    assert {t: n for t, n in s.published.items() if t != "RunEvent"} == {
        t: n for t, n in s.recorded.items() if t != "RunEvent"
    }
    assert s.recorded.get("RunEvent", 0) >= s.published.get("RunEvent", 0)
    assert_matches_reference(out)


@pytest.mark.timeout(240)
def test_nodes_started_by_hand_against_a_router(tmp_path: Path) -> None:
    """`rdlmpc router`, then recorder, agents and plant each started alone: same run, same result."""
    cfg = preset("paper").replace(run={"duration": 2.0, "seed": 7})
    conf = tmp_path / "config.json"
    conf.write_text(json.dumps(cfg.to_dict()))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run = f"hand{os.getpid()}"
    out = tmp_path / "hand.mcap"
    procs: dict[str, subprocess.Popen] = {}

    def start(name: str, *args: str) -> None:
        log = open(tmp_path / f"{name}.log", "w")
        procs[name] = subprocess.Popen(
            [sys.executable, "-m", "rdlmpc.launch.cli", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
        )

    try:
        start("router", "router", "--port", str(port))
        common = ["--config", str(conf), "--run", run, "--connect", endpoint]
        start("recorder", "record", *common, "--out", str(out))
        for i in range(3):
            start(f"agent-{i}", "agent", *common, "--link", str(i))
        start("plant", "plant", *common)  # waits for every node's liveliness token
        assert procs["plant"].wait(timeout=200) == 0
        for name in ("recorder", "agent-0", "agent-1", "agent-2"):
            assert procs[name].wait(timeout=30) == 0, name
    finally:
        for name, p in procs.items():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for name, p in procs.items():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in sorted(tmp_path.glob("*.log")):
            print(f"--- {f.name}\n{f.read_text()[-3000:]}")
    s = summarise(str(out))
    assert s.ticks == 20 and s.missing["Estimate"] == 0
    assert_matches_reference(out)


def _recorded_ticks(out: Path) -> int:
    """Ticks with an applied input (``PlantStats``, what the summary's ``ticks`` counts) in the complete chunks of
    a recording being written (0 before its first chunk). Not the truths: tick 0's is out before any input."""
    try:
        return sum(isinstance(m, PlantStats) for _, _, m in read_run(str(out)).messages)
    except (OSError, ProtocolError):  # not there yet, or not even its magic yet
        return 0


@pytest.mark.timeout(120)
def test_sigint_stops_everything_and_keeps_the_recording(tmp_path: Path) -> None:
    out = tmp_path / "int.mcap"
    p = subprocess.Popen(
        [sys.executable, "-m", "rdlmpc.launch.cli", "run", "--duration", "600", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
    )
    try:
        # Wait until ticks are in the file (the recorder flushes a chunk at least once a second); the
        # file's size says nothing: its header, schemas and metadata come before any tick.
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and _recorded_ticks(out) == 0:
            time.sleep(0.2)
        assert p.poll() is None
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    print(stdout, stderr[-5000:])
    assert p.returncode == 128 + signal.SIGINT  # the shell's convention for a run stopped by Ctrl-C
    assert "interrupted" in stderr
    s = summarise(str(out))
    assert not s.truncated  # finished cleanly: summary and index written
    assert 0 < s.ticks < 6000
    # No node of that run is left: every child was reaped by the launcher.
    leftover = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout.split()
    assert leftover == []


@pytest.mark.timeout(60)
def test_bad_cli_input_is_one_clear_line_and_starts_nothing(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[chain]\nn_links = 1\n")
    p = rdlmpc("run", "--config", str(bad), "--out", str(tmp_path / "x.mcap"), check=False)
    assert p.returncode == 2
    assert p.stderr.strip() == "rdlmpc: error: chain.n_links: a chain needs at least 2 links, got 1"
    assert not (tmp_path / "x.logs").exists()
    bad.write_text("[run]\nspeed = 3\n")
    p = rdlmpc("run", "--config", str(bad), "--out", str(tmp_path / "x.mcap"), check=False)
    assert p.returncode == 2 and "run.speed: unknown key" in p.stderr


@pytest.mark.timeout(240)
def test_compare_writes_table_figures_and_results_from_real_runs(tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    p = rdlmpc(
        "compare",
        "--seeds",
        "1",
        "--duration",
        "0.5",
        "--methods",
        "rd-lmpc",
        "d-mpc",
        "l1",
        "--out",
        str(out),
        "--quiet",
    )
    assert "| RD-LMPC |" in p.stdout and "| D-MPC |" in p.stdout
    text = (out / "results.md").read_text()
    assert "TV(u_0): RD-LMPC" in text
    for f in ("fig2_subsystem0.png", "fig5_rdlmpc_vs_l1.png"):
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Each run is its own MCAP, equal to the reference loop for that method and seed.
    assert_matches_reference(out / "runs" / "d-mpc-seed0.mcap")
    # --reuse reads the recordings instead of running again: same table, no new run directory.
    before = sorted(x.name for x in (out / "runs").iterdir())
    again = rdlmpc(
        "compare",
        "--seeds",
        "1",
        "--duration",
        "0.5",
        "--methods",
        "rd-lmpc",
        "d-mpc",
        "l1",
        "--out",
        str(out),
        "--quiet",
        "--reuse",
    )
    assert sorted(x.name for x in (out / "runs").iterdir()) == before
    assert again.stdout.split("wrote")[0] == p.stdout.split("wrote")[0]
