"""Plug and play: time to decide a change, the cost around it, the certified share, against a restart.

Run::

    python benchmarks/pnp_study.py --out docs/results/pnp.md

For each case (the paper's chain with link2 joining at 3 s and link0 leaving at 6 s, the ``platoon_merge``
preset, the ``formation`` preset and the formation with its tow bar at 20 N/m) the in-process reference loop
(which a lockstep run reproduces bit for bit) runs with its schedule. Per change: the reporters, the wall time
of the slowest one's report (:func:`~rdlmpc.agents.replug.report`, its compiled problems cached; in a run each
reporter makes its own in its process, in parallel, while the plant keeps ticking), the cost ``J`` of the
``--window`` seconds from the change on, and the certified share of the inputs applied in that window; against
a *restart*: the system after the change started afresh at the true state of that tick (new agents and filters
from that state, the same seed, so other noise draws), over the same window. A refused change's restart is the
run the refusal avoids.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from rdlmpc.agents import replug
from rdlmpc.agents.reference import simulate
from rdlmpc.plant.topology import after, in_force
from rdlmpc.protocol.cachedir import cache_dir
from rdlmpc.protocol.config import from_dict, preset
from rdlmpc.protocol.problemcache import DiskProblemCache


def chain_case():
    c = preset("paper")
    d = {k: v for k, v in c.to_dict().items() if k != "chain"}
    d.update(c.system_spec.to_dict())
    d["agent"][2]["present"] = False
    d["event"] = [{"at": 3.0, "join": "link2", "x0": [0.05, 0.0]}, {"at": 6.0, "leave": "link0"}]
    d["run"] = {**d["run"], "duration": 10.0}
    return from_dict(d)


def tow_bar(stiffness: float):
    """The ``formation`` preset with r3's tow bar at ``stiffness`` N/m (600 in the preset)."""
    d = preset("formation").to_dict()
    for cd in d["coupling"]:
        if (cd["from"], cd["to"]) == ("r3", "r2"):
            cd["A"] = (np.array(cd["A"]) * stiffness / 600.0).tolist()
    return from_dict(d)


CASES = {
    "chain (join, leave)": chain_case,
    "platoon_merge": lambda: preset("platoon_merge"),
    "formation (refused join)": lambda: preset("formation"),
    "formation, tow bar 20 N/m": lambda: tow_bar(20.0),
}


def timed_reports() -> list[float]:
    """Time every :func:`~rdlmpc.agents.replug.report` the reference loop makes from now on (seconds, in order)."""
    times: list[float] = []
    plain = replug.report

    def timed(*a, **kw):
        t0 = time.perf_counter()
        out = plain(*a, **kw)
        times.append(time.perf_counter() - t0)
        return out

    replug.report = timed
    return times


def window_counts(tr, k0: int, k1: int) -> tuple[float, int, int]:
    """``(cost, certified, applied)`` of ticks ``k0 .. k1 - 1`` (applied: link-ticks present)."""
    costs = tr.stage_costs()[k0:k1]
    present = tr.present[k0:k1] if tr.present is not None else np.ones(costs.shape, dtype=bool)
    cert = sum(
        1
        for k in range(k0, k1)
        for i in range(costs.shape[1])
        if present[k - k0, i] and (c := tr.certificates[k][i]) is not None and c.status != "none" and c.margin >= 0.0
    )
    return float(costs.sum()), cert, int(present.sum())


def restart(cfg, tr, decision, ticks: int):
    """The system after ``decision`` (the joiner in, for a refused join too), started afresh at ``x(k)``."""
    system = cfg.system_spec
    topo = decision.topology if decision.accepted else after(system, decision.topology, decision.change)
    new = in_force(system, topo)
    x = tr.x[decision.tick]
    agents = []
    for i, (a, sl) in enumerate(zip(new.agents, new.state_slices)):
        x0 = x[sl]
        if not decision.accepted and a.name == decision.change.agent:  # never entered the refusing run
            x0 = a.x0 if decision.change.x0 is None else decision.change.x0
        agents.append(replace(a, x0=np.array(x0), present=i in topo.present))
    d = {
        k: v
        for k, v in cfg.to_dict().items()
        if k not in ("system", "agent", "coupling", "event", "platoon", "grid", "ring", "chain", "topology")
    }
    d.update(replace(new, agents=tuple(agents)).to_dict())
    d["run"] = {**d["run"], "duration": ticks * cfg.run.Ts}
    c2 = from_dict(d)
    return simulate(c2.scenario, c2.run.method, c2.method_params)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--window", type=float, default=2.0, help="seconds after each change [s]")
    ap.add_argument("--out", default=None, help="write the markdown table here")
    args = ap.parse_args()
    rows = [
        "| case | change | tick | decision | reporters | slowest report [ms] | J window | certified | restart J | "
        "restart certified |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    times = timed_reports()
    for name, make in CASES.items():
        cfg = make()
        times.clear()
        # the disk cache a run's launcher fills (precompile covers the shapes the changes design): no compile timed
        tr = simulate(cfg.scenario, cfg.run.method, cfg.method_params, problems=DiskProblemCache(cache_dir()))
        W = int(round(args.window / cfg.run.Ts))
        at = 0
        for dec in tr.changes:
            n = len(dec.verdicts)
            ms = max(times[at : at + n], default=0.0) * 1e3
            at += n
            k1 = min(dec.tick + W, len(tr.u))
            J, cert, applied = window_counts(tr, dec.tick, k1)
            rs = restart(cfg, tr, dec, k1 - dec.tick)
            rJ, rcert, rapplied = window_counts(rs, 0, k1 - dec.tick)
            who = ", ".join(v.agent for v in dec.verdicts)
            verdict = "applied" if dec.accepted else f"refused: {dec.reason.split(':')[0]}"
            rows.append(
                f"| {name} | {dec.change.label()} | {dec.tick} | {verdict} | {who} | {ms:.0f} | {J:.4g} | "
                f"{cert}/{applied} | {rJ:.4g} | {rcert}/{rapplied} |"
            )
            print(rows[-1], flush=True)
        c = tr.verdict.counts
        print(f"{name}: whole run J {tr.cost():.6g}, certified {c.certified}/{c.applied}", flush=True)
    text = "\n".join(rows)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
