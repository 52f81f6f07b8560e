"""Plug and play without Zenoh: the description, the topology in force, the redesign (checked by the LMI's
eigenvalues at the returned values), the decision rule, and the reference loop across a change against the
derivation of docs/modelling.md, "Across a change of the topology".

The systems are the paper's chain with one link absent at the start: every agent then has a shape (states,
inputs, neighbours) the chain's own agents have, so the compiled problems are the session's (conftest).
"""

from __future__ import annotations

import sys
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zenoh

from rdlmpc.agents.lapack import sqrtm_psd
from rdlmpc.agents.lmi import lmi_blocks
from rdlmpc.agents.reference import simulate
from rdlmpc.agents.replug import ChangePlan, Verdict, decide
from rdlmpc.launch.recording import load
from rdlmpc.launch.replay import summarise
from rdlmpc.launch.replug_socket import ask_launcher, socket_path
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.plant import SystemPlant
from rdlmpc.plant.topology import JOIN, LEAVE, Change, Topology, affected, after, in_force, initial, neighbours
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol.config import from_dict, preset
from rdlmpc.protocol.keys import alive_all, plant_key, request_key
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.messages import RunEvent
from rdlmpc.protocol.nodes import PLANT
from rdlmpc.protocol.plugplay import TopologyApplied, TopologyDecision, TopologyRequest
from rdlmpc.protocol.security import RunSecurity, client_extra
from rdlmpc.protocol.zenohcfg import LivelinessWatcher, client_config, free_port, wait_matching

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import assert_matches_reference, launch_beside, stopped_counters, wait_until  # noqa: E402

#: The eigenvalue check's tolerance relative to a block's largest entry: the controller's own acceptance
#: (``rd_lmpc.lmi_tol``'s default order, agents/lmi.py ``certified``), for a solution the solver returns
#: to its own tolerance.
EIG_TOL = 1e-7


def chain_config(events: list[dict], absent: tuple[int, ...] = (2,), duration: float = 1.0, coupling: float = 1.0):
    """The paper's chain written out, links ``absent`` at the start, link 2's coupling into link 1 scaled by
    ``coupling``, and ``events``."""
    c = preset("paper")
    d = {k: v for k, v in c.to_dict().items() if k != "chain"}
    d.update(c.system_spec.to_dict())
    for i in absent:
        d["agent"][i]["present"] = False
    for cd in d.get("coupling", []):
        if (cd["from"], cd["to"]) == ("link2", "link1"):
            cd["A"] = (np.array(cd["A"]) * coupling).tolist()
    d["run"] = {**d["run"], "duration": duration}
    if events:
        d["event"] = events
    return from_dict(d)


JOIN_LEAVE = [{"at": 0.3, "join": "link2", "x0": [0.05, 0.0]}, {"at": 0.6, "leave": "link0"}]


# -- the description --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "events, absent, message",
    [
        ([{"at": 0.3, "join": "link9"}], (2,), "event[0]: join of 'link9': no agent named 'link9'"),
        ([{"at": 0.3, "join": "link1"}], (2,), "event[0]: join of 'link1': the agent is present already"),
        ([{"at": 0.3, "leave": "link2"}], (2,), "event[0]: leave of 'link2': the agent is not present"),
        ([{"at": 0.3, "join": "link2", "leave": "link0"}], (2,), "event[0]: expected exactly one of join"),
        ([{"at": 0.3}], (2,), "event[0]: expected exactly one of join"),
        ([{"at": 0.3, "join": "link2", "speed": 1}], (2,), "event[0].speed: unknown key"),
        ([{"at": 0.3, "join": "link2", "x0": [1.0]}], (2,), "event[0].x0"),
        ([{"at": 0.3, "leave": "link0", "x0": [1.0, 0.0]}], (2,), "event[0].x0: only a join has an initial state"),
        ([{"at": -1.0, "join": "link2"}], (2,), "event[0].at: expected a time > 0 [s]"),
        ([{"at": 5.0, "join": "link2"}], (2,), "event[0].at: 5.0 s is tick 50, after the run's last tick 9"),
        ([{"at": 0.3, "join": "link2"}, {"at": 0.3, "leave": "link0"}], (2,), "(one change per tick)"),
        ([{"at": 0.3, "leave": "link0"}, {"at": 0.6, "leave": "link1"}], (2,), "it is the last agent present"),
        ([{"at": 0.3, "join": "link2"}, {"at": 0.5, "leave": "link0"}], (2,), "tick 5 is within 3 ticks of event[0]'s"),
    ],
)
def test_a_bad_event_is_one_line_naming_it(events, absent, message) -> None:
    with pytest.raises(ConfigError) as e:
        chain_config(events, absent)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_what_plug_and_play_does_not_run_with_is_refused_in_one_line() -> None:
    for changes, message in (
        ({"run": {"method": "c-mpc"}}, "needs a distributed method"),
        ({"run": {"decide_every": 2}}, "runs with run.decide_every = 1"),
        ({"topology": {"absent": ["v9"]}}, "topology.absent: no agent named 'v9'"),
    ):
        with pytest.raises(ConfigError, match=message) as e:
            preset("platoon_merge").replace(**changes)
        assert "\n" not in str(e.value)
    assert [a.present for a in preset("platoon_merge").system_spec.agents] == [True] * 4 + [False]


