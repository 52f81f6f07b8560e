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

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..agents.base import CERTIFIED_STATUSES
from ..agents.methods import Method
from ..agents.verdict import INSIDE_TOL
from ..plant.stress import widen
from ..plant.system import ConfigError
from ..protocol.config import GENERATORS, RunConfig, from_dict
from .replay import MARGIN_TOL as REPLAY_MARGIN_TOL
from .variants import COMPARE_METHODS, RD_LMPC_PAPER, base_method, variant_config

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
            raise ConfigError(f"--variations: expected KIND:HOLD with KIND random or switching and HOLD an integer "
                              f">= 1 (ticks), got {text!r}")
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
            zz = sum(float(tr.x[k][system.state_slices[j]] @ tr.x[k][system.state_slices[j]])
                     for j in system.neighbours(i))
            held += zz <= c.beta * (1.0 + BOUND_TOL)
    return Outcome(method=method, variation=variation, spread=spread, seed=seed, cost=tr.cost() if finite else math.inf,
                   peak=float(np.max(n) / scale) if finite else math.inf,
                   final=float(np.mean(n[-window:]) / scale) if finite else math.inf, finite=finite,
                   input_excess=excess, claims=claims, uncertified=uncertified, confidence=confidence, inside=inside,
                   inside_total=total, bound_held=held)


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


def sweep(spreads: tuple[float, ...], variations: tuple[str, ...], run_level: Callable[[str, float], Level],
          keep_going: bool = False) -> list[Level]:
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
    smallest = {v: min((lv for lv in levels if lv.variation == v), key=lambda lv: lv.spread, default=None)
                for v in variations}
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
    d["uncertainty"] = {**d["uncertainty"], "kind": variation.kind, "hold": variation.hold, "vertex": None,
                        "weights": None}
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


def run_one(cfg: RunConfig, method: str, spread: float, variation: Variation, seed: int, out: Path,
            runtime: bool = False, central_vertices: int = CENTRAL_VERTICES) -> Outcome:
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
                from ..protocol.problemcache import DiskProblemCache, cache_dir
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


def _runtime_outcome(c: RunConfig, method: str, variation: str, spread: float, seed: int, out: Path,
                     confidence: float) -> Outcome:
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


def recorded_outcome(log, path: str, method: str, variation: str, spread: float, seed: int, confidence: float,
                     completed: bool = True) -> Outcome:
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
    return Outcome(method=method, variation=variation, spread=spread, seed=seed, cost=m.cost,
                   peak=float(n.max() / scale), final=float(n[-window:].mean() / scale), finite=finite,
                   input_excess=float(np.max(np.abs(u) / cfg.system_spec.u_max_vector()) - 1.0),
                   claims=claims, uncertified=max(claims - ok, 0) if certified else 0,
                   confidence=confidence if confidence > 0 else 0.0, **contained)


@dataclass
class Study:
    """Every level run, per preset and method, with what the sweep was given."""

    spreads: tuple[float, ...]
    variations: tuple[str, ...]
    duration: float
    seeds: tuple[int, ...]
    levels: dict[str, dict[str, list[Level]]] = field(default_factory=dict)


def run_study(cfgs: dict[str, RunConfig], methods: tuple[str, ...], spreads: tuple[float, ...],
              variations: tuple[Variation, ...], seeds: tuple[int, ...], out: Path, runtime: bool = False,
              keep_going: bool = False, progress: bool = True, central_vertices: int = CENTRAL_VERTICES) -> Study:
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
                        print(f"stress: {name} {method} {v} x{s:g} seed {seed}: cost {o.cost:.4g}, {what} "
                              f"({time.perf_counter() - t0:.1f} s)", flush=True)
                return Level(v, s, tuple(outcomes))

            study.levels[name][method] = sweep(tuple(spreads), study.variations, run_level, keep_going)
    return study


# -- reporting ----------------------------------------------------------------------------------------------------
def _spread(s: float | None, top: float) -> str:
    return "none" if s is None else (f"≥ {s:g}" if s >= top else f"{s:g}")


def stress_table(study: Study) -> str:
    """Per preset and method: the largest spread held at each variation, the fastest variation held at the
    smallest spread, and what failed first (at which level)."""
    top = max(study.spreads)
    head = " | ".join(f"largest spread held, {v}" for v in study.variations)
    lines = [f"| preset | method | {head} | fastest λ(t) held at × {min(study.spreads):g} | failed first |",
             "|---|---|" + "---|" * len(study.variations) + "---|---|"]
    from .figstyle import LABELS

    for name, by_method in study.levels.items():
        for method, levels in by_method.items():
            v = verdict(levels, study.variations)
            if v.skipped:
                na = "n/a | " * (len(study.variations) + 1)
                lines.append(f"| {name} | {LABELS[method]} | {na}{v.skipped} |")
                continue
            cells = " | ".join(_spread(v.held[x], top) for x in study.variations)
            f = v.first_failure
            first = f"{f.variation} × {f.spread:g}: {'; '.join(f.failures)}" if f else "nothing (held every level)"
            lines.append(f"| {name} | {LABELS[method]} | {cells} | {v.fastest or 'none'} | {first} |")
    return "\n".join(lines)


