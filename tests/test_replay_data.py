"""Data out of a recording: ``replay.load`` arrays, ``--export csv``, the figures, the provenance
metadata, the progress line, the real-time summary, and the nodes' own log records.

One real run (RD-LMPC on the paper's chain, 3 s, separate processes over the launcher's embedded
router: a fresh run namespace, a free port, scouting off, readiness by liveliness) serves the
module; everything else reads its file. During it a helper with agent 0's credentials puts one
malformed input on agent 0's control key: the plant rejects it (nothing else changes) and logs a
warning, which must reach the recording as a ``foxglove.Log``.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import shlex
import socket
import subprocess
import sys
import uuid
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from rdlmpc.launch import figstyle
from rdlmpc.launch.cli import main
from rdlmpc.launch.export import columns
from rdlmpc.launch.export import header as csv_header
from rdlmpc.launch.inforce import decisions
from rdlmpc.launch.progress import PLAIN_STEPS, Progress, format_eta
from rdlmpc.launch.provenance import git_commit
from rdlmpc.launch.recording import load, load_trajectory
from rdlmpc.launch.replay import summarise
from rdlmpc.launch.replay_plot import plot
from rdlmpc.launch.summary_text import format_summary
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.keys import link_key, plant_key
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.mcapview import LOG_CHANNEL_TOPIC
from rdlmpc.protocol.messages import Estimate, NodeLog
from rdlmpc.protocol.security import RunSecurity, client_extra
from rdlmpc.protocol.zenohcfg import client_config, free_port, wait_matching

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import launch_beside, wait_until  # noqa: E402

DURATION = 3.0
#: The helper's malformed input (a msgpack array, not a map) and what the plant says of it.
BAD_CONTROL = msgpack.packb(["not", "a", "control"])
BAD_REASON = "Control: expected a map, got array"


def _listening(port: int) -> bool:
    """Whether the run's router accepts TCP connections on ``port`` (127.0.0.1) yet."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=1.0):
            return True
    except OSError:
        return False


def _put_bad_control(run: str, endpoint: str, sec: RunSecurity) -> int:
    """Once the plant has run two ticks, one malformed input on link 0's control key (agent 0's
    credentials: the access-control list lets it through, the plant's decoder does not).

    The client opens only once the launcher's router listens: opened before, under heavy load its
    connection attempts ran out while the launcher was still starting."""
    wait_until(lambda: _listening(int(endpoint.rsplit(":", 1)[1])), 180, "the run's router to listen")
    with zenoh.open(
        client_config([endpoint], connect_timeout=60.0, extra=client_extra(*sec.credentials("agent-0")))
    ) as s:
        ticks: list[int] = []
        sub = s.declare_subscriber(plant_key(run, "stats"), lambda _smp: ticks.append(len(ticks)))
        wait_until(lambda: len(ticks) >= 2, 120, "tick 2")
        pub = s.declare_publisher(link_key(run, 0, "control"))
        wait_matching(pub, 10.0)  # the plant's subscriber (a put right after a declare can be lost)
        pub.put(BAD_CONTROL)
        k = len(ticks)
        sub.undeclare()
        pub.undeclare()
    return k


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("replaydata")
    out = tmp / "run.mcap"
    cfg = preset("paper").replace(run={"duration": DURATION, "seed": 2})
    run, port = "t" + uuid.uuid4().hex[:12], free_port()
    sec = RunSecurity.generate(run, cfg.n_agents, False, tmp / "run.logs")
    res, k = launch_beside(
        lambda: _put_bad_control(run, f"tcp/127.0.0.1:{port}", sec),
        cfg,
        out,
        join_timeout=120,
        run=run,
        security=sec,
        port=port,
    )
    assert res.completed, res.reason
    assert k < cfg.scenario.n_ticks, "the bad input must arrive while the plant runs"
    return out


