"""Cooperative plan iterations (``rd_lmpc.iterations``), pure maths: no network.

* On two coupled agents (each one's neighbourhood is the whole system) the iterates converge to
  the centralized optimum of the horizon problem, solved here independently on the stacked model.
* Every iterate is feasible and its first input certified by the exact check of (*).
* ``iterations = 1`` is the single plan of before: the reference loop's ``decide`` path.
"""

from __future__ import annotations

import numpy as np
import pytest

from rdlmpc.agents import reference
from rdlmpc.agents.build import link_agent
from rdlmpc.agents.qpproblem import prediction_matrices
from rdlmpc.agents.reference import simulate
from rdlmpc.plant.discrete import discretise
from rdlmpc.protocol.config import preset


def _agents(n_links: int, **rd):
    cfg = preset("paper").replace(chain={"n_links": n_links}, rd_lmpc=rd)
    d = discretise(cfg.system_spec, cfg.run.Ts)
    # the session's problem cache (tests/conftest.py): each structure compiled once per test session
    agents = [
        link_agent("rd-lmpc", d, i, cfg.noise, cfg.method_params, reference.SHARED_PROBLEMS) for i in range(n_links)
    ]
    return cfg, d, agents


def _first_plans(agents, y):
    out = [a.measure(0, y[i : i + 1]) for i, a in enumerate(agents)]
    return [a.propose({j: out[j] for j in a.neighbours}) for a in agents]


def _iterate(agents, q):
    sent = [a.outgoing_iterate(q - 1) for a in agents]
    return [a.iterate(q, {j: sent[j] for j in a.neighbours}) for a in agents]


def _central(d, decisions, H, u_max):
    """The horizon problem on the stacked nominal model: min sum_a (sum_{n<H} x'Mx + u'Ru) + x_H'P_a x_H, |u| <= u_max,
    every agent's P_a its certificate's (no terminal set, S = 0, uncertified first input: what the iterates solve)."""
    import cvxpy as cp

    N = len(decisions)
    n = d.nominal[0].A.shape[0]
    A = np.zeros((n * N, n * N))
    B = np.zeros((n * N, N))
    for a in range(N):
        m = d.nominal[a]
        A[n * a : n * a + n, n * a : n * a + n] = m.A
        B[n * a : n * a + n, a] = m.B[:, 0]
        for b_idx, b in enumerate(m.neighbours):
            A[n * a : n * a + n, n * b : n * b + n] += m.D_block(b_idx)
    Phi, Gam, _ = prediction_matrices(A, B, H)
    x0 = np.concatenate([c.certificate.x_hat for c in decisions])
    W = np.eye(n * N * H)
    last = (H - 1) * n * N
    for a, c in enumerate(decisions):
        W[last + n * a : last + n * a + n, last + n * a : last + n * a + n] = c.certificate.P
    Hs = Gam.T @ W @ Gam + np.eye(H * N)
    f = Gam.T @ W @ Phi @ x0

    def cost(U):  # U time-major (H N,)
        X = Phi @ x0 + Gam @ U
        return float(X @ W @ X + U @ U)

    U = cp.Variable(H * N)
    cp.Problem(cp.Minimize(cp.quad_form(U, cp.psd_wrap(0.5 * (Hs + Hs.T))) + 2 * f @ U), [cp.abs(U) <= u_max]).solve(
        solver="CLARABEL"
    )
    return cost, U.value


@pytest.mark.timeout(120)
def test_iterates_converge_to_the_centralized_horizon_optimum_on_two_agents() -> None:
    """Two coupled links, tick 0 (each holds the other at its estimate in the first plan). Relative gap of
    the horizon cost to the centralized optimum: 4.9 at iterate 0, 3.5e-5 at 20, 7e-9 at 40 (measured). The
    bound 1e-6 at 40 leaves two decades over Clarabel's accuracy on the reference (1e-8 relative)."""
    cfg, d, agents = _agents(2, iterations=50, certify_input="off", terminal_set=False, S=0.0)
    H = cfg.rd_lmpc.horizon
    first = _first_plans(agents, np.array([0.1, 0.1]))
    cost, U_c = _central(d, first, H, 4.0)
    J_c = cost(U_c)

    def stacked():
        return np.stack([a.controller._tick.U[:, 0] for a in agents], axis=1).ravel()

    gaps = [cost(stacked()) / J_c - 1.0]
    for q in range(1, 41):
        _iterate(agents, q)
        gaps.append(cost(stacked()) / J_c - 1.0)
    assert gaps[0] > 1.0  # the first plan is far from it: there is something to converge
    assert gaps[40] <= 1e-6, gaps[::5]
    assert gaps[40] < gaps[20] < gaps[5]
    assert np.abs(stacked() - U_c).max() <= 1e-3 * 4.0  # inputs within 0.1 % of the bound (measured 1.5e-5)
    assert [a.iterations_moved for a in agents] == [40, 40]


