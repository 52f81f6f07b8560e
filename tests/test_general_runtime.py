"""General systems through the real runtime: the grid and KBM presets over localhost Zenoh.

Each test starts ``rdlmpc run`` as a real process (embedded router on a free localhost port,
scouting off, a fresh run id, readiness by liveliness inside the launcher) and reads the MCAP
file it wrote. What the processes printed is printed by the test (pytest shows it on failure).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rdlmpc.launch.recording import load_trajectory
from rdlmpc.launch.replay import summarise

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import assert_matches_reference  # noqa: E402

pytestmark = pytest.mark.network
ROOT = Path(__file__).resolve().parent.parent


def rdlmpc(*args: str, timeout: float = 240.0, ok: tuple[int, ...] = (0,)) -> subprocess.CompletedProcess:
    p = subprocess.run(
        [sys.executable, "-m", "rdlmpc.launch.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
    )
    print(f"$ rdlmpc {' '.join(args)}\n--- stdout\n{p.stdout}\n--- stderr\n{p.stderr[-6000:]}")
    if p.returncode not in ok:
        out = next((Path(a) for a in args if a.endswith(".mcap")), None)
        logs = out.with_name(out.stem + ".logs") / "logs" if out else None
        for f in sorted(logs.glob("*.log")) if logs and logs.exists() else []:
            print(f"--- {f.name}\n{f.read_text()[-3000:]}")
        pytest.fail(f"rdlmpc {' '.join(args)} exited {p.returncode}")
    return p


@pytest.mark.timeout(300)
def test_grid_lockstep_equals_the_reference_loop(tmp_path: Path) -> None:
    """3 x 3 grid (4 states, 2 inputs, 2 vertices, up to 4 neighbours): every message of every tick once,
    every certificate re-checked from the file, and the recorded trajectory equal to the in-process loop
    (bound 1e-9, the issue's; the same float64 operations in the same order give 0)."""
    out = tmp_path / "grid.mcap"
    rdlmpc("run", "--preset", "grid", "--duration", "1", "--out", str(out), "--quiet")
    s = summarise(str(out))
    T = s.config.scenario.n_ticks
    N = s.config.n_agents
    assert (N, T, s.ticks) == (9, 10, 10)
    for name in ("Measurement", "Estimate", "Control", "Certificate"):
        assert s.missing[name] == 0 and s.duplicated[name] == 0, name
    assert s.certificates == N * T and s.certificates_ok == N * T
    assert s.bound_violations == 0 and s.deadline_misses == 0
    assert_matches_reference(out)
    tr = load_trajectory(str(out))
    assert tr.x.shape == (T + 1, 36) and tr.u.shape == (T, 18) and tr.t[-1] == pytest.approx(1.0)
    assert tr.cost() == pytest.approx(s.cost, rel=1e-12)  # one definition of the cost


@pytest.mark.timeout(300)
@pytest.mark.parametrize("method", ["c-mpc", "rd-lmpc"])
def test_one_agent_system_runs_centralized_and_alone(tmp_path: Path, method: str) -> None:
    """KBM's benchmark (N = 1, a discrete [system] file): C-MPC is KBM itself, RD-LMPC the agent alone
    (no neighbours: no z, no K); both certified at every tick, re-checked offline, equal to the reference."""
    out = tmp_path / f"kbm-{method}.mcap"
    # RD-LMPC on kbm: the true state leaves the certified set (issue 24, part 1: the model error is not in the
    # bound yet), which the run reports with exit 5; this test is about the runtime, not that bound
    rdlmpc(
        "run",
        "--preset",
        "kbm",
        "--method",
        method,
        "--duration",
        "2",
        "--out",
        str(out),
        "--quiet",
        ok=(0, 5) if method == "rd-lmpc" else (0,),
    )
    s = summarise(str(out))
    assert s.config.n_agents == 1 and s.ticks == s.config.scenario.n_ticks
    assert s.certificates == s.ticks and s.certificates_ok == s.ticks
    assert s.bound_violations == 0
    assert_matches_reference(out)
    tr = load_trajectory(str(out))
    assert np.linalg.norm(tr.x[-1]) < np.linalg.norm(tr.x[0])


@pytest.mark.timeout(300)
def test_a_users_own_system_from_python(tmp_path: Path) -> None:
    """The notebook path: a System built in Python (heterogeneous agents, a directed coupling, one agent
    with three vertices), run as real processes through ``rdlmpc.launch.api.run``; the trajectory it
    returns (read back from the recording, with its time vector) equals ``api.simulate`` (bound 1e-9)."""
    from rdlmpc.launch.api import Agent, Coupling, System, config_for, run, simulate

    system = System(
        agents=(
            Agent(
                name="cart",
                A=[[[1.0, 0.1], [0.0, 0.98]], [[1.0, 0.1], [0.0, 0.9]], [[1.0, 0.1], [-0.05, 0.95]]],
                B=[[0.0], [0.1]],
                C=[[1.0, 0.0]],
                M=[[1.0, 0.0], [0.0, 0.1]],
                R=[[0.1]],
                u_max=[2.0],
                x0=[0.3, 0.0],
            ),
            Agent(
                name="arm",
                A=[[0.95, 0.1, 0.0], [0.0, 0.9, 0.1], [0.0, 0.0, 0.8]],
                B=[[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]],
                u_max=[1.0, 1.0],
                x0=[0.2, -0.1, 0.0],
            ),
        ),
        couplings=(Coupling(src="cart", dst="arm", A=[[0.0, 0.0], [0.02, 0.0], [0.0, 0.01]]),),
        time="discrete",
    )
    cfg = config_for(system, run={"method": "rd-lmpc", "duration": 1.0})
    tr = run(cfg, tmp_path / "mine.mcap")
    ref = simulate(cfg)
    assert tr.t.shape == (11,) and tr.x.shape == (11, 5) and tr.u.shape == (10, 3)
    assert np.abs(tr.x - ref.x).max() <= 1e-9 and np.abs(tr.u - ref.u).max() <= 1e-9
    assert tr.cost() == pytest.approx(ref.cost(), rel=1e-12)
