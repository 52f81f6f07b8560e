"""The stress study (``rdlmpc compare --stress``): the spread scaling, the failure rules and the sweep, end to end.

Tolerances: the scaling is ``V + (s - 1)(V - c)`` in float64, a few roundings of numbers of order
``max |V|``, so the centre and the offsets are compared at ``SCALE_RTOL`` (100 ulp) of that size.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rdlmpc.agents.base import LMICertificate
from rdlmpc.launch.stress import (
    Level,
    Outcome,
    Variation,
    _certified,
    allowed_outside,
    failures_of,
    stressed_config,
    sweep,
    verdict,
)
from rdlmpc.launch.stress_report import load_study, stress_table
from rdlmpc.launch.variants import RD_LMPC_PAPER
from rdlmpc.plant.discrete import discretise, zoh
from rdlmpc.plant.model import ChainSpec
from rdlmpc.plant.stress import widen
from rdlmpc.plant.system import Agent, Coupling, System
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol.config import preset

ROOT = Path(__file__).resolve().parent.parent
#: 100 ulp relative to the matrices' size (module docstring).
SCALE_RTOL = 100 * np.finfo(float).eps


def carts() -> System:
    """The issue's two carts: continuous time, uncertain mass in [1, 2] kg, couplings given per vertex."""
    A = ([[0.0, 1.0], [-0.5, -0.2]], [[0.0, 1.0], [-0.25, -0.1]])
    B = ([[0.0], [1.0]], [[0.0], [0.5]])
    cpl = ([[0.0, 0.0], [0.5, 0.2]], [[0.0, 0.0], [0.25, 0.1]])
    agents = (
        Agent("r0", A, B, u_max=[2.0], x0=[0.5, 0.0], C=[[1.0, 0.0]]),
        Agent("r1", A, B, u_max=[2.0], x0=[-0.3, 0.0], C=[[1.0, 0.0]]),
    )
    return System(agents, (Coupling("r1", "r0", cpl), Coupling("r0", "r1", cpl)), time="continuous")


def systems() -> dict[str, System]:
    return {"carts": carts(), **{p: preset(p).system_spec for p in ("paper", "platoon", "ring", "kbm")}}


def vertex_sets(system: System) -> list[tuple[np.ndarray, ...]]:
    """Every vertex family the scaling acts on: each agent's A and B, each coupling given per vertex."""
    out = [fam for a in system.agents for fam in (a.A, a.B)]
    return out + [c.A for c in system.couplings if len(c.A) > 1]


@pytest.mark.parametrize("name", ["carts", "paper", "platoon", "ring", "kbm"])
def test_a_spread_of_one_is_the_same_system(name: str) -> None:
    s = systems()[name]
    assert widen(s, 1.0) == s  # every matrix bit for bit (System.__eq__ compares the file forms)
    assert widen(s, 1) == s


@pytest.mark.parametrize("name", ["carts", "paper", "ring"])
@pytest.mark.parametrize("s", [0.0, 0.5, 3.0, 8.0])
def test_the_centre_stays_and_each_vertex_moves_to_s_times_its_offset(name: str, s: float) -> None:
    old = systems()[name]
    new = widen(old, s)
    assert new.time == old.time and new.name == old.name
    for before, after in zip(vertex_sets(old), vertex_sets(new), strict=True):
        c = np.mean(before, axis=0)
        tol = SCALE_RTOL * max(1.0, s) * max(float(np.abs(before).max()), 1.0)
        np.testing.assert_allclose(np.mean(after, axis=0), c, rtol=0, atol=tol)
        for v, w in zip(before, after):
            np.testing.assert_allclose(w - c, s * (v - c), rtol=0, atol=tol)
    for a, b in zip(old.couplings, new.couplings):  # one matrix for every vertex: nothing to spread
        if len(a.A) == 1:
            assert np.array_equal(a.A[0], b.A[0])


