"""Cost of constructing, encoding, decoding and viewing each wire message, in one process.

Run::

    python benchmarks/messages.py --reps 5000

For each message type, built with the sizes a run uses (the Estimate carries a (20, 2) plan,
PlantTruth/PlantStats a chain of N = 32 links), it times ``construct`` (the dataclass call
with numpy arrays, i.e. full validation), ``encode``, ``decode`` (msgpack unpack plus strict
validation), ``decode ctx`` (the same with ``run`` and ``n_links``, then ``check_dims`` against
the chain's :func:`~rdlmpc.protocol.messages.system_dims`, as the transport decodes)
and ``to_json_dict``, one operation per sample with ``time.perf_counter_ns``, and prints the
median and p99 in microseconds. Every operation gets a warm-up first; the operations of one
type are interleaved so a noisy machine affects them alike.
"""

from __future__ import annotations

import argparse
import time
from typing import Any, Callable

import numpy as np

from rdlmpc.plant.model import ChainSpec
from rdlmpc.protocol.messages import Certificate, Control, Estimate, Measurement, PlantStats, PlantTruth, system_dims
from rdlmpc.protocol.wire import Message

RUN = "r1"
N_CHAIN = 32  # links of the chain for PlantTruth / PlantStats
OPS = ("construct", "encode", "decode", "decode ctx", "to_json_dict")


def sample_kwargs() -> dict[str, tuple[type[Message], dict[str, Any]]]:
    """Constructor arguments of one typical message of each timed type."""
    rng = np.random.default_rng(0)
    n = N_CHAIN
    return {
        "Measurement": (Measurement, dict(run=RUN, k=5, link=1, y=np.array([0.1]), t=0.5)),
        "Estimate": (
            Estimate,
            dict(
                run=RUN,
                k=5,
                link=1,
                x_prior=np.zeros(2),
                innovation=np.zeros(1),
                sigma=np.eye(2),
                q_lmax=0.1,
                plan=np.zeros((20, 2)),
                pi=np.zeros((2, 2)),
            ),
        ),
        # with its certificate part (protocol v3): the check of its input against the certificate in force
        "Control": (
            Control,
            dict(
                run=RUN,
                k=5,
                link=1,
                u=np.zeros(1),
                status="reused",
                step_time=0.001,
                plan=np.zeros((20, 1)),
                certificate=0,
                neighbours_missing=(),
                alpha=1.0,
                beta=1.0,
                fallback=False,
                solver_status="reused",
                lmi_min_eig=np.ones(4),
                solve_time=0.0,
                detail="",
                applied="qp",
                margin=0.1,
                x_hat=np.zeros(2),
                z_hat=np.zeros(4),
                chi2=9.2,
                error_shape=np.zeros((2, 2)),
                z_radius=0.0,
                ball="beta",
            ),
        ),
        # sent when the gains change
        "Certificate": (
            Certificate,
            dict(
                run=RUN,
                k=5,
                link=1,
                gamma=1.0,
                Q=np.eye(2),
                F=np.zeros((1, 2)),
                K=np.zeros((1, 4)),
                lmi_names=("a", "b", "c", "d"),
                containment_multiplier=0.5,
            ),
        ),
        "PlantTruth": (
            PlantTruth,
            dict(
                run=RUN,
                k=5,
                x=rng.standard_normal(2 * n),
                weights=rng.uniform(0, 1, 2 * n),
                w=rng.standard_normal(2 * n),
                v_noise=rng.standard_normal(n),
                t=0.5,
            ),
        ),
        "PlantStats": (
            PlantStats,
            dict(
                run=RUN,
                k=5,
                u_applied=rng.standard_normal(n),
                held=[3],
                zeroed=[],
                planned=[],
                deadline_misses_total=2,
                tick_wall=0.001,
                stage_cost=1.5,
            ),
        ),
    }


def _decode_ctx(cls: type[Message], data: bytes, dims: Callable[[Message], dict[str, int]]) -> Message:
    """What a node's transport does with a sample: decode in context, then check the sizes."""
    msg = cls.decode(data, run=RUN, n_links=N_CHAIN)
    return msg.check_dims(dims(msg))


def time_ops(ops: dict[str, Callable[[], Any]], reps: int, warmup: int = 200) -> dict[str, np.ndarray]:
    """Nanoseconds of each call of each op, `reps` samples per op, ops interleaved."""
    for fn in ops.values():
        for _ in range(warmup):
            fn()
    samples = {name: np.empty(reps, dtype=np.int64) for name in ops}
    clock = time.perf_counter_ns
    for i in range(reps):
        for name, fn in ops.items():
            t0 = clock()
            fn()
            samples[name][i] = clock() - t0
    return samples


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5000, help="timed calls per operation")
    args = ap.parse_args()
    dims = system_dims(ChainSpec(n_links=N_CHAIN).system())
    print(f"us per operation, median / p99 over {args.reps} calls")
    print(f"{'message':<12s}" + "".join(f" {op:>15s}" for op in OPS))
    for name, (cls, kw) in sample_kwargs().items():
        msg = cls(**kw)
        data = msg.encode()
        assert cls.decode(data) == msg and cls.decode(data).encode() == data
        ops = {
            "construct": lambda cls=cls, kw=kw: cls(**kw),
            "encode": msg.encode,
            "decode": lambda cls=cls, data=data: cls.decode(data),
            "decode ctx": lambda cls=cls, data=data: _decode_ctx(cls, data, dims),
            "to_json_dict": msg.to_json_dict,
        }
        assert tuple(ops) == OPS
        res = time_ops(ops, args.reps)
        cells = [f"{np.median(s) / 1e3:6.1f} / {np.percentile(s, 99) / 1e3:6.1f}" for s in res.values()]
        print(f"{name:<12s} " + " ".join(f"{c:>15s}" for c in cells))


if __name__ == "__main__":
    main()
