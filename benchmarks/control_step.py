"""Per-agent RD-LMPC control step (``LinkAgent.decide``: DKF + LMI + Lasso QP), three ways, and C-MPC vs N.

Run::

    python benchmarks/control_step.py                 # everything, ~5-10 minutes
    python benchmarks/control_step.py --cmpc-budget 0 # skip C-MPC

In one invocation, on the reference loop of ``benchmarks/core.py`` (paper preset, real closed
loop, plant and noise included, only ``decide`` timed, after a warm-up of 3 ticks):

(a) ``backend="fast"``: Clarabel called directly on the compiled problem (``agents/compiled.py``),
    eq. 20 solved every step, as the paper does;
(a') the same with ``lmi_reuse = true``: eq. 20 solved only when the last solution no longer
    certifies at this step's data (``agents/rdlmpc.py``, "Reuse");
(a'') the ``fast`` preset: ``lmi_reuse`` and ``lmi_headroom = 1.1`` (a fresh solve made with room
    to keep certifying, "Headroom"): on this case no step solves eq. 20 after the warm-up;
(b) ``backend="cvxpy"``: the same problems built once, re-solved through ``problem.solve`` (DPP);
(c) the cvxpy problems rebuilt every step: a new ``RDLMPCController`` (so a new ``AgentLMI`` and
    ``HorizonQP``, ``backend="cvxpy"``) constructed inside each timed step, carrying over only
    its last certified gains -- what a direct transcription of the paper does.

Then the fast per-agent step on a chain of N = 3 and N = 64 links (every agent's problem has
the same size, so the ratio should be ~1), and C-MPC's whole-chain step for N = 3, 4, ... under
a wall-clock budget: the next N is attempted only if the time it is predicted to take (from
the growth so far) fits in what is left of the budget and memory is available.

Old against new (issue 15)::

    git worktree add /tmp/old-tree main    # or any checkout of the code to compare with
    python benchmarks/control_step.py --ab /tmp/old-tree --ab-n 3 16

times the ``fast`` preset's step (wall and the thread's CPU) with the ``rdlmpc`` of that tree
(imported as ``rdlmpc_old``) and with the installed one: two closed loops in this process that
alternate tick by tick, so a machine whose load changes loads both alike. Prints each one's
median and p99, its count of certified inputs and its cost (hex: equal bits when the arithmetic
is the same), with the load average before and after. ``--breakdown N`` prints where the step's
CPU goes (each layer's inclusive time per ``decide``, Clarabel's set-up and solve apart); with
``PYTHONPATH`` at a directory whose ``rdlmpc/`` links another tree's folders, that tree's.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rdlmpc.agents.build import central_agent, link_agent
from rdlmpc.agents.compiled import ProblemCache, set_solver_hooks
from rdlmpc.agents.methods import Method, MethodParams
from rdlmpc.agents.rdlmpc import RDLMPCController
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.plant import SystemPlant
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.solverguard import process_guard

WARM_TICKS = 3
FAST_HEADROOM = preset("fast").rd_lmpc.lmi_headroom


def _mem_available_gb() -> float:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 2**20
    return float("nan")


def _rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def scenario(n_links: int, duration: float, seed: int = 0):
    # the paper's link, repeated: every per-link value of the preset is the same, so it broadcasts
    return preset("paper").replace(run={"seed": seed, "duration": duration}, chain={"n_links": n_links}).scenario


def distributed_steps(sc, params: MethodParams, *, rebuild: bool = False) -> tuple[list[float], float]:
    """Per-agent ``decide`` times after the warm-up, and the agents' construction time (s)."""
    system = sc.system
    dsys = discretise(system, sc.Ts)
    plant = SystemPlant(system, sc.Ts, sc.uncertainty, sc.noise, sc.n_ticks, sc.seed)
    N, ys = system.n_agents, system.output_slices
    t0 = time.perf_counter()
    cache = ProblemCache()  # as in the runtime: agents of one shape share their compiled problems
    agents = [link_agent(Method.RD_LMPC, dsys, i, sc.noise, params, cache) for i in range(N)]
    build = time.perf_counter() - t0
    times: list[float] = []
    for k in range(sc.n_ticks):
        y = plant.measure()
        out = [a.measure(k, y[ys[i]]) for i, a in enumerate(agents)]
        decisions = []
        for a in agents:
            t0 = time.perf_counter()
            if rebuild:
                old = a.controller
                ag = system.agents[a.i]  # the agent's own weights, as link_agent passes them
                a.controller = RDLMPCController(
                    old.nominal, old.lmi.vertices, old.u_max, old.params, M=ag.M, R=ag.R, S=ag.S
                )
                a.controller.last = old.last
            decisions.append(a.decide({j: out[j] for j in a.neighbours}))
            dt = time.perf_counter() - t0
            if k >= WARM_TICKS:
                times.append(dt)
        plant.apply(np.concatenate([d.u for d in decisions]))
    return times, build


