"""``rdlmpc compare --stress``: what robustness buys. Each method on a preset under a wider and faster uncertainty.

The study widens the preset's polytope, every vertex's spread about the centre times ``s`` for ``s`` in
``--spreads`` (default 1, 2, 4, 8, 16; :func:`~rdlmpc.plant.stress.widen`, on the continuous matrices of a
continuous-time system: on the paper's chain ``chain.uncertainty`` times ``s``), at each ``lambda(t)`` of
``--variations``, slowest first (default ``random:20 random:5 random:1 switching:1``: ``[uncertainty] kind``
and ``hold``, ticks between redraws). At each variation the spread grows until the method first fails; a
failed run is a data point, never a crash. A level (variation, spread) is held when every seed holds it.

A run **fails** when (the names in the tables):

* ``bound``: an applied input beyond its bound ``|u| <= u_max`` (the plant saturates, so this checks the
  record), or, where the method states one at a confidence (RD-LMPC with ``rd_lmpc.confidence > 0``), the true
  state outside the certified set ``x_i' Q_i^-1 x_i <= 1`` or the neighbours' true ``||z||^2`` above ``beta`` on
  more agent-ticks than that confidence allows: more than the ``1 - CONTAINMENT_RISK`` quantile of a
  binomial(agent-ticks, 1 - confidence), so a controller meeting its confidence fails this with probability
  at most ``CONTAINMENT_RISK`` (0.1 %);
* ``regulation``: a state or input not finite, or ``max_k ||x(k)||`` above ``DIVERGENCE_FACTOR`` (1000) times
  ``||x(0)||`` (diverged), or the mean ``||x(k)||`` over the last ``REGULATION_WINDOW`` (a fifth) of the run above
  ``REGULATION_FRACTION`` (one half) of ``||x(0)||`` (not regulated);
* ``certify``: a certified method's agent-tick without a certificate. RD-LMPC: its applied input not
  certified by (*) (``applied`` ``none``, or a margin below ``-MARGIN_TOL gamma``); RD-LMPC as published
  (``rd-lmpc-paper``, whose QP input is uncertified by design) and C-MPC: a tick on which the LMI found no
  solution (status ``fallback`` or ``none``);
* ``error``: the run raised (a refused config, a solver error): its message.

Methods (``--methods``, default all): ``rd-lmpc``, ``rd-lmpc-paper`` (:mod:`~rdlmpc.launch.variants`),
``c-mpc`` (skipped with a note where the whole system has more vertices than ``--central-vertices``, default
``CENTRAL_VERTICES``, or ``c_mpc.max_vertices``: one step of the platoon's 16 takes seconds), ``d-mpc``, ``l1``.
Runs use the in-process reference loop (:func:`~rdlmpc.agents.reference.simulate`, as ``rdlmpc simulate``);
``--runtime`` runs each through the real processes instead. The verdicts are computed here from the run's
states, inputs and certificates (:func:`outcome_of`). Deterministic per seed; a solver's own output on
stderr (Clarabel's panics) goes to ``OUT/stress/solver.log``, counted per run. Writes ``OUT/stress.md``
(the tables), ``OUT/stress.json`` (every run) and ``OUT/stress.png`` (cost against spread per preset).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..agents.base import CERTIFIED_STATUSES
from ..agents.methods import Method
from ..agents.verdict import INSIDE_TOL
from ..agents.verdict import MARGIN_TOL as REPLAY_MARGIN_TOL
from ..plant.stress import widen
from ..plant.validate import ConfigError
from ..protocol.config import GENERATORS, RunConfig, from_dict
from .variants import base_method, variant_config

DEFAULT_SPREADS = (1.0, 2.0, 4.0, 8.0, 16.0)
DEFAULT_VARIATIONS = ("random:20", "random:5", "random:1", "switching:1")
#: The last fraction of the run over which the regulation is judged [-].
REGULATION_WINDOW = 0.2
#: Regulated: the mean ``||x||`` over that window at most this fraction of ``||x(0)||`` [-].
REGULATION_FRACTION = 0.5
#: Diverged: ``max ||x||`` above this many times ``||x(0)||`` [-].
DIVERGENCE_FACTOR = 1e3
#: Probability [-] that a controller meeting its stated confidence still fails the containment test.
CONTAINMENT_RISK = 1e-3
#: (*)'s margin accepted at the applied input, relative to ``gamma``: replay's tolerance [-].
MARGIN_TOL = REPLAY_MARGIN_TOL
#: Relative tolerance of the input bound and of ``x' Q^-1 x <= 1``: the verdict's (rounding) [-].
BOUND_TOL = INSIDE_TOL
#: C-MPC is run where the whole system has at most this many vertices (``--central-vertices``).
CENTRAL_VERTICES = 8


@dataclass(frozen=True)
class Variation:
    """A ``lambda(t)``: ``[uncertainty] kind`` and ``hold`` [ticks]; ``random:20`` or ``switching:1`` on the CLI."""

    kind: str
    hold: int

    @property
    def label(self) -> str:
        return f"{self.kind}/{self.hold}"

    @classmethod
    def parse(cls, text: str) -> "Variation":
        kind, _, hold = text.partition(":")
        if kind not in ("random", "switching") or not hold.isdigit() or int(hold) < 1:
            raise ConfigError(
                f"--variations: expected KIND:HOLD with KIND random or switching and HOLD an integer "
                f">= 1 (ticks), got {text!r}"
            )
        return cls(kind, int(hold))


@dataclass(frozen=True)
class Outcome:
    """What one run scored, and its verdict inputs (module docstring). Norms relative to ``||x(0)||``."""

    method: str
    variation: str
    spread: float
    seed: int
    cost: float = float("nan")
    peak: float = float("nan")
    final: float = float("nan")
    finite: bool = True
    input_excess: float = 0.0  # max |u| / u_max - 1 over the applied inputs
    claims: int = 0  # agent-ticks with a certificate claim (certified methods)
    uncertified: int = 0
    confidence: float = 0.0
    inside: int = 0
    inside_total: int = 0
    bound_held: int = 0
    solver_panics: int = 0
    error: str = ""
    note: str = ""  # a run not made (C-MPC past its vertex count): neither held nor failed
    refused: str = ""  # refused before the run (admission.preflight): the level is not held, and says why

    @property
    def failures(self) -> tuple[str, ...]:
        return failures_of(self)


def allowed_outside(total: int, confidence: float) -> int:
    """Most agent-ticks outside a set stated to hold at ``confidence`` before the containment test fails."""
    if total == 0 or confidence <= 0:
        return total
    from scipy.stats import binom

    return int(binom.ppf(1.0 - CONTAINMENT_RISK, total, 1.0 - confidence))


def failures_of(o: Outcome) -> tuple[str, ...]:
    """Why ``o`` failed (module docstring), each ``kind: detail``; empty when it held (or was not run)."""
    if o.note:
        return ()
    if o.refused:
        return (f"refused: {o.refused}",)
    if o.error:
        return (f"error: {o.error}",)
    out = []
    if not o.finite or not o.peak <= DIVERGENCE_FACTOR:
        out.append("regulation: diverged" if o.finite else "regulation: not finite")
    elif not o.final <= REGULATION_FRACTION:
        out.append(f"regulation: final ‖x‖ {o.final:.2f} of ‖x(0)‖")
    if o.input_excess > BOUND_TOL:
        out.append(f"bound: input {1 + o.input_excess:.3g} u_max")
    allowed = allowed_outside(o.inside_total, o.confidence)
    for what, held in (("certified set", o.inside), ("interaction bound", o.bound_held)):
        if o.inside_total - held > allowed:
            out.append(f"bound: {what} {100.0 * held / o.inside_total:.1f} % < {100 * o.confidence:g} %")
    if o.uncertified:
        out.append(f"certify: {o.uncertified}/{o.claims} agent-ticks")
    return tuple(out)


# -- the verdicts of one reference-loop run (small on purpose: replaced by the run result's own when it has them)
def outcome_of(tr, method: str, variation: str, spread: float, seed: int, confidence: float) -> Outcome:
    """The :class:`Outcome` of a :class:`~rdlmpc.agents.reference.Trajectory` (module docstring's definitions).

    Counted here from the trajectory; a result that carries its own counts (a run verdict) can feed
    :class:`Outcome` instead. The study's rules differ from a run verdict's where the study asks more: the
    interaction bound is tested too, the paper's variant is judged on its LMI solutions only (its input is
    uncertified by design), and the regulation has a final-window rule besides the divergence."""
    system = tr.system
    n = np.linalg.norm(tr.x, axis=1)
    scale = n[0] if n[0] > 0 else 1.0  # a system starting at the origin: absolute norms
    window = max(1, int(round(REGULATION_WINDOW * (len(n) - 1))))
    finite = bool(np.all(np.isfinite(tr.x)) and np.all(np.isfinite(tr.u)))
    excess = float(np.max(np.abs(tr.u) / system.u_max_vector()) - 1.0) if tr.u.size and finite else 0.0
    claims = uncertified = inside = total = held = 0
    base = base_method(method)
    for k, row in enumerate(tr.certificates):
        for i, c in enumerate(row):
            if not base.certified:
                continue
            claims += 1
            uncertified += not _certified(c, method)
            if base is not Method.RD_LMPC or confidence <= 0 or c is None or c.status == "none":
                continue
            xi = tr.x[k][system.state_slices[i]]
            total += 1
            inside += float(xi @ np.linalg.solve(c.Q, xi)) <= 1.0 + BOUND_TOL
            zz = sum(
                float(tr.x[k][system.state_slices[j]] @ tr.x[k][system.state_slices[j]]) for j in system.neighbours(i)
            )
            held += zz <= c.beta * (1.0 + BOUND_TOL)
    return Outcome(
        method=method,
        variation=variation,
        spread=spread,
        seed=seed,
        cost=tr.cost() if finite else math.inf,
        peak=float(np.max(n) / scale) if finite else math.inf,
        final=float(np.mean(n[-window:]) / scale) if finite else math.inf,
        finite=finite,
        input_excess=excess,
        claims=claims,
        uncertified=uncertified,
        confidence=confidence,
        inside=inside,
        inside_total=total,
        bound_held=held,
    )


def _certified(c, method: str) -> bool:
    """Whether one agent-tick's certificate certifies what the method claims (module docstring, ``certify``)."""
    if c is None:
        return False
    if method == Method.RD_LMPC:
        return c.applied in ("qp", "law") and bool(np.isfinite(c.margin)) and c.margin >= -MARGIN_TOL * abs(c.gamma)
    return c.status in CERTIFIED_STATUSES and not c.fallback


