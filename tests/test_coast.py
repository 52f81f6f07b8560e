"""An agent that fell behind in real time coasts through a tick (agents/agent.py, ``LinkAgent.coast``):
the filter takes the measurement, predicts with the input the plant applies from the agent's last plan,
and the controller is not run. Pure: no Zenoh. Exact comparisons: coasting calls the same filter
update with the same arguments as a hand-made reference, so the bits must agree."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np

from rdlmpc.agents import reference
from rdlmpc.agents.build import link_agent
from rdlmpc.agents.dkf import NeighbourEstimate
from rdlmpc.plant.discrete import discretise
from rdlmpc.protocol.config import preset


def _chain(n_links: int = 3):
    cfg = preset("fast").replace(chain={"n_links": n_links})
    d = discretise(cfg.system_spec, cfg.run.Ts)
    # the session's problem cache (tests/conftest.py): each structure compiled once per test session
    return cfg, [
        link_agent("rd-lmpc", d, i, cfg.noise, cfg.method_params, reference.SHARED_PROBLEMS) for i in range(n_links)
    ]


def _tick(agents, k, y):
    out = [a.measure(k, y[i : i + 1]) for i, a in enumerate(agents)]
    return out, [a.decide({j: out[j] for j in a.neighbours}) for a in agents]


def test_the_applied_guess_is_the_row_of_the_last_plan_then_what_the_plant_holds() -> None:
    _, agents = _chain()
    y = np.array([0.3, -0.2, 0.1])
    _, decisions = _tick(agents, 0, y)
    a, d = agents[1], decisions[1]
    assert d.u_plan.shape[0] >= 2, "the certified law's plan covers the horizon"
    assert np.array_equal(a.applied_guess(1), d.u_plan[0])  # u(1 | 0)
    assert np.array_equal(a.applied_guess(3), d.u_plan[2])  # u(3 | 0)
    past = d.u_plan.shape[0] + 1  # beyond the plan the plant holds what it applied last: the plan's last row
    assert np.array_equal(a.applied_guess(past), d.u_plan[-1])


def test_coasting_is_the_filter_update_with_the_planned_input_and_no_controller_step() -> None:
    _, agents = _chain()
    y0, y1 = np.array([0.3, -0.2, 0.1]), np.array([0.29, -0.19, 0.1])
    _tick(agents, 0, y0)
    a = agents[1]
    out1 = [b.measure(1, y1[i : i + 1]) for i, b in enumerate(agents)]
    heard = {j: out1[j] for j in a.neighbours}
    ref_dkf = copy.deepcopy(a.dkf)  # the filter before the tick's update (measure() does not change it)
    guess = a.applied_guess(1)
    calls = []
    a.controller.step = lambda obs: calls.append(obs)  # the controller must not run
    plan_before = a._plan.copy()
    u = a.coast(heard)
    assert calls == []
    assert np.array_equal(u, guess)
    nbs = tuple(NeighbourEstimate(o.x_prior, o.innovation, o.sigma) for o in (heard[j] for j in a.neighbours))
    ref_dkf.update(y1[1:2], u, nbs)
    assert np.array_equal(a.dkf.x_prior, ref_dkf.x_prior)
    assert np.array_equal(a.dkf.sigma, ref_dkf.sigma)
    assert np.array_equal(a._plan, plan_before[1:])
    # the next tick runs normally from the coasted filter
    out2 = [b.measure(2, y1[i : i + 1]) for i, b in enumerate(agents)]
    a.controller.step = type(a.controller).step.__get__(a.controller)
    d = a.decide({j: out2[j] for j in a.neighbours})
    assert np.all(np.isfinite(d.u))


def test_a_missing_neighbour_is_bridged_by_the_own_prediction_while_coasting() -> None:
    _, agents = _chain()
    _tick(agents, 0, np.array([0.3, -0.2, 0.1]))
    a = agents[1]
    a.measure(1, np.array([-0.19]))
    u = a.coast({})  # nobody heard: each neighbour is its own prediction (substitute)
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(a.dkf.x_prior))


def test_a_late_input_leaves_the_filter_on_what_the_plant_applied_from_the_previous_plan() -> None:
    """``commit(late=True)``: the decision goes out (its plan takes over from the next tick), but the filter
    predicts tick k with the previous plan's row for k, which is what the plant applies there."""
    _, agents = _chain()
    _tick(agents, 0, np.array([0.3, -0.2, 0.1]))
    a = agents[1]
    y1 = np.array([0.29, -0.19, 0.1])
    out1 = [b.measure(1, y1[i : i + 1]) for i, b in enumerate(agents)]
    heard = {j: out1[j] for j in a.neighbours}
    ref_dkf = copy.deepcopy(a.dkf)
    guess = a.applied_guess(1)
    d = a.propose(heard)
    d_late = a.commit(late=True)
    assert np.array_equal(d_late.u, d.u)  # the decision itself is unchanged
    assert not np.array_equal(guess, d.u)  # (a different input, or the test would prove nothing)
    nbs = tuple(NeighbourEstimate(o.x_prior, o.innovation, o.sigma) for o in (heard[j] for j in a.neighbours))
    ref_dkf.update(y1[1:2], guess, nbs)
    assert np.array_equal(a.dkf.x_prior, ref_dkf.x_prior)
    assert np.array_equal(a.applied_guess(2), d_late.u_plan[0])  # from now on the new plan's rows


