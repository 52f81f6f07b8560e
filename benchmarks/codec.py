"""The compiled codec (protocol/codec.py, msgspec) against the spec engine it replaced on the hot path, per
message type, the two alternated call by call in one process.

Run::

    python benchmarks/codec.py [--reps 5000]

``encode``: msgpack-python's ``packb`` (old) against msgspec's encoder (new) of the same payload map, both
from the message (arrays to nested lists included); the bytes are checked equal first. ``decode``: the spec
engine's strict decode (old, ``Message._reference_decode``: msgpack unpack, then the field specs' coercion)
against today's ``Message.decode`` (new: msgspec's typed decode, the shape and cross-field checks, the
reference only for what it does not accept). The sample messages are ``benchmarks/messages.py``'s, sized
as a run has them. Medians and p99 in microseconds, one call per sample (``time.perf_counter_ns``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from messages import sample_kwargs  # noqa: E402


def alternated(fns: dict, reps: int, warmup: int = 200) -> dict[str, np.ndarray]:
    """Nanoseconds per call of each of ``fns``, called in turn (the order swapped every sample)."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    names = list(fns)
    out = {name: np.empty(reps, dtype=np.int64) for name in names}
    clock = time.perf_counter_ns
    for i in range(reps):
        for name in names if i % 2 == 0 else names[::-1]:
            fn = fns[name]
            t0 = clock()
            fn()
            out[name][i] = clock() - t0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5000, help="timed calls per operation and variant")
    args = ap.parse_args()
    print(f"us per call, median / p99 over {args.reps} calls, old and new alternated")
    print(f"{'message':<12s} {'op':<7s} {'old':>17s} {'new':>17s} {'new/old median':>15s}")
    for name, (cls, kw) in sample_kwargs().items():
        msg = cls(**kw)
        data = msg.encode()
        assert data == msgpack.packb(msg._mapped(msg._layout().wire), use_bin_type=True)
        assert cls.decode(data) == cls._reference_decode(data) == msg
        wire = msg._layout().wire
        ops = {
            "encode": {
                "old": lambda msg=msg, wire=wire: msgpack.packb(msg._mapped(wire), use_bin_type=True),
                "new": msg.encode,
            },
            "decode": {
                "old": lambda cls=cls, data=data: cls._reference_decode(data),
                "new": lambda cls=cls, data=data: cls.decode(data),
            },
        }
        for op, fns in ops.items():
            res = alternated(fns, args.reps)
            cell = {v: f"{np.median(s) / 1e3:7.2f} / {np.percentile(s, 99) / 1e3:7.2f}" for v, s in res.items()}
            ratio = np.median(res["new"]) / np.median(res["old"])
            print(f"{name:<12s} {op:<7s} {cell['old']:>17s} {cell['new']:>17s} {ratio:15.2f}", flush=True)


if __name__ == "__main__":
    main()