def test_on_the_chain_the_spread_is_the_uncertainty_parameter() -> None:
    """The brief: on the paper's chain, widening by s is ``chain.uncertainty`` times s (to one rounding)."""
    for s in (3.0, 4.0, 7.5):
        w, ref = widen(ChainSpec(uncertainty=0.2).system(), s), ChainSpec(uncertainty=0.2 * s).system()
        for a, b in zip(w.agents, ref.agents):
            for x, y in zip(a.A, b.A):
                np.testing.assert_allclose(x, y, rtol=0, atol=SCALE_RTOL)


def test_a_continuous_system_is_widened_before_it_is_discretised() -> None:
    """The discrete vertices are the ZOH of the widened continuous ones, not the discrete vertices widened
    (the two differ: ``expm`` is not affine), and the nominal (centre) model is the centre's ZOH."""
    s, Ts = 4.0, 0.1
    old, new = carts(), widen(carts(), s)
    d = discretise(new, Ts)
    for i, a in enumerate(new.agents):
        for l in range(a.n_vertices):
            D = np.hstack([new.coupling(i, j, l) for j in new.neighbours(i)])
            Phi, G = zoh(a.A[l], np.hstack([a.B[l], D]), Ts)
            np.testing.assert_allclose(d.vertices[i][l].A, Phi, rtol=0, atol=SCALE_RTOL)
            np.testing.assert_allclose(d.vertices[i][l].D, G[:, 1:], rtol=0, atol=SCALE_RTOL)
    d_old = discretise(old, Ts)
    Phis = [m.A for m in d_old.vertices[0]]
    c = np.mean(Phis, axis=0)
    scaled_discrete = [c + s * (P - c) for P in Phis]
    # expm's curvature: O(Ts^2 |s dA|^2 / 2) ~ 5e-4 here, far above rounding (SCALE_RTOL)
    assert max(np.abs(scaled_discrete[l] - d.vertices[0][l].A).max() for l in range(2)) > 1e6 * SCALE_RTOL
    np.testing.assert_allclose(d.nominal[0].A, d_old.nominal[0].A, rtol=0, atol=SCALE_RTOL)


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), True, "2"])
def test_a_bad_spread_factor_is_refused_in_one_line(bad) -> None:
    with pytest.raises(ConfigError, match="spread factor"):
        widen(carts(), bad)


def test_the_stressed_config_runs_the_variant_on_the_widened_system_under_the_variation() -> None:
    cfg = preset("paper")
    c = stressed_config(cfg, RD_LMPC_PAPER, 1.0, Variation.parse("switching:1"), 3)
    assert c.system_spec == cfg.system_spec  # x 1: the preset's own system, written out
    assert (c.uncertainty.kind, c.uncertainty.hold, c.run.seed, c.run.method) == ("switching", 1, 3, "rd-lmpc")
    assert (c.rd_lmpc.certify_input, c.rd_lmpc.confidence) == ("off", 0.0)
    c4 = stressed_config(cfg, "rd-lmpc", 4.0, Variation.parse("random:5"), 0)
    assert c4.system_spec == widen(cfg.system_spec, 4.0)
    assert (c4.rd_lmpc.certify_input, c4.rd_lmpc.confidence) == (cfg.rd_lmpc.certify_input, cfg.rd_lmpc.confidence)
    for bad in ("random", "sinusoid:3", "random:0", "switching:x"):
        with pytest.raises(ConfigError, match="--variations"):
            Variation.parse(bad)


# -- the failure rules on hand-made records -----------------------------------------------------------------------
def good(**kw) -> Outcome:
    base = dict(method="rd-lmpc", variation="random/20", spread=1.0, seed=0, cost=1.0, peak=1.0, final=0.05)
    return Outcome(**{**base, **kw})


