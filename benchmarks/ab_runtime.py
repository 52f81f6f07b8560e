"""Two installs of rdlmpc, old and new, through ``benchmarks/runtime.py --cpu``, alternated in one invocation.

Run::

    python benchmarks/ab_runtime.py --old-python /path/to/old/python --repeat 3 -- \\
        --agents 16 --duration 10 --preset fast

This checkout's ``benchmarks/runtime.py`` (so both are measured alike) runs under each interpreter, each
with its own rdlmpc installed (the nodes it launches run that interpreter too), in the order old, new,
new, old, old, new, ... (each pair reversed, so a load that drifts over the invocation weighs on both
alike); ``--old-env``/``--new-env`` add environment variables to one side (an experiment's switch). From each run's
output it takes the agents' CPU per tick
by thread kind (per agent process), the plant's and the recorder's, and the tick latency median and
p99; it prints every run with the load average at its start, then per checkout the median over its
runs of each figure.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

#: a row of runtime.py's CPU table: role, thread kind, processes, ms per tick (per agent process)
_CPU_ROW = re.compile(r"^\s*(agent|plant|record|launcher\+router)\s+(\S+)\s+(\d+)\s+([\d.]+)\s*$")
#: runtime.py's results row: N [K] ok ticks ticks/s lat-median p99 ... (K: agents per process, newer runtime.py)
_RESULT_ROW = re.compile(r"^\s*(\d+)\s+(?:\d+\s+)?([yn])\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s")


#: runtime.py's wire line: messages and bytes an agent sends per tick
_WIRE_ROW = re.compile(r"^wire per agent-tick: ([\d.]+) messages, ([\d.]+) bytes")
#: runtime.py's pause table (``--pause``): a role's CPU per wall second with the plant stopped, all its threads
_IDLE_HEAD = "CPU per wall second with the plant stopped"
_IDLE_ROW = re.compile(r"^\s*(agent|plant|record|launcher\+router)\s+all\s+([\d.]+)\s+[\d.]+")
#: runtime.py's recorder line: its CPU per tick from the first tick to its exit
_RECORDER_ROW = re.compile(r"^recorder, first tick to exit: ([\d.]+) ms of CPU per tick")


def parse(out: str) -> dict[str, float]:
    """The figures of one runtime.py run: ``agent.<thread>``, ``agent`` (all its threads), ``plant``,
    ``record`` (while ticking), ``record_whole`` (first tick to exit), ``router`` in ms of CPU per tick;
    ``lat_median``, ``lat_p99`` in ms; ``wire_msgs``, ``wire_bytes`` per agent-tick; with ``--pause``,
    ``idle.<role>`` in ms of CPU per wall second with the plant stopped (agents: per agent)."""
    fig: dict[str, float] = {}
    idle = False
    for line in out.splitlines():
        if line.startswith(_IDLE_HEAD):
            idle = True
            continue
        if idle:
            m = _IDLE_ROW.match(line)
            if m:
                role = "router" if m.group(1) == "launcher+router" else m.group(1)
                fig[f"idle.{role}"] = float(m.group(2))
                continue
        m = _CPU_ROW.match(line)
        if m:
            role, kind, ms = m.group(1), m.group(2), float(m.group(4))
            role = "router" if role == "launcher+router" else role
            if role == "agent":
                fig[f"agent.{kind}"] = ms
            fig[role] = fig.get(role, 0.0) + ms
            continue
        m = _WIRE_ROW.match(line)
        if m:
            fig["wire_msgs"], fig["wire_bytes"] = float(m.group(1)), float(m.group(2))
            continue
        m = _RECORDER_ROW.match(line)
        if m:
            fig["record_whole"] = float(m.group(1))
            continue
        m = _RESULT_ROW.match(line)
        if m:
            fig["lat_median"], fig["lat_p99"] = float(m.group(5)), float(m.group(6))
    return fig


RUNTIME = Path(__file__).resolve().with_name("runtime.py")


def run_one(python: str, env: list[str], args: list[str]) -> tuple[dict[str, float], str]:
    cmd = [python, str(RUNTIME), "--cpu", *args]
    res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **dict(e.split("=", 1) for e in env)})
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)}: rc {res.returncode}\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}")
    return parse(res.stdout), res.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old-python", required=True, help="interpreter with the old rdlmpc installed")
    ap.add_argument("--new-python", default=sys.executable, help="interpreter with the new one (default: this)")
    ap.add_argument("--old-env", nargs="*", default=[], metavar="KEY=VALUE", help="environment of the old runs")
    ap.add_argument("--new-env", nargs="*", default=[], metavar="KEY=VALUE", help="environment of the new runs")
    ap.add_argument("--repeat", type=int, default=2, metavar="K", help="runs of each checkout")
    ap.add_argument("--show", action="store_true", help="print every run's runtime.py output too")
    ap.add_argument("runtime_args", nargs=argparse.REMAINDER, help="after --: the arguments of runtime.py")
    args = ap.parse_args()
    rest = [a for a in args.runtime_args if a != "--"]
    for e in args.old_env + args.new_env:
        if "=" not in e:
            ap.error(f"--old-env/--new-env: expected KEY=VALUE, got {e!r}")
    variants = {"old": (args.old_python, args.old_env), "new": (args.new_python, args.new_env)}
    order = [v for i in range(args.repeat) for v in (("old", "new") if i % 2 == 0 else ("new", "old"))]
    runs: dict[str, list[dict[str, float]]] = {"old": [], "new": []}
    print(f"runtime.py {' '.join(rest)} --cpu; order {' '.join(order)}", flush=True)
    for v in order:
        load = os.getloadavg()[0]
        fig, out = run_one(*variants[v], rest)
        fig["load"] = load
        runs[v].append(fig)
        if args.show:
            print(out)
        print(
            f"  {v}: load {load:4.1f}  agent {fig.get('agent', float('nan')):6.3f} ms/tick "
            f"(main {fig.get('agent.main', 0.0):.3f}, rx {fig.get('agent.rx', 0.0):.3f}, "
            f"tx {fig.get('agent.tx', 0.0):.3f})  plant {fig.get('plant', float('nan')):6.2f}  "
            f"recorder {fig.get('record', float('nan')):6.2f}  router {fig.get('router', float('nan')):6.2f}  "
            f"tick median {fig.get('lat_median', float('nan')):6.1f} p99 {fig.get('lat_p99', float('nan')):6.1f} ms"
            + (f"  paused: agent {fig['idle.agent']:.2f} ms/s" if "idle.agent" in fig else ""),
            flush=True,
        )
    keys = [
        "agent",
        "agent.main",
        "agent.rx",
        "agent.tx",
        "agent.python",
        "plant",
        "record",
        "record_whole",
        "router",
        "wire_msgs",
        "wire_bytes",
        "lat_median",
        "lat_p99",
        "idle.agent",
        "idle.router",
        "idle.record",
        "load",
    ]
    print(f"\nmedian over {args.repeat} runs each (CPU in ms per tick, agents per process; latency in ms)")
    print(f"{'':14s} {'old':>9s} {'new':>9s} {'new/old':>8s}")
    for key in keys:
        # a run too short to sample has no CPU rows: left out of the CPU medians (a thread kind missing
        # from a sampled run was under the print threshold: 0)
        cpu = key not in ("lat_median", "lat_p99", "load", "wire_msgs", "wire_bytes") and not key.startswith("idle.")
        old = [r.get(key, 0.0) for r in runs["old"] if ("agent" in r if cpu else key in r)]
        new = [r.get(key, 0.0) for r in runs["new"] if ("agent" in r if cpu else key in r)]
        if not old or not new:
            print(f"{key:14s} {'-':>9s} {'-':>9s}  no sampled run on one side (make --duration longer)")
            continue
        mo, mn = float(np.median(old)), float(np.median(new))
        print(f"{key:14s} {mo:9.3f} {mn:9.3f} {mn / mo if mo else float('nan'):8.2f}")


if __name__ == "__main__":
    main()
