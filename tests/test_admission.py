"""Admission of real-time runs (launch/admission.py): the arithmetic, the probe, and the refusal
with --strict-realtime. No timing threshold: the refusal is made certain by the affinity (one
core) and the overhead term alone, whatever the CPU's speed."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rdlmpc.launch.admission import OVERHEAD_PER_AGENT_S, OVERHEAD_PER_TICK_S, UTILISATION, admit, estimate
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


def test_the_probe_measures_a_positive_step() -> None:
    cfg = preset("paper").replace(run={"mode": "realtime"})
    a = admit(cfg, cores=2)
    assert a.maths_per_agent_s > 0 and a.n_agents == 3 and a.cores == 2


@pytest.mark.timeout(180)
def test_strict_realtime_refuses_a_run_one_core_cannot_keep_in_one_line(tmp_path: Path) -> None:
    """48 agents at Ts = 0.1 s on one core: the overhead alone (48 x 2.5 ms = 120 ms) exceeds the
    80 ms budget. Refused before any node starts; without --strict-realtime it would only warn."""
    if not hasattr(os, "sched_setaffinity"):
        pytest.skip("needs os.sched_setaffinity (Linux)")
    out = tmp_path / "rt.mcap"
    p = subprocess.run([sys.executable, "-m", "rdlmpc.launch.cli", "run", "--preset", "fast", "--agents", "48",
                        "--mode", "realtime", "--duration", "1", "--strict-realtime", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=170, stdin=subprocess.DEVNULL,
                       preexec_fn=lambda: os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}))
    print(p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and lines[-1].startswith("rdlmpc: error: --strict-realtime: real time: this run needs")
    assert "1 core(s)" in lines[-1] and "Traceback" not in p.stderr
    assert not out.exists() or out.stat().st_size == 0
    logs = tmp_path / "rt.logs" / "logs"
    assert not list(logs.glob("*.pid")) if logs.exists() else True  # no node was started