def test_each_failure_is_named() -> None:
    assert failures_of(good()) == ()
    assert failures_of(good(finite=False, peak=float("inf"))) == ("regulation: not finite",)
    assert failures_of(good(peak=1001.0)) == ("regulation: diverged",)
    assert failures_of(good(final=0.51))[0].startswith("regulation: final")
    assert failures_of(good(final=0.5)) == ()  # at the fraction: still regulated
    assert failures_of(good(input_excess=0.01))[0].startswith("bound: input")
    assert failures_of(good(claims=300, uncertified=1)) == ("certify: 1/300 agent-ticks",)
    assert failures_of(good(error="ValueError: x")) == ("error: ValueError: x",)
    assert failures_of(good(note="c_mpc.max_vertices", final=9.0)) == ()  # not run: neither held nor failed
    both = failures_of(good(final=0.9, claims=10, uncertified=10))
    assert [f.split(":")[0] for f in both] == ["regulation", "certify"]


def test_the_containment_test_allows_what_the_confidence_allows() -> None:
    """With 300 agent-ticks at 0.99 the binomial's 99.9 % quantile of the outside count is the limit:
    one more outside fails; at confidence 0 (the paper variant) nothing is claimed."""
    n, conf = 300, 0.99
    k = allowed_outside(n, conf)
    from scipy.stats import binom

    assert binom.cdf(k, n, 1 - conf) >= 0.999 > binom.cdf(k - 1, n, 1 - conf)
    at = good(confidence=conf, inside_total=n, inside=n - k, bound_held=n)
    assert failures_of(at) == ()
    over = failures_of(good(confidence=conf, inside_total=n, inside=n - k - 1, bound_held=n))
    assert len(over) == 1 and over[0].startswith("bound: certified set")
    beta = failures_of(good(confidence=conf, inside_total=n, inside=n, bound_held=n - k - 1))
    assert len(beta) == 1 and beta[0].startswith("bound: interaction bound")
    assert failures_of(good(confidence=0.0, inside_total=n, inside=0, bound_held=0)) == ()


def test_what_certifies_a_tick_depends_on_what_the_method_claims() -> None:
    """RD-LMPC certifies its applied input (the margin of (*)); the paper's RD-LMPC and C-MPC only claim an LMI
    solution at the tick (a fallback or none is a tick without one)."""

    def cert(**kw) -> LMICertificate:
        base = dict(
            gamma=2.0,
            Q=np.eye(2),
            F=np.zeros((1, 2)),
            K=np.zeros((1, 2)),
            alpha=1.0,
            beta=1.0,
            status="optimal",
            fallback=False,
            solver_status="optimal",
            lmi_min_eig=(),
            lmi_names=(),
            solve_time=0.0,
            applied="qp",
            margin=0.1,
        )
        return LMICertificate(**{**base, **kw})

    assert _certified(cert(), "rd-lmpc") and _certified(cert(), RD_LMPC_PAPER)
    assert _certified(cert(margin=-1.9e-9), "rd-lmpc")  # within MARGIN_TOL * gamma
    assert not _certified(cert(margin=-1e-6), "rd-lmpc") and _certified(cert(margin=-1e-6), RD_LMPC_PAPER)
    assert not _certified(cert(margin=float("nan")), "rd-lmpc")
    assert not _certified(cert(applied="none", status="none"), "rd-lmpc")
    assert _certified(cert(status="fallback", fallback=True), "rd-lmpc")  # the last gains certify this input
    assert not _certified(cert(status="fallback", fallback=True), RD_LMPC_PAPER)
    assert not _certified(cert(status="fallback", fallback=True, applied=""), "c-mpc")
    assert not _certified(None, "rd-lmpc")


