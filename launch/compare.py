"""``rdlmpc compare``: every method through the real runtime, per seed, then Table 1 and Figs 2-5.

Each (method, seed) is one ``rdlmpc run`` (separate processes over Zenoh, lockstep) into its
own MCAP file; for a given seed every method sees the same ``alpha(t)`` and noise (they are
drawn up front from the seed). Everything reported is read back from those files through the
replay code. Definitions (also in ``results.md``):

* **cost** ``J = sum_k sum_i x_i(k)' M_i x_i(k) + u_i(k)' R_i u_i(k)`` over the run, on the
  true state (eq. 14 summed over links, without the l1 term so every method is scored alike);
  **per-step** ``J / T``;
* **peak |u|**: ``max_k,i |u_i(k)|``;
* **settling time**: the first ``t`` after which ``||x(t')|| <= 0.1 ||x(0)||`` for all ``t' >= t``;
* **TV(u_0)**: total variation ``sum_k |u_0(k+1) - u_0(k)|`` of link 0's input, the smoothness measure;
* **step time**: wall time of one controller step as measured by the node (per agent for the
  distributed methods, for the whole chain for C-MPC), median and p99 over all steps.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..agents.methods import METHODS, Method
from ..plant.validate import ConfigError
from ..protocol.config import RunConfig
from ..protocol.mcapcheck import INTACT
from ..protocol.mcapread import RunLog, read_run
from ..protocol.messages import Control
from . import figstyle as fs
from .figstyle import LABELS
from .progress import Progress
from .recording import states_and_inputs, trajectories
from .replay import summarise, summary_of
from .run import launch
from .variants import COMPARE_METHODS, RD_LMPC_PAPER, base_method, variant_config


@dataclass(frozen=True)
class RunMetrics:
    """What one recorded run scored (see module docstring for the definitions)."""

    method: str
    seed: int
    path: str
    completed: bool
    cost: float
    per_step: float
    peak_u: float
    settling: float
    tv_u0: float
    step_times: tuple[float, ...]
    fallbacks: int
    certificates_ok: int
    certificates: int
    bound_violations: int
    deadline_misses: int
    #: RD-LMPC and C-MPC (replay's counts): applied inputs certified, of every input the plant applied;
    #: RD-LMPC: agent-ticks with the true state inside the certified set, and with ||z||^2 <= beta.
    inputs_certified: int = 0
    inputs_applied: int = 0
    inside: int = 0
    inside_total: int = 0
    bound_held: int = 0
    #: The run's control verdict (replay's, from the file): its failures' kinds and last line, its exit code
    #: (0: none; docs/reliability.md, "Control failures")
    failures: tuple[str, ...] = ()
    failure_line: str = ""
    exit_code: int = 0


def failed_metrics(path: str, method: str, seed: int) -> RunMetrics:
    """A run that left no usable recording: every figure NaN, so it shows in the table."""
    nan = float("nan")
    return RunMetrics(
        method=method,
        seed=seed,
        path=path,
        completed=False,
        cost=nan,
        per_step=nan,
        peak_u=nan,
        settling=nan,
        tv_u0=nan,
        step_times=(),
        fallbacks=0,
        certificates_ok=0,
        certificates=0,
        bound_violations=0,
        deadline_misses=0,
    )


def metrics(path: str, method: str, seed: int, completed: bool = True) -> RunMetrics:
    """The figures of the recording at ``path`` (:func:`metrics_of` its one read)."""
    try:
        log = read_run(path)  # once: the summary, the trajectory and the step times from the same records
    except (OSError, ValueError):
        return failed_metrics(path, method, seed)
    return metrics_of(log, path, method, seed, completed)


def metrics_of(log: RunLog, path: str, method: str, seed: int, completed: bool = True) -> RunMetrics:
    """The figures of a recording already read (``path``: where it came from, for the tables)."""
    try:
        s = summary_of(log)
    except ValueError:
        return failed_metrics(path, method, seed)
    if s.ticks == 0:
        return failed_metrics(path, method, seed)
    cfg, x, u = states_and_inputs(log)
    norms = np.linalg.norm(x, axis=1)
    outside = np.nonzero(norms > 0.1 * norms[0])[0]
    settle = (outside[-1] + 1) * cfg.run.Ts if outside.size else 0.0
    if outside.size and outside[-1] == len(norms) - 1:
        settle = float("nan")  # never settled within the run
    steps = tuple(m.step_time for _, _, m in log.of_type(Control))
    if base_method(method).centralized:  # one step for the whole system is published as N controls
        steps = steps[:: cfg.n_agents]
    return RunMetrics(
        method=method,
        seed=seed,
        path=path,
        completed=completed,
        cost=s.cost,
        per_step=s.cost / max(s.ticks, 1),
        peak_u=float(np.abs(u).max()) if u.size else float("nan"),
        settling=settle,
        tv_u0=float(np.abs(np.diff(u[:, 0])).sum()) if len(u) > 1 else 0.0,
        step_times=steps,
        fallbacks=s.fallbacks,
        certificates_ok=s.certificates_ok,
        certificates=s.certificates,
        bound_violations=s.bound_violations,
        deadline_misses=s.deadline_misses,
        inputs_certified=s.inputs_certified,
        inputs_applied=s.inputs_applied,
        inside=s.inside,
        inside_total=s.inside_total,
        bound_held=s.bound_held,
        failures=s.verdict.kinds,
        failure_line=s.verdict.line(),
        exit_code=s.verdict.exit_code,
    )


class Interrupted(Exception):
    """SIGINT or SIGTERM during a comparison: it stops there (the runs done stay in OUT)."""

    def __init__(self, done: int, total: int) -> None:
        super().__init__(f"interrupted after {done} of {total} runs")
        self.done, self.total = done, total


def run_all(
    cfg: RunConfig,
    seeds: list[int],
    out_dir: Path,
    methods: tuple[str, ...] = COMPARE_METHODS,
    progress: bool = True,
    tag: str = "",
    reuse: bool = False,
) -> list[RunMetrics]:
    """One real run per (method, seed); returns their metrics.

    ``reuse``: a recording already in ``out_dir/runs`` whose config equals this run's is read
    instead of run again (to redo the report, or to resume an interrupted comparison).
    """
    runs = [(m, s) for s in seeds for m in methods]
    out: list[RunMetrics] = []
    (out_dir / "runs").mkdir(parents=True, exist_ok=True)
    bar = Progress(len(runs), "run", enabled=progress)
    for n, (method, seed) in enumerate(runs):
        bar.update(n, f"{method} seed {seed}")
        path = out_dir / "runs" / f"{tag}{method}-seed{seed}.mcap"
        run_cfg = variant_config(cfg, method).replace(run={"seed": seed})  # a variant: its own settings
        if reuse and _recorded(path, run_cfg):
            out.append(metrics(str(path), method, seed, True))
            continue
        res = launch(run_cfg, path, progress=False, overwrite=True)  # compare owns OUT/runs
        if res.interrupted:  # the signal was for the comparison, not for this one run
            bar.close()
            raise Interrupted(n, len(runs))
        if not res.completed:
            print(f"\nrdlmpc compare: {method} seed {seed} did not complete: {res.reason}", file=sys.stderr)
        out.append(metrics(str(path), method, seed, res.completed))
        if out[-1].failures:
            print(f"\nrdlmpc compare: {method} seed {seed}: {out[-1].failure_line}", file=sys.stderr)
    bar.update(len(runs), "done")
    bar.close()
    return out


def control_summary(rows: list[RunMetrics], on_failure: str = "fail") -> tuple[str, int]:
    """The comparison's last line and exit code: 1 if a run did not complete; else, if a run failed its control
    (:attr:`RunMetrics.failures`), the largest of their exit codes (0 with ``on_failure = "report"``); else 0."""
    incomplete = [r for r in rows if not r.completed]
    failed = [r for r in rows if r.failures]
    if not failed:
        line = f"control: every one of {len(rows)} runs kept its promises"
    else:
        which = "; ".join(f"{r.method} seed {r.seed}: {', '.join(r.failures)}" for r in failed)
        line = f"control failed in {len(failed)} of {len(rows)} runs ({which})"
        if on_failure == "report":
            line += ' (reported only: run.on_control_failure = "report")'
    if incomplete:
        return line + f"; {len(incomplete)} runs did not complete", 1
    return line, max((r.exit_code for r in failed), default=0) if on_failure == "fail" else 0


def compare_exit(rows: list[RunMetrics], on_failure: str = "fail") -> int:
    """Print the comparison's last line (:func:`control_summary`) and return its exit code."""
    line, code = control_summary(rows, on_failure)
    sys.stdout.flush()
    print(f"rdlmpc compare: {line}", file=sys.stderr)
    return code