# -- the sweep: pure logic over a function that runs one level ----------------------------------------------------
@dataclass(frozen=True)
class Level:
    """One (variation, spread) of one method: every seed's outcome."""

    variation: str
    spread: float
    outcomes: tuple[Outcome, ...]

    @property
    def failures(self) -> tuple[str, ...]:
        """Every seed's reasons, each once, in order."""
        return tuple(dict.fromkeys(f for o in self.outcomes for f in o.failures))

    @property
    def skipped(self) -> str:
        return next((o.note for o in self.outcomes if o.note), "")

    @property
    def held(self) -> bool:
        return not self.failures and not self.skipped


def sweep(
    spreads: tuple[float, ...],
    variations: tuple[str, ...],
    run_level: Callable[[str, float], Level],
    keep_going: bool = False,
) -> list[Level]:
    """Per variation (slowest first), the spreads in increasing order until the first level not held
    (every one with ``keep_going``); a level skipped (a note) ends the method's sweep."""
    levels: list[Level] = []
    for v in variations:
        for s in sorted(spreads):
            lv = run_level(v, s)
            levels.append(lv)
            if lv.skipped:
                return levels
            if not lv.held and not keep_going:
                break
    return levels


@dataclass(frozen=True)
class Verdict:
    """A method's sweep in three figures: per variation the largest spread held (every smaller one held too; None:
    not even the smallest), the fastest variation held at the smallest spread, and the first level not held."""

    held: dict[str, float | None]
    fastest: str | None
    first_failure: Level | None
    skipped: str = ""