def test_present_is_a_boolean_and_round_trips() -> None:
    d = chain_config([], absent=()).to_dict()
    d["agent"][0]["present"] = "no"
    with pytest.raises(ConfigError, match=r"present: expected true or false, got 'no'"):
        from_dict(d)
    cfg = chain_config(JOIN_LEAVE)
    assert from_dict(cfg.to_dict()).to_dict() == cfg.to_dict()
    assert [a.present for a in cfg.system_spec.agents] == [True, True, False]
    assert [e.tick(cfg.run.Ts) for e in cfg.event] == [3, 6]  # 0.3 / 0.1 is 2.9999...: tick 3, not 4


# -- the topology ---------------------------------------------------------------------------------
def test_topology_in_force_and_the_agents_a_change_affects() -> None:
    system = chain_config(JOIN_LEAVE).system_spec
    t0 = initial(system)
    pairs = {(system.couplings[e].src, system.couplings[e].dst) for e in t0.couplings}
    assert t0.present == {0, 1} and pairs == {("link0", "link1"), ("link1", "link0")}
    t1 = after(system, t0, Change(JOIN, "link2"))
    assert t1.present == {0, 1, 2} and len(t1.couplings) == 4
    assert affected(system, t0, t1) == (1, 2)  # link1 hears link2 now; link0 hears the same; the joiner
    assert neighbours(system, t1, 1) == {0, 2}
    t2 = after(system, t1, Change(LEAVE, "link0"))
    assert affected(system, t1, t2) == (1,) and neighbours(system, t2, 1) == {2}
    assert in_force(system, t2).neighbours(1) == (2,) and in_force(system, t2).neighbours(0) == ()


# -- the redesign and the decision ----------------------------------------------------------------
def _eq20_min_eig(cert, vertices, agent) -> float:
    """Worst relative smallest eigenvalue of eq. 20's blocks at the certificate's own values, the containment
    block at its recorded x(k|k), E and multiplier, against ``vertices`` (those of the system in force)."""
    Q = np.array(cert.Q)
    Y = np.array(cert.F) @ Q
    blocks = lmi_blocks(
        vertices,
        sqrtm_psd(agent.M),
        sqrtm_psd(agent.R),
        Q,
        Y,
        np.array(cert.K),
        cert.gamma,
        np.array(cert.x_hat),
        cert.alpha,
        cert.alpha * cert.beta,
        cert.beta,
        agent.u_max**2,
        np.array(cert.error_shape),
        cert.containment_multiplier,
    )
    return min(float(np.linalg.eigvalsh(b).min()) / max(1.0, float(np.abs(b).max())) for b in blocks)


@pytest.fixture(scope="module")
def chain_run():
    cfg = chain_config(JOIN_LEAVE)
    return cfg, simulate(cfg.scenario, cfg.run.method, cfg.method_params)