def test_an_input_is_too_late_once_the_next_measurement_is_in_or_a_period_has_passed() -> None:
    import time as _time

    from rdlmpc.agents.tickstate import LATE_MARGIN, TickState

    assert not TickState(period=None).too_late(3)  # lockstep: the plant waits
    st = TickState(period=0.1)
    st.measurements[3] = object()
    st.arrived[3] = _time.monotonic() + 3600.0  # a period away whatever the machine's load (no timing)
    assert not st.too_late(3)
    st.arrived[3] = _time.monotonic() - (1.0 - LATE_MARGIN) * 0.1 - 1e-3
    assert st.too_late(3)
    st.arrived[3] = _time.monotonic() + 3600.0
    st.measurements[4] = object()  # the plant has moved on: late whatever the clock says
    assert st.too_late(3)
    # tick 0: the plant waits for every input of it (plant/policy.py, the first tick), however long it took
    st.measurements[0], st.arrived[0] = object(), _time.monotonic() - 3600.0
    assert not st.too_late(0)
    st.measurements[1] = object()
    assert st.too_late(0)


def test_a_controller_lowers_its_priority_only_when_the_launcher_asks(monkeypatch) -> None:
    from rdlmpc.agents import node

    calls = []
    monkeypatch.setattr(node.os, "nice", lambda n: calls.append(n) or 0)
    monkeypatch.delenv(node.NICENESS_ENV, raising=False)
    node.yield_cpu_if_asked()
    assert calls == []
    monkeypatch.setenv(node.NICENESS_ENV, "not a number")
    node.yield_cpu_if_asked()  # logged and ignored, never raised
    assert calls == []
    monkeypatch.setenv(node.NICENESS_ENV, "10")
    node.yield_cpu_if_asked()
    assert calls == [10]


def test_a_neighbours_estimate_that_came_after_its_tick_is_what_it_is_predicted_from_next() -> None:
    """``hear_late``: a neighbour heard only late is substituted from its newest estimate (age 1: its covariance
    doubled), not as one never heard from (the configured start with ``UNHEARD_SIGMA``), whose error radius
    left eq. 20 without a certificate in real time."""
    from rdlmpc.agents.agent import UNHEARD_SIGMA

    _, agents = _chain()
    out0 = [b.measure(0, np.array([0.3, -0.2, 0.1])[i : i + 1]) for i, b in enumerate(agents)]
    a = agents[1]
    a.decide({0: out0[0]})  # neighbour 2's estimate of tick 0 missed its tick
    a.measure(1, np.array([-0.19]))
    unheard = a.substitute(2, 1)
    assert np.array_equal(unheard.sigma, UNHEARD_SIGMA * np.eye(unheard.sigma.shape[0]))  # the premise
    a.hear_late(2, out0[2])
    sub = a.substitute(2, 1)
    assert np.array_equal(sub.sigma, 2.0 * out0[2].sigma)  # the rule of substitute() at age 1, exactly
    assert float(np.trace(sub.sigma)) < 1e-2 * float(np.trace(unheard.sigma))
    a.hear_late(2, dataclasses.replace(out0[2], k=-1, sigma=5.0 * out0[2].sigma))  # older: the newest stays
    assert np.array_equal(a.substitute(2, 1).sigma, sub.sigma)
    a.hear_late(7, out0[2])  # not a neighbour: ignored
    assert 7 not in a._last


def test_tick_0_waits_for_the_estimates_as_lockstep_does_and_later_ticks_half_a_period() -> None:
    from rdlmpc.agents.tickstate import TickState

    rt = TickState(period=0.1, full_wait=1.0)
    assert rt.estimate_wait(0, 0.05) == 1.0  # the plant waits for tick 0's inputs: no input is late there
    assert rt.estimate_wait(1, 0.05) == 0.05
    assert TickState(period=None, full_wait=1.0).estimate_wait(0, 0.7) == 0.7  # lockstep: the node's deadline
    assert TickState(period=0.1).estimate_wait(0, 0.05) == 0.05  # none given


def test_the_solve_budget_ends_at_the_ticks_share_of_the_period_and_is_none_where_the_plant_waits() -> None:
    from rdlmpc.agents.tickstate import LATE_MARGIN, SOLVE_RESERVE, TickState

    st = TickState(period=0.1)
    st.arrived[3] = 10.0  # monotonic seconds: the budget is a pure function of ``now``
    share = (1.0 - LATE_MARGIN - SOLVE_RESERVE) * 0.1
    assert abs(st.solve_budget(3, 10.0) - share) <= 1e-15  # one rounding of the sum
    assert st.solve_budget(3, 10.0 + share + 1.0) == 0.0  # past it: none left, never negative
    assert st.solve_budget(4, 10.0) is None  # no measurement time: no limit
    st.arrived[0] = 10.0
    assert st.solve_budget(0, 10.0) is None  # tick 0: the plant waits for every input
    assert TickState(period=None).solve_budget(3, 10.0) is None  # lockstep