def test_the_sweep_stops_at_each_variations_first_failure_and_the_verdict_reads_it() -> None:
    """A hand-made method that holds spreads below 4 at random/20, below 2 at random/1 and nothing at switching/1."""
    limit = {"random/20": 4.0, "random/1": 2.0, "switching/1": 0.5}
    ran = []

    def run_level(v: str, s: float) -> Level:
        ran.append((v, s))
        bad = s >= limit[v]
        return Level(
            v, s, (good(variation=v, spread=s, final=0.9 if bad else 0.05), good(variation=v, spread=s, seed=1))
        )

    spreads, variations = (8.0, 1.0, 2.0, 4.0), ("random/20", "random/1", "switching/1")
    levels = sweep(spreads, variations, run_level)
    assert ran == [
        ("random/20", 1.0),
        ("random/20", 2.0),
        ("random/20", 4.0),
        ("random/1", 1.0),
        ("random/1", 2.0),
        ("switching/1", 1.0),
    ]
    v = verdict(levels, variations)
    assert v.held == {"random/20": 2.0, "random/1": 1.0, "switching/1": None}
    assert v.fastest == "random/1"
    assert (v.first_failure.variation, v.first_failure.spread) == ("random/20", 4.0)
    assert v.first_failure.failures[0].startswith("regulation")  # one seed's failure fails the level
    ran.clear()
    assert len(sweep(spreads, variations, run_level, keep_going=True)) == 12 and len(ran) == 12
    assert verdict(sweep(spreads, variations, run_level, keep_going=True), variations).held == v.held


def test_a_method_that_cannot_run_ends_its_sweep_with_a_note() -> None:
    def run_level(v: str, s: float) -> Level:
        return Level(v, s, (good(method="c-mpc", note="c_mpc.max_vertices: 4096 vertices"),))

    levels = sweep((1.0, 2.0), ("random/20", "switching/1"), run_level)
    assert len(levels) == 1
    v = verdict(levels, ("random/20", "switching/1"))
    assert v.skipped.startswith("c_mpc.max_vertices") and v.first_failure is None and v.fastest is None


# -- end to end ---------------------------------------------------------------------------------------------------
def rdlmpc(*args: str, timeout: float = 280.0) -> subprocess.CompletedProcess:
    p = subprocess.run(
        [sys.executable, "-m", "rdlmpc.launch.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
    )
    print(f"$ rdlmpc {' '.join(args)}\n--- stdout\n{p.stdout}\n--- stderr\n{p.stderr[-4000:]}")
    return p


@pytest.mark.timeout(300)
def test_compare_stress_on_the_fast_preset_writes_the_table_the_runs_and_the_figure(tmp_path: Path) -> None:
    """Two spread levels, 1 s: every method fails the regulation rule in so short a run (a failure is a data
    point, the study goes on), ``--keep-going`` runs the second level anyway."""
    p = rdlmpc(
        "compare",
        "--stress",
        "fast",
        "--seeds",
        "1",
        "--duration",
        "1",
        "--spreads",
        "1",
        "2",
        "--variations",
        "switching:1",
        "--methods",
        "rd-lmpc",
        RD_LMPC_PAPER,
        "d-mpc",
        "--keep-going",
        "--out",
        str(tmp_path),
    )
    assert p.returncode == 0
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("stress: fast")]
    assert len(lines) == 6  # 3 methods x 2 spreads x 1 seed, one progress line each
    md = (tmp_path / "stress.md").read_text()
    for label in ("| fast | RD-LMPC |", "| fast | RD-LMPC (paper) |", "| fast | D-MPC |"):
        assert label in md
    assert "--stress fast" in md and "--spreads 1 2" in md  # the command that re-makes it
    runs = json.loads((tmp_path / "stress.json").read_text())["levels"]["fast"]
    assert sorted(runs) == sorted(["rd-lmpc", RD_LMPC_PAPER, "d-mpc"])
    for levels in runs.values():
        assert [lv["spread"] for lv in levels] == [1.0, 2.0]
        for lv in levels:
            o = lv["outcomes"][0]
            assert np.isfinite(o["cost"]) and o["error"] == ""
            assert lv["held"] == (not o["failures"])
    assert runs["rd-lmpc"][0]["outcomes"][0]["claims"] == 3 * 10  # 3 links x 10 ticks
    assert (tmp_path / "stress.png").stat().st_size > 0
    again = load_study([tmp_path / "stress.json"])  # read back, the same table
    assert stress_table(again) in md