@pytest.mark.timeout(240)
def test_load_gives_every_array_with_a_time_vector(recording: Path) -> None:
    rec = load(str(recording))
    cfg, system = rec.config, rec.system
    T = cfg.scenario.n_ticks
    assert rec.T == T and rec.t.shape == (T + 1,) and np.array_equal(rec.t, np.arange(T + 1) * cfg.run.Ts)
    tr = load_trajectory(str(recording))  # load wraps load_trajectory: the same arrays
    assert np.array_equal(rec.x, tr.x) and np.array_equal(rec.u, tr.u) and np.array_equal(rec.y, tr.y)
    assert rec.cost() == tr.cost()
    assert rec.certifiers == ("link0", "link1", "link2") and rec.gamma.shape == rec.V.shape == (T, 3)
    assert np.isfinite(rec.gamma).all() and np.isfinite(rec.V).all()  # RD-LMPC certifies every step
    log = read_run(str(recording))
    for _, _, m in log.of_type(Estimate):
        assert np.array_equal(rec.x_hat[m.k, system.state_slices[m.link]], m.x_prior)
    for d in decisions(log, False).by_tick.values():
        m = d.certificate
        xi = rec.x[d.k, system.state_slices[d.link]]
        assert rec.gamma[d.k, d.link] == m.gamma and rec.fallback[d.k, d.link] == m.fallback
        assert rec.V[d.k, d.link] == pytest.approx(m.gamma * xi @ np.linalg.inv(np.array(m.Q)) @ xi, rel=1e-9)
    assert np.array_equal(rec.u_max, [4.0, 4.0, 4.0]) and rec.deadline_misses[-1] == 0


@pytest.mark.timeout(240)
def test_export_csv_reads_back_bit_for_bit(recording: Path, tmp_path: Path, capsys) -> None:
    assert main(["replay", str(recording), "--export", "csv", str(tmp_path / "out")]) == 0
    assert f"wrote {tmp_path / 'out' / 'run.csv'}" in capsys.readouterr().out
    expect = columns(load(str(recording)))
    with open(tmp_path / "out" / "run.csv") as f:
        header = f.readline().strip().split(",")
    data = np.loadtxt(tmp_path / "out" / "run.csv", delimiter=",", skiprows=1)
    assert header == [csv_header(c[0], c[1]) for c in expect] and data.shape == (len(expect[0][3]), len(expect))
    assert header[:3] == ["k", "t [s]", "x.link0.angle [rad]"]  # each column's unit in its header
    for j, (name, _, _, values) in enumerate(expect):
        assert np.array_equal(data[:, j], values, equal_nan=True), name
    with open(tmp_path / "out" / "run.columns.csv") as f:
        meta = {r["column"]: r for r in csv.DictReader(f)}
    assert list(meta) == [c[0] for c in expect]
    assert meta["t"]["unit"] == "s" and meta["x.link0.angle"]["unit"] == "rad"
    assert meta["u.link2.torque"]["unit"] == "N m"
    assert meta["V.link1"]["description"] == "V = gamma x'Q^-1 x of link1 at the true state"


