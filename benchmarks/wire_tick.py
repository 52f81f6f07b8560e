"""What an agent publishes per tick for its input and certificate, old protocol against new, in one process.

Run::

    git worktree add /tmp/old-tree main      # any checkout of the code to compare with
    python benchmarks/wire_tick.py --ab /tmp/old-tree --agents 32 --duration 10 --preset fast

The reference loop (this checkout's, ``agents/reference.py``) gives every agent's decisions of the run;
then, agent-tick by agent-tick, old and new alternated (which goes first alternating), it times what a
node does with a decision besides the maths: the old tree builds its Control and its whole Certificate
(``agents/node.py``: ``Control(...)`` and ``certificate_message``) and encodes both; the new one builds the
Control with its certificate part and, when the gains changed, the Certificate (``decision_messages``)
and encodes them. It also times the strict decode of what was sent (what the plant does with the
Control, and the recorder's view pass with every message). Prints per agent-tick: messages and payload
bytes (exact), and the median and p99 of each timing in µs, with the load average before and after.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rdlmpc.agents.base import ControlDecision
from rdlmpc.agents.outbox import CertificateIssuer, decision_messages
from rdlmpc.agents.reference import simulate
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.messages import Certificate, Control

RUN = "r-wire"


def _alias_tree(tree: Path, root: Path, name: str) -> None:
    """``import <name>`` loads the source tree ``tree`` (benchmarks/control_step.py does the same)."""
    pkg = root / name
    pkg.mkdir(parents=True)
    for part in ("agents", "plant", "protocol", "launch"):
        (pkg / part).symlink_to(tree.resolve() / part, target_is_directory=True)
    sys.path.insert(0, str(root))


def _stats(v: list[float]) -> tuple[float, float]:
    a = np.asarray(v) * 1e6
    return float(np.median(a)), float(np.percentile(a, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ab", type=Path, required=True, help="the old source tree")
    ap.add_argument("--agents", type=int, default=32)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--preset", choices=["paper", "fast"], default="fast")
    args = ap.parse_args()
    cfg = preset(args.preset).replace(run={"duration": args.duration}, chain={"n_links": args.agents})
    tr = simulate(cfg.scenario, cfg.run.method, cfg.method_params)
    H, N, T = cfg.rd_lmpc.horizon, args.agents, len(tr.certificates)
    us = cfg.system_spec.input_slices
    with tempfile.TemporaryDirectory() as tmp:
        _alias_tree(args.ab, Path(tmp), "rdlmpc_old")
        old_node = importlib.import_module("rdlmpc_old.agents.node")
        old_msgs = importlib.import_module("rdlmpc_old.protocol.messages")
        load0 = os.getloadavg()[0]
        issuers = [CertificateIssuer() for _ in range(N)]
        t: dict[str, list[float]] = {"old build+encode": [], "new build+encode": [], "old decode": [], "new decode": []}
        sent = {"old": [0, 0], "new": [0, 0]}
        for k in range(T):
            for i in range(N):
                c = tr.certificates[k][i]
                u = np.asarray(tr.u[k, us[i]], dtype=float)
                plan = np.repeat(u[None, :], H, axis=0)
                d = ControlDecision(u=u, certificate=c)
                for side in ("old", "new") if (k + i) % 2 == 0 else ("new", "old"):
                    t0 = time.perf_counter()
                    if side == "old":
                        msgs = [
                            old_msgs.Control(run=RUN, k=k, link=i, u=u, status=c.status, step_time=1e-3, plan=plan),
                            old_node.certificate_message(RUN, k, i, d, 1e-3, []),
                        ]
                    else:
                        ctl, cert = decision_messages(issuers[i], RUN, k, i, d, u, c.status, 1e-3, plan, [])
                        msgs = [ctl] if cert is None else [ctl, cert]
                    data = [m.encode() for m in msgs]
                    t1 = time.perf_counter()
                    types = (old_msgs.Control, old_msgs.Certificate) if side == "old" else (Control, Certificate)
                    for m, b in zip(msgs, data):
                        types[0].decode(b) if isinstance(m, types[0]) else types[1].decode(b)
                    t2 = time.perf_counter()
                    t[f"{side} build+encode"].append(t1 - t0)
                    t[f"{side} decode"].append(t2 - t1)
                    sent[side][0] += len(msgs)
                    sent[side][1] += sum(len(b) for b in data)
    load1 = os.getloadavg()[0]
    per = N * T
    print(
        f"{args.preset} preset, N = {N}, {T} ticks ({per} agent-ticks), old and new alternated; "
        f"load average {load0:.1f} before, {load1:.1f} after"
    )
    print("| per agent-tick | old | new | new/old |")
    print("|---|---|---|---|")
    for j, what in enumerate(("messages", "payload bytes")):
        o, n = sent["old"][j] / per, sent["new"][j] / per
        print(f"| {what} | {o:.3f} | {n:.3f} | {n / o:.2f} |")
    for what in ("build+encode", "decode"):
        (om, op), (nm, np99) = _stats(t[f"old {what}"]), _stats(t[f"new {what}"])
        print(f"| {what} µs, median / p99 | {om:.1f} / {op:.1f} | {nm:.1f} / {np99:.1f} | {nm / om:.2f} |")


if __name__ == "__main__":
    main()