def stats(t: list[float]) -> tuple[float, float, int]:
    return float(np.median(t)) * 1e3, float(np.percentile(t, 99)) * 1e3, len(t)


def cmpc_steps(n_links: int, n_steps: int) -> tuple[list[float], float, float]:
    """C-MPC step times (after one warm-up step), construction time, first-step time."""
    sc = scenario(n_links, (n_steps + 1) * 0.1)
    dsys = discretise(sc.system, sc.Ts)
    plant = SystemPlant(sc.system, sc.Ts, sc.uncertainty, sc.noise, sc.n_ticks, sc.seed)
    t0 = time.perf_counter()
    central = central_agent(dsys, sc.noise, preset("paper").method_params)
    build = time.perf_counter() - t0
    times = []
    for k in range(sc.n_ticks):
        y = plant.measure()
        t0 = time.perf_counter()
        d = central.decide(k, y)
        times.append(time.perf_counter() - t0)
        plant.apply(d.u)
    return times[1:], build, times[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds for (a) and (b)")
    ap.add_argument("--rebuild-duration", type=float, default=2.0, help="simulated seconds for (c)")
    ap.add_argument("--chain-duration", type=float, default=3.0, help="simulated seconds for N = 3 vs 64")
    ap.add_argument("--big-n", type=int, default=64)
    ap.add_argument("--cmpc-n", type=int, nargs="*", default=[3, 4, 5, 6])
    ap.add_argument("--cmpc-steps", type=int, default=4)
    ap.add_argument("--cmpc-budget", type=float, default=300.0, help="wall seconds for the C-MPC sweep")
    ap.add_argument("--cmpc-only", action="store_true", help="only the C-MPC sweep (it can take an hour to N = 8)")
    ap.add_argument(
        "--ab",
        metavar="OLD_TREE",
        help="only old vs new: the fast preset's step with the rdlmpc of this "
        "source tree against the installed one, alternated tick by tick in this process",
    )
    ap.add_argument("--ab-n", type=int, nargs="*", default=[3, 16], help="chain lengths of --ab")
    ap.add_argument("--ab-duration", type=float, default=20.0, help="simulated seconds per N (--ab)")
    ap.add_argument("--ab-presets", nargs="*", default=["fast"], choices=["fast", "paper"], help="presets of --ab")
    ap.add_argument(
        "--solver-ab",
        action="store_true",
        help="only the QP solver, old (Clarabel) against new (the "
        "dense path, DAQP), alternated tick by tick in this process, fast and paper presets, N of --ab-n",
    )
    ap.add_argument(
        "--breakdown",
        type=int,
        metavar="N",
        help="only where the fast preset's step goes, on N links "
        "(--ab-duration simulated seconds), for the installed rdlmpc",
    )
    args = ap.parse_args()
    # Rust's panic text off stderr, as the nodes and the command line keep it (a panic is a failed solve, counted)
    guard = process_guard()
    set_solver_hooks(guard=guard)
    try:
        run(args)
    finally:
        if guard.panics:
            print(f"solver panics: {guard.panics} (each a failed solve; first: {guard.messages[0]})")


def run(args: argparse.Namespace) -> None:
    """The mode ``args`` asks for."""
    if args.breakdown:
        breakdown(args.breakdown, args.ab_duration)
        return
    if args.ab:
        ab(args)
        return
    if args.solver_ab:
        solver_ab(args)
        return
    base = preset("paper").method_params

    def with_backend(b: str, reuse: bool = False, headroom: float = 1.0) -> MethodParams:
        return dataclasses.replace(
            base, rd_lmpc=dataclasses.replace(base.rd_lmpc, backend=b, lmi_reuse=reuse, lmi_headroom=headroom)
        )

    if not args.cmpc_only:
        distributed(args, with_backend)
    cmpc_sweep(args)


def distributed(args: argparse.Namespace, with_backend) -> None:
    """(a), (a'), (b), (c) on N = 3, then the fast step on N = 3 vs ``--big-n``."""
    sc3 = scenario(3, args.duration)
    rows = {}
    ta, ba = distributed_steps(sc3, with_backend("fast"))
    rows["(a) fast backend"] = stats(ta)
    tr, _ = distributed_steps(sc3, with_backend("fast", reuse=True))
    rows["(a') fast, lmi_reuse"] = stats(tr)
    th, _ = distributed_steps(sc3, with_backend("fast", reuse=True, headroom=FAST_HEADROOM))
    rows["(a'') fast preset (+ headroom)"] = stats(th)
    tb, bb = distributed_steps(sc3, with_backend("cvxpy"))
    rows["(b) cvxpy, built once (DPP)"] = stats(tb)
    tc, _ = distributed_steps(scenario(3, args.rebuild_duration), with_backend("cvxpy"), rebuild=True)
    rows["(c) cvxpy, rebuilt every step"] = stats(tc)
    print(
        f"\nRD-LMPC per-agent step (LinkAgent.decide: DKF + LMI + QP), paper preset N = 3, warm-up {WARM_TICKS} ticks"
    )
    print(f"{'variant':34s} {'median ms':>10s} {'p99 ms':>8s} {'steps':>6s}")
    for name, (med, p99, n) in rows.items():
        print(f"{name:34s} {med:10.3f} {p99:8.3f} {n:6d}")
    a, b, c = rows["(a) fast backend"], rows["(b) cvxpy, built once (DPP)"], rows["(c) cvxpy, rebuilt every step"]
    r, h = rows["(a') fast, lmi_reuse"], rows["(a'') fast preset (+ headroom)"]
    print(f"ratio (c)/(a): median {c[0] / a[0]:.1f}x, p99 {c[1] / a[1]:.1f}x")
    print(f"ratio (c)/(a'): median {c[0] / r[0]:.1f}x, p99 {c[1] / r[1]:.1f}x")
    print(f"ratio (c)/(a''): median {c[0] / h[0]:.1f}x, p99 {c[1] / h[1]:.1f}x")
    print(f"ratio (b)/(a): median {b[0] / a[0]:.2f}x, p99 {b[1] / a[1]:.2f}x")
    print(f"construction of 3 agents: fast {ba:.2f} s, cvxpy {bb:.2f} s")

    t3, _ = distributed_steps(scenario(3, args.chain_duration), with_backend("fast"))
    tN, bN = distributed_steps(scenario(args.big_n, args.chain_duration), with_backend("fast"))
    fast = with_backend("fast", reuse=True, headroom=FAST_HEADROOM)
    t3r, _ = distributed_steps(scenario(3, args.chain_duration), fast)
    tNr, _ = distributed_steps(scenario(args.big_n, args.chain_duration), fast)
    m3, mN = stats(t3), stats(tN)
    print(f"\nfast per-agent step vs chain length ({args.chain_duration:g} s simulated)")
    print(f"{'N':>4s} {'median ms':>10s} {'p99 ms':>8s} {'steps':>6s}")
    print(f"{3:4d} {m3[0]:10.3f} {m3[1]:8.3f} {m3[2]:6d}")
    print(f"{args.big_n:4d} {mN[0]:10.3f} {mN[1]:8.3f} {mN[2]:6d}")
    print(
        f"ratio N={args.big_n} / N=3: median {mN[0] / m3[0]:.2f}, p99 {mN[1] / m3[1]:.2f}; "
        f"building {args.big_n} agents took {bN:.1f} s"
    )
    m3r, mNr = stats(t3r), stats(tNr)
    print(
        f"fast preset: N=3 {m3r[0]:.3f} / {m3r[1]:.3f} ms, N={args.big_n} {mNr[0]:.3f} / {mNr[1]:.3f} ms "
        f"(median / p99), ratio {mNr[0] / m3r[0]:.2f}"
    )


class _Loop:
    """A preset's reference loop (default ``fast``) on N links with one implementation's modules, stepped a tick
    at a time. ``dense = False``: every agent's QP by Clarabel (the dense path of ``agents/denseqp.py`` off)."""

    def __init__(
        self, mods: dict, n_links: int, duration: float, preset_name: str = "fast", dense: bool = True
    ) -> None:
        cfg = mods["preset"](preset_name).replace(run={"seed": 0, "duration": duration}, chain={"n_links": n_links})
        sc = cfg.scenario
        self.system = sc.system
        self.plant = mods["SystemPlant"](sc.system, sc.Ts, sc.uncertainty, sc.noise, sc.n_ticks, sc.seed)
        dsys = mods["discretise"](sc.system, sc.Ts)
        cache = mods["ProblemCache"]()
        self.agents = [
            mods["link_agent"]("rd-lmpc", dsys, i, sc.noise, cfg.method_params, cache) for i in range(n_links)
        ]
        if not dense:
            for a in self.agents:
                a.controller.qp._dense = None
        self.n_ticks, self.cost = sc.n_ticks, 0.0
        self.wall: list[float] = []
        self.cpu: list[float] = []
        self.certified = 0

    def tick(self, k: int) -> None:
        x = self.plant.x.copy()
        y = self.plant.measure()
        ys = self.system.output_slices
        out = [a.measure(k, y[ys[i]]) for i, a in enumerate(self.agents)]
        decisions = []
        for a in self.agents:
            nb = {j: out[j] for j in a.neighbours}
            c0, t0 = time.thread_time(), time.perf_counter()
            decisions.append(a.decide(nb))
            dt, dc = time.perf_counter() - t0, time.thread_time() - c0
            if k >= WARM_TICKS:
                self.wall.append(dt)
                self.cpu.append(dc)
        self.certified += sum(1 for d in decisions if d.certificate.margin >= 0.0)
        u = self.plant.apply(np.concatenate([d.u for d in decisions]))
        self.cost += self.system.stage_cost(x, u)


def _modules(prefix: str) -> dict:
    """What a :class:`_Loop` needs, from the package ``prefix`` (``rdlmpc``, or the old tree's alias)."""
    import importlib

    mod = lambda name: importlib.import_module(f"{prefix}.{name}")  # noqa: E731
    return {
        "preset": mod("protocol.config").preset,
        "SystemPlant": mod("plant.plant").SystemPlant,
        "discretise": _discretise(mod),
        "ProblemCache": mod("agents.compiled").ProblemCache,
        "link_agent": mod("agents.build").link_agent,
        "file": mod("agents.rdlmpc").__file__,
    }


def _guard_solvers(prefix: str) -> None:
    """The process's guard (:func:`process_guard`, one per process) around the solves of the package ``prefix``
    too, where that tree has the hook."""
    import importlib

    hook = getattr(importlib.import_module(f"{prefix}.agents.compiled"), "set_solver_hooks", None)
    if hook is not None:
        hook(guard=process_guard())


def _discretise(mod):
    """``discretise`` of either tree: ``plant.discrete`` since the split of ``plant.system``, before it there."""
    try:
        return mod("plant.discrete").discretise
    except ModuleNotFoundError:
        return mod("plant.system").discretise


def _alias_tree(tree: Path, root: Path, name: str) -> None:
    """Make ``import <name>`` load the source tree ``tree`` (its folders mapped as pyproject.toml's
    ``package-dir`` maps them under ``rdlmpc.``; the package's modules import each other relatively)."""
    pkg = root / name
    pkg.mkdir(parents=True)
    for part in ("agents", "plant", "protocol", "launch"):
        (pkg / part).symlink_to(tree.resolve() / part, target_is_directory=True)
    sys.path.insert(0, str(root))


AB_HEADER = (
    f"{'preset':7s} {'N':>4s} {'variant':9s} {'wall med ms':>11s} {'wall p99':>9s} {'cpu med ms':>10s} "
    f"{'cpu p99':>8s} {'steps':>6s} {'certified':>9s}  cost"
)


def _alternate(preset_name: str, n: int, loops: dict[str, _Loop]) -> None:
    """Step two loops (old first, new second in ``loops``) alternately tick by tick, which goes first alternating,
    so both see the same load; print each one's wall and CPU medians and p99, certified inputs and cost (hex),
    and new against old."""
    load0 = os.getloadavg()[0]
    (old, lo), (new, ln) = loops.items()
    for k in range(lo.n_ticks):
        for lp in (lo, ln) if k % 2 == 0 else (ln, lo):
            lp.tick(k)
    for label, lp in loops.items():
        w, c = stats(lp.wall), stats(lp.cpu)
        print(
            f"{preset_name:7s} {n:4d} {label:9s} {w[0]:11.3f} {w[1]:9.3f} {c[0]:10.3f} {c[1]:8.3f} {w[2]:6d} "
            f"{lp.certified:9d}  {float(lp.cost).hex()}"
        )
    o, nw = stats(lo.cpu), stats(ln.cpu)
    rel = float(ln.cost) / float(lo.cost) - 1.0
    print(
        f"{preset_name:7s} {n:4d} {new}/{old} CPU: median {nw[0] / o[0]:.2f}, p99 {nw[1] / o[1]:.2f}; cost "
        f"{rel:+.2e} relative (load average {load0:.1f} before, {os.getloadavg()[0]:.1f} after)",
        flush=True,
    )


def ab(args: argparse.Namespace) -> None:
    """Old (``--ab`` tree) vs new (installed) per-agent step in one process, per preset of ``--ab-presets``
    (:func:`_alternate`)."""
    with tempfile.TemporaryDirectory() as tmp:
        _alias_tree(Path(args.ab), Path(tmp), "rdlmpc_old")
        impl = {"old": _modules("rdlmpc_old"), "new": _modules("rdlmpc")}
        _guard_solvers("rdlmpc_old")
        print(f"old: {impl['old']['file']}\nnew: {impl['new']['file']}\n{AB_HEADER}")
        for pr in args.ab_presets:
            for n in args.ab_n:
                _alternate(pr, n, {name: _Loop(mods, n, args.ab_duration, pr) for name, mods in impl.items()})


def solver_ab(args: argparse.Namespace) -> None:
    """``--solver-ab``: per preset (``fast``, ``paper``) and N, two closed loops of the installed ``rdlmpc`` that
    differ only in the QP solver (Clarabel on the cone program; the dense path, :mod:`rdlmpc.agents.denseqp`),
    alternated (:func:`_alternate`)."""
    mods = _modules("rdlmpc")
    print(f"{mods['file']}\n{AB_HEADER}")
    for name in ("fast", "paper"):
        for n in args.ab_n:
            _alternate(
                name,
                n,
                {
                    "clarabel": _Loop(mods, n, args.ab_duration, name, dense=False),
                    "daqp": _Loop(mods, n, args.ab_duration, name, dense=True),
                },
            )


#: The functions ``--breakdown`` times (inclusive), where the package has them: the step's layers, top down.
BREAKDOWN = (
    ("agents.agent", "LinkAgent", ("propose", "commit")),
    ("agents.rdlmpc", "RDLMPCController", ("step", "error_bounds", "_reuse", "_input", "margin")),
    ("agents.lmi", "AgentLMI", ("recheck",)),
    ("agents.certify", "InputCertifier", ("bound", "multipliers")),
    ("agents.horizon_qp", "HorizonQP", ("solve", "_interval", "_dense_solve")),
    ("agents.denseqp", "DenseLassoQP", ("solve",)),
    ("agents.compiled", "CompiledProblem", ("theta", "solve_theta")),
    ("agents.dkf", "DistributedKalmanFilter", ("update",)),
)


def breakdown(n_links: int, duration: float) -> None:
    """Where the fast preset's step goes: the thread's CPU inside each :data:`BREAKDOWN` function and inside
    Clarabel (set-up and solve), per ``decide``, on the installed ``rdlmpc`` (``PYTHONPATH`` picks another)."""
    import functools
    import importlib

    import clarabel

    spent: dict[str, float] = {}

    def timed(label: str, f):
        @functools.wraps(f)
        def g(*a, **k):
            c0 = time.thread_time()
            try:
                return f(*a, **k)
            finally:
                spent[label] = spent.get(label, 0.0) + time.thread_time() - c0

        return g

    for module, cls, names in BREAKDOWN:
        owner = getattr(importlib.import_module(f"rdlmpc.{module}"), cls)
        for name in names:
            if hasattr(owner, name):
                setattr(owner, name, timed(f"{cls}.{name}", getattr(owner, name)))
    solver = clarabel.DefaultSolver

    class Timed:  # Clarabel's constructor (the set-up) and solve, apart
        def __init__(self, *a):
            c0 = time.thread_time()
            self.s = solver(*a)
            spent["clarabel set-up"] = spent.get("clarabel set-up", 0.0) + time.thread_time() - c0

        def solve(self):
            c0 = time.thread_time()
            try:
                return self.s.solve()
            finally:
                spent["clarabel solve"] = spent.get("clarabel solve", 0.0) + time.thread_time() - c0

    clarabel.DefaultSolver = Timed
    loop = _Loop(_modules("rdlmpc"), n_links, duration)
    for k in range(loop.n_ticks):
        if k == WARM_TICKS:
            spent.clear()
        loop.tick(k)
    steps = len(loop.cpu)
    print(
        f"{_modules('rdlmpc')['file']}: N = {n_links}, {steps} steps, CPU median {stats(loop.cpu)[0]:.3f} ms, "
        f"mean {1e3 * sum(loop.cpu) / steps:.3f} ms, load average {os.getloadavg()[0]:.1f}"
    )
    for label, t in sorted(spent.items(), key=lambda kv: -kv[1]):
        print(f"  {label:34s} {1e3 * t / steps:7.3f} ms per decide")


def cmpc_sweep(args: argparse.Namespace) -> None:
    """C-MPC's whole-chain step for each N of ``--cmpc-n`` while the predicted time fits the budget."""
    if args.cmpc_budget <= 0:
        return
    print(
        f"\nC-MPC whole-chain step vs N (cvxpy DPP re-solve, {args.cmpc_steps} steps after 1 warm-up step, "
        f"budget {args.cmpc_budget:g} s)"
    )
    print(f"{'N':>4s} {'build s':>8s} {'first s':>8s} {'median s':>9s} {'p99 s':>8s} {'max RSS GB':>10s}")
    t_start = time.perf_counter()
    prev_total: list[tuple[int, float]] = []
    for n in args.cmpc_n:
        left = args.cmpc_budget - (time.perf_counter() - t_start)
        if len(prev_total) >= 2:
            growth = prev_total[-1][1] / max(prev_total[-2][1], 1e-9)
            predicted = prev_total[-1][1] * growth
        elif prev_total:
            predicted = prev_total[-1][1] * 10.0
        else:
            predicted = 0.0
        if predicted > left:
            print(f"stopped before N = {n}: predicted {predicted:.0f} s > {left:.0f} s left of the budget")
            break
        if _mem_available_gb() < 4.0:
            print(f"stopped before N = {n}: only {_mem_available_gb():.1f} GB available")
            break
        t0 = time.perf_counter()
        times, build, first = cmpc_steps(n, args.cmpc_steps)
        total = time.perf_counter() - t0
        prev_total.append((n, total))
        print(
            f"{n:4d} {build:8.2f} {first:8.2f} {np.median(times):9.3f} {np.percentile(times, 99):8.3f} "
            f"{_rss_gb():10.2f}",
            flush=True,
        )
    else:
        print(f"all N in {args.cmpc_n} done within the budget")


if __name__ == "__main__":
    main()
