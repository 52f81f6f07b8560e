"""How a run that completed ends: its control verdict as the command's last line and exit code, and the
reference loop (``rdlmpc simulate``, the API's ``simulate``) under the solver guard.

A run that completed but failed its control (an applied input not certified, the true state outside the
certified set beyond its confidence, the loop diverged: :mod:`~rdlmpc.agents.verdict`) ends with one line
on stderr naming the failures and exits with the largest of their codes (4, 5, 6); with
``run.on_control_failure = "report"`` the line says it is reported only and the exit code is 0
(docs/reliability.md, "Control failures").
"""

from __future__ import annotations

import sys
import time
from typing import Callable

from ..agents.compiled import set_solver_hooks
from ..agents.verdict import RunCounts, Verdict
from ..protocol.cachedir import cache_dir
from ..protocol.config import RunConfig
from ..protocol.solverguard import process_guard
from .admission import preflight

#: ``run.on_control_failure`` that reports a failure without a non-zero exit or an exception.
REPORT = "report"


def control_exit(verdict: Verdict | None, on_failure: str) -> int:
    """Print ``verdict``'s last line (nothing when it is ok) and return the exit code it asks for."""
    if verdict is None or verdict.ok:
        return 0
    sys.stdout.flush()  # the line is the last one, after whatever went to stdout before it
    if on_failure == REPORT:
        print(f'rdlmpc: {verdict.line()} (reported only: run.on_control_failure = "report")', file=sys.stderr)
        return 0
    print(f"rdlmpc: {verdict.line()} (exit {verdict.exit_code})", file=sys.stderr)
    return verdict.exit_code


def counts_lines(c: RunCounts) -> list[str]:
    """The reference loop's summary of its counts, in the words of ``rdlmpc replay``."""
    lines = []
    if c.certifies:
        why = ", ".join(f"{k} {n}" for k, n in sorted(c.uncertified.items(), key=lambda kv: -kv[1]))
        lines.append(
            f"applied inputs certified: {c.certified}/{c.applied}" + (f" (not certified: {why})" if why else "")
        )
    if c.inside_total:
        lines.append(
            f"true state inside certified set: {100.0 * c.inside / c.inside_total:.2f} % of agent-ticks "
            f"({c.inside}/{c.inside_total})"
        )
    return lines


def guarded_simulate(cfg: RunConfig, say: Callable[[str], None] | None = None):
    """The reference loop of ``cfg`` (its compiled problems from the runtime's disk cache), with Rust's panic
    text kept off stderr: ``(trajectory, solver panics, their first message)``. ``say``: where the line
    before a first compile goes (:class:`~rdlmpc.launch.progress.CompileNotice`; None: nowhere)."""
    from ..agents.reference import simulate
    from .progress import CompileNotice

    guard = process_guard()
    set_solver_hooks(guard=guard)
    problems = CompileNotice(
        cache_dir(), f"{cfg.system_spec.name} ({cfg.n_agents} agents, {cfg.run.method})", say or (lambda line: None)
    )
    preflight(cfg, problems)  # refused before the loop starts (admission.py)
    before = guard.panics
    tr = simulate(cfg.scenario, cfg.run.method, cfg.method_params, problems=problems, decide_every=cfg.run.decide_every)
    return tr, guard.panics - before, (guard.messages[0] if guard.messages else "")


def simulate_command(cfg: RunConfig) -> int:
    """``rdlmpc simulate``: the cost line, the counts, one line for solver panics, the verdict."""
    t0 = time.perf_counter()
    tr, panics, first = guarded_simulate(cfg, lambda line: print(line, file=sys.stderr, flush=True))
    print(
        f"{cfg.run.method}: cost {tr.cost():.6f} over {cfg.scenario.n_ticks} ticks, "
        f"max|u| {abs(tr.u).max():.3f}, {time.perf_counter() - t0:.1f} s"
    )
    for line in counts_lines(tr.verdict.counts):
        print(line)
    if panics:
        print(
            f"solver panics: {panics} (Clarabel; first: {first}); each such solve counted as failed, its step "
            "as not certified",
            file=sys.stderr,
        )
    return control_exit(tr.verdict, cfg.run.on_control_failure)


__all__ = ["REPORT", "control_exit", "counts_lines", "guarded_simulate", "simulate_command"]
