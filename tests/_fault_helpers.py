"""Helpers of tests/test_reliability.py: bad payloads, reading counters back from a recording,
running the launcher in-process next to a test thread."""

from __future__ import annotations

import math
import random
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from rdlmpc.agents.reference import simulate
from rdlmpc.launch.recording import trajectories
from rdlmpc.protocol.cachedir import cache_dir
from rdlmpc.protocol.fields import ProtocolError
from rdlmpc.protocol.keys import plant_key
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.messages import Estimate, Measurement, PlantStats, RunEvent
from rdlmpc.protocol.problemcache import DiskProblemCache
from rdlmpc.protocol.transport import reject_bucket
from rdlmpc.protocol.wire import Message

OTHER_RUN = "someotherrun"


def repack(payload: dict) -> bytes:
    return msgpack.packb(payload, use_bin_type=True)


def sample_measurement(run: str, link: int, k: int) -> Measurement:
    return Measurement(run=run, k=k, link=link, y=[0.01 * (link + 1)], t=0.1 * k)


def sample_estimate(run: str, link: int, k: int) -> Estimate:
    return Estimate(
        run=run,
        k=k,
        link=link,
        x_prior=[0.1, 0.0],
        innovation=[0.0],
        sigma=np.eye(2) * 1e-4,
        q_lmax=1.0,
        plan=np.zeros((3, 2)),
        pi=np.zeros((2, 2)),
    )


_JUNK: list[Any] = [
    None,
    True,
    "x",
    b"\x00",
    1.5,
    -1,
    2**70 % 2**63,
    [],
    {},
    [[1.0]],
    [1.0, 2.0],
    float("nan"),
    float("inf"),
    {"a": 1},
    [None],
    "1",
]


def mutate(rng: random.Random, msg: Message) -> bytes:
    """One bad payload derived from ``msg`` (or random bytes): schema, version, shapes, NaN/Inf,
    types, missing/unknown fields, another run, cut or flipped bytes."""
    payload = msgpack.unpackb(msg.encode(), raw=False)
    how = rng.choice(
        ["bytes", "cut", "flip", "schema", "version", "shape", "nonfinite", "set", "del", "add", "run", "link"]
    )
    arrays = [n for n, v in payload.items() if isinstance(v, list)]
    if how in ("shape", "nonfinite") and not arrays:
        how = "set"
    if how == "bytes":
        return rng.randbytes(rng.randrange(0, 96))
    if how == "schema":
        payload["schema"] = rng.choice(["rdlmpc.Control", "rdlmpc.Other", "", 7, None])
    elif how == "version":
        payload["v"] = rng.choice([0, 2, 99, "1", 1.0, None, True])
    elif how == "shape":
        payload[rng.choice(arrays)] = rng.choice([[], [1.0, 2.0, 3.0], [[1.0, 2.0]], [[[0.0]]], "a", 3.0])
    elif how == "nonfinite":
        name = rng.choice(arrays)
        bad = rng.choice([float("nan"), float("inf"), -float("inf")])
        val = payload[name]
        payload[name] = (
            [[bad] * len(val[0]) for _ in val] if val and isinstance(val[0], list) else ([bad] * max(1, len(val)))
        )
        if name == "plan" and not val:
            payload[name] = [[bad, bad]]
    elif how == "set":
        payload[rng.choice(sorted(payload))] = rng.choice(_JUNK)
    elif how == "del":
        del payload[rng.choice(sorted(payload))]
    elif how == "add":
        payload["extra_" + str(rng.randrange(100))] = rng.choice(_JUNK)
    elif how == "run":
        payload["run"] = OTHER_RUN
    elif how == "link":
        payload["link"] = rng.choice([99, -3, 3])
    raw = repack(payload)
    if how == "cut":
        return raw[: rng.randrange(0, len(raw))]
    if how == "flip":
        pos = rng.randrange(len(raw))
        return raw[:pos] + bytes([raw[pos] ^ rng.randrange(1, 256)]) + raw[pos + 1 :]
    return raw


def rejection_field(
    cls: type[Message], data: bytes, run: str, n_links: int, dims: Callable[[Message], Mapping[str, int]] | None = None
) -> str | None:
    """The counter a node's transport increments for ``data`` (``rejected.<field>``), None if it is accepted.

    As the transport does: decode with the run and the link count, then (``dims``, e.g.
    :func:`~rdlmpc.protocol.messages.system_dims` of the run's system) check the sizes against
    the system, so a well-formed message of the wrong size for its agent is a rejection too.
    """
    try:
        msg = cls.decode(data, run=run, n_links=n_links)
        if dims is not None:
            msg.check_dims(dims(msg))
    except ProtocolError as exc:
        return reject_bucket(exc.field)
    return None


def stopped_counters(path: str | Path) -> dict[str, dict[str, int]]:
    """Each node's counters in its last ``stopped`` RunEvent, by node."""
    out: dict[str, dict[str, int]] = {}
    for _, _, m in read_run(str(path)).of_type(RunEvent):
        if m.event == "stopped":
            out[m.node] = dict(m.counters)
    return out


def events(path: str | Path) -> list[tuple[int, RunEvent]]:
    """Every RunEvent with the recorder's receive time (ns)."""
    return [(t, m) for _, t, m in read_run(str(path)).of_type(RunEvent)]