def cost_table(study: Study) -> str:
    """Per preset, variation and method: the cost ``J`` (mean over seeds) at each spread run; ``*``: not held."""
    lines = []
    from .figstyle import LABELS

    for name, by_method in study.levels.items():
        for v in study.variations:
            spreads = sorted({lv.spread for lvs in by_method.values() for lv in lvs if lv.variation == v})
            if not spreads:
                continue
            lines += ["", f"{name}, λ(t) {v}: cost J (mean over seeds; * not held)", "",
                      "| method | " + " | ".join(f"× {s:g}" for s in spreads) + " |", "|---|" + "---|" * len(spreads)]
            for method, levels in by_method.items():
                at = {lv.spread: lv for lv in levels if lv.variation == v}
                cells = []
                for s in spreads:
                    lv = at.get(s)
                    if lv is None or lv.skipped:
                        cells.append("")
                        continue
                    c = float(np.mean([o.cost for o in lv.outcomes]))
                    cells.append(f"{c:.4g}{'' if lv.held else ' *'}")
                lines.append(f"| {LABELS[method]} | " + " | ".join(cells) + " |")
    return "\n".join(lines).lstrip("\n")


def stress_figure(study: Study, path: Path) -> list[Path]:
    """Cost against spread, one panel per preset and variation, one line per method; a cross where it failed."""
    from . import figstyle as fs

    presets = list(study.levels)
    with fs.style() as plt:
        fig, axes = plt.subplots(len(presets), len(study.variations), squeeze=False,
                                 figsize=(max(3.6 * len(study.variations), 6.0), 2.9 * len(presets) + 0.6))
        for r, name in enumerate(presets):
            for col, v in enumerate(study.variations):
                ax = axes[r][col]
                for method, levels in study.levels[name].items():
                    pts = sorted((lv for lv in levels if lv.variation == v and not lv.skipped),
                                 key=lambda lv: lv.spread)
                    if not pts:
                        continue
                    s = [lv.spread for lv in pts]
                    c = [min(float(np.mean([o.cost for o in lv.outcomes])), 1e30) for lv in pts]
                    ax.loglog(s, c, "-o", ms=3, color=fs.COLOURS[method], label=fs.LABELS[method])
                    bad = [(a, b) for a, b, lv in zip(s, c, pts) if not lv.held]
                    if bad:
                        ax.loglog(*zip(*bad), "x", ms=9, mew=2, color=fs.COLOURS[method])
                ax.set_xscale("log", base=2)
                ax.set_xticks(study.spreads, [f"{s:g}" for s in study.spreads])
                ax.minorticks_off()
                ax.set_title(f"{name}, λ(t) {v}")
                ax.set_xlabel("spread factor s [-]")
                ax.set_ylabel("cost J [-]")
        fig.suptitle("Cost against the spread (x: not held)")
        fs.finish(fig, [ax for row in axes for ax in row])
        return fs.save(fig, path.with_suffix(""), ("png",))


def write_study(study: Study, out: Path, command: str) -> Path:
    text = ["# Stress study: what robustness buys", "", f"`{command}`", "",
            f"{study.duration:g} s per run, seeds {', '.join(map(str, study.seeds))}; spreads "
            f"{', '.join(f'{s:g}' for s in study.spreads)}; λ(t) {', '.join(study.variations)} (slowest first).", "",
            stress_table(study), "", cost_table(study), "", "![cost against spread](stress.png)", ""]
    meta = {"spreads": study.spreads, "variations": study.variations, "duration": study.duration,
            "seeds": study.seeds, "command": command}
    levels = {name: {m: [{"variation": lv.variation, "spread": lv.spread, "held": lv.held,
                          "outcomes": [{**asdict(o), "failures": list(o.failures)} for o in lv.outcomes]} for lv in lvs]
                     for m, lvs in bm.items()} for name, bm in study.levels.items()}
    (out / "stress.json").write_text(json.dumps({"study": meta, "levels": levels}, indent=1))
    stress_figure(study, out / "stress.png")
    path = out / "stress.md"
    path.write_text("\n".join(text))
    return path