def test_an_accepted_join_is_certified_by_eigenvalues_with_the_new_neighbours(chain_run) -> None:
    """The reports of the join (asked at tick 0, applied at tick 3): link1 and the joiner redesign, link0 (which
    hears link1) checks its cover; each certificate passes eq. 20 by eigenvalues against the new vertices, and
    each cover holds (docs/modelling.md, "The decision")."""
    cfg, tr = chain_run
    system, Ts = cfg.system_spec, cfg.run.Ts
    d = tr.changes[0]
    assert d.accepted and d.tick == 3 and d.affected == (1, 2) and d.checked == (0,)
    assert "'link1', 'link2'" in d.reason
    new = discretise(in_force(system, d.topology), Ts)
    old = discretise(in_force(system, initial(system)), Ts)
    by = {v.link: v for v in d.verdicts}
    for i, v in by.items():
        assert v.certified and v.certificate is not None and v.redesigned == (i in d.affected)
        assert np.array(v.certificate.K).shape[1] == new.vertices[i][0].D.shape[1]  # K for the new neighbours
        assert _eq20_min_eig(v.certificate, new.vertices[i], system.agents[i]) >= -EIG_TOL
        assert np.isclose(v.q_lmax, np.linalg.eigvalsh(np.array(v.certificate.Q)).max(), rtol=1e-12)
    assert new.vertices[1][0].D.shape[1] == 4 and old.vertices[1][0].D.shape[1] == 2
    # link0 covers link1's new set, link1 the joiner's and the joiner link1's: beta + lambda_max(Q) <= capacity
    for i, hears in ((0, (1,)), (1, (2,)), (2, (1,))):
        assert by[i].beta + sum(by[j].q_lmax for j in hears) <= by[i].capacity
    # the reports are from link1's own estimate of the asking tick, not the true state
    assert np.array_equal(by[1].certificate.x_hat, tr.certificates[0][1].x_hat)


def _formation(tow: float):
    """The ``formation`` preset to the tick after r3's join (tick 20), its tow bar at ``tow`` N/m."""
    c = preset("formation")
    d = c.to_dict()
    for cd in d["coupling"]:
        if (cd["from"], cd["to"]) == ("r3", "r2"):
            cd["A"] = (np.array(cd["A"]) * tow / 600.0).tolist()
    d["run"] = {**d["run"], "duration": 2.1}
    return from_dict(d)


@pytest.fixture(scope="module")
def formation_without():
    """The formation to tick 21 without r3's request (the tow bar then plays no part)."""
    cfg = replace(_formation(600.0), event=())
    return simulate(cfg.scenario, cfg.run.method, cfg.method_params)


def test_a_join_a_neighbour_cannot_cover_is_refused_naming_it(formation_without) -> None:
    """The tow bar at 20 N/m: r2 certifies with r3 (one tick of eq. 20 at its data holds), but its new certified
    set is 8.8e3 m^2 wide, far beyond any interaction bound r1 certifies at: refused naming r1. Accepted, that
    join diverged (docs/results/pnp.md)."""
    cfg = _formation(20.0)
    tr = simulate(cfg.scenario, cfg.run.method, cfg.method_params)
    d = tr.changes[0]
    assert not d.accepted and d.tick == 20
    assert (
        d.reason.startswith("agent 'r1' cannot cover the new certified set of 'r2': it needs an interaction bound of ")
        and "\n" not in d.reason
    )
    by = {v.agent: v for v in d.verdicts}
    assert by["r2"].certified and by["r1"].beta + by["r2"].q_lmax > by["r1"].capacity
    assert np.array_equal(tr.x, formation_without.x) and np.array_equal(tr.u, formation_without.u)


def test_the_decision_rule() -> None:
    """decide() on hand-made reports: every reporter in and certified, and each covers the redesigned agents it
    hears; else refused naming the first that did not."""
    ch = Change(JOIN, "b")
    plan = ChangePlan(
        ch,
        Topology(frozenset({0}), frozenset()),
        Topology(frozenset({0, 1}), frozenset({0})),
        (1,),
        (0,),
        {0: (1,), 1: ()},
        {0: "a", 1: "b"},
    )
    ok = (
        Verdict("a", True, "", link=0, redesigned=False, beta=1.0, capacity=10.0, q_lmax=2.0),
        Verdict("b", True, "", link=1, beta=1.0, capacity=1.0, q_lmax=3.0),
    )
    assert decide(ch, 4, None, plan, ok).accepted
    wide = (ok[0], replace(ok[1], q_lmax=9.5))
    d = decide(ch, 4, None, plan, wide)
    assert not d.accepted and d.reason.startswith("agent 'a' cannot cover the new certified set of 'b'")
    d = decide(ch, 4, None, plan, (ok[0], replace(ok[1], certified=False, what="eq. 20 infeasible")))
    assert not d.accepted and d.reason == "agent 'b' cannot certify: eq. 20 infeasible"
    assert d.line() == "join of 'b' at tick 4: refused: agent 'b' cannot certify: eq. 20 infeasible"
    assert decide(ch, 4, None, plan, ok[:1]).reason == "agent 'b' did not report by tick 4"
    assert not decide(ch, 4, "join of 'b': the agent is present already").accepted


