"""RD-LMPC's cooperative plan iterations in one process: cost ratio to C-MPC and step time against p.

Run::

    python benchmarks/iterations.py --seeds 3 --iterations 1 2 3 5
    python benchmarks/iterations.py --seeds 3 --iterations 1 --set confidence=0 --set certify_input=off
    python benchmarks/iterations.py --agents 4 --set horizon=10
    python benchmarks/iterations.py --seeds 5 --iterations 1 --balls beta error

For each ``rd_lmpc.iterations = p`` (and each ``--set`` variant of the ``[rd_lmpc]`` table, applied
to every row) the in-process reference loop (which the lockstep runtime reproduces exactly) runs on
the preset for each seed and prints the mean cost ``J``, its ratio to C-MPC on the same seeds (the
mean of the per-seed ratios), the applied inputs certified (margin of (*) >= 0), the iterates that
moved, and the wall time of one agent's whole step (all its iterations), median and p99, without
the first 3 ticks. ``--balls`` runs each row once per ``rd_lmpc.certify_ball`` and adds, for every
applied input, the certified count under *each* definition (margin of (*) >= 0 on the beta-ball, and on
the neighbours' estimation-error ball ``||z - z_hat|| <= r_z``), the true state inside the certified set
(``x_i' Q^-1 x_i <= 1`` on ``plant/truth``) and (*) at the true ``z(k)`` itself (every vertex, at the
estimate ``x_hat`` the input was certified at). The rows are interleaved seed by seed, so a loaded machine
slows them alike. C-MPC's costs are cached in ``--cache`` (keyed by the whole configuration), since they
do not depend on ``[rd_lmpc]``; ``--cmpc-mean J`` gives the ratio of the means against a C-MPC mean measured before
instead (C-MPC not run).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from rdlmpc.agents.certify import InputCertifier
from rdlmpc.agents.reference import simulate
from rdlmpc.plant.discrete import discretise
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.configref import to_toml

WARM_TICKS = 3


def _value(text: str):
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text, text)


def cmpc_cost(cfg, cache: Path) -> float:
    c = cfg.replace(run={"method": "c-mpc"})
    key = hashlib.sha256(to_toml(c.replace(rd_lmpc={})).encode()).hexdigest()
    table = json.loads(cache.read_text()) if cache.exists() else {}
    if key not in table:
        table[key] = simulate(c.scenario, "c-mpc", c.method_params).cost()
        cache.write_text(json.dumps(table))
    return float(table[key])


def certified_checks(tr, Ts: float) -> tuple[int, int, int, int, int]:
    """``(on beta-ball, on error ball, true state inside, (*) at the true z, n)`` over every agent-tick of ``tr``."""
    system = tr.system
    d = discretise(system, Ts)
    certifiers = []
    for i, a in enumerate(system.agents):
        v = d.vertices[i]
        certifiers.append(
            InputCertifier(
                (np.stack([m.A for m in v]), np.stack([m.B for m in v]), np.stack([m.D for m in v])), a.M, a.R
            )
        )
    on_beta = on_error = inside = at_true = n = 0
    for k, row in enumerate(tr.certificates):
        xt = tr.x[k]
        for i, c in enumerate(row):
            if c is None or not np.all(np.isfinite(c.Q)):
                continue
            n += 1
            cert, P = certifiers[i], c.P
            u = tr.u[k, system.input_slices[i]]
            on_beta += -np.max(cert.bound(P, c.gamma, c.alpha, c.beta, c.x_hat, u)[0]) >= 0.0
            on_error += -np.max(cert.bound(P, c.gamma, c.alpha, c.beta, c.x_hat, u, (c.z_hat, c.z_radius**2))[0]) >= 0.0
            xi = xt[system.state_slices[i]]
            inside += float(xi @ np.linalg.solve(c.Q, xi)) <= 1.0
            z = np.concatenate([xt[system.state_slices[j]] for j in d.nominal[i].neighbours] or [np.zeros(0)])
            x = c.x_hat
            nxt = cert.As @ x + cert.Bs @ u + (cert.Ds @ z if z.size else 0.0)
            g = (
                np.einsum("li,ij,lj->l", nxt, P, nxt)
                - x @ P @ x
                + x @ cert.M @ x
                + u @ cert.R @ u
                - c.alpha * (c.gamma * float(z @ z) - c.beta * x @ P @ x)
            )
            at_true += float(np.max(g)) <= 0.0
    return on_beta, on_error, inside, at_true, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--agents", type=int, default=0, help="chain length (0: the preset's)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--iterations", type=int, nargs="+", default=[1, 2, 3, 5])
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an [rd_lmpc] value, every row")
    ap.add_argument(
        "--balls",
        nargs="+",
        default=[],
        choices=["beta", "error"],
        help="rd_lmpc.certify_ball values, each a row (and the certified counts under both definitions)",
    )
    ap.add_argument(
        "--cmpc-mean",
        type=float,
        default=0.0,
        help="C-MPC's mean J on these seeds, measured before: the ratio is then mean J / it, C-MPC not run",
    )
    ap.add_argument("--cache", type=Path, default=Path("/tmp/rdlmpc-cmpc-costs.json"))
    args = ap.parse_args()
    extra = {k: _value(v) for k, v in (s.split("=", 1) for s in args.set)}
    base = preset(args.preset).replace(run={"duration": args.duration})
    if args.agents:
        base = base.replace(chain={"n_links": args.agents})
    balls = args.balls or [None]
    rows = {
        (b, p): {"J": [], "ratio": [], "steps": [], "cert": 0, "n": 0, "checks": np.zeros(5, dtype=int)}
        for b in balls
        for p in args.iterations
    }
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        cfg_seed = base.replace(run={"seed": seed})
        J_c = args.cmpc_mean or cmpc_cost(cfg_seed, args.cache)
        for b, p in rows:
            cfg = cfg_seed.replace(rd_lmpc={**extra, "iterations": p, **({"certify_ball": b} if b else {})})
            tr = simulate(cfg.scenario, "rd-lmpc", cfg.method_params, clock=time.perf_counter)
            r = rows[(b, p)]
            if b:
                r["checks"] += np.array(certified_checks(tr, cfg.run.Ts))
            r["J"].append(tr.cost())
            r["ratio"].append(tr.cost() / J_c)
            r["steps"].extend(tr.step_time[WARM_TICKS:].ravel().tolist())
            margins = [c.margin for row in tr.certificates for c in row if c is not None]
            r["cert"] += sum(1 for m in margins if m >= 0.0)
            r["n"] += len(margins)
    what = ", ".join(f"{k} = {v}" for k, v in extra.items()) or "preset values"
    print(
        f"{args.preset}, N = {base.system_spec.n_agents}, seeds {args.first_seed}..{args.first_seed + args.seeds - 1}, "
        f"{args.duration:g} s, [rd_lmpc] {what}"
    )
    extra_head = (
        (
            " certify_ball | p | cost J (mean) | RD-LMPC / C-MPC | applied inputs certified (own ball) | on the "
            "beta-ball "
            "| on the error ball | true state inside | (*) at the true z |"
        )
        if args.balls
        else (" p | cost J (mean) | RD-LMPC / C-MPC | applied inputs certified |")
    )
    print(f"|{extra_head} step median [ms] | step p99 [ms] |")
    print("|" + "---|" * (extra_head.count("|") + 2))
    for (b, p), r in rows.items():
        st = np.asarray(r["steps"]) * 1e3
        c = r["checks"]
        checks = (f"{b} | " if b else "", "".join(f"{v}/{c[4]} | " for v in c[:4]) if b else "")
        ratio = np.mean(r["J"]) / args.cmpc_mean if args.cmpc_mean else np.mean(r["ratio"])
        print(
            f"| {checks[0]}{p} | {np.mean(r['J']):.5f} | {ratio:.4f} | {r['cert']}/{r['n']} | "
            f"{checks[1]}{np.median(st):.2f} | {np.percentile(st, 99):.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
