"""A failure of control is never silent (issue 24, part 3): every applied input counted, a certificate
without a solution published and counted, a run that failed its control ending with a line and an exit
code of its own (docs/reliability.md, "Control failures"), and no solver stack trace.

The pure rules (the binomial test, the divergence threshold, the counting) are tested on numbers; the
commands on cases that produce each code, injected: ``run.decide_every = 2`` (half the inputs come from
plans, uncertified by definition), the paper chain at ``uncertainty = 1.0`` (eq. 20 has no solution: at the vertex
alpha = -1 the angle's rate gain 1 - 1.0 is zero, no quadratic certificate exists; NaN certificates, u = 0,
divergence), a measurement bias (the estimate, hence the certified set, off the
true state), a Clarabel panic whose text is written to descriptor 2 as Rust's hook writes it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rdlmpc.agents.verdict import (
    CONTAINMENT_LEVEL,
    DIVERGED,
    DIVERGED_FLOOR,
    DIVERGED_GROWTH,
    EXIT_CODES,
    OUTSIDE,
    UNCERTIFIED,
    RunCounts,
    binomial_tail,
    judge,
)

ROOT = Path(__file__).resolve().parent.parent
#: What Rust's panic hook writes (Clarabel 0.11, as measured with RUST_BACKTRACE=1; frames shortened).
RUST_PANIC = (
    "\nthread '<unnamed>' panicked at src/solver/core/cones/psdtrianglecone.rs:453:35:\n"
    "Eigval error: Eigen(1)\nstack backtrace:\n   0: __rustc::rust_begin_unwind\n"
    "   1: core::panicking::panic_fmt\n  12: _PyEval_EvalFrameDefault\n"
    "             at /tmp/python-build/Python-3.11.7/Python/ceval.c:4769:23\n"
    "note: Some details are omitted, run with `RUST_BACKTRACE=full` for a verbose backtrace.\n"
)
#: Rust's own words, none of which may reach a user's stderr.
RUST_TEXT = ("panicked at", "stack backtrace", "RUST_BACKTRACE", "psdtrianglecone.rs")
CHAIN_10 = '[chain]\nuncertainty = 1.0\n[uncertainty]\nkind = "switching"\nhold = 1\n'


def rdlmpc(*args: str, timeout: float = 300.0, env: dict | None = None) -> subprocess.CompletedProcess:
    """The CLI as a real process, with Rust's backtraces asked for (so any that escapes shows)."""
    p = subprocess.run(
        [sys.executable, "-m", "rdlmpc.launch.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        env={**os.environ, "RUST_BACKTRACE": "1", **(env or {})},
    )
    print(f"$ rdlmpc {' '.join(args)} -> {p.returncode}\n--- stdout\n{p.stdout}\n--- stderr\n{p.stderr[-4000:]}")
    return p


def assert_clean(stderr: str) -> None:
    assert "Traceback" not in stderr
    for word in RUST_TEXT:
        assert word not in stderr, word


def last_line(text: str) -> str:
    return text.strip().splitlines()[-1]


# -- the rules --------------------------------------------------------------------------------------


def test_one_miss_in_50_at_99_percent_passes_and_23_of_50_inside_fails() -> None:
    ok = judge(RunCounts(inside=49, inside_total=50, confidence=0.99, x0_norm=1.0, peak_norm=1.0))
    assert ok.ok and ok.exit_code == 0
    bad = judge(RunCounts(inside=23, inside_total=50, confidence=0.99, x0_norm=1.0, peak_norm=1.0))
    assert bad.kinds == (OUTSIDE,) and bad.exit_code == EXIT_CODES[OUTSIDE]
    # the tail against the sum of the binomial terms (tolerance: float64 round-off of 28 terms, 1e-12 relative)
    direct = sum(math.comb(50, j) * 0.01**j * 0.99 ** (50 - j) for j in range(27, 51))
    assert abs(binomial_tail(27, 50, 0.01) - direct) <= 1e-12 * direct
    assert binomial_tail(1, 50, 0.01) == pytest.approx(1 - 0.99**50, rel=1e-12)
    assert binomial_tail(1, 50, 0.01) > CONTAINMENT_LEVEL
    # no stated confidence (0: the estimate only): no containment claim to test
    assert judge(RunCounts(inside=0, inside_total=50, confidence=0.0, x0_norm=1.0, peak_norm=1.0)).ok


def test_divergence_is_growth_over_the_initial_norm_or_anything_non_finite() -> None:
    limit = DIVERGED_GROWTH * 0.5
    assert judge(RunCounts(x0_norm=0.5, peak_norm=limit)).ok
    assert judge(RunCounts(x0_norm=0.5, peak_norm=np.nextafter(limit, np.inf))).kinds == (DIVERGED,)
    assert judge(RunCounts(x0_norm=0.5, peak_norm=1.0, finite=False)).kinds == (DIVERGED,)
    assert judge(RunCounts(x0_norm=0.5, peak_norm=float("nan"))).kinds == (DIVERGED,)
    # a run from rest is measured from the floor
    assert judge(RunCounts(x0_norm=0.0, peak_norm=DIVERGED_GROWTH * DIVERGED_FLOOR)).ok
    assert not judge(RunCounts(x0_norm=0.0, peak_norm=2 * DIVERGED_GROWTH * DIVERGED_FLOOR)).ok


def test_uncertified_inputs_count_only_for_a_certifying_method_and_the_largest_code_wins() -> None:
    c = RunCounts(
        applied=100,
        certified=95,
        uncertified={"no solution": 5},
        certifies=True,
        inside=20,
        inside_total=95,
        confidence=0.99,
        x0_norm=1.0,
        peak_norm=1e6,
    )
    v = judge(c)
    assert v.kinds == (UNCERTIFIED, OUTSIDE, DIVERGED)
    assert v.exit_code == max(EXIT_CODES.values()) == EXIT_CODES[DIVERGED]
    assert "5 of 100 applied inputs not certified (no solution 5)" in v.line()
    assert len(set(EXIT_CODES.values())) == 3 and not {1, 2} & set(EXIT_CODES.values())
    assert judge(RunCounts(applied=100, certified=0, certifies=False, x0_norm=1.0, peak_norm=1.0)).ok  # D-MPC, L1


# -- a certificate without a solution on the wire -----------------------------------------------------


def _none_decision():
    from rdlmpc.agents.base import ControlDecision, LMICertificate

    nan = float("nan")
    cert = LMICertificate(
        gamma=nan,
        Q=np.full((2, 2), nan),
        F=np.full((1, 2), nan),
        K=np.full((1, 2), nan),
        alpha=nan,
        beta=0.1096,
        status="none",
        fallback=True,
        solver_status="infeasible",
        lmi_min_eig=(nan, nan),
        lmi_names=("decrease", "input"),
        solve_time=0.006,
        applied="none",
        margin=nan,
        x_hat=np.array([0.5, 0.0]),
        z_hat=np.array([-0.3, 0.0]),
        chi2=9.21,
    )
    return ControlDecision(u=np.zeros(1), certificate=cert)


def test_a_certificate_without_a_solution_round_trips_on_the_wire_and_through_mcap(tmp_path) -> None:
    """The carts' tick 0 (agent 0 finds no solution of eq. 20: alpha NaN): no certificate in force, and the
    tick's Control says so, bit for bit."""
    from rdlmpc.agents.outbox import CertificateIssuer, decision_messages, uncertified_control
    from rdlmpc.protocol.fields import ProtocolError
    from rdlmpc.protocol.mcapread import read_run
    from rdlmpc.protocol.messages import NO_CERTIFICATE, Control

    d = _none_decision()
    plan = np.zeros((0, 1))
    msg, cert = decision_messages(CertificateIssuer(), "r1", 0, 0, d, d.u, "none", 0.01, plan, [])
    assert cert is None and msg.certificate == NO_CERTIFICATE
    back = Control.decode(msg.encode(), run="r1")
    assert back.status == "none" and math.isnan(back.alpha) and back.beta == 0.1096 and back.applied == "none"
    assert back.encode() == msg.encode()
    with pytest.raises(ProtocolError, match="Control.alpha: NaN allowed only without a certificate in force"):
        dataclasses.replace(msg, certificate=0)
    # a certificate that cannot go on the wire (inf) goes out as status 'none', saying why
    bad = uncertified_control("r1", 1, 0, d, d.u, 0.01, plan, [1], "certificate not publishable: inf")
    assert bad.status == "none" and bad.neighbours_missing == (1,) and "inf" in bad.detail
    assert bad.certificate == NO_CERTIFICATE
    path = tmp_path / "c.mcap"
    _write_mcap(path, [msg, bad])
    got = [m for _, _, m in read_run(str(path)).of_type(Control)]
    assert [m.encode() for m in got] == [msg.encode(), bad.encode()]


def _write_mcap(path: Path, messages) -> None:
    """``messages`` recorded as the recorder records them (its receipt check, its views at close)."""
    from rdlmpc.protocol.keys import link_key
    from rdlmpc.protocol.mcaplog import McapRecorder

    with McapRecorder(path, metadata={"test": {"what": "controls"}}, run="r1", n_links=2) as rec:
        for t, m in enumerate(messages):
            rec.write(link_key("r1", m.link, m.TOPIC), m.encode(), 1_000 + t)


# -- the solver: no NaN in, no panic text out ---------------------------------------------------------


def _tiny_problem():
    import cvxpy as cp

    from rdlmpc.agents.fastsolve import compile_problem

    a = cp.Parameter(2, name="a")
    S = cp.Variable((2, 2), symmetric=True, name="S")
    prob = cp.Problem(cp.Minimize(cp.trace(S) + a @ cp.diag(S)), [S >> np.eye(2)])
    return compile_problem(prob, {"iterative_refinement_enable": False}), prob, {"a": a}, {"S": S}


def test_non_finite_data_never_reach_clarabel_on_either_backend(monkeypatch) -> None:
    import clarabel
    import cvxpy as cp

    from rdlmpc.agents.compiled import NONFINITE_DATA
    from rdlmpc.agents.fastsolve import solve_cvxpy

    compiled, prob, params, variables = _tiny_problem()
    assert compiled.solve({"a": np.array([0.5, 1.0])}).status == "optimal"

    def never(*_a, **_k):
        raise AssertionError("Clarabel called with non-finite data")

    monkeypatch.setattr(clarabel, "DefaultSolver", never)
    monkeypatch.setattr(cp.Problem, "solve", never)
    for bad in (np.array([np.nan, 1.0]), np.array([np.inf, 1.0])):
        got = compiled.solve({"a": bad})
        assert got.status == "solver_error" and got.error == NONFINITE_DATA and got.values is None
        res = solve_cvxpy(prob, params, variables, {"a": bad})
        assert res.failed and NONFINITE_DATA in res.status


def test_strip_panics_keeps_everything_but_rusts_panic_output() -> None:
    from rdlmpc.protocol.solverguard import strip_panics

    text, msgs = strip_panics("a warning\n" + RUST_PANIC + "after\n")
    assert text == "a warning\nafter\n"
    assert msgs == ["Eigval error: Eigen(1)"]
    short = (
        "\nthread '<unnamed>' panicked at src/x.rs:1:2:\nboom\n"
        "note: run with `RUST_BACKTRACE=1` environment variable to display a backtrace\n"
    )
    assert strip_panics(short * 2) == ("", ["boom"] * 2)


def test_a_clarabel_panic_is_one_counted_line_and_no_rust_text(capfd, monkeypatch) -> None:
    """The panic injected as it happens: Rust's hook writes its text to descriptor 2, then pyo3 raises
    PanicException. Under the guard the text is swallowed and counted, the rest of stderr kept, the solve
    retried with iterative refinement (the measured cause), and the hook sees the message once per panic."""
    import clarabel

    from rdlmpc.agents import compiled as compiled_mod
    from rdlmpc.protocol.solverguard import StderrGuard

    compiled, _, _, _ = _tiny_problem()
    real = clarabel.DefaultSolver
    tries: list[bool] = []

    class PanicException(BaseException):
        pass

    def solver(P, q, A, b, cones, settings):
        tries.append(settings.iterative_refinement_enable)
        if not settings.iterative_refinement_enable:
            os.write(2, RUST_PANIC.encode())
            raise PanicException("Eigval error: Eigen(1)")
        return real(P, q, A, b, cones, settings)

    guard, seen = StderrGuard(), []
    monkeypatch.setattr(clarabel, "DefaultSolver", solver)
    monkeypatch.setattr(compiled_mod, "_HOOKS", {"guard": guard, "panicked": seen.append})
    os.write(2, b"before\n")
    got = compiled.solve({"a": np.array([0.5, 1.0])})
    assert tries == [False, True]
    assert got.status == "optimal" and got.error.startswith("PanicException: Eigval error: Eigen(1); re-solved")
    assert seen == ["Eigval error: Eigen(1)"] and guard.panics == 1
    err = capfd.readouterr().err
    assert err == "before\n"


# -- the commands -----------------------------------------------------------------------------------


def test_simulate_exits_4_when_inputs_come_from_plans_and_0_when_that_is_only_reported(tmp_path) -> None:
    """``run.decide_every = 2``: each agent decides every other tick; the plant applies its plan between,
    which nothing certifies: B = every applied input (3 agents x 20 ticks), A = the 30 decisions."""
    cfg = tmp_path / "every2.toml"
    cfg.write_text("[run]\nduration = 2.0\ndecide_every = 2\n")
    p = rdlmpc("simulate", "--config", str(cfg))
    assert p.returncode == EXIT_CODES[UNCERTIFIED]
    assert "applied inputs certified: 30/60 (not certified: scheduled 30)" in p.stdout
    assert last_line(p.stderr) == (
        "rdlmpc: control failed: uncertified: 30 of 60 applied inputs not certified (scheduled 30) (exit 4)"
    )
    assert_clean(p.stderr)
    cfg.write_text('[run]\nduration = 2.0\ndecide_every = 2\non_control_failure = "report"\n')
    p = rdlmpc("simulate", "--config", str(cfg))
    assert p.returncode == 0 and last_line(p.stderr).endswith('(reported only: run.on_control_failure = "report")')


def test_simulate_exits_6_when_no_certificate_exists_and_the_chain_diverges_without_a_panic_trace(tmp_path) -> None:
    """The chain at uncertainty 1.0 (the issue's 0.8 certifies since the kappa rule): eq. 20 infeasible
    at every tick, u = 0, the chain diverges
    (past 100 x ||x(0)|| by t = 6 s); Clarabel panics on one of the LMIs (this build, AMD EPYC): one line."""
    cfg = tmp_path / "chain10.toml"
    cfg.write_text("[run]\nduration = 6.0\n" + CHAIN_10)
    p = rdlmpc("simulate", "--config", str(cfg))  # refused before the run: no certificate can exist
    assert p.returncode == 2 and "refused before the run: agent 'link0' at vertex 0 is not stabilisable" in p.stderr
    cfg.write_text("[run]\nduration = 6.0\npreflight = false\n" + CHAIN_10)  # run anyway: the failure is loud
    p = rdlmpc("simulate", "--config", str(cfg))
    assert p.returncode == EXIT_CODES[DIVERGED]
    # No certificate can exist (an uncontrollable unit mode at a vertex); the few ticks where eq. 20 passes its
    # tolerance (the model-error bound keeps the estimate near the truth) fail the check of (*), or are noise.
    got = re.search(r"applied inputs certified: (\d+)/180 \(.*no solution (\d+)", p.stdout)
    assert got and int(got[1]) <= 18 and int(got[2]) >= 90, p.stdout
    line = last_line(p.stderr)
    assert line.startswith("rdlmpc: control failed: uncertified: ") and "of 180 applied inputs" in line
    assert "diverged: max ||x(k)||" in line
    assert line.endswith("(exit 6)")
    assert_clean(p.stderr)
    assert sum("solver panics:" in s for s in p.stderr.splitlines()) <= 1


def test_simulate_exits_5_when_the_true_state_leaves_the_certified_set(monkeypatch, capsys) -> None:
    """A bias on every measurement (50 noise deviations, injected into the plant) puts the estimate, and the
    certified set around it, off the true state: far more misses than 1 % allows."""
    from rdlmpc.launch import cli
    from rdlmpc.plant import plant as plant_mod

    measure = plant_mod.SystemPlant.measure
    monkeypatch.setattr(plant_mod.SystemPlant, "measure", lambda self: measure(self) + 0.05)
    assert cli.main(["simulate", "--duration", "3"]) == EXIT_CODES[OUTSIDE]
    err = capsys.readouterr().err
    assert "outside: true state inside the certified set on" in last_line(err) and last_line(err).endswith("(exit 5)")


def test_the_api_raises_control_failed_with_the_trajectory_unless_reported(tmp_path) -> None:
    from rdlmpc.launch.api import ControlFailed, load_config, simulate

    cfg = load_config(preset="paper").replace(run={"duration": 2.0, "decide_every": 2})
    with pytest.raises(ControlFailed) as info:
        simulate(cfg)
    assert info.value.verdict.kinds == (UNCERTIFIED,) and info.value.trajectory.u.shape == (20, 3)
    tr = simulate(cfg.replace(run={"on_control_failure": "report"}))
    assert tr.verdict.kinds == (UNCERTIFIED,) and tr.verdict.counts.applied == 60
    assert simulate(cfg.replace(run={"decide_every": 1})).verdict.ok


# -- over the network: real processes, the file alone ------------------------------------------------


@pytest.mark.network
def test_a_run_without_certificates_publishes_them_counts_every_input_and_exits_4(tmp_path) -> None:
    """The chain at uncertainty 1.0 over real processes, 2 s: every tick's certificate part is published with
    its NaNs and no certificate in force (none missing), none certifies, B counts every input the plant
    applied; `rdlmpc run` and `rdlmpc replay` of the file exit 4 with the same last line; no node's log
    holds Rust's text; a node whose solver panicked says so in one line."""
    from rdlmpc.launch.inforce import decisions
    from rdlmpc.launch.replay import summarise
    from rdlmpc.protocol.mcapread import read_run

    cfg = tmp_path / "chain10.toml"
    cfg.write_text("[run]\nduration = 2.0\ninput_deadline = 5.0\npreflight = false\n" + CHAIN_10)
    out = tmp_path / "run.mcap"
    p = rdlmpc("run", "--config", str(cfg), "--out", str(out), "--quiet")
    assert p.returncode == EXIT_CODES[UNCERTIFIED]
    got = re.search(r"applied inputs certified: (\d+)/60 \(.*no solution (\d+)", p.stdout)
    assert got and int(got[1]) <= 6 and int(got[2]) >= 30, p.stdout
    assert "Certificate  missing     0" in p.stdout
    run_line = last_line(p.stderr)
    assert run_line.startswith("rdlmpc: control failed: uncertified: ") and run_line.endswith("(exit 4)")
    assert_clean(p.stderr)
    certs = [d.certificate for d in decisions(read_run(str(out)), False).by_tick.values()]
    none = [c for c in certs if c.status == "none"]
    assert len(certs) == 60 and len(none) == int(got[2]) and all(math.isnan(c.alpha) for c in none)
    s = summarise(str(out))
    assert (s.inputs_applied, s.inputs_certified, s.uncertified["no solution"]) == (60, int(got[1]), len(none))
    logs = "".join(f.read_text() for f in (tmp_path / "run.logs" / "logs").glob("*.log"))
    for word in RUST_TEXT:
        assert word not in logs, word
    assert logs.count("the solver panicked (Clarabel:") <= 3  # at most one line per agent
    r = rdlmpc("replay", str(out))
    assert r.returncode == EXIT_CODES[UNCERTIFIED] and last_line(r.stderr) == run_line


@pytest.mark.network
def test_replay_counts_every_applied_input_as_the_reference_loop_does(tmp_path) -> None:
    """``decide_every = 2`` over real processes (lockstep): B = 60 with the 30 scheduled inputs in it, the
    same counts, reasons and verdict as the reference loop of the same config."""
    from rdlmpc.agents.reference import simulate
    from rdlmpc.launch.replay import summarise
    from rdlmpc.launch.summary_text import format_applied
    from rdlmpc.protocol.config import load

    cfg_path = tmp_path / "every2.toml"
    cfg_path.write_text("[run]\nduration = 2.0\ndecide_every = 2\n")
    out = tmp_path / "every2.mcap"
    p = rdlmpc("run", "--config", str(cfg_path), "--out", str(out), "--quiet")
    assert p.returncode == EXIT_CODES[UNCERTIFIED]
    s = summarise(str(out))
    cfg = load(str(cfg_path))
    ref = simulate(cfg.scenario, cfg.run.method, cfg.method_params, decide_every=2).verdict.counts
    assert (s.inputs_applied, s.inputs_certified, s.uncertified) == (ref.applied, ref.certified, ref.uncertified)
    assert (s.inputs_applied, s.scheduled_inputs) == (60, 30)
    assert format_applied(s).startswith("applied inputs certified: 30/60 (")
    assert s.verdict.line() == judge(ref).line()


def test_the_paper_method_as_published_claims_no_certified_input_so_its_uncertified_inputs_are_no_failure() -> None:
    """``certify_input = "off"`` (``rd-lmpc-paper``) makes no claim for its applied input: the verdict counts its
    inputs but does not fail the run on them; the certified default is held to every input."""
    from rdlmpc.agents.methods import Method, certifies_inputs
    from rdlmpc.agents.rdlmpc_params import RDLMPCParams
    from rdlmpc.launch.api import load_config, simulate

    assert certifies_inputs(Method.RD_LMPC, RDLMPCParams()) and certifies_inputs(Method.C_MPC, RDLMPCParams())
    assert not certifies_inputs(Method.RD_LMPC, RDLMPCParams(certify_input="off", confidence=0.0))
    assert not certifies_inputs(Method.D_MPC, RDLMPCParams())
    cfg = load_config(preset="paper")
    cfg = dataclasses.replace(
        cfg,
        run=dataclasses.replace(cfg.run, duration=2.0),
        rd_lmpc=dataclasses.replace(cfg.rd_lmpc, certify_input="off", confidence=0.0),
    )
    tr = simulate(cfg)
    counts = tr.verdict.counts
    assert counts.applied == 60 and counts.certified < counts.applied  # the unchecked QP input misses (*) here
    assert not counts.certifies and tr.verdict.ok
