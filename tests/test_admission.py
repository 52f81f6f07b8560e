"""Admission of real-time runs (launch/admission.py): the arithmetic, the probe, and the refusal
with --strict-realtime. No timing threshold: the refusal is made certain by the affinity (one
core) and the overhead term alone, whatever the CPU's speed."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rdlmpc.launch.admission import (
    OVERHEAD_PER_AGENT_S,
    OVERHEAD_PER_PLAN_S,
    OVERHEAD_PER_TICK_S,
    PLAN_EXCHANGE_S,
    UTILISATION,
    admit,
    estimate,
)
from rdlmpc.protocol.config import preset

ROOT = Path(__file__).resolve().parent.parent


def test_the_estimate_is_maths_plus_overhead_against_the_cores() -> None:
    a = estimate(64, 1e-3, 0.1, 2)
    assert a.need_s == pytest.approx(64 * (1e-3 + OVERHEAD_PER_AGENT_S) + OVERHEAD_PER_TICK_S, rel=1e-12)
    assert a.budget_s == pytest.approx(2 * 0.1 * UTILISATION, rel=1e-12)
    assert a.ok == (a.need_s <= a.budget_s)
    c = estimate(5, 0.03, 0.1, 2, central=True)  # C-MPC: one step for the whole system
    assert c.need_s == pytest.approx(0.03 + 5 * OVERHEAD_PER_AGENT_S + OVERHEAD_PER_TICK_S, rel=1e-12)
    assert estimate(3, 1e-3, 0.1, 2).ok and not estimate(3, 1e-3, 0.001, 1).ok
    msg = estimate(64, 1e-3, 0.1, 1).message()
    assert "\n" not in msg and "64 agents" in msg and "--connect" in msg


def test_cooperative_iterations_add_their_plans_messaging_and_waits() -> None:
    """``rd_lmpc.iterations = p``: the maths given is the whole tick's (all p plans); each of the p - 1 plans
    adds its messaging per agent, and each exchange its wait to the tick's wall time, which no core recovers.
    With one plan per sample the wall time is the CPU need over the cores, as before (exact arithmetic up to
    round-off: rel 1e-12)."""
    one = estimate(8, 4e-3, 0.1, 2)
    assert one.wall_s == pytest.approx(one.need_s / 2, rel=1e-12) and one.ok == (one.need_s <= one.budget_s)
    three = estimate(8, 12e-3, 0.1, 2, plans_per_tick=2)
    assert three.need_s == pytest.approx(
        8 * (12e-3 + OVERHEAD_PER_AGENT_S + 2 * OVERHEAD_PER_PLAN_S) + OVERHEAD_PER_TICK_S, rel=1e-12
    )
    assert three.wall_s == pytest.approx(three.need_s / 2 + 2 * PLAN_EXCHANGE_S, rel=1e-12)
    # the waits alone can refuse: a run whose CPU fits, with the exchanges on top of it not (a period between
    # the two, from the model's constants)
    waits_need = 2 * (1e-3 + OVERHEAD_PER_AGENT_S + 4 * OVERHEAD_PER_PLAN_S) + OVERHEAD_PER_TICK_S
    Ts = (waits_need / 2 + 2 * PLAN_EXCHANGE_S) / UTILISATION
    fits = estimate(2, 1e-3, Ts, 2)
    waits = estimate(2, 1e-3, Ts, 2, plans_per_tick=4)
    assert fits.ok and fits.need_s + 2 * 4 * OVERHEAD_PER_PLAN_S <= fits.budget_s and not waits.ok
    # one agent's whole step runs on one core, however many cores there are
    lone = estimate(2, 0.075, 0.1, 16, plans_per_tick=4)
    assert lone.need_s <= lone.budget_s and lone.wall_s == pytest.approx(0.075 + 4 * PLAN_EXCHANGE_S, rel=1e-12)
    assert not lone.ok
    msg = three.message()
    assert "\n" not in msg and "2 plan exchange(s) per tick" in msg


def test_scheduled_decisions_divide_the_decisions_not_the_filter_and_the_warning_names_the_d_that_fits() -> None:
    """``run.decide_every = d``: an agent's maths per tick is its filter plus ``1 / d`` of the rest; messaging is
    kept (exact arithmetic up to round-off: rel 1e-12). A run short of CPU is told the smallest d that fits by
    the same arithmetic, up to the largest its config allows; none when even that does not fit."""
    N, filt, Ts, cores = 16, 0.5e-3, 0.1, 2
    # a step whose every-tick decisions do not fit and every second tick's do (at 95 % of the budget)
    maths = filt + 2 * ((0.95 * cores * Ts * UTILISATION - OVERHEAD_PER_TICK_S) / N - filt - OVERHEAD_PER_AGENT_S)
    for d in (1, 2, 3):
        a = estimate(N, maths, Ts, cores, decide_every=d, filter_per_agent_s=filt)
        assert a.need_s == pytest.approx(
            N * (filt + (maths - filt) / d + OVERHEAD_PER_AGENT_S) + OVERHEAD_PER_TICK_S, rel=1e-12
        )
        assert a.wall_s == pytest.approx(a.need_s / cores, rel=1e-12)
    budget = cores * Ts * UTILISATION
    fits = [
        d
        for d in range(1, 21)
        if N * (filt + (maths - filt) / d + OVERHEAD_PER_AGENT_S) + OVERHEAD_PER_TICK_S <= budget
    ]
    assert fits and fits[0] > 1  # the case is one that d > 1 rescues
    short = estimate(N, maths, Ts, cores, filter_per_agent_s=filt, max_every=21)
    assert not short.ok and short.fits_every == fits[0]
    msg = short.message()
    assert "\n" not in msg and f"run.decide_every = {fits[0]}" in msg and "[run]" in msg
    at = estimate(N, maths, Ts, cores, filter_per_agent_s=filt, decide_every=fits[0], max_every=21)
    assert at.ok and at.fits_every is None
    # a config that allows no schedule (max_every 1), or one too short to fit: no d named
    assert estimate(N, maths, Ts, cores, filter_per_agent_s=filt).fits_every is None
    assert "decide_every" not in estimate(N, maths, Ts, cores, filter_per_agent_s=filt).message()
    assert estimate(N, maths, Ts, cores, filter_per_agent_s=filt, max_every=fits[0] - 1).fits_every is None
    # messaging alone over the budget: no schedule helps, and the warning says so
    alone = estimate(48, maths, Ts, 1, filter_per_agent_s=filt, max_every=21)
    assert alone.fits_every is None and "no run.decide_every up to 21" in alone.message()


def test_the_schedule_a_config_allows_is_up_to_its_plans_rows_plus_one() -> None:
    cfg = preset("fast")
    assert cfg.schedule_problem(cfg.plan_rows + 1) is None and cfg.schedule_problem(cfg.plan_rows + 2)
    assert cfg.replace(rd_lmpc={"iterations": 2}).schedule_problem(2)
    assert cfg.replace(run={"input_plans": False}).schedule_problem(2)


@pytest.mark.timeout(120)
def test_the_probe_steps_every_iterate(monkeypatch: pytest.MonkeyPatch) -> None:
    """The probe's step is a whole tick's: with p = 3 each probed step solves the first plan and two iterates
    (counted, not timed: 3 agents probed x PROBE_TICKS steps x 2 iterates), and none at p = 1."""
    from rdlmpc.agents import rdlmpc as R
    from rdlmpc.agents import reference
    from rdlmpc.launch.admission import PROBE_TICKS

    calls = []
    real = R.RDLMPCController.iterate
    monkeypatch.setattr(R.RDLMPCController, "iterate", lambda self, *a: calls.append(1) or real(self, *a))
    cfg = preset("paper").replace(run={"mode": "realtime"})
    cache = reference.SHARED_PROBLEMS  # the session's (tests/conftest.py): compiled once per session
    assert admit(cfg, cache, cores=2).plans_per_tick == 0 and calls == []
    a = admit(cfg.replace(rd_lmpc={"iterations": 3}), cache, cores=2)
    assert len(calls) == 3 * PROBE_TICKS * 2 and a.plans_per_tick == 2 and a.maths_per_agent_s > 0


def test_the_probe_hears_every_neighbour_as_at_the_start_of_a_run(monkeypatch: pytest.MonkeyPatch) -> None:
    """A neighbour left unheard would be bridged by a prediction whose variance grows each probe tick, and
    eq. 20 would be solved again at every one of them: a probe ten times a run's step. Each probed step
    hears every neighbour: its configured initial state with variance sigma0 (exact values)."""
    from rdlmpc.agents import reference
    from rdlmpc.agents.agent import LinkAgent

    heard = []
    real = LinkAgent.propose
    monkeypatch.setattr(LinkAgent, "propose", lambda self, nbs: heard.append((self, dict(nbs))) or real(self, nbs))
    cfg = preset("paper").replace(run={"mode": "realtime"}, estimator={"sigma0": 2e-4})
    a = admit(cfg, reference.SHARED_PROBLEMS, cores=2)
    assert a.maths_per_agent_s > 0 and a.n_agents == 3 and a.cores == 2
    assert heard
    for agent, nbs in heard:
        assert set(nbs) == set(agent.neighbours)
        for j, o in nbs.items():
            a = cfg.system_spec.agents[j]
            assert np.array_equal(o.x_prior, a.x0) and np.array_equal(o.sigma, 2e-4 * np.eye(a.n_x))
            assert not np.any(o.innovation)


@pytest.mark.timeout(180)
def test_strict_realtime_refuses_a_run_one_core_cannot_keep_in_one_line(tmp_path: Path) -> None:
    """80 agents at Ts = 0.1 s on one core: the overhead alone (80 x OVERHEAD_PER_AGENT_S, plus the plant's) exceeds
    the 80 ms budget whatever the probed maths. Refused before any node starts; without --strict-realtime it would
    only warn."""
    assert 80 * OVERHEAD_PER_AGENT_S + OVERHEAD_PER_TICK_S > 0.1 * UTILISATION
    if not hasattr(os, "sched_setaffinity"):
        pytest.skip("needs os.sched_setaffinity (Linux)")
    out = tmp_path / "rt.mcap"
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "rdlmpc.launch.cli",
            "run",
            "--preset",
            "fast",
            "--agents",
            "80",
            "--mode",
            "realtime",
            "--duration",
            "1",
            "--strict-realtime",
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=170,
        stdin=subprocess.DEVNULL,
        preexec_fn=lambda: os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}),
    )
    print(p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and lines[-1].startswith("rdlmpc: error: --strict-realtime: real time: this run needs")
    assert "1 core(s)" in lines[-1] and "Traceback" not in p.stderr
    assert not out.exists() or out.stat().st_size == 0
    logs = tmp_path / "rt.logs" / "logs"
    assert not list(logs.glob("*.pid")) if logs.exists() else True  # no node was started