# -- the reference loop across the changes -----------------------------------------------------------
def test_the_reference_loop_across_a_join_and_a_leave_follows_the_derivation(chain_run) -> None:
    """docs/modelling.md: x(k_s) comes from the old dynamics, the step from k_s from the new ones; the joiner
    is at its x0 at k_s; an absent agent has zero state, no input, no certificate and no cost."""
    cfg, tr = chain_run
    system, Ts = cfg.system_spec, cfg.run.Ts
    assert [d.accepted for d in tr.changes] == [True, True]
    s0, s2 = system.state_slices[0], system.state_slices[2]
    assert tr.present[:3].tolist() == [[True, True, False]] * 3 and tr.present[3:6, 2].all()
    assert not tr.present[6:, 0].any()
    assert np.array_equal(tr.x[3, s2], [0.05, 0.0]) and not tr.x[:3, s2].any() and not tr.x[7:, s0].any()
    assert all(tr.certificates[k][2] is None for k in range(3))
    assert all(tr.certificates[k][i] is not None for k in range(10) for i in range(3) if tr.present[k, i])
    # the plant's step k -> k+1 is the topology in force at k: replayed with the same noise, exactly
    plant = SystemPlant(system, Ts, cfg.uncertainty, cfg.noise, cfg.scenario.n_ticks, cfg.run.seed)
    dist = plant.disturbances
    topo = initial(system)
    for k in range(10):
        if k in (3, 6):
            topo = after(system, topo, cfg.event[(3, 6).index(k)].change)
        Phi, Gam = discretise(in_force(system, topo), Ts).whole_at(dist.weights[k])
        x = Phi @ tr.x[k] + Gam @ tr.u[k] + dist.w[k]
        for i in range(3):
            if i not in topo.present:
                x[system.state_slices[i]] = 0.0
        if k + 1 == 3:  # the joiner enters at its state as it joins; the others from the old dynamics
            x[s2] = [0.05, 0.0]
        if k + 1 == 6:  # the leaver's state is no longer the system's (recorded as zero from its leave on)
            x[s0] = 0.0
        assert np.array_equal(x, tr.x[k + 1]), k
    assert tr.verdict.counts.applied == int(tr.present.sum()) == tr.verdict.counts.certified


def test_the_formation_presets_refused_join_leaves_the_run_as_a_run_without_it(formation_without) -> None:
    """The ``formation`` preset: r3's tow bar would leave r2 with no certified solution, the join is refused
    naming r2, and the run (every state, input and its cost) is bit for bit the run without the request."""
    refused = _formation(600.0)
    a = simulate(refused.scenario, refused.run.method, refused.method_params)
    b = formation_without
    assert [d.accepted for d in a.changes] == [False] and a.changes[0].tick == 20
    assert a.changes[0].reason.startswith("agent 'r2' cannot certify: eq. 20 has no certified solution")
    assert a.cost() == b.cost() and np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
    assert a.verdict.ok and not a.x[:, 6:].any()  # r3 never entered


# -- over localhost Zenoh ---------------------------------------------------------------------------------
#: Requests from outside that are bad at whatever tick the plant takes them: an unknown agent (to join, to leave),
#: a join of one present throughout, an unknown change. Not a leave of link2: absent before tick 3, it is a good
#: request taken at tick 6 or later (CI took these at tick 6 once, and link2 left at tick 9); the refusal of a leave
#: of an absent agent is the pure :func:`~rdlmpc.plant.topology.request_problem`'s, tested above.
BAD_REQUESTS = (("join", "link9"), ("join", "link1"), ("swap", "link1"), ("leave", "link9"))


