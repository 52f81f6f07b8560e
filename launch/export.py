"""``rdlmpc replay RUN.mcap --export csv|parquet DIR``: a recording's arrays as a table.

One row per tick ``k = 0..T`` and one column per signal (:func:`columns`), each with its unit and
meaning, from :func:`rdlmpc.launch.recording.load`.
"""

from __future__ import annotations

import math

import numpy as np

from .recording import Recording, load


def columns(rec: Recording) -> list[tuple[str, str, str, np.ndarray]]:
    """The export's columns, one row per tick ``k = 0..T`` (the last row: the final state, inputs NaN):
    ``(name, unit, description, values)``; a state's, input's or output's unit is the one the
    system declares (``Agent.state_units``, ...), ``""`` where it declares none."""
    system = rec.system
    T = rec.T

    def per_tick(a: np.ndarray) -> np.ndarray:  # (T, ...) -> (T + 1, ...), NaN after the last input
        pad = np.full((1, *a.shape[1:]), np.nan)
        return np.concatenate([a.astype(float), pad])

    cols = [("k", "", "tick", np.arange(T + 1, dtype=float)), ("t", "s", "simulated time", rec.t)]
    for i, a in enumerate(system.agents):
        for h, name in enumerate(a.state_names):
            j = system.state_slices[i].start + h
            unit = a.state_units[h]
            cols.append((f"x.{a.name}.{name}", unit, f"true state {name} of {a.name}", rec.x[:, j]))
            cols.append(
                (
                    f"xhat.{a.name}.{name}",
                    unit,
                    f"prior estimate x(k|k-1) of {name} by {a.name}",
                    per_tick(rec.x_hat[:, j]),
                )
            )
        for h, name in enumerate(a.input_names):
            j = system.input_slices[i].start + h
            cols.append(
                (
                    f"u.{a.name}.{name}",
                    a.input_units[h],
                    f"applied input {name} of {a.name} (|u| <= {rec.u_max[j]:g})",
                    per_tick(rec.u[:, j]),
                )
            )
        for h in range(system.output_slices[i].stop - system.output_slices[i].start):
            j = system.output_slices[i].start + h
            cols.append((f"y.{a.name}.{h}", a.output_units[h], f"measurement {h} of {a.name}", per_tick(rec.y[:, j])))
        for h in range(system.weight_slices[i].stop - system.weight_slices[i].start):
            j = system.weight_slices[i].start + h
            cols.append(
                (f"lambda.{a.name}.{h}", "-", f"true weight of vertex {h} of {a.name}", per_tick(rec.weights[:, j]))
            )
    for c, name in enumerate(rec.certifiers):
        cols.append((f"gamma.{name}", "-", f"LMI objective gamma of {name}'s certificate", per_tick(rec.gamma[:, c])))
        cols.append((f"V.{name}", "-", f"V = gamma x'Q^-1 x of {name} at the true state", per_tick(rec.V[:, c])))
        cols.append(
            (f"fallback.{name}", "", f"1: {name} fell back to its last certified gains", per_tick(rec.fallback[:, c]))
        )
    cols.append(("deadline_misses", "", "deadline misses so far (plant)", per_tick(rec.deadline_misses)))
    cols.append(("tick_wall", "s", "wall time of the tick", per_tick(rec.tick_wall)))
    return cols


def csv_number(v: float) -> str:
    """``v`` as the shortest text that reads back to the same float64 (Python's ``repr``: ``0.1``, not
    ``%.17g``'s ``0.10000000000000001``); a whole number without its ``.0`` (a tick, a count), ``nan``,
    ``inf``, ``-inf``."""
    text = repr(v)
    if math.isfinite(v) and v == int(v):  # whole: int() is exact; the shorter of 3 and 3.0, of 1e+300 and 1000...0
        whole = "-0" if text == "-0.0" else str(int(v))  # -0.0 keeps its sign
        return min(whole, text, key=len)
    return text


#: The one line a Parquet export without pyarrow gives (the CLI checks it before reading anything).
PYARROW_MISSING = "--export parquet needs pyarrow: pip install 'rdlmpc[parquet]'"


def parquet_module():
    """``pyarrow.parquet`` and ``pyarrow``, or ImportError with :data:`PYARROW_MISSING`."""
    try:
        import pyarrow
        import pyarrow.parquet
    except ImportError:
        raise ImportError(PYARROW_MISSING) from None
    return pyarrow.parquet, pyarrow


def header(name: str, unit: str) -> str:
    """A CSV column's header: its name and, where it has one, its unit (``x.link0.angle [rad]``)."""
    return f"{name} [{unit}]" if unit else name


def export(path: str, out_dir: str, fmt: str = "csv") -> list[str]:
    """Write the recording's arrays (:func:`columns`) into ``out_dir``; the files written.

    ``csv``: ``<stem>.csv``, headed by each column's name and unit (:func:`header`), and
    ``<stem>.columns.csv`` (each column's name, unit and meaning); every
    number in its shortest form that reads back bit for bit (:func:`csv_number`), NaN as ``nan``. ``parquet``:
    ``<stem>.parquet``, the same columns (names, order, float64 values, NaN as NaN, not null)
    with each column's unit and meaning in its field metadata (``unit``, ``description``) and
    the run id, method and ``Ts`` in the file's metadata.
    """
    from pathlib import Path

    if fmt not in ("csv", "parquet"):
        raise ValueError(f"--export: expected csv or parquet, got {fmt!r}")
    if fmt == "parquet":
        pq, pa = parquet_module()  # before any work
    rec = load(path)
    cols = columns(rec)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = Path(path).stem
    if fmt == "parquet":
        fields = [
            pa.field(name, pa.float64(), metadata={"unit": unit, "description": text}) for name, unit, text, _ in cols
        ]
        meta = {"rdlmpc.run": rec.run, "rdlmpc.method": rec.config.run.method, "rdlmpc.Ts": repr(rec.config.run.Ts)}
        table = pa.Table.from_arrays(
            [pa.array(np.asarray(c[3], dtype=np.float64)) for c in cols], schema=pa.schema(fields, metadata=meta)
        )
        data = out / f"{stem}.parquet"
        pq.write_table(table, data)
        return [str(data)]
    data = out / f"{stem}.csv"
    table = np.column_stack([np.asarray(c[3], dtype=np.float64) for c in cols])
    with open(data, "w") as f:
        f.write(",".join(header(c[0], c[1]) for c in cols) + "\n")
        f.writelines(",".join(map(csv_number, row)) + "\n" for row in table.tolist())
    meta_file = out / f"{stem}.columns.csv"
    import csv

    with open(meta_file, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["column", "unit", "description"])
        w.writerows([(name, unit, text) for name, unit, text, _ in cols])
    return [str(data), str(meta_file)]
