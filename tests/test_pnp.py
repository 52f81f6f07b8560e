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

from rdlmpc.agents import reference
from rdlmpc.agents.lapack import sqrtm_psd
from rdlmpc.agents.lmi import lmi_blocks
from rdlmpc.agents.reference import simulate
from rdlmpc.agents.replug import Verdict, decide, request
from rdlmpc.launch.recording import load
from rdlmpc.launch.replay import summarise
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.plant import SystemPlant
from rdlmpc.plant.topology import JOIN, LEAVE, Change, affected, after, in_force, initial, neighbours
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol.config import from_dict, preset
from rdlmpc.protocol.keys import plant_key, request_key
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.messages import RunEvent
from rdlmpc.protocol.plugplay import TopologyApplied, TopologyDecision, TopologyRequest
from rdlmpc.protocol.security import RunSecurity, client_extra
from rdlmpc.protocol.zenohcfg import client_config, free_port, wait_matching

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
@pytest.mark.parametrize("events, absent, message", [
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
    ([{"at": 0.3, "leave": "link0"}, {"at": 0.4, "leave": "link1"}], (2,), "it is the last agent present"),
])
def test_a_bad_event_is_one_line_naming_it(events, absent, message) -> None:
    with pytest.raises(ConfigError) as e:
        chain_config(events, absent)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_what_plug_and_play_does_not_run_with_is_refused_in_one_line() -> None:
    for changes, message in (({"run": {"method": "c-mpc"}}, "needs a distributed method"),
                             ({"run": {"decide_every": 2}}, "runs with run.decide_every = 1"),
                             ({"topology": {"absent": ["v9"]}}, "topology.absent: no agent named 'v9'"),):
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
    blocks = lmi_blocks(vertices, sqrtm_psd(agent.M), sqrtm_psd(agent.R), Q, Y, np.array(cert.K), cert.gamma,
                        np.array(cert.x_hat), cert.alpha, cert.alpha * cert.beta, cert.beta, agent.u_max ** 2,
                        np.array(cert.error_shape), cert.containment_multiplier)
    return min(float(np.linalg.eigvalsh(b).min()) / max(1.0, float(np.abs(b).max())) for b in blocks)


def test_an_accepted_join_is_certified_by_eigenvalues_with_the_new_neighbours() -> None:
    cfg = chain_config(JOIN_LEAVE)
    system, Ts = cfg.system_spec, cfg.run.Ts
    t0 = initial(system)
    x = system.x0_vector()
    d = request(cfg.run.method, system, t0, cfg.event[0].change, 3, x, Ts, cfg.noise, cfg.method_params,
                reference.SHARED_PROBLEMS)
    assert d.accepted and d.affected == (1, 2) and "'link1', 'link2'" in d.reason
    new = discretise(in_force(system, d.topology), Ts)
    old = discretise(in_force(system, t0), Ts)
    for i, v in zip(d.affected, d.verdicts):
        assert v.certified and v.certificate is not None
        assert np.array(v.certificate.K).shape[1] == new.vertices[i][0].D.shape[1]  # K for the new neighbours
        assert _eq20_min_eig(v.certificate, new.vertices[i], system.agents[i]) >= -EIG_TOL
    # link1's solution is about the new coupling: its K has link2's columns, which the old model lacks
    assert new.vertices[1][0].D.shape[1] == 4 and old.vertices[1][0].D.shape[1] == 2


def test_a_join_whose_coupling_a_neighbour_cannot_certify_is_refused_naming_it() -> None:
    cfg = chain_config(JOIN_LEAVE[:1], coupling=30.0)  # link2's coupling into link1 thirty times the chain's
    system = cfg.system_spec
    d = request(cfg.run.method, system, initial(system), cfg.event[0].change, 3, system.x0_vector(), cfg.run.Ts,
                cfg.noise, cfg.method_params, reference.SHARED_PROBLEMS)
    assert not d.accepted and d.topology == initial(system)
    assert d.reason.startswith("agent 'link1' cannot certify: eq. 20 has no certified solution with the new "
                               "neighbours") and "\n" not in d.reason
    v = d.verdicts[0]
    assert v.agent == "link1" and not v.certified
    new = discretise(in_force(system, after(system, initial(system), cfg.event[0].change)), cfg.run.Ts)
    # what the solve returned fails the eigenvalue check (or there is nothing finite to check)
    c = v.certificate
    if c is not None and np.all(np.isfinite(np.array(c.Q))) and np.isfinite(c.gamma):
        assert _eq20_min_eig(c, new.vertices[1], system.agents[1]) < -EIG_TOL