def verdict(levels: list[Level], variations: tuple[str, ...]) -> Verdict:
    held: dict[str, float | None] = {}
    for v in variations:
        best = None
        for lv in sorted((lv for lv in levels if lv.variation == v), key=lambda lv: lv.spread):
            if not lv.held:
                break
            best = lv.spread
        held[v] = best
    smallest = {
        v: min((lv for lv in levels if lv.variation == v), key=lambda lv: lv.spread, default=None) for v in variations
    }
    fastest = None
    for v in variations:
        if smallest[v] is None or not smallest[v].held:
            break
        fastest = v
    skipped = next((lv.skipped for lv in levels if lv.skipped), "")
    return Verdict(held, fastest, next((lv for lv in levels if not lv.held and not lv.skipped), None), skipped)


# -- running ------------------------------------------------------------------------------------------------------
def stressed_config(cfg: RunConfig, method: str, spread: float, variation: Variation, seed: int) -> RunConfig:
    """``cfg`` running ``method`` (a variant's settings too) on its system widened by ``spread``, under
    ``variation``, at ``seed``. Every agent follows the run's ``[uncertainty]`` (an agent's own is dropped)."""
    c = variant_config(cfg, method)
    system = widen(c.system_spec, spread)
    system = dataclasses.replace(system, agents=tuple(dataclasses.replace(a, uncertainty=None) for a in system.agents))
    d = {k: v for k, v in c.to_dict().items() if k not in ("system", "agent", "coupling", *GENERATORS)}
    d.update(system.to_dict())
    d["uncertainty"] = {
        **d["uncertainty"],
        "kind": variation.kind,
        "hold": variation.hold,
        "vertex": None,
        "weights": None,
    }
    d["run"] = {**d["run"], "seed": seed}
    return from_dict(d)