def _ask_badly(run: str, endpoint: str, sec: RunSecurity) -> int:
    """As soon as the plant is alive (its request subscriber is declared before its token), :data:`BAD_REQUESTS`
    as the launcher, and one good-looking request as agent-0 (on its own key, which the ACL lets it use); returns
    the number of ticks seen by then (0 usually: the plant still waits for the agents; any number is right)."""

    def request(kind: str, agent: str) -> bytes:
        return TopologyRequest(run=run, k=0, kind=kind, agent=agent, x0=np.zeros(0), source="launcher").encode()

    ticks: list[int] = []
    as_agent = client_config([endpoint], connect_timeout=60.0, extra=client_extra(*sec.credentials("agent-0")))
    as_launcher = client_config([endpoint], connect_timeout=60.0, extra=client_extra(*sec.credentials("launcher")))
    with zenoh.open(as_agent) as a, zenoh.open(as_launcher) as b:
        sub = a.declare_subscriber(plant_key(run, "stats"), lambda _smp: ticks.append(len(ticks)))
        with LivelinessWatcher(b, alive_all(run)) as alive:
            alive.wait_for({PLANT}, 120.0)
        forged = a.declare_publisher(request_key(run, "agent-0"))
        pub = b.declare_publisher(request_key(run, "launcher"))
        wait_matching(forged, 60.0)
        wait_matching(pub, 60.0)
        seen = len(ticks)
        forged.put(request("leave", "link1"))  # not the launcher: rejected on receipt
        for kind, agent in BAD_REQUESTS:
            pub.put(request(kind, agent))
        sub.undeclare()
    return seen


@pytest.mark.network
@pytest.mark.timeout(200)
def test_a_lockstep_run_with_a_join_and_a_leave_equals_the_reference_loop(tmp_path) -> None:
    """The chain, link2 joining at tick 3 and link0 leaving at tick 6, one process per agent under the run's
    ACL: the plant's request, decision and applied change recorded (and as run events: foxglove.Log lines),
    each certificate re-checked against the topology in force at its tick, the absent link-ticks neither
    inputs nor missing messages; bad requests from outside (the launcher's, and one on an agent's key) refused
    in one line each and counted; and the trajectory the reference loop's with no tolerance (lockstep is
    deterministic; the same functions decide and rebuild on both sides, and a refused request changes nothing)."""
    cfg = chain_config(JOIN_LEAVE)
    out = tmp_path / "pnp.mcap"
    run, port = "t" + uuid.uuid4().hex[:12], free_port()
    sec = RunSecurity.generate(run, cfg.n_agents, False, tmp_path / "pnp.logs")
    res, seen = launch_beside(
        lambda: _ask_badly(run, f"tcp/127.0.0.1:{port}", sec),
        cfg,
        out,
        join_timeout=120,
        run=run,
        security=sec,
        port=port,
    )
    assert res.completed, res.reason
    print(f"the bad requests sent after {seen} ticks")
    s = summarise(str(out))
    assert s.ticks == 10 and s.deadline_misses == 0 and all(v == 0 for v in s.missing.values()), s.missing
    present = 3 * 2 + 3 * 3 + 4 * 2  # link-ticks: 0-2 two agents, 3-5 three, 6-9 two
    assert s.certificates == s.certificates_ok == s.inputs_applied == s.inputs_certified == present, (
        s.uncertified,
        s.certificates,
        s.certificates_ok,
        s.inputs_applied,
    )
    text = "\n".join(s.topology_lines)
    assert "topology: tick 3: applied: every affected agent certified ('link1', 'link2')" in text
    assert "topology: tick 6: applied: every affected agent certified ('link1')" in text
    log = read_run(str(out))
    assert [(m.k, m.kind, m.agent) for _, _, m in log.of_type(TopologyApplied)] == [
        (3, "join", "link2"),
        (6, "leave", "link0"),
    ]
    refusals = [m for _, _, m in log.of_type(TopologyDecision) if not m.accepted]
    assert [(m.kind, m.agent) for m in refusals] == list(BAD_REQUESTS)
    assert all(m.reason and "\n" not in m.reason and m.source == "launcher" for m in refusals)
    assert "no agent named 'link9'" in refusals[0].reason and "present already" in refusals[1].reason
    said = [e.event for _, _, e in log.of_type(RunEvent) if e.node == "plant"]
    assert said.count("topology_request") == said.count("topology_decision") == said.count("topology_applied") == 2
    assert said.count("topology_refused") == len(BAD_REQUESTS)
    counters = stopped_counters(out)
    assert counters["plant"]["topology_request_refused"] == len(BAD_REQUESTS)
    assert counters["plant"]["rejected.topology_not_launcher"] == 1
    assert not any(
        v
        for n, c in counters.items()
        for k, v in c.items()
        if (k.startswith("rejected") and n != "plant") or k == "topology_mismatch"
    ), counters
    rec = load(str(out))  # every tick, an absent agent's measurement NaN
    assert rec.x.shape == (11, 6) and np.isnan(rec.y[:3, 2]).all() and np.isfinite(rec.y[3:6]).all()
    assert_matches_reference(out, tol=0.0)