@pytest.mark.timeout(240)
def test_export_parquet_holds_the_csvs_columns_values_and_units(recording: Path, tmp_path: Path, capsys) -> None:
    """The same columns as the CSV, in the same order, float64 values equal to the CSV's (which
    reads back bit for bit), NaN as NaN (not null); each column's unit and meaning as the columns
    file has them, in the field's metadata."""
    import pyarrow.parquet as pq  # in the test extra: CI runs this

    assert main(["replay", str(recording), "--export", "csv", str(tmp_path / "csv")]) == 0
    assert main(["replay", str(recording), "--export", "parquet", str(tmp_path / "pq")]) == 0
    assert f"wrote {tmp_path / 'pq' / 'run.parquet'}" in capsys.readouterr().out
    table = pq.read_table(tmp_path / "pq" / "run.parquet")
    with open(tmp_path / "csv" / "run.csv") as f:
        f.readline()  # the CSV's header: names with their units; Parquet's names are bare, units in metadata
    data = np.loadtxt(tmp_path / "csv" / "run.csv", delimiter=",", skiprows=1)
    with open(tmp_path / "csv" / "run.columns.csv") as f:
        meta = {r["column"]: r for r in csv.DictReader(f)}
    header = list(meta)
    assert table.column_names == header and table.num_rows == data.shape[0]
    for j, name in enumerate(header):
        col = table.column(name)
        assert col.type == "double" and col.null_count == 0, name
        assert np.array_equal(col.to_numpy(), data[:, j], equal_nan=True), name
        field = table.schema.field(name)
        assert {k.decode(): v.decode() for k, v in field.metadata.items()} == {
            "unit": meta[name]["unit"],
            "description": meta[name]["description"],
        }, name
    assert table.schema.field("x.link0.angle").metadata[b"unit"] == b"rad"
    assert np.isnan(table.column("u.link0.torque").to_numpy()[-1])  # the final state's row has no input
    file_meta = table.schema.metadata
    assert file_meta[b"rdlmpc.run"].decode() == read_run(str(recording)).metadata["rdlmpc.config"]["run"]
    assert file_meta[b"rdlmpc.method"] == b"rd-lmpc" and float(file_meta[b"rdlmpc.Ts"]) == 0.1


@pytest.mark.timeout(240)
def test_every_figure_axis_has_units_a_grid_and_a_legend(recording: Path, tmp_path: Path, monkeypatch) -> None:
    seen = []
    save = figstyle.save

    def capture(fig, base, formats=("png",)):
        seen.append((base.name, fig))
        for ax in fig.axes:  # inspect before save() closes the figure
            if ax.get_label() == "<colorbar>":
                assert re.search(r"\[.+\]", ax.get_ylabel()), (base.name, "colorbar")
                continue
            heat = bool(ax.images)
            assert re.search(r"\[.+\]", ax.get_ylabel()) or ax.get_ylabel() == "agent", (base.name, ax.get_ylabel())
            if heat:
                continue
            assert any(g.get_visible() for g in ax.get_xgridlines()), (base.name, ax.get_ylabel())
            assert ax.get_legend() is not None, (base.name, ax.get_ylabel())
        assert re.search(
            r"\[s\]",
            fig.axes[-1 if base.name != "overview" else -2].get_xlabel()
            or [a for a in fig.axes if a.get_xlabel()][0].get_xlabel(),
        )
        return save(fig, base, formats)

    monkeypatch.setattr(figstyle, "save", capture)
    files = plot(str(recording), str(tmp_path / "figs"), formats=("png", "svg", "pdf"))
    names = [n for n, _ in seen]
    assert names == ["subsystem0", "subsystem1", "subsystem2", "overview"]  # agents from 0, as link/<i> and agent-<i>
    assert sorted(Path(f).name for f in files) == sorted(f"{n}.{x}" for n in names for x in ("png", "svg", "pdf"))
    assert all(Path(f).stat().st_size > 1000 for f in files)
    sub1 = dict(seen)["subsystem0"]
    labels = [ax.get_ylabel() for ax in sub1.axes]
    assert labels[:3] == ["angle $x_{0,1}$ [rad]", "rate $x_{0,2}$ [rad/s]", "input [N m]"]
    levels = {round(float(line.get_ydata()[0]), 12) for line in sub1.axes[2].lines if len(set(line.get_ydata())) == 1}
    assert levels == {4.0, -4.0}  # the bounds +-u_max
    legends = [t.get_text() for ax in sub1.axes for t in ax.get_legend().get_texts()]
    assert "estimate x(k|k-1)" in legends and "$\\gamma(t)$" in legends and "$\\alpha_i(t)$ (true)" in legends
    heat = dict(seen)["overview"].axes[0].images[0].get_array()
    rec = load(str(recording))
    assert heat.shape == (3, rec.T + 1)
    assert np.allclose(heat[1], np.linalg.norm(rec.x[:, rec.system.state_slices[1]], axis=1))


