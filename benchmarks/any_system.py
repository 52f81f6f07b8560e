"""Every method on K random physical systems nobody tuned the controllers for (``plant/generate.py``).

Run::

    python benchmarks/any_system.py                       # seeds 0..19, 2-4 agents, 5 s each
    python benchmarks/any_system.py --seeds 5 --agents 2 3 --duration 10
    python benchmarks/any_system.py --seeds 20 --write systems/   # also each system as a config file
    python benchmarks/any_system.py --seeds 3 --first 7 --write systems/ --no-run   # only the files
    python benchmarks/any_system.py --set dof=1,1 vertices=2,2 p_lag=0   # small enough for C-MPC

Each seed ``s`` gives one system (``draw(s)`` with ``agents`` set from ``--agents``); every method runs on it
through the in-process reference loop (``agents/reference.py``, what ``rdlmpc simulate`` runs and the lockstep
runtime reproduces), at ``Ts = spec.Ts``, the run's default ``[noise]`` and ``[uncertainty]``, every method's
default tuning, seed ``s``. C-MPC runs only where the whole polytope is within ``c_mpc.max_vertices`` and its
estimated step (``estimated_step_time``) within ``--central-budget`` seconds. Per system, a row:

* ``RD/C``, ``RD/D``: RD-LMPC's cost ``J`` (eq. 14 without the l1 term, on the true state) over C-MPC's and D-MPC's;
* ``certified``: RD-LMPC's applied inputs that satisfy (*) at their certificate (``applied`` ``qp`` or ``law`` with
  margin >= 0), of every input the plant applied (every agent-tick: one without a certificate counts as not);
* ``inside``: agent-ticks whose *true* state ``x_i(k)`` lies in the certificate's set ``x' Q^-1 x <= 1``
  (+1e-9, replay's tolerance), of every agent-tick (a tick without a certified set is not inside);
* ``diverged``: the methods whose state ended non-finite or above ``DIVERGED`` times ``||x(0)||``;
* ``notes``: what failed (``uncert.`` below 100 % certified, ``outside`` below ``rd_lmpc.confidence`` inside, ``RD>D``,
  a method refused with its reason's first words).

Then a summary (medians and worst) and each method's step time (median and p99 over agent-steps, without the
first ``WARM_TICKS`` ticks; C-MPC's is the whole system's step). ``--write DIR`` writes each system as
``DIR/random-<seed>.toml`` (``rdlmpc run --config DIR/random-<seed>.toml`` runs it; ``rdlmpc simulate`` too).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rdlmpc.agents.cmpc_params import estimated_step_time
from rdlmpc.agents.compiled import set_solver_hooks
from rdlmpc.agents.methods import METHODS, Method
from rdlmpc.agents.reference import simulate
from rdlmpc.plant.generate import RandomSpec, draw
from rdlmpc.plant.system import System
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol import configref
from rdlmpc.protocol.cachedir import cache_dir
from rdlmpc.protocol.config import RunConfig, RunSection
from rdlmpc.protocol.problemcache import DiskProblemCache
from rdlmpc.protocol.solverguard import process_guard

WARM_TICKS = 3
#: A run whose final state norm exceeds this many times the initial one has diverged.
DIVERGED = 10.0
#: replay's tolerance of x' Q^-1 x <= 1 (launch/replay.py INSIDE_TOL).
INSIDE_TOL = 1e-9


@dataclass
class Outcome:
    cost: float = float("nan")
    refused: str = ""
    diverged: bool = False
    steps: list[float] = field(default_factory=list)
    certified: int = 0
    applied: int = 0
    inside: int = 0
    per_agent: list[int] = field(default_factory=list)  # certified inputs of each agent


def config_of(
    system: System, Ts: float, method: str = Method.RD_LMPC, duration: float = 5.0, seed: int = 0
) -> RunConfig:
    """The run config of a generated system: its tables written out, every other section at its default."""
    return RunConfig(run=RunSection(method=method, Ts=Ts, duration=duration, seed=seed), system=system, chain=None)


def run_one(cfg: RunConfig, method: str, problems) -> Outcome:
    """One method on one system; a refusal (ConfigError, e.g. L1's assumptions) is its reason."""
    out = Outcome()
    try:
        c = cfg.replace(run={"method": method})
        tr = simulate(c.scenario, method, c.method_params, clock=time.perf_counter, problems=problems)
    except ConfigError as exc:
        out.refused = str(exc)
        return out
    system = cfg.system_spec
    out.cost = tr.cost()
    x0, xT = np.linalg.norm(tr.x[0]), np.linalg.norm(tr.x[-1])
    out.diverged = not np.all(np.isfinite(tr.x)) or xT > DIVERGED * max(x0, 1e-12)
    st = tr.step_time[WARM_TICKS:]
    out.steps = (st[:, :1] if Method(method).centralized else st).ravel().tolist()
    if method == Method.RD_LMPC:
        T, N = tr.u.shape[0], system.n_agents
        out.applied = T * N
        out.per_agent = [0] * N
        for k, row in enumerate(tr.certificates):
            for i, cert in enumerate(row):
                if cert is None:
                    continue
                ok = cert.applied in ("qp", "law") and cert.margin >= 0.0
                out.certified += ok
                out.per_agent[i] += ok
                Q = np.asarray(cert.Q)
                if cert.status != "none" and np.all(np.isfinite(Q)):
                    xi = tr.x[k][system.state_slices[i]]
                    out.inside += float(xi @ np.linalg.solve(Q, xi)) <= 1.0 + INSIDE_TOL
    return out


def _short(reason: str, words: int = 8) -> str:
    """A refusal's reason in a table cell: without its ``table: agent 'x':`` prefix, its first words."""
    text = reason.split(": ", 2)[-1] if reason.count(": ") >= 2 and "agent" in reason.split(": ")[1] else reason
    w = text.replace("|", "/").split()
    return " ".join(w[:words]) + (" ..." if len(w) > words else "")


def _setting(text: str) -> tuple[str, object]:
    """``FIELD=VALUE`` of ``--set``: a pair or list by commas, numbers as numbers."""
    key, sep, value = text.partition("=")
    if not sep:
        raise ConfigError(f"--set {text}: expected FIELD=VALUE")

    def num(v: str) -> object:
        for kind in (int, float):
            try:
                return kind(v)
            except ValueError:
                pass
        return v

    parts = [num(v) for v in value.split(",")]
    return key, tuple(parts) if "," in value or isinstance(parts[0], str) else parts[0]


def _ratio(a: float, b: float) -> float:
    return a / b if np.isfinite(a) and np.isfinite(b) and b > 0 else float("nan")


def _fmt(v: float, spec: str = ".4f") -> str:
    return "n/a" if not np.isfinite(v) else format(v, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20, help="systems of seeds 0..K-1 (default 20)")
    ap.add_argument("--first", type=int, default=0, help="first seed (default 0)")
    ap.add_argument(
        "--agents",
        type=int,
        nargs=2,
        default=[2, 4],
        metavar=("MIN", "MAX"),
        help="agents per system, drawn in [MIN, MAX] (default 2 4)",
    )
    ap.add_argument("--duration", type=float, default=5.0, help="simulated seconds per run (default 5)")
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    ap.add_argument(
        "--central-budget",
        type=float,
        default=0.2,
        help="run C-MPC where its estimated step is at most this many seconds (default 0.2)",
    )
    ap.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="FIELD=VALUE",
        help="override RandomSpec fields, e.g. dof=1,1 vertices=2,2 graphs=chain,ring p_lag=0",
    )
    ap.add_argument("--write", metavar="DIR", help="also write each system as DIR/random-<seed>.toml")
    ap.add_argument("--no-run", action="store_true", help="with --write: only write the files")
    args = ap.parse_args()
    if args.no_run and not args.write:
        ap.error("--no-run needs --write DIR")
    try:
        spec = RandomSpec(agents=tuple(args.agents), **dict(_setting(kv) for kv in args.set))
    except (ConfigError, TypeError) as exc:
        ap.error(str(exc))
    problems = DiskProblemCache(cache_dir())
    guard = process_guard()  # Rust's panic text off stderr: a panic is a failed solve, counted per system
    set_solver_hooks(guard=guard)
    if args.write:
        Path(args.write).mkdir(parents=True, exist_ok=True)
    methods = sorted(args.methods, key=lambda m: not Method(m).centralized)
    if not args.no_run:
        print("| seed | system | V | RD/C | RD/D | certified | inside | diverged | notes |")
        print("|---|---|---|---|---|---|---|---|---|")
    rows, steps = [], {m: [] for m in methods}
    t_all, cpu_all = time.perf_counter(), time.process_time()
    for seed in range(args.first, args.first + args.seeds):
        d = draw(seed, spec)
        system = d.system
        cfg = config_of(system, spec.Ts, duration=args.duration, seed=seed)
        if args.write:
            path = Path(args.write) / f"random-{seed}.toml"
            path.write_text(
                f"# plant/generate.py draw({seed}, agents={tuple(args.agents)}): {d.description}\n"
                + configref.to_toml(cfg)
            )
            if args.no_run:
                print(f"wrote {path}: {d.description}")
                continue
        V = system.n_whole_vertices
        res: dict[str, Outcome] = {}
        panics = guard.panics
        for method in methods:
            if Method(method).centralized:
                est = estimated_step_time(V, system.n_states)
                if V > cfg.c_mpc.max_vertices or est > args.central_budget:
                    res[method] = Outcome(refused=f"not run: est. {est:.2g} s/step")
                    continue
            res[method] = run_one(cfg, method, problems)
            steps[method].extend(res[method].steps)
        rd, cm, dm = (res.get(m, Outcome()) for m in (Method.RD_LMPC, Method.C_MPC, Method.D_MPC))
        rc, rdd = _ratio(rd.cost, cm.cost), _ratio(rd.cost, dm.cost)
        cert = rd.certified / rd.applied if rd.applied else float("nan")
        inside = rd.inside / rd.applied if rd.applied else float("nan")
        notes = []
        if rd.applied and rd.certified < rd.applied:
            notes.append("uncert.")
        if rd.applied and inside < cfg.rd_lmpc.confidence:
            notes.append("outside")
        never = [
            f"g{i} ({'unstable, ' if d.unstable[i] else ''}{d.sensors[i]}, n={system.agents[i].n_x}, "
            f"L={system.agents[i].n_vertices})"
            for i, c in enumerate(rd.per_agent)
            if c == 0
        ]
        if never:
            notes.append(f"never certified: {', '.join(never)}")
        if rdd > 1.0:
            notes.append("RD>D")
        if guard.panics > panics:
            notes.append(f"{guard.panics - panics} solver panics (failed solves)")
        notes += [f"{m} {_short(o.refused)}" for m, o in res.items() if o.refused]
        div = [m for m, o in res.items() if o.diverged]
        rows.append(dict(seed=seed, rc=rc, rd=rdd, cert=cert, inside=inside, div=div, desc=d.description))
        cert_s = f"{rd.certified}/{rd.applied}" if rd.applied else "n/a"
        print(
            f"| {seed} | {d.description} | {V} | {_fmt(rc)} | {_fmt(rdd)} | {cert_s} | "
            f"{_fmt(100 * inside, '.1f')} % | {', '.join(div) or '-'} | {'; '.join(notes) or '-'} |",
            flush=True,
        )

    def stats(key: str) -> str:
        v = np.array([r[key] for r in rows], dtype=float)
        v = v[np.isfinite(v)]
        if not len(v):
            return "n/a"
        worst = v.min() if key in ("cert", "inside") else v.max()
        return f"median {np.median(v):.4g}, worst {worst:.4g} ({len(v)} systems)"

    if not rows:
        return
    print(
        f"\nsummary over {len(rows)} systems: RD/C {stats('rc')}; RD/D {stats('rd')}; certified share "
        f"{stats('cert')}; inside share {stats('inside')}; diverged: "
        f"{sum(bool(r['div']) for r in rows)} systems ({', '.join(sorted({m for r in rows for m in r['div']})) or '-'})"
    )
    for m in methods:
        ms = np.array(steps[m]) * 1e3
        if len(ms):
            print(f"step time {m}: median {np.median(ms):.2f} ms, p99 {np.percentile(ms, 99):.2f} ms ({len(ms)} steps)")
    print(
        f"wall time {time.perf_counter() - t_all:.0f} s, CPU time {time.process_time() - cpu_all:.0f} s "
        "(this process; on a shared machine the wall time is the CPU time over its share)"
    )


if __name__ == "__main__":
    main()