def load_study(paths: list[Path]) -> Study:
    """The studies written as ``stress.json`` (:func:`write_study`) back in one (e.g. presets run apart)."""
    study: Study | None = None
    for path in paths:
        data = json.loads(Path(path).read_text())
        meta, levels = data["study"], data["levels"]
        if study is None:
            study = Study(tuple(meta["spreads"]), tuple(meta["variations"]), meta["duration"], tuple(meta["seeds"]))
        for name, by_method in levels.items():
            study.levels[name] = {m: [Level(lv["variation"], lv["spread"], tuple(
                Outcome(**{k: v for k, v in o.items() if k != "failures"}) for o in lv["outcomes"]))
                for lv in lvs] for m, lvs in by_method.items()}
    if study is None:
        raise ConfigError("load_study: no stress.json given")
    return study


# -- the command line ---------------------------------------------------------------------------------------------
def add_options(c: argparse.ArgumentParser) -> None:
    """``compare``'s stress-study options (``--stress`` and its settings)."""
    c.add_argument("--stress", nargs="*", metavar="PRESET", default=None,
                   help="the stress study (launch/stress.py) on these presets (none: --preset/--config): each method's "
                        "uncertainty widened and sped up until it first fails; OUT/stress.md, .json, .png")
    c.add_argument("--spreads", type=float, nargs="+", default=list(DEFAULT_SPREADS),
                   help="--stress: factors on the vertices' spread about the centre (default 1 2 4 8 16)")
    c.add_argument("--variations", nargs="+", default=list(DEFAULT_VARIATIONS), metavar="KIND:HOLD",
                   help="--stress: lambda(t) kinds and holds [ticks], slowest first "
                        "(default random:20 random:5 random:1 switching:1)")
    c.add_argument("--keep-going", action="store_true", help="--stress: every spread, not only up to the first failure")
    c.add_argument("--central-vertices", type=int, default=CENTRAL_VERTICES, metavar="V",
                   help=f"--stress: C-MPC where the whole system has at most V vertices (default {CENTRAL_VERTICES})")
    c.add_argument("--runtime", action="store_true",
                   help="--stress: each run through the real processes (default: the in-process reference loop)")


def command(args: argparse.Namespace, config: Callable[[argparse.Namespace], RunConfig],
            output_dir: Callable[[str, str], Path]) -> int:
    """``rdlmpc compare --stress [PRESET ...]``; ``config`` and ``output_dir`` are the CLI's own checks.
    Exit 0 once the study is written: a method failing is what the study measures, not an error."""
    if args.seeds < 1:
        raise ConfigError(f"--seeds: need at least 1, got {args.seeds}")
    if any(not (math.isfinite(s) and s >= 0) for s in args.spreads):
        raise ConfigError(f"--spreads: every factor must be a finite number >= 0, got {args.spreads}")
    variations = tuple(Variation.parse(v) for v in args.variations)
    names = args.stress or [None]
    cfgs = {(n or getattr(args, "preset", None) or ("config" if args.config else "paper")):
            config(argparse.Namespace(**{**vars(args), "preset": n or args.preset})) for n in names}
    out = output_dir(args.out, "--out")
    methods = tuple(m for m in COMPARE_METHODS if m in args.methods)
    study = run_study(cfgs, methods, tuple(sorted(set(args.spreads))), variations, tuple(range(args.seeds)), out,
                      runtime=args.runtime, keep_going=args.keep_going, progress=not args.quiet,
                      central_vertices=args.central_vertices)
    print(stress_table(study))
    print(f"wrote {write_study(study, out, _command_line(args, list(cfgs), methods, study))}")
    return 0


def _command_line(args: argparse.Namespace, presets: list[str], methods: tuple[str, ...], study: Study) -> str:
    """The command that re-makes this study (every setting spelled out)."""
    src = f"--config {args.config}" if args.config else f"--stress {' '.join(presets)}"
    return (f"rdlmpc compare {src}{' --stress' if args.config else ''} --seeds {len(study.seeds)} --duration "
            f"{study.duration:g} --methods {' '.join(methods)} --spreads {' '.join(f'{s:g}' for s in study.spreads)} "
            f"--variations {' '.join(args.variations)}{' --keep-going' if args.keep_going else ''}"
            f"{' --runtime' if args.runtime else ''} --central-vertices {args.central_vertices} --out {args.out}")


__all__ = ["CENTRAL_VERTICES", "COMPARE_METHODS", "DEFAULT_SPREADS", "DEFAULT_VARIATIONS", "Level", "Outcome",
           "RD_LMPC_PAPER", "Study", "Variation",
           "Verdict", "add_options", "allowed_outside", "command", "failures_of", "load_study", "outcome_of", "run_one",
           "run_study", "stressed_config", "stress_table", "sweep", "verdict", "write_study"]
