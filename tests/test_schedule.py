"""Scheduled decisions (``run.decide_every = d``): the schedule, the plant's ``scheduled`` policy, the agent's
off-tick, the config's checks, and one lockstep run equal to the reference loop. Exact comparisons: the
schedule and the policy only select and copy; an off-tick calls the same filter update as a hand-made one
with the same arguments, so the bits must agree; lockstep reproduces the reference loop's float64
operations in order (tests/_fault_helpers.py, ``assert_matches_reference``)."""

from __future__ import annotations

import copy
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from rdlmpc.agents import reference
from rdlmpc.agents.build import link_agent
from rdlmpc.agents.dkf import NeighbourEstimate
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.policy import (
    FRESH,
    HELD,
    LATE,
    PLANNED,
    SCHEDULED,
    LinkInputs,
    Sent,
    decides_at,
    last_decision,
    next_input,
)
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol.config import from_dict, preset

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import assert_matches_reference, launch_logged, stopped_counters  # noqa: E402

# -- the schedule ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("N, d", [(3, 2), (16, 3), (64, 4), (5, 1)])
def test_each_link_decides_once_every_d_ticks_and_each_tick_has_its_share(N: int, d: int) -> None:
    for i in range(N):
        ticks = [k for k in range(4 * d) if decides_at(k, i, d)]
        assert ticks == list(range(i % d, 4 * d, d))
    for k in range(4 * d):
        deciding = sum(decides_at(k, i, d) for i in range(N))
        assert deciding in (N // d, -(-N // d))  # spread evenly: floor or ceil of N / d


def test_the_last_decision_is_the_latest_scheduled_tick_not_after_k() -> None:
    for d in (1, 2, 3, 5):
        for i in range(7):
            for k in range(12):
                want = max((j for j in range(k + 1) if decides_at(j, i, d)), default=None)
                got = last_decision(k, i, d)
                assert got == want if want is not None else got < 0
    assert all(last_decision(k, i, 1) == k for k in range(5) for i in range(3))  # d = 1: every tick


# -- the plant's policy ----------------------------------------------------------------------------------


def _sent(u: float, plan: list[float], k: int) -> Sent:
    return Sent(u=np.array([u]), plan=np.array(plan, dtype=float).reshape(-1, 1), k=k)


def _drive(
    link: int, d: int, fresh: dict[int, Sent], late: dict[int, Sent], ticks: int, zero_after: int = 1
) -> list[tuple[float, str]]:
    state, out = LinkInputs.start(1), []
    for k in range(ticks):
        u, source, state = next_input(state, k, fresh.get(k), late.get(k), zero_after, last_decision(k, link, d))
        out.append((float(u[0]), source))
    return out


def test_off_ticks_apply_the_rows_of_the_plan_of_the_last_decision_as_scheduled() -> None:
    # link 1, d = 3: decides at 1 and 4; before 1 its starting input (zero) by design
    fresh = {1: _sent(1.0, [1.1, 1.2, 1.3], 1), 4: _sent(4.0, [4.1, 4.2, 4.3], 4)}
    assert _drive(1, 3, fresh, {}, 7) == [
        (0.0, SCHEDULED),
        (1.0, FRESH),
        (1.1, SCHEDULED),
        (1.2, SCHEDULED),
        (4.0, FRESH),
        (4.1, SCHEDULED),
        (4.2, SCHEDULED),
    ]


def test_a_decision_arriving_during_the_next_off_tick_is_its_miss_only() -> None:
    # link 0, d = 2: its decision of tick 2 arrives during tick 3: tick 2 is a miss (the plan of 0), tick 3
    # applies the late decision's own row for 3, by the schedule
    fresh = {0: _sent(0.5, [0.6, 0.7, 0.8], 0)}
    late = {3: _sent(2.0, [2.1, 2.2], 2)}
    assert _drive(0, 2, fresh, late, 5) == [
        (0.5, FRESH),
        (0.6, SCHEDULED),
        (0.7, PLANNED),
        (2.1, SCHEDULED),
        (2.2, PLANNED),
    ]


def test_an_off_tick_whose_decision_never_came_falls_back_to_the_miss_policy() -> None:
    fresh = {0: _sent(0.5, [0.6, 0.7, 0.8], 0)}  # link 0, d = 2: nothing after tick 0
    got = _drive(0, 2, fresh, {}, 6, zero_after=1)
    assert got[:4] == [(0.5, FRESH), (0.6, SCHEDULED), (0.7, PLANNED), (0.8, PLANNED)]
    assert [s for _, s in got[4:]] == [HELD, "zeroed"]


def test_with_d_1_nothing_is_scheduled_and_the_policy_is_as_before() -> None:
    fresh = {0: _sent(0.5, [0.6, 0.7], 0)}
    late = {2: _sent(1.0, [1.1], 1)}
    with_due = _drive(0, 1, fresh, late, 5)
    state, without = LinkInputs.start(1), []
    for k in range(5):
        u, source, state = next_input(state, k, fresh.get(k), late.get(k), 1)
        without.append((float(u[0]), source))
    assert with_due == without == [(0.5, FRESH), (0.6, PLANNED), (1.1, LATE), (1.1, HELD), (0.0, "zeroed")]


# -- the config ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "table, says",
    [
        ({"run": {"decide_every": 0}}, "run.decide_every: expected an integer >= 1, got 0"),
        ({"run": {"decide_every": 2.0}}, "run.decide_every"),
        ({"run": {"decide_every": 2, "input_plans": False}}, "needs run.input_plans = true"),
        ({"run": {"decide_every": 2, "method": "c-mpc"}}, "distributed methods"),
        ({"run": {"decide_every": 2, "method": "l1"}}, "l1's plans have 0 rows"),
        ({"run": {"decide_every": 2}, "rd_lmpc": {"iterations": 2}}, "needs rd_lmpc.iterations = 1"),
        ({"run": {"decide_every": 22}}, "rd-lmpc's plans have 20 rows"),
    ],
)
def test_the_config_refuses_a_schedule_its_plans_cannot_carry(table: dict, says: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(says)):
        from_dict(table)


