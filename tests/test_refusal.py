"""Refusals before the run (docs/modelling.md, "Refusals before the run"): the PBH tests against
hand-computed cases, and the configs refused (or not) in one line by every entry.

Tolerances: the PBH rank test's ``PBH_RTOL = 1e-9`` (plant/stabilisability.py says where it comes from);
the hand-computed singular values below are exact up to rounding of order ``1e-16``, so they are compared
with ``1e-12``. Eq. 20 is accepted by the controller's own eigenvalue check at the returned values.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rdlmpc.agents.methods import METHODS
from rdlmpc.launch.admission import Refused, preflight
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.stabilisability import (
    PBH_RTOL,
    detectable,
    model_defects,
    stabilisable,
    unobservable_modes,
    unreachable_modes,
)
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol.config import PRESETS, from_dict, load, preset

ROOT = Path(__file__).resolve().parents[1]
CARTS = Path("/work/scratch/carts.toml")
#: rounding of the hand-computed singular values (entries of order one, a 2x3 SVD)
EXACT = 1e-12


# -- the PBH functions, by hand ---------------------------------------------------------------------
def test_an_unstable_mode_the_input_misses_is_found_with_a_zero_singular_value() -> None:
    # [A - 1.2 I, B] = [[0, 0, 0], [0, -0.7, 1]]: the first row is zero, sigma_min = 0
    A, B = np.diag([1.2, 0.5]), np.array([[0.0], [1.0]])
    modes = unreachable_modes(A, B)
    assert len(modes) == 1 and abs(modes[0].mu - 1.2) < EXACT and modes[0].sigma_ratio <= EXACT
    assert abs(abs(modes[0].direction[0]) - 1.0) < EXACT  # along x1
    assert not stabilisable(A, B)


def test_a_reached_unstable_mode_passes_with_the_hand_computed_ratio() -> None:
    # [A - 1.2 I, B] = [[0, 0, 1], [0, -0.7, 0]]: singular values 1 and 0.7
    A, B = np.diag([1.2, 0.5]), np.array([[1.0], [0.0]])
    assert stabilisable(A, B)
    # the stable mode 0.5 is not tested, however unreachable
    assert stabilisable(np.diag([0.5, 1.2]), np.array([[0.0], [1.0]]))


@pytest.mark.parametrize("gain, reached", [(1e-6, True), (1e-11, False)])
def test_the_rank_tolerance_is_relative_to_the_pbh_matrix(gain: float, reached: bool) -> None:
    # [A - 1.2 I, B] = [[0, 0, g], [0, -0.7, 0]]: singular values 0.7 and g; ||[A, B]|| = 1.2 (g < 1.2),
    # so the ratio is g / 1.2 against 1e-9
    A, B = np.diag([1.2, 0.5]), np.array([[gain], [0.0]])
    assert (gain / 1.2 > PBH_RTOL) is reached
    assert stabilisable(A, B) is reached
    modes = unreachable_modes(A, B, rtol=1.0)  # every tested mode, to read its ratio
    assert len(modes) == 1 and abs(modes[0].sigma_ratio - gain / 1.2) <= EXACT * gain


def test_the_unit_circle_counts_an_integrator_and_a_complex_pair() -> None:
    Ts = 0.1
    A = np.array([[1.0, Ts], [0.0, 1.0]])  # a discretised double integrator: mu = 1, twice (a Jordan block)
    assert stabilisable(A, np.array([[Ts**2 / 2], [Ts]]))
    assert not stabilisable(A, np.array([[1.0], [0.0]]))  # [A - I, B] = [[0, Ts, 1], [0, 0, 0]]: rank 1
    th = 0.3
    rot = 1.05 * np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    modes = unreachable_modes(rot, np.zeros((2, 1)))
    assert len(modes) == 2 and all(abs(abs(m.mu) - 1.05) < EXACT for m in modes)


def test_a_defective_unreachable_mode_in_a_random_basis_is_found() -> None:
    # a 2x2 Jordan block at 1.2 that B cannot reach, hidden by a random change of basis: its computed
    # eigenvalues move by ~sqrt(eps), the PBH matrix's sigma_min only by ~eps (the module docstring)
    J = np.array([[1.2, 1.0, 0.0], [0.0, 1.2, 0.0], [0.0, 0.0, 0.5]])
    V = np.random.default_rng(0).standard_normal((3, 3))
    A = V @ J @ np.linalg.inv(V)
    B = V @ np.array([[0.0], [0.0], [1.0]])
    modes = unreachable_modes(A, B)
    assert len(modes) == 2 and all(m.sigma_ratio <= PBH_RTOL for m in modes)


def test_detectability_is_the_dual() -> None:
    A = np.diag([1.2, 0.5])
    assert not detectable(A, np.array([[0.0, 1.0]]))  # [A - 1.2 I; C] = [[0, 0], [0, -0.7], [0, 1]]: rank 1
    assert detectable(A, np.array([[1.0, 0.0]]))
    modes = unobservable_modes(A, np.array([[0.0, 1.0]]))
    assert len(modes) == 1 and abs(modes[0].mu - 1.2) < EXACT


# -- configs ----------------------------------------------------------------------------------------
def _one_agent(A, B, *, C=None, u_max=1.0, x0=(1.0, 0.0), time="discrete", Ts=0.1, **run) -> dict:
    agent = {"name": "lone", "A": A, "B": B, "u_max": u_max, "x0": list(x0)}
    if C is not None:
        agent["C"] = C
    return {"run": {"method": "rd-lmpc", "Ts": Ts, "duration": 1.0, **run}, "system": {"time": time}, "agent": [agent]}


#: the issue's case: an unstable mode (x1, mu = 1.2) that B does not reach
UNREACHABLE = _one_agent([[1.2, 0.0], [0.0, 0.5]], [[0.0], [1.0]])
#: an unstable mode (x1) that C does not see
UNSEEN = _one_agent([[1.2, 0.0], [0.0, 0.5]], [[1.0], [1.0]], C=[[0.0, 1.0]])


def _refusal(d: dict) -> str:
    with pytest.raises(Refused) as exc:
        preflight(from_dict(d))
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_the_issues_unreachable_unstable_mode_is_refused_naming_the_agent() -> None:
    text = _refusal(UNREACHABLE)
    assert text.startswith("refused before the run: agent 'lone' at vertex 0 is not stabilisable: mode mu = 1.2")
    assert "along x1 is not reached by its input B" in text and "give B a column that acts on x1" in text
    assert text.endswith("run.preflight = false runs it anyway")


def test_an_undetectable_unstable_mode_is_refused() -> None:
    text = _refusal(UNSEEN)
    assert "agent 'lone' at vertex 0 is not detectable: mode mu = 1.2" in text and "measure x1" in text


def test_every_vertex_is_tested() -> None:
    d = _one_agent([[[1.2, 0.0], [0.0, 0.5]], [[1.2, 0.0], [0.0, 0.5]]], [[[1.0], [1.0]], [[0.0], [1.0]]])
    assert "agent 'lone' at vertex 1 is not stabilisable" in _refusal(d)


def test_the_coupled_system_is_tested_where_each_agent_passes() -> None:
    # each agent's x2 (mu = 0.5) is out of its input's reach but stable; coupled x2 to x2 both ways with
    # gain 1, the pair of x2's has [[0.5, 1], [1, 0.5]]: mu = 1.5 and -0.5, and no input reaches either
    def agent(name: str, x0: list[float]) -> dict:
        return {"name": name, "A": [[0.5, 0.0], [0.0, 0.5]], "B": [[1.0], [0.0]], "u_max": 1.0, "x0": x0}

    d = {
        "run": {"method": "d-mpc", "duration": 1.0},
        "system": {"time": "discrete"},
        "agent": [agent("a", [0.1, 0.0]), agent("b", [0.0, 0.1])],
        "coupling": [
            {"from": "a", "to": "b", "A": [[0.0, 0.0], [0.0, 1.0]]},
            {"from": "b", "to": "a", "A": [[0.0, 0.0], [0.0, 1.0]]},
        ],
    }
    text = _refusal(d)
    assert "the coupled system at vertices [0, 0] is not stabilisable: mode mu = 1.5" in text
    assert "along a.x2" in text or "along b.x2" in text


def test_a_sample_time_that_aliases_a_mode_is_named() -> None:
    # an undamped oscillator sampled at its period: Phi = I, Gamma = 0; the continuous pair is controllable
    w = 2.0
    d = _one_agent([[0.0, w], [-w, 0.0]], [[0.0], [1.0]], time="continuous", Ts=2 * math.pi / w)
    d["run"]["duration"] = 10.0
    text = _refusal(d)
    assert "is not stabilisable" in text and "change run.Ts" in text
    assert not model_defects(discretise(from_dict({**d, "run": {**d["run"], "Ts": 0.1}}).system_spec, 0.1))


def test_eq20_infeasible_at_x0_with_a_tiny_input_bound_names_u_max() -> None:
    # x+ = 1.5 x + u: holding x0 = 10 needs |F| > 0.5 on an ellipsoid through x0, so |u| up to 5; u_max = 2
    # cannot, u_max x 10 can
    d = {
        "run": {"method": "rd-lmpc", "duration": 1.0},
        "system": {"time": "discrete"},
        "agent": [{"name": "tiny", "A": [[1.5]], "B": [[1.0]], "u_max": 2.0, "x0": [10.0]}],
    }
    text = _refusal(d)
    assert text.startswith("refused before the run: agent 'tiny': eq. 20 has no certified solution at x0")
    assert "feasible with u_max x10 (the input bound is the cause: raise u_max)" in text
    d["agent"][0]["u_max"] = 20.0
    preflight(from_dict(d))  # the hint holds: passes


def test_eq20_infeasible_at_a_huge_x0_names_x0() -> None:
    d = {
        "run": {"method": "rd-lmpc", "duration": 1.0},
        "system": {"time": "discrete"},
        "agent": [{"name": "far", "A": [[1.5]], "B": [[1.0]], "u_max": 1.0, "x0": [8.0]}],
    }
    text = _refusal(d)
    assert "x0 /10 (the initial state is outside every certified set: start nearer the origin)" in text
    d["agent"][0]["x0"] = [0.8]
    preflight(from_dict(d))


def test_the_opt_out_runs_it_anyway() -> None:
    d = {**UNREACHABLE, "run": {**UNREACHABLE["run"], "preflight": False}}
    preflight(from_dict(d))  # no refusal
    with pytest.raises(ConfigError, match="run.preflight: expected bool"):
        from_dict({**UNREACHABLE, "run": {**UNREACHABLE["run"], "preflight": "no"}})


@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_passes(name: str) -> None:
    preflight(preset(name))


@pytest.mark.parametrize("method", [m for m in METHODS if m != "rd-lmpc"])
@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_passes_with_the_other_methods(name: str, method: str) -> None:
    """The PBH tests for every method, and KBM's LMI at x0 for c-mpc where it is checked (admission.py). Where the
    config itself refuses c-mpc (too many vertices, or agents that join later), the refusal is that line."""
    try:
        cfg = preset(name).replace(run={"method": method})
    except ConfigError as exc:
        assert method == "c-mpc", exc
        assert "c_mpc.max_vertices" in str(exc) or "plug and play" in str(exc), exc
        return
    preflight(cfg)


def test_the_carts_are_refused_exactly_where_the_controller_finds_no_certificate_at_x0() -> None:
    """The issue's carts (stabilisable and detectable): the refusal names exactly the agents whose controller,
    stepped on its own at the warm-up's data, finds no certified solution of eq. 20, with the hint. Before
    issue 24's less conservative eq. 20 that was r0 (it found none at ticks 0-4 on main; docs/modelling.md has
    the line); with it, none: the carts pass. r1 (x0 = (-0.3, 0)) passes either way."""
    from rdlmpc.agents.feasibility import certificate_at_start, feasible_at_start

    if not CARTS.exists():
        pytest.skip(f"{CARTS}: the issue's file is not on this machine")
    cfg = load(str(CARTS))
    dsys = discretise(cfg.system_spec, cfg.run.Ts)
    assert not model_defects(dsys)
    failing = [
        a.name
        for i, a in enumerate(cfg.system_spec.agents)
        if not feasible_at_start(certificate_at_start("rd-lmpc", dsys, i, cfg.noise, cfg.method_params))
    ]
    assert "r1" not in failing
    if not failing:
        preflight(cfg)
        return
    with pytest.raises(Refused) as exc:
        preflight(cfg)
    assert [r.split("'")[1] for r in exc.value.reasons] == failing
    assert all(": eq. 20 has no certified solution at x0" in r and "feasible with" in r for r in exc.value.reasons)


def test_launch_refuses_before_anything_starts(tmp_path: Path) -> None:
    from rdlmpc.launch.run import launch

    out = tmp_path / "run.mcap"
    with pytest.raises(Refused, match="agent 'lone' at vertex 0 is not stabilisable"):
        launch(from_dict(UNREACHABLE), out, progress=False)
    assert list(tmp_path.iterdir()) == []  # no recording, no logs, no lock, no credentials


def _cli(tmp_path: Path, d: dict) -> subprocess.CompletedProcess:
    from rdlmpc.protocol.configref import to_toml

    f = tmp_path / "system.toml"
    f.write_text(to_toml(from_dict(d)))
    env = {**os.environ, "RUST_BACKTRACE": "1"}
    return subprocess.run(
        [sys.executable, "-m", "rdlmpc.launch.cli", "simulate", "--config", str(f)],
        capture_output=True,
        text=True,
        env=env,
        timeout=240,
        cwd=ROOT,
    )


def test_the_cli_prints_one_line_and_exits_as_for_a_wrong_config(tmp_path: Path) -> None:
    from rdlmpc.launch.inputs import EXIT_USAGE

    r = _cli(tmp_path, UNREACHABLE)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == EXIT_USAGE and r.stdout == ""
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert lines[0].startswith("rdlmpc: error: refused before the run: agent 'lone' at vertex 0 is not stabilisable")
    # opted out: the same file runs (what its control does is the run's to report, not the refusal's)
    d = {**UNREACHABLE, "run": {**UNREACHABLE["run"], "preflight": False}}
    r = _cli(tmp_path, d)
    assert r.stdout.startswith("rd-lmpc: cost"), r.stderr
    assert "refused" not in r.stderr and "Traceback" not in r.stderr
