"""Would msgspec replace the field engine? Decode and encode of Measurement and Estimate: rdlmpc's
engine (``protocol/fields.py``, ``protocol/wire.py``) against msgspec Structs (typed, strict msgpack
decoding) plus the numpy conversion and the shape and finite checks the engine also does.

Run (msgspec is not a dependency: ``pip install msgspec`` first)::

    python benchmarks/msgspec_compare.py [--reps 20000]

The two are alternated sample by sample; medians and p99 in microseconds. The encode rows are
msgspec's encoding of a Struct of lists, without the conversion from numpy arrays that a switch
would add. It also prints each one's error for the same bad field.
"""
import argparse
import sys
import time
from typing import Annotated

import numpy as np

try:
    import msgspec
except ImportError:
    sys.exit("benchmarks/msgspec_compare.py: needs msgspec (pip install msgspec)")

import msgpack

from rdlmpc.protocol.messages import Estimate, Measurement

NonNeg = Annotated[int, msgspec.Meta(ge=0)]


class EstimateS(msgspec.Struct, forbid_unknown_fields=True):
    schema: str
    v: int
    run: str
    k: NonNeg
    link: NonNeg
    x_prior: list[float]
    innovation: list[float]
    sigma: list[list[float]]
    q_lmax: float
    plan: list[list[float]]


class MeasurementS(msgspec.Struct, forbid_unknown_fields=True):
    schema: str
    v: int
    run: str
    k: NonNeg
    link: NonNeg
    y: list[float]
    t: float


def arr(x, shape_ok):
    a = np.array(x, dtype=float)
    if not shape_ok(a.shape) or not np.all(np.isfinite(a)):
        raise ValueError("shape/finite")
    a.flags.writeable = False
    return a


def ms_est(dec, data):
    s = dec.decode(data)
    n = len(s.x_prior)
    return (arr(s.x_prior, lambda sh: True), arr(s.innovation, lambda sh: True),
            arr(s.sigma, lambda sh: sh == (n, n)), arr(s.plan, lambda sh: len(sh) == 2 and sh[1] == n))


def ms_meas(dec, data):
    s = dec.decode(data)
    return arr(s.y, lambda sh: True)


def bench(name, ours, theirs, reps):
    a, b = [], []
    for f in (ours, theirs):
        for _ in range(200):
            f()
    for _ in range(reps):
        for f, times in ((ours, a), (theirs, b)):
            t0 = time.perf_counter_ns()
            f()
            times.append(time.perf_counter_ns() - t0)
    for lab, v in (("rdlmpc", a), ("msgspec", b)):
        v = np.array(v) / 1e3
        print(f"{name:28s} {lab:8s} median {np.median(v):7.2f} us  p99 {np.percentile(v, 99):7.2f} us")


est = Estimate(run="r1", k=5, link=1, x_prior=[0.1, 0.0], innovation=[0.01], sigma=np.eye(2) * 1e-4, q_lmax=1.0,
               plan=np.zeros((20, 2)), pi=np.zeros((2, 2)))
meas = Measurement(run="r1", k=5, link=1, y=[0.01], t=0.5)
de, dm = msgspec.msgpack.Decoder(EstimateS), msgspec.msgpack.Decoder(MeasurementS)
enc = msgspec.msgpack.Encoder()
be, bm = est.encode(), meas.encode()
se, sm = de.decode(be), dm.decode(bm)
assert ms_est(de, be) is not None
ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--reps", type=int, default=20000)
reps = ap.parse_args().reps
bench("Estimate decode", lambda: Estimate.decode(be), lambda: ms_est(de, be), reps)
bench("Measurement decode", lambda: Measurement.decode(bm), lambda: ms_meas(dm, bm), reps)
bench("Estimate encode", est.encode, lambda: enc.encode(se), reps)
bench("Measurement encode", meas.encode, lambda: enc.encode(sm), reps)
try:
    de.decode(Estimate(run="r1", k=5, link=1, x_prior=[0.1, 0.0], innovation=[0.01], sigma=np.eye(2), q_lmax=1.0,
                       plan=np.zeros((0, 2)), pi=np.zeros((2, 2))).encode().replace(b"\xa6q_lmax", b"\xa6q_lmay"))
except msgspec.ValidationError as e:
    print("msgspec error:", e)
p = msgpack.unpackb(be)
p["x_prior"] = [0.1, "a"]
try:
    de.decode(msgpack.packb(p))
except msgspec.ValidationError as e:
    print("msgspec error:", e)
try:
    Estimate.decode(msgpack.packb(p))
except Exception as e:
    print("rdlmpc error:", e)