@pytest.mark.timeout(240)
def test_the_recording_says_where_it_comes_from(recording: Path) -> None:
    meta = read_run(str(recording)).metadata["rdlmpc.provenance"]
    assert meta["host"] == socket.gethostname() and meta["cpu_count"] == str(os.cpu_count())
    assert meta["cpu"] and meta["python"] and re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", meta["started_utc"])
    # the launcher ran in this process: its command line is this process's (pytest's, or an xdist worker's)
    assert meta["command"] == shlex.join(sys.argv)
    assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?|unknown", meta["git_commit"])


def test_git_commit_is_unknown_outside_an_rdlmpc_checkout(tmp_path: Path) -> None:
    assert git_commit(tmp_path) == "unknown"  # not a repository
    try:
        subprocess.run(["git", "init", "-q", str(tmp_path)], check=True, capture_output=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        pytest.skip("git is not available")
    (tmp_path / "pyproject.toml").write_text('[project]\nname = "other"\n')
    assert git_commit(tmp_path) == "unknown"  # someone else's repository


def test_the_realtime_summary_reports_the_period_and_the_input_latency(recording: Path) -> None:
    s = summarise(str(recording))
    assert "tick latency ms (y(k) out to every u(k) in, plant clock): median" in format_summary(s)
    s.config = s.config.replace(run={"mode": "realtime"})
    text = format_summary(s)
    assert "tick latency" not in text and "tick period ms (real time, Ts = 100): median" in text
    assert "input latency ms (first y(k) to last u(k), receipt times): median" in text


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_progress_in_a_log_is_plain_lines_with_an_eta() -> None:
    out, clock = io.StringIO(), _Clock()
    bar = Progress(100, "tick", stream=out, clock=clock)
    assert not bar.tty  # a StringIO is no terminal
    for k in range(101):
        bar.update(k, "deadline misses 0")
        clock.t += 0.1
    bar.close()
    text = out.getvalue()
    lines = text.splitlines()
    assert "\r" not in text and len(lines) == PLAIN_STEPS + 1
    assert lines[1] == "tick 10/100 ( 10 %)  ETA 00:09  deadline misses 0"  # 10 ticks per second, 90 left
    assert lines[-1].startswith("tick 100/100 (100 %)  ETA 00:00")


def test_progress_on_a_terminal_redraws_one_line() -> None:
    out, clock = io.StringIO(), _Clock()
    bar = Progress(40, "run", stream=out, tty=True, clock=clock)
    for k in range(41):
        bar.update(k)
        clock.t += 1.0
    bar.close()
    text = out.getvalue()
    assert text.count("\n") == 1 and text.endswith("\n") and text.count("\r") >= 40
    assert text.rstrip("\n").split("\r")[-1].startswith("[" + "#" * 30 + "] run 40/40 (100 %)  ETA 00:00")


def test_progress_stopped_short_says_where_and_eta_formats() -> None:
    out = io.StringIO()
    bar = Progress(60, "tick", stream=out, clock=_Clock())
    bar.update(0)
    bar.update(37)
    bar.close()
    assert out.getvalue().splitlines()[-1].startswith("tick 37/60 ( 62 %)")
    assert (format_eta(float("nan")), format_eta(59.6), format_eta(3725)) == ("--:--", "01:00", "1:02:05")


@pytest.mark.timeout(240)
def test_a_nodes_warning_is_in_the_recording_as_a_foxglove_log(recording: Path) -> None:
    """The plant's warning about the malformed input: a NodeLog on its own key, and a foxglove.Log
    on /log (beside the run events) with the plant's name, level WARNING (3), the text, the file
    and line of the log call; the summary counts it."""
    with open(recording, "rb") as f:
        records = make_reader(f).iter_messages(topics=[LOG_CHANNEL_TOPIC])
        logs = [(schema.name, json.loads(m.data)) for schema, _, m in records]
    assert logs and {name for name, _ in logs} == {"foxglove.Log"}
    warned = [entry for _, entry in logs if entry["name"] == "plant" and BAD_REASON in entry["message"]]
    assert len(warned) == 1, [entry for _, entry in logs if entry["level"] >= 3]
    entry = warned[0]
    assert entry["level"] == 3 and entry["message"].startswith("rejected message on rdlmpc/")
    assert entry["file"].endswith("transport.py") and entry["line"] > 0
    assert any(e["message"].startswith("ready") and e["name"] == "plant" for _, e in logs)  # the run events stay
    records = [m for _, _, m in read_run(str(recording)).of_type(NodeLog)]
    ours = [m for m in records if m.node == "plant" and BAD_REASON in m.text]
    assert len(ours) == 1 and ours[0].level == 30 and ours[0].logger == "rdlmpc"
    s = summarise(str(recording))
    warnings = sum(1 for m in records if 30 <= m.level < 40 and not m.dropped)
    assert s.node_logs["warning"] == warnings >= 1 and s.node_logs_by_node["plant"] >= 1
    line = next(x for x in format_summary(s).splitlines() if x.startswith("node logs:"))
    assert line.startswith(f"node logs: {warnings} warning{'' if warnings == 1 else 's'}, ")
    assert s.lost_messages == 0  # node logs are outside the delivery count


@pytest.mark.timeout(240)
def test_the_recorder_wrote_raw_records_during_the_run_and_every_view_at_close(recording: Path) -> None:
    """Every message of a real run passed the recorder's receipt check (no view was written before the last
    raw record of a valid message: the views come after them, from the close-time pass); there is one view
    per valid raw record (``rdlmpc.views``: all); the malformed input is kept on the invalid channel with
    its /rejected note; the file reads with the official reader in log-time order, CRCs checked, although
    the views' chunks overlap the raw ones in log time."""
    log = read_run(str(recording))
    views = log.metadata["rdlmpc.views"]
    assert views["made"] == "all" and views["views"] == str(len(log.messages)) and views["without_view"] == "0"
    assert [p for _k, _t, p in log.rejected] == [BAD_CONTROL]
    last_raw = first_view = None
    n_views = 0
    with open(recording, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for i, (_s, ch, m) in enumerate(reader.iter_messages(log_time_order=False)):
            if ch.metadata.get("valid") == "true":
                last_raw = i
            elif "view_of" in ch.metadata:
                first_view = i if first_view is None else first_view
                n_views += 1
        times = [m.log_time for _s, _c, m in reader.iter_messages(log_time_order=True)]
    assert n_views == len(log.messages) and last_raw < first_view
    assert times == sorted(times)
    with open(recording, "rb") as f:
        notes = [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["/rejected"])]
    assert notes == [
        {
            "key": link_key(log.metadata["rdlmpc.config"]["run"], 0, "control"),
            "reason": "Message: expected a map, got array",
            "size": len(BAD_CONTROL),
        }
    ]


def test_the_real_time_period_line_gives_tick_0_apart_from_the_periods_median_and_p99() -> None:
    """Tick 0 waits for every first input (plant/policy.waits_for_every_input): in a short run it would be
    the p99 of the period, so it is printed apart. The figures are printed to 0.01 ms, far above the
    round-off of these walls (1e-13 ms), so the strings are exact."""
    from rdlmpc.launch.replay import Summary
    from rdlmpc.launch.summary_text import period_line
    from rdlmpc.protocol.config import preset

    s = Summary(run="r", config=preset("paper"), counts={}, ticks=4)
    s.tick_walls, s.first_tick_wall = [0.1, 0.32, 0.1, 0.1], 0.32
    assert period_line(s, 0.1) == (
        "tick period ms (real time, Ts = 100): median 100.00  p99 100.00  "
        "(tick 0, which waits for every first input: 320.00)"
    )
    s.first_tick_wall = None  # no tick 0 in the record: every wall counts (p99 by interpolation: 100 + 0.97 * 220)
    assert "p99 313.40" in period_line(s, 0.1) and "tick 0" not in period_line(s, 0.1)
