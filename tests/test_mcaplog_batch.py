"""McapRecorder.write_many (the recorder's drain, a burst at a time) against write, one sample at a time."""

from __future__ import annotations

import types

import msgpack
import pytest
from test_mcaplog import ALL, META, RUN, N, _broken_body

import rdlmpc.protocol.mcaplog as mcaplog
import rdlmpc.protocol.mcapraw as mcapraw
from rdlmpc.protocol.keys import key_for
from rdlmpc.protocol.mcaplog import McapRecorder
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.messages import Measurement

MEAS = Measurement(run=RUN, k=3, link=1, y=[1.0], t=0.0)
#: samples the receipt check refuses (a foreign key, another run, too large, junk), one that passes it and
#: fails the strict decode at close, one the strict path writes (its map in another order)
ODD = [
    ("some/foreign/key", b""),
    (key_for(MEAS), Measurement(run="other", k=3, link=1, y=[1.0], t=0.0).encode()),
    (key_for(MEAS), MEAS.encode()[:-1] + b"\x00" * 5000),
    (key_for(MEAS), b"\xc1\xc1"),
    (key_for(MEAS), _broken_body(MEAS)),
    (key_for(MEAS), msgpack.packb(dict(reversed(list(msgpack.unpackb(MEAS.encode()).items()))), use_bin_type=True)),
]


def _samples() -> list[tuple[str, bytes, int, int]]:
    """Every message type of 40 ticks with the odd ones among them, as the drain hands them over."""
    out = [(key, payload, t, t + 7) for key, payload, t in ALL]
    for i, (key, payload) in enumerate(ODD):
        at = 37 * (i + 1)
        out.insert(at, (key, payload, out[at][2], out[at][3]))
    return out


@pytest.mark.parametrize("sim_clock", [None, (1_000_000_000, 0.1)])
def test_write_many_writes_the_bytes_of_write_one_at_a_time(tmp_path, monkeypatch, sim_clock):
    """Bursts of every size (chunks filling up inside them, the odd samples among them) make the same file,
    byte for byte, as the same samples written one by one: records, sequences, chunks, indexes, counters,
    rejections and views; real time and lockstep."""
    # the view pass's timings (rdlmpc.views metadata) are the only bytes that may differ: fixed here
    monkeypatch.setattr(mcaplog, "time", types.SimpleNamespace(monotonic=lambda: 0.0, process_time=lambda: 0.0))
    monkeypatch.setattr(mcaplog, "MAX_PAYLOAD", 4096)
    samples = _samples()
    recs, paths = [], []
    for burst in (1, 3, 50, len(samples)):
        path = tmp_path / f"b{burst}.mcap"
        rec = McapRecorder(
            path, metadata=META, run=RUN, n_links=N, chunk_size=8 * 1024, flush_interval=None, sim_clock=sim_clock
        )
        if burst == 1:
            written = sum(rec.write(*s) for s in samples)
        else:
            written = sum(rec.write_many(samples[i : i + burst]) for i in range(0, len(samples), burst))
        assert written == len(samples) - 4  # the four the receipt check refuses
        rec.close()
        recs.append(rec)
        paths.append(path)
    for rec, path in zip(recs[1:], paths[1:]):
        assert path.read_bytes() == paths[0].read_bytes()
        assert (rec.written, rec.rejected, rec.views, rec.by_type, rec.counts) == (
            recs[0].written,
            recs[0].rejected,
            recs[0].views,
            recs[0].by_type,
            recs[0].counts,
        )
    assert recs[0].rejected == 5 and recs[0].rejected_late == 1 and recs[0].io_errors == 0


def test_a_failure_inside_a_burst_loses_that_sample_only_and_counts_it(tmp_path, monkeypatch):
    """An error on a sample of a burst (a fault injected into its key's receipt check, on every sample of
    that key) is counted in io_errors with its reason; the samples between them are all written, in order."""
    bad = ALL[5][0]
    real = mcapraw.receipt_for

    def faulty(key, run, n_links):
        if key == bad:
            raise RuntimeError("injected")
        return real(key, run, n_links)

    monkeypatch.setattr(mcaplog, "receipt_for", faulty)
    path = tmp_path / "fault.mcap"
    with McapRecorder(path, metadata=META, run=RUN, n_links=N) as rec:
        lost = sum(1 for k, _p, _t in ALL if k == bad)
        assert lost > 1 and rec.write_many([(k, p, t, t) for k, p, t in ALL]) == len(ALL) - lost
    assert rec.io_errors == lost and rec.last_error == "RuntimeError('injected')"
    got = [(key, t) for key, t, _m in read_run(path).messages]
    assert got == [(k, t) for k, _p, t in ALL if k != bad]


def test_a_disk_failure_inside_a_burst_stops_the_recording_and_counts_the_rest(tmp_path, monkeypatch):
    """OSError (disk full) while a burst's records go in: :attr:`failed` names it, every sample of the burst
    from there on counts as an I/O error, nothing more is written, nothing raises."""
    path = tmp_path / "full.mcap"
    rec = McapRecorder(path, metadata=META, run=RUN, n_links=N, chunk_size=4 * 1024)

    def full(self, records):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(mcapraw.Appender, "add_many", full)
    burst = [(k, p, t, t) for k, p, t in ALL[:20]]
    assert rec.write_many(burst) == 0
    assert rec.failed == f"cannot write {path}: No space left on device"
    assert rec.io_errors == len(burst) and rec.written == 0
    assert rec.write_many(burst) == 0 and rec.io_errors == 2 * len(burst)
    rec.close()