def _join_from_outside(run: str, endpoint: str, sec: RunSecurity, out: Path, after_tick: int) -> tuple[dict, int]:
    """Once the plant has done ``after_tick`` ticks, ``rdlmpc join RUN.mcap --agent link0`` (its function: the
    launcher's socket, no credentials); the launcher's answer and the socket's mode."""
    ticks: list[int] = []
    watch = client_config([endpoint], connect_timeout=60.0, extra=client_extra(*sec.credentials("agent-0")))
    with zenoh.open(watch) as a:
        sub = a.declare_subscriber(plant_key(run, "stats"), lambda _smp: ticks.append(len(ticks)))
        wait_until(lambda: len(ticks) >= after_tick, 120, f"tick {after_tick}")
        sub.undeclare()
    mode = socket_path(out).stat().st_mode & 0o777
    return ask_launcher(out, "join", "link0", [0.05, 0.0]), mode


@pytest.mark.network
@pytest.mark.timeout(200)
def test_a_refused_change_and_a_join_from_outside_over_zenoh(tmp_path) -> None:
    """The chain, link0 leaving at tick 3, then link2 asked to join at tick 6 on a coupling into link1 thirty
    times the chain's: refused in one line naming link1, and the run up to the next change is bit for bit the
    run without that join; then ``rdlmpc join RUN.mcap --agent link0`` through the launcher's socket (0600, no
    secret on disk): applied CHANGE_LEAD ticks after it was asked, every applied input certified."""
    cfg = chain_config([{"at": 0.3, "leave": "link0"}, {"at": 0.6, "join": "link2"}], duration=2.0, coupling=30.0)
    out = tmp_path / "pnp2.mcap"
    run, port = "t" + uuid.uuid4().hex[:12], free_port()
    sec = RunSecurity.generate(run, cfg.n_agents, False, tmp_path / "pnp2.logs")
    res, (answer, mode) = launch_beside(
        lambda: _join_from_outside(run, f"tcp/127.0.0.1:{port}", sec, out, 7),
        cfg,
        out,
        join_timeout=120,
        run=run,
        security=sec,
        port=port,
    )
    assert res.completed, res.reason
    assert mode == 0o600 and not socket_path(out).exists()
    log = read_run(str(out))
    refused = [m for _, _, m in log.of_type(TopologyDecision) if not m.accepted]
    assert [(m.k, m.agent) for m in refused] == [(6, "link2")]
    assert (
        refused[0].reason.startswith(
            "agent 'link1' cannot certify: eq. 20 has no certified solution with the new neighbours"
        )
        and "\n" not in refused[0].reason
    )
    applied = [(m.k, m.kind, m.agent) for _, _, m in log.of_type(TopologyApplied)]
    assert answer["accepted"] and applied == [(3, "leave", "link0"), (answer["k"], "join", "link0")]
    s = summarise(str(out))
    assert s.inputs_applied == s.inputs_certified and s.certificates == s.certificates_ok
    # the refused join changed nothing: up to the outside join, the reference loop without it, bit for bit
    without = replace(cfg, event=cfg.event[:1])
    ref = simulate(without.scenario, without.run.method, without.method_params)
    rec, ka = load(str(out)), answer["k"]
    assert np.array_equal(rec.x[:ka], ref.x[:ka]) and np.array_equal(rec.u[:ka], ref.u[:ka])