@contextmanager
def _stderr_to(path: Path) -> Iterator[Callable[[], int]]:
    """File descriptor 2 appended to ``path`` (a solver's panics print there from native code); yields a
    function that counts the panics written so far."""
    sys.stderr.flush()
    saved = os.dup(2)
    start = path.stat().st_size if path.exists() else 0
    with open(path, "ab") as f:
        os.dup2(f.fileno(), 2)
        try:
            yield lambda: path.read_bytes()[start:].count(b"panicked at")
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


def run_one(
    cfg: RunConfig,
    method: str,
    spread: float,
    variation: Variation,
    seed: int,
    out: Path,
    runtime: bool = False,
    central_vertices: int = CENTRAL_VERTICES,
) -> Outcome:
    """One run, never raising for a failure of the method: an error is a data point."""
    key = dict(method=method, variation=variation.label, spread=spread, seed=seed)
    base = base_method(method)
    if base.centralized:
        cfg = cfg.replace(c_mpc={"max_vertices": min(cfg.c_mpc.max_vertices, central_vertices)})
    try:
        c = stressed_config(cfg, method, spread, variation, seed)
    except ConfigError as exc:
        if base.centralized and "vertices" in str(exc):
            return Outcome(**key, note=str(exc).split(";")[0])
        return Outcome(**key, error=str(exc).split("\n")[0])
    confidence = c.rd_lmpc.confidence if base is Method.RD_LMPC else 0.0
    log = out / "solver.log"
    with _stderr_to(log) as panics:
        try:
            if runtime:
                o = _runtime_outcome(c, method, variation.label, spread, seed, out, confidence)
            else:
                from ..agents.reference import simulate
                from ..protocol.cachedir import cache_dir
                from ..protocol.problemcache import DiskProblemCache
                from .admission import Refused, preflight

                # as `rdlmpc simulate`: refused first where the config's checks fail (run.preflight), compiled
                # problems shared with other processes (the result is the same)
                cache = DiskProblemCache(cache_dir())
                try:
                    preflight(c, cache)
                except Refused as exc:
                    return dataclasses.replace(Outcome(**key, refused=_refusal(exc)), solver_panics=panics())
                tr = simulate(c.scenario, base.value, c.method_params, problems=cache)
                o = outcome_of(tr, method, variation.label, spread, seed, confidence)
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # noqa: BLE001 (a method's failure is recorded; pyo3's panics are BaseException)
            o = Outcome(**key, error=f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
        n = panics()
    return dataclasses.replace(o, solver_panics=n)


def _refusal(exc) -> str:
    """A refusal's first reason (:class:`~rdlmpc.launch.admission.Refused`), short enough for a table cell."""
    return exc.reasons[0].split(" (PBH")[0] if exc.reasons else str(exc)


def _runtime_outcome(
    c: RunConfig, method: str, variation: str, spread: float, seed: int, out: Path, confidence: float
) -> Outcome:
    """The same verdicts from a real multi-process run, read back through the replay code."""
    from ..protocol.mcapread import read_run
    from .compare import Interrupted
    from .run import launch

    path = out / "runs" / f"{method}-{variation.replace('/', '')}-x{spread:g}-seed{seed}.mcap"
    path.parent.mkdir(parents=True, exist_ok=True)
    res = launch(c, path, progress=False, overwrite=True)
    if res.interrupted:
        raise Interrupted(0, 0)
    try:
        log = read_run(path)
    except (OSError, ValueError) as exc:
        return Outcome(method=method, variation=variation, spread=spread, seed=seed, error=f"run: {exc}")
    o = recorded_outcome(log, str(path), method, variation, spread, seed, confidence, res.completed)
    return o if o.error == "" else dataclasses.replace(o, error=f"run: {res.reason}")


def recorded_outcome(
    log, path: str, method: str, variation: str, spread: float, seed: int, confidence: float, completed: bool = True
) -> Outcome:
    """The :class:`Outcome` of a recorded run (a :class:`~rdlmpc.protocol.mcapread.RunLog` read once), from
    replay's counts: what the ``--runtime`` study judges, by the rules :func:`outcome_of` applies in process."""
    from .compare import metrics_of
    from .recording import recording_of

    m = metrics_of(log, path, method, seed, completed)
    if not m.completed:
        return Outcome(method=method, variation=variation, spread=spread, seed=seed, error="not completed")
    rec = recording_of(log)  # x with the state after the last input, as the in-process trajectory has it
    cfg, x, u = rec.config, rec.x, rec.u
    n = np.linalg.norm(x, axis=1)
    scale = n[0] if n[0] > 0 else 1.0
    window = max(1, int(round(REGULATION_WINDOW * (len(n) - 1))))
    finite = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(u)))
    certified = base_method(method).certified
    # as in outcome_of: RD-LMPC claims each applied input; its paper variant and C-MPC each LMI solution
    claims = m.inputs_applied if method == Method.RD_LMPC else (m.certificates if certified else 0)
    ok = m.inputs_certified if method == Method.RD_LMPC else m.certificates_ok - m.fallbacks
    # containment is judged where the method states a confidence, as outcome_of counts it
    judged = base_method(method) is Method.RD_LMPC and confidence > 0
    contained = dict(inside=m.inside, inside_total=m.inside_total, bound_held=m.bound_held) if judged else {}
    return Outcome(
        method=method,
        variation=variation,
        spread=spread,
        seed=seed,
        cost=m.cost,
        peak=float(n.max() / scale),
        final=float(n[-window:].mean() / scale),
        finite=finite,
        input_excess=float(np.max(np.abs(u) / cfg.system_spec.u_max_vector()) - 1.0),
        claims=claims,
        uncertified=max(claims - ok, 0) if certified else 0,
        confidence=confidence if confidence > 0 else 0.0,
        **contained,
    )