def dump_run_logs(out: Path) -> None:
    logs = out.with_name(out.stem + ".logs") / "logs"
    for f in sorted(logs.glob("*.log")) if logs.exists() else []:
        print(f"--- {f.name}\n{f.read_text(errors='replace')[-4000:]}")


def assert_matches_reference(path: str | Path, tol: float = 1e-9) -> None:
    """The recorded true trajectory equals the in-process reference loop for the same config.

    Tolerance 1e-9 (the issue's bound); in practice both run the same float64 operations in the
    same order on bit-identical inputs (msgpack keeps float64 exactly), so the difference is 0,
    and ``tol=0.0`` asks for exactly that.
    """
    cfg, x, u = trajectories(str(path))
    # the problems the run's launcher compiled into this test session's cache (conftest.problem_cache)
    ref = simulate(
        cfg.scenario,
        cfg.run.method,
        cfg.method_params,
        problems=DiskProblemCache(cache_dir()),
        decide_every=cfg.run.decide_every,
    )
    assert x.shape == ref.x[:-1].shape
    assert np.abs(x - ref.x[:-1]).max() <= tol
    assert np.abs(u - ref.u).max() <= tol


def wait_until(cond: Callable[[], bool], timeout: float, what: str, step: float = 0.02) -> None:
    """Bounded polling of a condition (never a bare sleep)."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(step)


class Background:
    """Run ``fn`` in a thread next to the (main-thread) launcher; re-raise its error on ``join``."""

    def __init__(self, fn: Callable[[], Any]) -> None:
        self.error: BaseException | None = None
        self.result: Any = None

        def body() -> None:
            try:
                self.result = fn()
            except BaseException as exc:  # noqa: BLE001 - reported by join()
                self.error = exc

        self.thread = threading.Thread(target=body, daemon=True)
        self.thread.start()

    def join(self, timeout: float = 30.0) -> Any:
        self.thread.join(timeout)
        if self.thread.is_alive():
            raise TimeoutError("background helper did not finish")
        if self.error is not None:
            raise self.error
        return self.result


def launch_logged(cfg: Any, out: Path, **launch_kw: Any) -> Any:
    """``launch(cfg, out, progress=False, **launch_kw)``; the run's node logs are printed whatever
    happens (pytest shows them on failure)."""
    from rdlmpc.launch.run import launch

    try:
        return launch(cfg, out, progress=False, **launch_kw)
    finally:
        dump_run_logs(out)


def launch_beside(
    fn: Callable[[], Any], cfg: Any, out: Path, *, join_timeout: float = 30.0, **launch_kw: Any
) -> tuple[Any, Any]:
    """:func:`launch_logged` with ``fn`` in a :class:`Background` thread beside it; returns the
    launch result and what ``fn`` returned (its error re-raised)."""
    helper = Background(fn)
    res = launch_logged(cfg, out, **launch_kw)
    return res, helper.join(join_timeout)


def stats_watcher(session: Any, run: str) -> tuple[list[PlantStats], object]:
    """The plant's stats of ``run`` as they come (a list), and the subscriber that fills it (undeclare it)."""
    got: list[PlantStats] = []

    def cb(sample: Any) -> None:
        try:
            got.append(PlantStats.decode(sample.payload.to_bytes(), run=run))
        except ProtocolError:
            pass

    return got, session.declare_subscriber(plant_key(run, "stats"), cb)


def node_pid(out: Path, name: str) -> int:
    """The pid of process ``name`` of the run recording to ``out`` (the supervisor's ``<name>.pid``)."""
    return int((out.with_name(out.stem + ".logs") / "logs" / f"{name}.pid").read_text())


def killer(endpoint: str, run: str, out: Path, name: str, at_tick: int) -> tuple[Callable[[], None], dict[str, int]]:
    """A function for :func:`launch_beside` that SIGKILLs process ``name`` once the plant has done ``at_tick``
    ticks and waits for the supervisor's restart (a new pid); and what it fills: the tick (``k``) and the
    time (``t``, ns) of the kill."""
    import os
    import signal

    import zenoh

    from rdlmpc.protocol.zenohcfg import client_config

    kill: dict[str, int] = {}

    def run_it() -> None:
        with zenoh.open(client_config([endpoint])) as s:
            ticks, sub = stats_watcher(s, run)
            wait_until(lambda: len(ticks) >= at_tick, 120, f"tick {at_tick}")
            pid = node_pid(out, name)
            kill["k"], kill["t"] = ticks[-1].k, time.time_ns()
            os.kill(pid, signal.SIGKILL)
            wait_until(lambda: node_pid(out, name) != pid, 10, f"a new {name}")
            sub.undeclare()

    return run_it, kill


def finite(x: float) -> bool:
    return math.isfinite(x)


__all__ = [
    "Background",
    "OTHER_RUN",
    "dump_run_logs",
    "events",
    "launch_beside",
    "launch_logged",
    "mutate",
    "rejection_field",
    "repack",
    "sample_estimate",
    "sample_measurement",
    "stats_watcher",
    "node_pid",
    "killer",
    "stopped_counters",
    "wait_until",
    "Counter",
]