@pytest.mark.timeout(180)
def test_every_iterate_is_feasible_and_its_first_input_certified() -> None:
    """The paper's three links with the certified first input (constraint form): at each of 10 ticks and each
    of 4 iterates, every agent's input plan is within |u| <= u_max, the applied input is the plan's first, and
    (*) holds at it for every vertex and every ||z||^2 <= beta by the exact check (margin >= 0)."""
    cfg, d, agents = _agents(3, iterations=5)
    u_max = np.array(cfg.system_spec.agents[0].u_max)
    from rdlmpc.plant.plant import SystemPlant

    sc = cfg.scenario
    plant = SystemPlant(sc.system, sc.Ts, sc.uncertainty, sc.noise, 10, sc.seed)
    moved = 0
    for k in range(10):
        y = plant.measure()
        out = [a.measure(k, y[i : i + 1]) for i, a in enumerate(agents)]
        ds = [a.propose({j: out[j] for j in a.neighbours}) for a in agents]
        for q in range(1, 5):
            ds = _iterate(agents, q)
            for a, dec in zip(agents, ds):
                U = a.controller._tick.U
                assert np.all(np.abs(U) <= u_max + 1e-12)
                assert np.array_equal(dec.u, np.clip(U[0], -u_max, u_max))
                c = dec.certificate
                assert c.margin >= 0.0 and c.margin == a.controller.margin(a.controller._tick.use, c.x_hat, dec.u)
        moved += sum(a.iterations_moved for a in agents)
        plant.apply(np.concatenate([a.commit().u for a in agents]))
    assert moved > 0  # the iterates did move (not just the first plan kept)


@pytest.mark.timeout(180)
def test_one_iteration_is_the_single_plan_of_before(monkeypatch: pytest.MonkeyPatch) -> None:
    """``iterations = 1``: the reference loop calls ``decide`` (propose then commit, no iterate) and the run is
    the same, bit for bit, as with ``iterations = 2`` on a controller whose iterates are never accepted
    (exactly 0 difference: the same float64 operations)."""
    cfg = preset("paper").replace(run={"duration": 1.0})
    one = simulate(cfg.scenario, "rd-lmpc", cfg.method_params)
    two = simulate(cfg.scenario, "rd-lmpc", cfg.replace(rd_lmpc={"iterations": 2}).method_params)
    assert not np.array_equal(one.u, two.u)  # an iterate changes the input: the comparison can fail

    from rdlmpc.agents import rdlmpc as R

    # every iterate rejected (as on a missed deadline): the applied input must be the first plan's
    monkeypatch.setattr(R.RDLMPCController, "iterate", lambda self, obs, plans, P: (self._tick.decision, False))
    kept = simulate(cfg.scenario, "rd-lmpc", cfg.replace(rd_lmpc={"iterations": 2}).method_params)
    assert np.array_equal(one.x, kept.x) and np.array_equal(one.u, kept.u)


class _Wire:
    """What the node's tick functions need of a transport: what they publish and count, kept."""

    def __init__(self) -> None:
        self.sent: list = []
        self.counts: dict[str, int] = {}

    def publish(self, msg) -> None:
        self.sent.append(msg)

    def count(self, name: str, n: int = 1) -> None:
        self.counts[name] = self.counts.get(name, 0) + n

    def reject(self, field: str, why: str, key: str = "") -> None:
        self.count(f"rejected.{field}")

    def event(self, *a, **kw) -> None:
        pass


@pytest.mark.timeout(180)
def test_a_node_goes_on_at_once_when_its_neighbours_plans_are_already_in() -> None:
    """p = 3, agent 1: its neighbours were faster, so their estimates and their plans of iterates 0 and 1 are
    all filed before agent 1 steps. One ``_advance`` call must finish the tick (first plan, two iterates,
    input out), with the deadlines infinite: no message would come to wake the loop (the neighbours are
    waiting for agent 1's plans), so a node that stopped after publishing an iterate stalled until the
    deadline (measured before the fix: 1 s ticks in lockstep, no miss counted). The input equals the
    reference loop's order of the same calls (exactly: the same float64 operations)."""
    from rdlmpc.agents.node import _advance
    from rdlmpc.agents.tickstate import TickState
    from rdlmpc.protocol.messages import Measurement

    agent = _agents(3, iterations=3)[2][1]  # stepped by the node's functions
    ref = _agents(3, iterations=3)[2]  # the reference loop's order of the same calls
    y = np.array([0.1, 0.1, 0.1])
    out = [r.measure(0, y[i : i + 1]) for i, r in enumerate(ref)]
    for r in ref:
        r.propose({j: out[j] for j in r.neighbours})
    sent0 = [r.outgoing_iterate(0) for r in ref]
    for r in ref:
        r.iterate(1, {j: sent0[j] for j in r.neighbours})
    sent1 = [r.outgoing_iterate(1) for r in ref]
    for r in ref:
        r.iterate(2, {j: sent1[j] for j in r.neighbours})
    expected = ref[1].commit()

    st = TickState(next_k=0, n_ticks=10)
    st.measurements[0] = Measurement(run="r", k=0, link=1, y=y[1:2], t=0.0)
    st.estimates[0] = {0: out[0], 2: out[2]}
    st.plans[(0, 0)] = {j: sent0[j] for j in (0, 2)}
    st.plans[(0, 1)] = {j: sent1[j] for j in (0, 2)}
    wire = _Wire()
    assert _advance(st, agent, wire, "r", 1, float("inf"), iterations=3, iteration_deadline=float("inf"))
    kinds = [type(m).__name__ for m in wire.sent]
    assert kinds == ["Estimate", "Plan", "Plan", "Control", "Certificate"], kinds
    assert [m.iteration for m in wire.sent if type(m).__name__ == "Plan"] == [0, 1]
    assert st.next_k == 1 and wire.counts == {}
    assert np.array_equal(wire.sent[3].u, expected.u)