def _recorded(path: Path, cfg: RunConfig) -> bool:
    """Whether ``path`` is a complete and intact recording of exactly ``cfg`` (one that is damaged is run again,
    and said so: its CRCs do not match, protocol/mcapcheck.py)."""
    try:
        s = summarise(str(path))
    except (OSError, ValueError):
        return False
    if s.damage_lines:
        print(f"\nrdlmpc compare: {path} is damaged, running it again: {s.damage_lines[1].strip()}", file=sys.stderr)
    return s.config == cfg and s.ticks == cfg.scenario.n_ticks and s.integrity == INTACT


def table1(rows: list[RunMetrics]) -> str:
    """Table 1 in Markdown: mean +- std over seeds, ratio to C-MPC."""
    by = {m: [r for r in rows if r.method == m] for m in COMPARE_METHODS if any(r.method == m for r in rows)}
    ref = np.mean([r.cost for r in by[Method.C_MPC]]) if Method.C_MPC in by else float("nan")
    lines = [
        "| method | cost J (mean ± std) | per step | ratio to C-MPC | peak abs(u) | settling [s] | TV(u_0) "
        "| step median [ms] | step p99 [ms] | fallbacks | certificates OK | applied inputs certified "
        "| true state inside [%] | interaction bound held [%] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m, rs in by.items():
        c = np.array([r.cost for r in rs])
        st = np.concatenate([np.array(r.step_times) for r in rs]) * 1e3 if rs else np.array([np.nan])
        cert = sum(r.certificates for r in rs)
        ok = f"{sum(r.certificates_ok for r in rs)}/{cert}" if cert else "n/a"
        checked, total = sum(r.inputs_applied for r in rs), sum(r.inside_total for r in rs)
        applied = f"{sum(r.inputs_certified for r in rs)}/{checked}" if checked else "n/a"
        inside = f"{100.0 * sum(r.inside for r in rs) / total:.2f}" if total else "n/a"
        held = f"{100.0 * sum(r.bound_held for r in rs) / total:.2f}" if total else "n/a"
        lines.append(
            f"| {LABELS[m]} | {c.mean():.4f} ± {c.std():.4f} | {np.mean([r.per_step for r in rs]):.5f} "
            f"| {c.mean() / ref:.4f} | {max(r.peak_u for r in rs):.3f} | {_nanmean([r.settling for r in rs]):.1f} "
            f"| {np.mean([r.tv_u0 for r in rs]):.3f} | {np.median(st):.2f} | {np.percentile(st, 99):.2f} "
            f"| {sum(r.fallbacks for r in rs)} | {ok} | {applied} | {inside} | {held} |"
        )
    return "\n".join(lines)


def figures(rows: list[RunMetrics], out_dir: Path, seed: int, formats: tuple[str, ...] = ("png",)) -> list[Path]:
    """Figs 2-4 (RD-LMPC, D-MPC, C-MPC per subsystem) and Fig 5 (RD-LMPC vs L1, subsystem 0), in the
    style of ``rdlmpc replay --plot`` (:mod:`~rdlmpc.launch.figstyle`); the PNGs first of each."""
    paths = {r.method: r.path for r in rows if r.seed == seed}
    data = {m: trajectories(p) for m, p in paths.items()}
    files: list[Path] = []
    if not data:
        return files
    cfg = next(iter(data.values()))[0]

    def panel(plt, methods: tuple[str, ...], i: int, name: str, title: str) -> None:
        system = cfg.system_spec
        a = system.agents[i]
        sx, su = system.state_slices[i], system.input_slices[i]
        nplot = min(a.n_x, 2)  # the first two states (the chain's angle and rate; position and velocity)
        fig, ax = plt.subplots(nplot + 1, 1, figsize=(7, 2.5 + 2 * nplot), sharex=True)
        for m in methods:
            if m not in data:
                continue
            _, x, u = data[m]
            t = np.arange(len(u)) * cfg.run.Ts
            for h in range(nplot):
                ax[h].plot(t, x[:, sx][:, h], color=fs.COLOURS[m], label=LABELS[m])
            ax[-1].step(t, u[:, su][:, 0], where="post", color=fs.COLOURS[m], label=LABELS[m])
        for h in range(nplot):
            ax[h].set_ylabel(fs.label(a.state_names[h], a.state_units[h], f"$x_{{{i},{h + 1}}}$"))
        ax[-1].set_ylabel(fs.label(a.input_names[0], a.input_units[0], f"$u_{{{i},1}}$"))
        ax[-1].set_xlabel("t [s]")
        fig.suptitle(title)
        fs.finish(fig, ax)
        files.extend(fs.save(fig, out_dir / name, formats))

    with fs.style() as plt:
        files.extend(
            overview_figure(data, out_dir / "overview", f"{cfg.system_spec.name}: every agent (seed {seed})", formats)
        )
        for i in range(min(cfg.n_agents, 3)):
            panel(
                plt,
                (Method.RD_LMPC, Method.D_MPC, Method.C_MPC),
                i,
                f"fig{i + 2}_subsystem{i}",
                f"Fig. {i + 2}: RD-LMPC, D-MPC and C-MPC, subsystem {i} ({cfg.system_spec.agents[i].name}; "
                f"seed {seed})",
            )
        panel(
            plt,
            (Method.RD_LMPC, Method.L1),
            0,
            "fig5_rdlmpc_vs_l1",
            f"Fig. 5: RD-LMPC and L1 adaptive control, subsystem 0 ({cfg.system_spec.agents[0].name}; seed {seed})",
        )
    return files


def overview_figure(data: dict, out: Path, title: str, formats: tuple[str, ...] = ("png",)) -> list[Path]:
    """Every agent of one seed, every method: the whole system at a glance, for any system.

    Planar robots (states ``px``, ``py``): their paths in the plane, relative to their slots
    (a dot at the start). Otherwise each agent's first state over time. Beside it: the whole state
    norm ``||x(t)||`` and the largest ``|u_h| / u_max_h`` over the agents, per method (one panel each).
    ``out`` without its suffix: one file per format.
    """
    cfg = next(iter(data.values()))[0]
    system = cfg.system_spec
    planar = all(a.state_names[:2] == ("px", "py") for a in system.agents)
    with fs.style() as plt:
        fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
        colours = plt.cm.viridis(np.linspace(0, 0.9, system.n_agents))
        umax = system.u_max_vector()
        for m, (_, x, u) in data.items():
            t = np.arange(len(u)) * cfg.run.Ts
            for i, sx in enumerate(system.state_slices):
                xi = x[:, sx]
                label = LABELS[m] if i == 0 else None
                if planar:
                    ax[0].plot(xi[:, 0], xi[:, 1], fs.STYLES[m], color=colours[i], lw=1, label=label)
                    ax[0].plot(xi[:1, 0], xi[:1, 1], "o", color=colours[i], ms=3)
                else:
                    ax[0].plot(t, xi[:, 0], fs.STYLES[m], color=colours[i], lw=1, label=label)
            ax[1].semilogy(t, np.linalg.norm(x, axis=1), fs.STYLES[m], color=fs.COLOURS[m], label=LABELS[m])
            ax[2].step(
                t,
                np.abs(u / umax).max(axis=1),
                fs.STYLES[m],
                where="post",
                lw=0.8,
                color=fs.COLOURS[m],
                label=LABELS[m],
            )
        a0 = system.agents[0]
        if planar:
            ax[0].set(
                xlabel=f"px - slot [{fs.unit_text(a0.state_units[0])}]",
                ylabel=f"py - slot [{fs.unit_text(a0.state_units[1])}]",
            )
            ax[0].set_aspect("equal", "datalim")
        else:
            ax[0].set(xlabel="t [s]", ylabel=f"{fs.label(a0.state_names[0], a0.state_units[0])} of every agent")
        ax[1].set(xlabel="t [s]", ylabel="$\\|x(t)\\|$ (every agent's true state) [state units]")
        ax[2].set(xlabel="t [s]", ylabel="max over inputs of $|u|/u_{max}$ [-]", ylim=(0, 1.05))
        fig.suptitle(title)
        fs.finish(fig, ax)
        return fs.save(fig, Path(out).with_suffix(""), formats)


def _definitions() -> list[str]:
    """The module docstring's definition bullets, one Markdown bullet each."""
    text = __doc__.split("Definitions (also in ``results.md``):")[1]
    items = [" ".join(b.split()) for b in text.split("\n* ") if b.strip()]
    return [f"- {b[2:] if b.startswith('* ') else b}".replace("``", "`") for b in items]


def write_results(
    rows: list[RunMetrics], cfg: RunConfig, seeds: list[int], out_dir: Path, formats: tuple[str, ...] = ("png",)
) -> Path:
    figs = figures(rows, out_dir, seeds[0], formats if "png" in formats else ("png", *formats))
    by = {
        m: np.mean([r.cost for r in rows if r.method == m]) for m in COMPARE_METHODS if any(r.method == m for r in rows)
    }
    tv = {m: np.mean([r.tv_u0 for r in rows if r.method == m]) for m in by}
    claims = []
    rd, c, d, l1 = Method.RD_LMPC, Method.C_MPC, Method.D_MPC, Method.L1
    if c in by:
        if rd in by:
            claims.append(f"- RD-LMPC / C-MPC = {by[rd] / by[c]:.4f} (paper: 6.21 / 6.17 = 1.0065).")
        if RD_LMPC_PAPER in by:
            claims.append(f"- RD-LMPC as published / C-MPC = {by[RD_LMPC_PAPER] / by[c]:.4f} (paper: 1.0065).")
        if d in by:
            claims.append(f"- D-MPC / C-MPC = {by[d] / by[c]:.4f} (paper: 6.67 / 6.17 = 1.081).")
    if rd in tv and l1 in tv:
        claims.append(
            f"- TV(u_0): RD-LMPC {tv[rd]:.4f}, L1 {tv[l1]:.4f} "
            f"({'smoother' if tv[rd] < tv[l1] else 'not smoother'}; the paper says smoother)."
        )
    text = [
        "# Results: RD-LMPC against C-MPC, D-MPC and L1 adaptive control",
        "",
        f"Preset: {cfg.system_spec.name} of {cfg.n_agents} agents, Ts = {cfg.run.Ts} s, {cfg.run.duration:g} s per "
        "run, "
        f"alpha(t) `{cfg.uncertainty.kind}`, seeds {seeds[0]}..{seeds[-1]} ({len(seeds)}), lockstep, "
        "every method through the real multi-process runtime over Zenoh.",
        "",
        table1(rows),
        "",
        "Definitions:",
        *_definitions(),
        "",
        "What the paper claims, as measured here:",
        *claims,
        "",
        *[f"![{f.stem}]({f.name})" for f in figs if f.suffix == ".png"],
        "",
    ]
    path = out_dir / "results.md"
    path.write_text("\n".join(text))
    return path


def _nanmean(v: list[float]) -> float:
    """Mean over the runs that settled; NaN (printed as nan) when none did."""
    a = np.array(v, dtype=float)
    return float(a[np.isfinite(a)].mean()) if np.isfinite(a).any() else float("nan")


@dataclass(frozen=True)
class ScaleRow:
    """One (N, method) point of the scale study."""

    n_links: int
    method: str
    completed: bool
    cost: float
    step_median_ms: float
    step_p99_ms: float
    tick_median_ms: float
    tick_p99_ms: float
    rss_mb: float
    note: str = ""


def central_step_time(n_links: int, cfg: RunConfig) -> float:
    """Wall time of one C-MPC step (one LMI block per vertex) at the initial state, after warm-up."""
    import time

    from ..agents.build import central_agent
    from ..plant.discrete import discretise

    c = cfg.with_agents(n_links)
    system = c.system_spec
    agent = central_agent(discretise(system, c.run.Ts), c.noise, c.method_params)
    agent.warm_up()
    t0 = time.perf_counter()
    agent.decide(0, system.output_matrix() @ system.x0_vector())
    return time.perf_counter() - t0


def run_scale(
    cfg: RunConfig,
    sizes: list[int],
    out_dir: Path,
    methods: tuple[str, ...] = METHODS,
    central_budget: float = 10.0,
    central_duration: float = 2.0,
    progress: bool = True,
) -> list[ScaleRow]:
    """The scale study: each N through the real runtime (one process per link); C-MPC while its
    2^N-vertex LMI takes at most ``central_budget`` seconds per step (run for ``central_duration``)."""
    rows: list[ScaleRow] = []
    (out_dir / "scale").mkdir(parents=True, exist_ok=True)
    central_ok = True
    bar = Progress(len(sizes) * len(methods), "run", enabled=progress)
    for n in sizes:
        for method in methods:
            c = variant_config(cfg.with_agents(n), method) if not base_method(method).centralized else None
            note = ""
            if base_method(method).centralized:
                if not central_ok:
                    continue
                try:
                    c = cfg.with_agents(n).replace(run={"method": method})
                    t1 = central_step_time(n, cfg)
                except ConfigError as exc:  # past c_mpc.max_vertices: refused with the count
                    central_ok = False
                    rows.append(
                        ScaleRow(
                            n,
                            method,
                            False,
                            float("nan"),
                            float("nan"),
                            float("nan"),
                            float("nan"),
                            float("nan"),
                            float("nan"),
                            str(exc).split(";")[0],
                        )
                    )
                    continue
                if t1 > central_budget:
                    central_ok = False
                    rows.append(
                        ScaleRow(
                            n,
                            method,
                            False,
                            float("nan"),
                            t1 * 1e3,
                            float("nan"),
                            float("nan"),
                            float("nan"),
                            float("nan"),
                            f"one step took {t1:.1f} s > {central_budget:g} s: stopped",
                        )
                    )
                    continue
                c = c.replace(run={"duration": min(c.run.duration, central_duration)})
                note = f"{c.run.duration:g} s run"
            bar.update(len(rows), f"N={n} {method}")
            path = out_dir / "scale" / f"n{n}-{method}.mcap"
            res = launch(c, path, progress=False, overwrite=True)
            if res.interrupted:
                bar.close()
                raise Interrupted(len(rows), len(sizes) * len(methods))
            m = metrics(str(path), method, c.run.seed, res.completed)
            st = np.array(m.step_times) * 1e3
            tw = np.array(res.tick_walls) * 1e3
            rss = [v for k, v in getattr(res, "peak_rss_mb", {}).items() if k.startswith("agent-") or k == "central"]
            rows.append(
                ScaleRow(
                    n,
                    method,
                    res.completed,
                    m.cost,
                    float(np.median(st)),
                    float(np.percentile(st, 99)),
                    float(np.median(tw)),
                    float(np.percentile(tw, 99)),
                    float(np.mean(rss)) if rss else float("nan"),
                    note or res.reason,
                )
            )
    bar.update(len(rows), "done")
    bar.close()
    return rows


def scale_table(rows: list[ScaleRow]) -> str:
    lines = [
        "| N | method | completed | cost J | step median [ms] | step p99 [ms] | tick median [ms] | tick p99 [ms] "
        "| RSS per controller process [MB] | note |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.n_links} | {LABELS[r.method]} | {'yes' if r.completed else 'no'} | {r.cost:.4f} "
            f"| {r.step_median_ms:.2f} | {r.step_p99_ms:.2f} | {r.tick_median_ms:.2f} | {r.tick_p99_ms:.2f} "
            f"| {r.rss_mb:.0f} | {r.note} |"
        )
    return "\n".join(lines)


def robustness_table(rows_by_family: dict[str, list[RunMetrics]], u_max: float) -> str:
    """Per alpha(t) family and method: peak |u| against the bound, certificates re-checked, fallbacks."""
    lines = [
        "| alpha(t) family | method | runs | peak abs(u) | within bound | certificates OK | fallbacks | "
        "bound violations | deadline misses |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for fam, rows in rows_by_family.items():
        for m in sorted({r.method for r in rows}):
            rs = [r for r in rows if r.method == m]
            peak = max(r.peak_u for r in rs)
            lines.append(
                f"| {fam} | {LABELS[m]} | {len(rs)} | {peak:.3f} | {'yes' if peak <= u_max else 'NO'} "
                f"| {sum(r.certificates_ok for r in rs)}/{sum(r.certificates for r in rs)} "
                f"| {sum(r.fallbacks for r in rs)} | {sum(r.bound_violations for r in rs)} "
                f"| {sum(r.deadline_misses for r in rs)} |"
            )
    return "\n".join(lines)