@dataclass
class Study:
    """Every level run, per preset and method, with what the sweep was given."""

    spreads: tuple[float, ...]
    variations: tuple[str, ...]
    duration: float
    seeds: tuple[int, ...]
    levels: dict[str, dict[str, list[Level]]] = field(default_factory=dict)


def run_study(
    cfgs: dict[str, RunConfig],
    methods: tuple[str, ...],
    spreads: tuple[float, ...],
    variations: tuple[Variation, ...],
    seeds: tuple[int, ...],
    out: Path,
    runtime: bool = False,
    keep_going: bool = False,
    progress: bool = True,
    central_vertices: int = CENTRAL_VERTICES,
) -> Study:
    """The sweep of every method on every preset (module docstring); a line per run on stdout."""
    by_label = {v.label: v for v in variations}
    study = Study(tuple(spreads), tuple(by_label), next(iter(cfgs.values())).run.duration, tuple(seeds))
    (out / "stress").mkdir(parents=True, exist_ok=True)
    for name, cfg in cfgs.items():
        study.levels[name] = {}
        for method in methods:

            def run_level(v: str, s: float) -> Level:
                outcomes = []
                for seed in seeds:
                    t0 = time.perf_counter()
                    o = run_one(cfg, method, s, by_label[v], seed, out / "stress", runtime, central_vertices)
                    outcomes.append(o)
                    if progress:
                        what = o.note or "; ".join(o.failures) or "held"
                        print(
                            f"stress: {name} {method} {v} x{s:g} seed {seed}: cost {o.cost:.4g}, {what} "
                            f"({time.perf_counter() - t0:.1f} s)",
                            flush=True,
                        )
                return Level(v, s, tuple(outcomes))

            study.levels[name][method] = sweep(tuple(spreads), study.variations, run_level, keep_going)
    return study


__all__ = [
    "CENTRAL_VERTICES",
    "DEFAULT_SPREADS",
    "DEFAULT_VARIATIONS",
    "Level",
    "Outcome",
    "Study",
    "Variation",
    "Verdict",
    "allowed_outside",
    "failures_of",
    "outcome_of",
    "recorded_outcome",
    "run_one",
    "run_study",
    "stressed_config",
    "sweep",
    "verdict",
]