def test_the_default_decides_every_tick() -> None:
    assert from_dict({}).run.decide_every == 1 and from_dict({"run": {"decide_every": 3}}).run.decide_every == 3


# -- the agent's off-tick in the reference loop ----------------------------------------------------------


def test_an_off_tick_is_the_filter_update_with_the_planned_row_and_no_controller_step() -> None:
    cfg = preset("fast").replace(chain={"n_links": 3})
    dsys = discretise(cfg.system_spec, cfg.run.Ts)
    agents = [link_agent("rd-lmpc", dsys, i, cfg.noise, cfg.method_params, reference.SHARED_PROBLEMS) for i in range(3)]
    y0, y1 = np.array([0.3, -0.2, 0.1]), np.array([0.29, -0.19, 0.1])
    # d = 2, tick 0: links 0 and 2 decide, link 1 (first decision at tick 1) filters with zero
    inputs0, decisions0 = reference._distributed_tick(
        agents, 0, [y0[i : i + 1] for i in range(3)], 1, lambda: 0.0, None, 2
    )
    assert decisions0[1] is None and decisions0[0] is not None and decisions0[2] is not None
    assert np.array_equal(inputs0[1], np.zeros(1))
    a = agents[0]
    ref_dkf = copy.deepcopy(a.dkf)
    plan_before = a._plan.copy()
    calls = []
    step = a.controller.step
    a.controller.step = lambda obs: calls.append(obs)  # the controller must not run on an off-tick
    # what each agent publishes at tick 1 (measure() does not change the filter: the loop's own call
    # below returns the same)
    out = [b.measure(1, y1[i : i + 1]) for i, b in enumerate(agents)]
    inputs1, decisions1 = reference._distributed_tick(
        agents, 1, [y1[i : i + 1] for i in range(3)], 1, lambda: 0.0, None, 2
    )
    a.controller.step = step
    assert calls == [] and decisions1[0] is None and decisions1[2] is None and decisions1[1] is not None
    # link 0's input at tick 1 is the first row of its tick-0 plan, what the plant applies as scheduled
    assert np.array_equal(inputs1[0], decisions0[0].u_plan[0])
    nbs = tuple(NeighbourEstimate(o.x_prior, o.innovation, o.sigma) for o in (out[j] for j in a.neighbours))
    ref_dkf.update(y1[0:1], decisions0[0].u_plan[0], nbs)
    assert np.array_equal(a.dkf.x_prior, ref_dkf.x_prior) and np.array_equal(a.dkf.sigma, ref_dkf.sigma)
    assert np.array_equal(a._plan, plan_before[1:])  # its state plan, for its neighbours, shifts by one