def test_a_bad_stress_option_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from rdlmpc.launch.cli import main

    for args, text in ((["--variations", "often"], "--variations"), (["--spreads", "-1"], "--spreads")):
        code = main(["compare", "--stress", "fast", "--out", str(tmp_path / "out"), *args])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and err[0].startswith(f"rdlmpc: error: {text}:"), err
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_the_paper_variant_is_a_named_compare_method_beside_the_default() -> None:
    """``rd-lmpc-paper`` runs RD-LMPC with the QP's input uncertified and no estimation error in the certificate;
    every other setting as the config's, and its row right after RD-LMPC's."""
    from rdlmpc.launch.figstyle import COLOURS, LABELS, STYLES
    from rdlmpc.launch.variants import COMPARE_METHODS, base_method, variant_config

    assert COMPARE_METHODS[:2] == ("rd-lmpc", RD_LMPC_PAPER) and set(COMPARE_METHODS) >= {"c-mpc", "d-mpc", "l1"}
    cfg = preset("platoon")
    c = variant_config(cfg, RD_LMPC_PAPER)
    assert c.run.method == "rd-lmpc" and base_method(RD_LMPC_PAPER) == "rd-lmpc"
    assert (c.rd_lmpc.certify_input, c.rd_lmpc.confidence) == ("off", 0.0)
    assert c.rd_lmpc.alpha_search == cfg.rd_lmpc.alpha_search and c.system_spec == cfg.system_spec
    assert variant_config(cfg, "d-mpc").run.method == "d-mpc" and variant_config(cfg, "d-mpc").rd_lmpc == cfg.rd_lmpc
    assert all(m in LABELS and m in COLOURS and m in STYLES for m in COMPARE_METHODS)


def test_a_level_where_no_controller_can_exist_is_refused_before_the_run(tmp_path: Path) -> None:
    """The chain at spread 5 (chain.uncertainty 1.0): at the vertex alpha = -1 the angle's rate gain is zero, a
    unit mode no input reaches; every method is refused before it runs (the config's run.preflight), and the
    outcome says so instead of a divergence."""
    from rdlmpc.launch.stress import run_one
    from rdlmpc.protocol.config import preset

    o = run_one(preset("paper"), "d-mpc", 5.0, Variation.parse("switching:1"), 0, tmp_path)
    assert o.refused.startswith("agent 'link0' at vertex 0 is not stabilisable")
    assert failures_of(o) == (f"refused: {o.refused}",) and np.isnan(o.cost)


@pytest.mark.timeout(60)
def test_the_runtime_study_judges_a_recording_by_replays_counts() -> None:
    """``--runtime``'s verdicts come from the recording read once (:func:`recorded_outcome`), here the
    committed paper recording (tests/data, RD-LMPC, lockstep, 20 ticks x 3 agents, every input certified):
    each applied input is a claim, none uncertified, and the cost is replay's own figure (the same sum)."""
    from rdlmpc.launch.replay import summarise
    from rdlmpc.launch.stress import recorded_outcome
    from rdlmpc.protocol.mcapread import read_run

    path = str(Path(__file__).parent / "data" / "v2-paper.mcap")
    s = summarise(path)
    o = recorded_outcome(read_run(path), path, "rd-lmpc", "random/20", 1.0, 0, 0.0)
    assert o.error == "" and o.finite
    assert (o.claims, o.uncertified) == (s.inputs_applied, 0) == (60, 0)
    assert o.cost == s.cost
    assert 0 < o.final < o.peak and o.input_excess <= 0.0
    # a 2 s run is not yet regulated by the study's final-window rule; nothing else fails
    assert not [f for f in failures_of(o) if not f.startswith("regulation")], failures_of(o)
