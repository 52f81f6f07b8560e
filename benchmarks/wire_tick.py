"""What an agent and the plant do with a tick's messages besides the maths, old tree against this one, in one process.

Run::

    git worktree add --detach /tmp/old-tree main      # any checkout of the code to compare with
    python benchmarks/wire_tick.py --ab /tmp/old-tree --agents 32 --duration 10 --preset fast

The reference loop (this checkout's, ``agents/reference.py``) gives every agent's decisions of the run; then,
agent-tick by agent-tick, old and new alternated (which goes first alternating), it times with each tree's own
code what the nodes do with a tick's messages: the agent builds its Estimate (``estimate_message``), its Control
and, when the gains changed, its Certificate (``decision_messages``), and encodes them; the plant builds and
encodes the link's Measurement (the trusted constructor where the tree has one, ``Message.trusted``). It also
times the strict decode of what was sent (what the plant does with the Control, a neighbour with the Estimate,
the recorder's view pass with every message). Then, on two hosted agents of each tree (its NodeTransport and
LocalBus, a session whose puts go nowhere): the Estimate published and handed to the co-hosted neighbour, taken
from its inbox; the input's plan as the node's ``_finish`` makes it; and, every 8 agent-ticks, a heartbeat.
Prints per agent-tick: messages and payload bytes (exact; equal bytes on both sides is the wire format
unchanged), and the median and p99 of each timing in µs (the heartbeat's per beat), with the load average
before and after.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from rdlmpc.agents.base import ControlDecision
from rdlmpc.agents.reference import simulate
from rdlmpc.protocol.config import preset

RUN = "r-wire"
#: what is timed per agent-tick, in the order printed; then per call, on two agents of one host: the Estimate
#: published (encoded, put, handed to the co-hosted neighbour, counted) and taken from its inbox, the input's plan
#: (agents/node.py's _finish) and a heartbeat (its counters, built, encoded, put and handed to the host's monitors)
PARTS = ("agent build+encode", "plant build+encode", "decode", "co-hosted publish+get", "input plan", "heartbeat")


def _alias_tree(tree: Path, root: Path, name: str) -> None:
    """``import <name>`` loads the source tree ``tree`` (benchmarks/control_step.py does the same)."""
    pkg = root / name
    pkg.mkdir(parents=True)
    for part in ("agents", "plant", "protocol", "launch"):
        (pkg / part).symlink_to(tree.resolve() / part, target_is_directory=True)
    sys.path.insert(0, str(root))


def _side(package: str) -> SimpleNamespace:
    """One tree's message code: its outbox (the agent's messages), its message types, its node's plan of the input
    and two of its hosted transports on one bus (:func:`_hosted_pair`)."""
    outbox = importlib.import_module(f"{package}.agents.outbox")
    msgs = importlib.import_module(f"{package}.protocol.messages")
    node = importlib.import_module(f"{package}.agents.node")
    base = importlib.import_module(f"{package}.agents.base")
    measurement = getattr(msgs.Measurement, "trusted", msgs.Measurement)
    plan_of = getattr(node, "_input_plan", base.input_plan)  # what the tree's _finish calls
    return SimpleNamespace(outbox=outbox, msgs=msgs, measurement=measurement, plan_of=plan_of, package=package)


class _Publisher:
    """A Zenoh publisher that drops what is put (the put is Zenoh's: benchmarks/transport_floor.py)."""

    def put(self, data: bytes) -> None:
        pass


class _Session:
    """What a NodeTransport asks of its session here: publishers, and a router it is connected to."""

    info = SimpleNamespace(routers_zid=lambda: [b"router"])

    def declare_publisher(self, key: str, **kw: object) -> _Publisher:
        return _Publisher()


def _hosted_pair(side: SimpleNamespace, n: int, n_ticks: int) -> SimpleNamespace:
    """Agents 0 and 1 of one host (their tree's NodeTransport and LocalBus, a stand-in session): 0 publishes, 1
    subscribes to 0's estimates in process with its window (agents/tickstate.py)."""
    transport = importlib.import_module(f"{side.package}.protocol.transport")
    bus = importlib.import_module(f"{side.package}.protocol.localbus").LocalBus({"agent-0", "agent-1"})
    st = importlib.import_module(f"{side.package}.agents.tickstate").TickState(next_k=0, n_ticks=n_ticks)
    keys = importlib.import_module(f"{side.package}.protocol.keys")
    pair = []
    for node in ("agent-0", "agent-1"):
        tr = transport.NodeTransport(node, RUN, ["tcp/127.0.0.1:7447"], n, hosted=True, bus=bus)
        tr.session = _Session()
        pair.append(tr)
    pair[1].subscribe(keys.link_key(RUN, 0, "estimate"), side.msgs.Estimate, st.window)
    return SimpleNamespace(sender=pair[0], receiver=pair[1], st=st)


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
    system = cfg.system_spec
    us, xs, ys = system.input_slices, system.state_slices, system.output_slices
    with tempfile.TemporaryDirectory() as tmp:
        _alias_tree(args.ab, Path(tmp), "rdlmpc_old")
        sides = {"old": _side("rdlmpc_old"), "new": _side("rdlmpc")}
        issuers = {s: [sides[s].outbox.CertificateIssuer() for _ in range(N)] for s in sides}
        hosts = {s: _hosted_pair(sides[s], N, T) for s in sides}
        load0 = os.getloadavg()[0]
        t: dict[str, list[float]] = {f"{s} {p}": [] for s in sides for p in PARTS}
        sent = {s: [0, 0] for s in sides}
        for k in range(T):
            for i in range(N):
                c = tr.certificates[k][i]
                u = np.asarray(tr.u[k, us[i]], dtype=float)
                x = np.asarray(tr.x[k, xs[i]], dtype=float)
                y = np.asarray(tr.y[k, ys[i]], dtype=float)
                plan = np.repeat(u[None, :], H, axis=0)
                n = x.shape[0]
                sigma = np.eye(n) * 0.1
                d = ControlDecision(u=u, certificate=c)
                planned = ControlDecision(u=u, certificate=c, u_plan=plan)
                for side in ("old", "new") if (k + i) % 2 == 0 else ("new", "old"):
                    s = sides[side]
                    out = s.outbox.Outgoing(
                        k=k,
                        x_prior=x,
                        innovation=y - y * 0.5,
                        sigma=sigma,
                        q_lmax=1.0,
                        plan=np.repeat(x[None, :], H, axis=0),
                        pi=np.zeros((n, n)),
                    )
                    t0 = time.perf_counter()
                    est = s.outbox.estimate_message(RUN, i, out)
                    ctl, cert = s.outbox.decision_messages(issuers[side][i], RUN, k, i, d, u, c.status, 1e-3, plan, [])
                    msgs = [est, ctl] + ([] if cert is None else [cert])
                    data = [m.encode() for m in msgs]
                    t1 = time.perf_counter()
                    meas = s.measurement(run=RUN, k=k, link=i, y=y, t=0.1 * k).encode()
                    t2 = time.perf_counter()
                    for m, b in zip(msgs, data):
                        type(m).decode(b)
                    t3 = time.perf_counter()
                    h = hosts[side]
                    h.st.next_k = k
                    est0 = s.outbox.estimate_message(RUN, 0, out)  # on agent-0's key: its co-hosted neighbour's
                    hb = h.sender._heartbeat if i % 8 == 0 else None  # a heartbeat every 8 agent-ticks
                    p0 = time.perf_counter()
                    h.sender.publish(est0)
                    h.receiver.inbox.get_nowait()
                    p1 = time.perf_counter()
                    s.plan_of(planned, u.shape[0])
                    p2 = time.perf_counter()
                    if hb is not None:
                        hb()
                        t[f"{side} heartbeat"].append(time.perf_counter() - p2)
                    t[f"{side} co-hosted publish+get"].append(p1 - p0)
                    t[f"{side} input plan"].append(p2 - p1)
                    t[f"{side} agent build+encode"].append(t1 - t0)
                    t[f"{side} plant build+encode"].append(t2 - t1)
                    t[f"{side} decode"].append(t3 - t2)
                    sent[side][0] += len(msgs) + 1
                    sent[side][1] += sum(len(b) for b in data) + len(meas)
    load1 = os.getloadavg()[0]
    per = N * T
    print(
        f"{args.preset} preset, N = {N}, {T} ticks ({per} agent-ticks), old and new alternated; "
        f"load average {load0:.1f} before, {load1:.1f} after"
    )
    print("| per agent-tick | old | new | new/old |")
    print("|---|---|---|---|")
    for j, what in enumerate(("messages", "payload bytes")):
        o, n_ = sent["old"][j] / per, sent["new"][j] / per
        print(f"| {what} | {o:.3f} | {n_:.3f} | {n_ / o:.2f} |")
    for what in PARTS:
        (om, op), (nm, np99) = _stats(t[f"old {what}"]), _stats(t[f"new {what}"])
        per = " (per beat)" if what == "heartbeat" else ""
        print(f"| {what}{per} µs, median / p99 | {om:.1f} / {op:.1f} | {nm:.1f} / {np99:.1f} | {nm / om:.2f} |")


if __name__ == "__main__":
    main()