def test_the_decision_rule() -> None:
    ch = Change(JOIN, "b")
    ok, bad = Verdict("a", True, ""), Verdict("c", False, "eq. 20 infeasible")
    assert decide(ch, 4, None, (0, 2), (ok, ok)).accepted
    d = decide(ch, 4, None, (0, 2), (ok, bad))
    assert not d.accepted and d.reason == "agent 'c' cannot certify: eq. 20 infeasible"
    assert d.line() == "join of 'b' at tick 4: refused: agent 'c' cannot certify: eq. 20 infeasible"
    assert not decide(ch, 4, "join of 'b': the agent is present already").accepted
    assert not decide(ch, 4, None, (0, 2), (ok,)).accepted  # an affected agent that did not redesign


# -- the reference loop across the changes -----------------------------------------------------------
def test_the_reference_loop_across_a_join_and_a_leave_follows_the_derivation() -> None:
    """docs/modelling.md: x(k_s) comes from the old dynamics, the step from k_s from the new ones; the joiner
    is at its x0 at k_s; an absent agent has zero state, no input, no certificate and no cost."""
    cfg = chain_config(JOIN_LEAVE)
    tr = simulate(cfg.scenario, cfg.run.method, cfg.method_params)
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


def test_the_formation_presets_refused_join_leaves_the_run_as_a_run_without_it() -> None:
    """The ``formation`` preset: r3's tow bar would leave r2 with no certified solution, the join is refused
    naming r2, and the run (every state, input and its cost) is bit for bit the run without the request."""
    refused = preset("formation").replace(run={"duration": 2.5})
    without = replace(refused, event=())
    a = simulate(refused.scenario, refused.run.method, refused.method_params)
    b = simulate(without.scenario, without.run.method, without.method_params)
    assert [d.accepted for d in a.changes] == [False] and a.changes[0].tick == 20
    assert a.changes[0].reason.startswith("agent 'r2' cannot certify: eq. 20 has no certified solution")
    assert a.cost() == b.cost() and np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
    assert a.verdict.ok and not a.x[:, 6:].any()  # r3 never entered


# -- over localhost Zenoh ---------------------------------------------------------------------------------
#: Requests from outside that are bad whenever they come: an unknown agent, a join of one present throughout,
#: an unknown change; and a leave of link2 while it is absent or its join pending (it is asked before tick 3).
BAD_REQUESTS = (("join", "link9"), ("join", "link1"), ("swap", "link1"), ("leave", "link2"))


def _ask_badly(run: str, endpoint: str, sec: RunSecurity) -> int:
    """While the run is at tick 1 or 2, :data:`BAD_REQUESTS` as the launcher, and one good-looking request as
    agent-0 (on its own key, which the ACL lets it use); returns the number of ticks seen by then."""
    def request(kind: str, agent: str) -> bytes:
        return TopologyRequest(run=run, k=0, kind=kind, agent=agent, x0=np.zeros(0), source="launcher").encode()

    ticks: list[int] = []
    as_agent = client_config([endpoint], connect_timeout=60.0, extra=client_extra(*sec.credentials("agent-0")))
    as_launcher = client_config([endpoint], connect_timeout=60.0, extra=client_extra(*sec.credentials("launcher")))
    with zenoh.open(as_agent) as a, zenoh.open(as_launcher) as b:
        sub = a.declare_subscriber(plant_key(run, "stats"), lambda _smp: ticks.append(len(ticks)))
        forged = a.declare_publisher(request_key(run, "agent-0"))
        pub = b.declare_publisher(request_key(run, "launcher"))
        wait_matching(forged, 60.0)
        wait_matching(pub, 60.0)
        wait_until(lambda: len(ticks) >= 1, 120, "tick 1")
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
    res, seen = launch_beside(lambda: _ask_badly(run, f"tcp/127.0.0.1:{port}", sec), cfg, out, join_timeout=120,
                              run=run, security=sec, port=port)
    assert res.completed, res.reason
    assert seen < 3, "the bad requests must come before link2's join"
    s = summarise(str(out))
    assert s.ticks == 10 and s.deadline_misses == 0 and all(v == 0 for v in s.missing.values()), s.missing
    present = 3 * 2 + 3 * 3 + 4 * 2  # link-ticks: 0-2 two agents, 3-5 three, 6-9 two
    assert s.certificates == s.certificates_ok == s.inputs_applied == s.inputs_certified == present
    text = "\n".join(s.topology_lines)
    assert "topology: tick 3: applied: every affected agent certified ('link1', 'link2')" in text
    assert "topology: tick 6: applied: every affected agent certified ('link1')" in text
    log = read_run(str(out))
    assert [(m.k, m.kind, m.agent) for _, _, m in log.of_type(TopologyApplied)] == [(3, "join", "link2"),
                                                                                    (6, "leave", "link0"),]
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
    assert not any(v for n, c in counters.items() for k, v in c.items()
                   if (k.startswith("rejected") and n != "plant") or k == "topology_mismatch"), counters
    rec = load(str(out))  # every tick, an absent agent's measurement NaN
    assert rec.x.shape == (11, 6) and np.isnan(rec.y[:3, 2]).all() and np.isfinite(rec.y[3:6]).all()
    assert_matches_reference(out, tol=0.0)