@pytest.mark.timeout(120)
def test_a_real_time_node_gives_its_controller_the_ticks_solve_budget_and_a_lockstep_one_none() -> None:
    """The node's wiring of ``solve_budget`` (``TickState.solve_budget`` into ``LocalObservation``): a real-time tick
    whose measurement arrived 0.8 of a period ago has none left (0.0: eq. 20's grid stops after its first solve; the
    period is 1000 s so that the tick is not yet too late whatever the machine's load); tick 0, which the plant
    waits for, and a lockstep tick have no limit (None). No clock is read but the node's own."""
    import time as _time

    from rdlmpc.agents.node import _advance
    from rdlmpc.agents.tickstate import TickState
    from rdlmpc.protocol.messages import Measurement

    def budget_seen(k: int, period: float | None) -> float | None:
        agents = _agents(3)[2]
        out = [a.measure(k, np.array([0.1])) for a in agents]
        seen = []
        ctrl = agents[1].controller
        step = ctrl.step
        ctrl.step = lambda obs: seen.append(obs.solve_budget) or step(obs)
        st = TickState(next_k=k, n_ticks=10, period=period)
        st.measurements[k] = Measurement(run="r", k=k, link=1, y=np.array([0.1]), t=0.0)
        st.arrived[k] = _time.monotonic() - 0.8 * (period or 0.0)
        st.estimates[k] = {0: out[0], 2: out[2]}
        assert _advance(st, agents[1], _Wire(), "r", 1, float("inf"))
        return seen[0]

    assert budget_seen(1, 1000.0) == 0.0
    assert budget_seen(0, 1000.0) is None
    assert budget_seen(1, None) is None


@pytest.mark.timeout(120)
def test_a_real_time_tick_too_late_when_its_turn_comes_is_coasted_without_the_controller() -> None:
    """``_advance``: the neighbours' estimates are in, but a period has passed since ``y(k)`` arrived
    (``TickState.too_late``), so an input finished now would miss the plant's deadline. The agent coasts (the
    filter's update with the input the plant applies from its last plan, counted ``coasted``), its controller
    is not run and no Control goes out; the tick is over. The filter ends where ``LinkAgent.coast`` of the same
    arguments leaves a copy of the agent (exactly: the same calls). In lockstep the same tick steps."""
    import time as _time

    from rdlmpc.agents.node import _advance
    from rdlmpc.agents.tickstate import TickState
    from rdlmpc.protocol.messages import Measurement

    def first_tick(agents):
        y0 = np.array([0.1, 0.1, 0.1])
        out0 = [a.measure(0, y0[i : i + 1]) for i, a in enumerate(agents)]
        for a in agents:
            a.decide({j: out0[j] for j in a.neighbours})
        return {j: agents[j].measure(1, np.array([0.09])) for j in (0, 2)}

    def advanced(period: float | None):
        agents = _agents(3)[2]
        heard = first_tick(agents)
        steps = []
        step = agents[1].controller.step
        agents[1].controller.step = lambda obs: steps.append(obs) or step(obs)
        st = TickState(next_k=1, n_ticks=10, period=period)
        st.measurements[1] = Measurement(run="r", k=1, link=1, y=np.array([0.09]), t=0.1)
        st.arrived[1] = _time.monotonic() - 3600.0  # an hour ago: late whatever the machine's load
        st.estimates[1] = heard
        wire = _Wire()
        assert _advance(st, agents[1], wire, "r", 1, float("inf"))
        return agents[1], steps, wire, st

    agent, steps, wire, st = advanced(0.1)
    assert steps == [] and wire.counts == {"coasted": 1} and st.next_k == 2
    assert [type(m).__name__ for m in wire.sent] == ["Estimate"]
    twins = _agents(3)[2]  # the same calls by hand: the filter must end on the same bits
    heard = first_tick(twins)
    twins[1].measure(1, np.array([0.09]))
    twins[1].coast(heard)
    assert np.array_equal(agent.dkf.x_prior, twins[1].dkf.x_prior)
    assert np.array_equal(agent.dkf.sigma, twins[1].dkf.sigma)
    _, steps, wire, _ = advanced(None)
    assert len(steps) == 1 and "Control" in [type(m).__name__ for m in wire.sent] and wire.counts == {}
