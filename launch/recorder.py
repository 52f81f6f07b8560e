"""The recorder node: every sample of the run into one MCAP file, as received.

Subscribes ``rdlmpc/<run>/@v1/**``; each sample is written raw (msgpack, schema jsonschema)
plus a JSON view copy for Foxglove (:class:`~rdlmpc.protocol.mcaplog.McapRecorder`). The
run's config, the discrete model (every vertex matrix) and the versions go in as metadata
first, so a replay can re-check everything offline. Flushed at least once a second; on
SIGINT/SIGTERM, or once the plant has finished and every node has said it stopped, the file
is finished cleanly (summary and index). The recorder's own ``stopped`` event (its counters) is
the last message it records. A SIGKILL leaves every chunk flushed so far readable; ``rdlmpc
replay`` reads such a file linearly and prints a ``TRUNCATED`` line with the bytes lost.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from importlib import metadata as importlib_metadata

import zenoh

from ..plant.model import ChainSpec, discretise, hull_error
from ..plant.node import expected_nodes
from ..protocol.config import RunConfig
from ..protocol.keys import all_keys
from ..protocol.mcaplog import McapRecorder
from ..protocol.messages import MESSAGE_TYPES, RunEvent
from .supervisor import shutdown_signals
from .transport import NodeTransport

log = logging.getLogger("rdlmpc")


def model_metadata(spec: ChainSpec, Ts: float) -> dict[str, str]:
    """Every matrix a replay needs to re-check certificates: per-agent vertices and nominal models."""
    dc = discretise(spec, Ts)
    out: dict[str, str] = {"Ts": repr(Ts), "n_links": str(spec.n_links)}
    for i, (lo, hi) in enumerate(dc.vertices):
        for tag, m in (("nominal", dc.nominal[i]), ("vertex_minus", lo), ("vertex_plus", hi)):
            out[f"agent{i}.{tag}"] = json.dumps({"A": m.A.tolist(), "B": m.B.tolist(), "D": m.D.tolist(),
                                                "C": m.C.tolist(), "neighbours": list(m.neighbours)})
    if spec.n_links <= 10:  # 2^N whole-chain vertices: bounded so metadata stays small
        out["chain_vertices"] = json.dumps([[P.tolist(), G.tolist()] for P, G in dc.chain_vertices()])
    out["hull_error"] = json.dumps(hull_error(spec, Ts, samples=11))
    return out


def versions() -> dict[str, str]:
    out = {}
    for pkg in ("rdlmpc", "numpy", "scipy", "cvxpy", "clarabel", "eclipse-zenoh", "msgpack", "mcap"):
        try:
            out[pkg] = importlib_metadata.version(pkg)
        except importlib_metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def run_recorder(cfg: RunConfig, run: str, connect: list[str], out: str, *, zenoh_config: str | None = None,
                 linger: float = 3.0) -> int:
    """Record the run to ``out`` until it is over (or a signal arrives)."""
    meta = {
        "rdlmpc.config": {"json": json.dumps(cfg.to_dict()), "run": run},
        "rdlmpc.model": model_metadata(cfg.chain, cfg.run.Ts),
        "rdlmpc.versions": versions(),
        "rdlmpc.schemas": {t.SCHEMA: str(t.VERSION) for t in MESSAGE_TYPES},
    }
    lock = threading.Lock()
    waiting = expected_nodes(cfg, with_recorder=False) | {"plant"}
    done = threading.Event()
    own_stop = threading.Event()
    finished_at: list[float] = []

    with McapRecorder(out, metadata=meta, run=run, n_links=cfg.chain.n_links) as rec, \
            shutdown_signals(raise_on_repeat=False) as stop, \
            NodeTransport("recorder", run, connect, cfg.chain.n_links, zenoh_config=zenoh_config) as tr:

        def on_sample(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            with lock:
                rec.write(str(sample.key_expr), data, time.time_ns())
            if str(sample.key_expr).endswith("/events"):
                try:
                    ev = RunEvent.decode(data, run=run)
                except Exception:
                    return
                if ev.event == "stopped" and ev.node == "recorder":
                    own_stop.set()
                if ev.event == "finished" and ev.node == "plant":
                    finished_at.append(time.monotonic())
                if ev.event == "stopped":
                    waiting.discard(ev.node)
                if finished_at and not waiting:
                    done.set()

        assert tr.session is not None
        sub = tr.session.declare_subscriber(all_keys(run), on_sample)
        tr.ready()
        while not stop.is_set() and not done.is_set():
            stop.wait(0.25)
            with lock:
                rec.maybe_flush()
                tr.counters.update({f"recorded.{k}": v for k, v in rec.stats().items()})
            if finished_at and time.monotonic() - finished_at[0] > linger:
                log.warning("run finished but %s never said they stopped; closing the file", sorted(waiting))
                break
        # Our own last message (counters as JSON) goes into the file too: local delivery, bounded wait.
        tr.stopped()
        own_stop.wait(2.0)
        sub.undeclare()
        with lock:
            rec.add_metadata("rdlmpc.stop", {"reason": "signal" if stop.is_set() else "run finished",
                                             "missing_stops": ",".join(sorted(waiting))})
    log.info("recorded %d messages (%d rejected) to %s", rec.written, rec.rejected, out)
    return 0


__all__ = ["run_recorder", "model_metadata", "versions"]