def test_the_reference_loop_with_d_1_is_the_default_loop() -> None:
    sc = preset("fast").replace(chain={"n_links": 3}, run={"duration": 1.0}).scenario
    a, b = reference.simulate(sc, "rd-lmpc"), reference.simulate(sc, "rd-lmpc", decide_every=1)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)


# -- one lockstep run ------------------------------------------------------------------------------------


@pytest.mark.network
@pytest.mark.timeout(180)
def test_a_lockstep_run_with_d_2_equals_the_reference_loop_bit_for_bit(tmp_path: Path) -> None:
    """N = 3, d = 2, 1 s: every off-tick input scheduled (no miss), Control and Certificate only on the decision
    ticks, none counted missing, and the trajectory the reference loop's with no tolerance."""
    from rdlmpc.launch.replay import summarise

    cfg = preset("paper").replace(run={"duration": 1.0, "decide_every": 2})
    out = tmp_path / "d2.mcap"
    res = launch_logged(cfg, out)
    assert res.completed, res.reason
    s = summarise(str(out))
    T, N = 10, 3
    decided = {i: sum(decides_at(k, i, 2) for k in range(T)) for i in range(N)}
    assert s.ticks == T and s.deadline_misses == 0 and s.lost_messages == 0
    assert s.scheduled_inputs == N * T - sum(decided.values())
    assert all(v == 0 for v in s.missing.values()), s.missing
    counters = stopped_counters(out)
    for i in range(N):
        c = counters[f"agent-{i}"]
        assert c["sent.Control"] == decided[i] and c["scheduled_off"] == T - decided[i], c
        assert c["sent.Estimate"] == T, c
    assert_matches_reference(out, tol=0.0)


# -- the nodes' bookkeeping, without Zenoh ---------------------------------------------------------------


def test_in_lockstep_an_agent_between_its_decisions_may_lag_d_minus_1_more_ticks_before_it_resynchronises() -> None:
    """The plant waits only for the links due, so it may lawfully be ``d - 1`` ticks ahead of an agent off its
    schedule: a resync there would break lockstep's determinism. In real time the lag allowed is unchanged."""
    from rdlmpc.agents.node import _sync
    from rdlmpc.agents.tickstate import RESYNC_LAG, TickState, resync_lag

    class _NoCalls:  # _sync must not touch the agent or the transport when it does not resynchronise
        def __getattr__(self, name):
            raise AssertionError(f"unexpected use of {name}")

    st = TickState(next_k=0, decide_every=8)
    st.measurements = {k: object() for k in range(RESYNC_LAG + 7 + 1)}  # newest: RESYNC_LAG + d - 1 ahead
    _sync(st, _NoCalls(), _NoCalls())
    assert st.next_k == 0
    assert resync_lag(st) == RESYNC_LAG + 7
    assert resync_lag(TickState(next_k=0, decide_every=8, period=0.1)) == RESYNC_LAG
