"""Bad input to the ``rdlmpc`` command: one line on stderr naming the problem, exit 2 (usage) or 1
(failed run), never a traceback, and nothing started.

The cases call the CLI's ``main(argv)`` in this process: every one of them is refused before a node
or a router would start, so no process is needed (a case that was not refused would start a real
run and fail its assertions). Two cases also go through the installed entry point in a subprocess
with ``RUST_BACKTRACE=1``, to show that neither Python nor Rust prints a trace.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from rdlmpc.launch.cli import main
from rdlmpc.launch.inputs import EXIT_FAILED, EXIT_USAGE

ROOT = Path(__file__).resolve().parents[1]


def _not_rdlmpc_mcap(path: Path) -> None:
    """A valid MCAP file that no rdlmpc recorder wrote (no ``rdlmpc.config`` metadata)."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()


def _setup(tmp: Path) -> None:
    (tmp / "notes.txt").write_text("not a recording\n")
    (tmp / "empty.mcap").write_bytes(b"")
    (tmp / "adir").mkdir()
    _not_rdlmpc_mcap(tmp / "other.mcap")
    (tmp / "cut.mcap").write_bytes(b"\x89MCAP")  # a recorder killed while writing the magic
    (tmp / "bad.toml").write_text("[run\n")
    (tmp / "unknown.toml").write_text("[run]\nspeed = 3\n")
    (tmp / "links.toml").write_text("[chain]\nn_links = 1\n")
    (tmp / "ok.toml").write_text("[run]\nduration = 1.0\n")
    (tmp / "exists.mcap").write_bytes(b"an earlier run")
    (tmp / "bad.json5").write_text("{ not json5\n")
    (tmp / "unknown.json5").write_text('{ "mode": "client", "no_such_key": 1 }\n')
    (tmp / "bad.json").write_text("{ not json\n")


#: (argv with {tmp}, exit code, the one stderr line with {tmp}); a line ending in "..." is a prefix.
CASES = [
    # replay: what the file is, said plainly
    (
        ["replay", "{tmp}/notes.txt"],
        EXIT_USAGE,
        "rdlmpc: error: replay: {tmp}/notes.txt is not an MCAP file (it does not start with the MCAP magic bytes)",
    ),
    (
        ["replay", "{tmp}/empty.mcap"],
        EXIT_USAGE,
        "rdlmpc: error: replay: {tmp}/empty.mcap is empty (0 bytes), not an MCAP recording",
    ),
    (["replay", "{tmp}/adir"], EXIT_USAGE, "rdlmpc: error: replay: {tmp}/adir is a directory, not a file"),
    (["replay", "{tmp}/missing.mcap"], EXIT_USAGE, "rdlmpc: error: replay: no such file: {tmp}/missing.mcap"),
    (
        ["replay", "{tmp}/other.mcap"],
        EXIT_USAGE,
        "rdlmpc: error: replay: {tmp}/other.mcap: not an rdlmpc recording: no rdlmpc.config metadata",
    ),
    (
        ["replay", "{tmp}/cut.mcap"],
        EXIT_USAGE,
        "rdlmpc: error: replay: {tmp}/cut.mcap: not an rdlmpc recording: no rdlmpc.config metadata (the file is cut "
        "short, 5 bytes unreadable: its recorder was killed before it wrote the metadata)",
    ),
    (
        ["replay", "{tmp}/other.mcap", "--plot", "{tmp}/notes.txt"],
        EXIT_USAGE,
        "rdlmpc: error: --plot: {tmp}/notes.txt exists and is not a directory",
    ),
    (
        ["replay", "{tmp}/other.mcap", "--export", "csv", "{tmp}/notes.txt"],
        EXIT_USAGE,
        "rdlmpc: error: --export: {tmp}/notes.txt exists and is not a directory",
    ),
    (
        ["replay", "{tmp}/other.mcap", "--export", "xlsx", "{tmp}/x"],
        EXIT_USAGE,
        "rdlmpc replay: error: argument --export: invalid choice: 'xlsx' ...",
    ),
    (
        ["replay", "{tmp}/other.mcap", "--plot", "{tmp}/p", "--format", "gif"],
        EXIT_USAGE,
        "rdlmpc replay: error: argument --format: invalid choice: 'gif' ...",
    ),
    (
        ["replay", "{tmp}/other.mcap", "--republish", "--speed", "-1"],
        EXIT_USAGE,
        "rdlmpc: error: --speed: must be >= 0, got -1",
    ),
    # run: config, preset, paths, Zenoh files and endpoints, all before anything starts
    (
        ["run", "--config", "{tmp}/bad.toml"],
        EXIT_USAGE,
        "rdlmpc: error: config: {tmp}/bad.toml is not valid TOML: Expected ']' at the end of a table declaration "
        "(at line 1, column 5)",
    ),
    (
        ["run", "--config", "{tmp}/unknown.toml"],
        EXIT_USAGE,
        "rdlmpc: error: run.speed: unknown key (known: Ts, decide_every, duration, input_deadline, input_plans, "
        "method, mode, neighbour_deadline, on_control_failure, preflight, seed, zero_after)",
    ),
    (
        ["run", "--config", "{tmp}/links.toml"],
        EXIT_USAGE,
        "rdlmpc: error: chain.n_links: a chain needs at least 2 links, got 1",
    ),
    (["run", "--config", "{tmp}/missing.toml"], EXIT_USAGE, "rdlmpc: error: config: no such file: {tmp}/missing.toml"),
    (
        ["run", "--config", "{tmp}/ok.toml", "--preset", "fast"],
        EXIT_USAGE,
        "rdlmpc: error: --config and --preset: give one of them ...",
    ),
    (
        ["run", "--preset", "nope"],
        EXIT_USAGE,
        "rdlmpc: error: preset: unknown preset 'nope'; known: ['paper', 'fast', 'platoon', 'grid', 'ring', 'kbm', "
        "'platoon_merge', 'formation']",
    ),
    (["run", "--agents", "0"], EXIT_USAGE, "rdlmpc: error: --agents: expected an integer >= 1, got 0"),
    (
        ["run", "--preset", "kbm", "--agents", "2"],
        EXIT_USAGE,
        "rdlmpc: error: --agents: this config writes its system out ...",
    ),
    (
        ["run", "--duration", "-1"],
        EXIT_USAGE,
        "rdlmpc: error: run.duration: must be a positive number of seconds, got -1.0",
    ),
    (
        ["run", "--duration", "abc"],
        EXIT_USAGE,
        "rdlmpc run: error: argument --duration: invalid float value: 'abc' (see rdlmpc run --help)",
    ),
    (["run", "--method", "x"], EXIT_USAGE, "rdlmpc run: error: argument --method: invalid choice: 'x' ..."),
    (
        ["run", "--live", "70000"],
        EXIT_USAGE,
        "rdlmpc run: error: argument --live: expected a port number 1..65535, got 70000 (see rdlmpc run --help)",
    ),
    (
        ["run", "--live", "9000", "--live-host", "nosuch.invalid", "--out", "{tmp}/x.mcap"],
        EXIT_USAGE,
        "rdlmpc: error: --live-host: cannot resolve 'nosuch.invalid': ...",
    ),
    (
        ["run", "--no-such-option"],
        EXIT_USAGE,
        "rdlmpc: error: unrecognized arguments: --no-such-option (see rdlmpc --help)",
    ),
    ([], EXIT_USAGE, "rdlmpc: error: the following arguments are required: cmd (see rdlmpc --help)"),
    (
        ["run", "--duration", "1", "--out", "{tmp}/exists.mcap"],
        EXIT_USAGE,
        "rdlmpc: error: --out: {tmp}/exists.mcap exists; give --overwrite to replace it, or another path",
    ),
    (
        ["run", "--duration", "1", "--out", "{tmp}/adir"],
        EXIT_USAGE,
        "rdlmpc: error: --out: {tmp}/adir is a directory; give a file path such as {tmp}/adir/run.mcap",
    ),
    (
        ["run", "--duration", "1", "--out", "/proc/rdlmpc-test/run.mcap"],
        EXIT_USAGE,
        "rdlmpc: error: --out: cannot write in /proc/rdlmpc-test: No such file or directory",
    ),
    (
        ["run", "--zenoh-config", "{tmp}/missing.json5"],
        EXIT_USAGE,
        "rdlmpc: error: --zenoh-config: no such file: {tmp}/missing.json5",
    ),
    (
        ["run", "--zenoh-config", "{tmp}/adir"],
        EXIT_USAGE,
        "rdlmpc: error: --zenoh-config: {tmp}/adir is a directory, not a file",
    ),
    (
        ["run", "--zenoh-config", "{tmp}/bad.json5"],
        EXIT_USAGE,
        "rdlmpc: error: --zenoh-config: {tmp}/bad.json5: not valid JSON5 at line 1, column 1: expected array, boolean, "
        "null, number, object, or string",
    ),
    (
        ["run", "--zenoh-config", "{tmp}/unknown.json5"],
        EXIT_USAGE,
        "rdlmpc: error: --zenoh-config: {tmp}/unknown.json5: unknown field `no_such_key`, expected one of ...",
    ),
    (
        ["run", "--connect", "localhost"],
        EXIT_USAGE,
        "rdlmpc: error: --connect: 'localhost': Endpoints must be of the form "
        "<protocol>/<address>[?<metadata>][#<config>]: "
        "localhost",
    ),
    # the other commands
    (["simulate", "--config", "{tmp}/unknown.toml"], EXIT_USAGE, "rdlmpc: error: run.speed: unknown key ..."),
    (["compare", "--seeds", "0"], EXIT_USAGE, "rdlmpc: error: --seeds: need at least 1, got 0"),
    (
        ["compare", "--out", "{tmp}/notes.txt"],
        EXIT_USAGE,
        "rdlmpc: error: --out: {tmp}/notes.txt exists and is not a directory",
    ),
    (
        ["deploy", "--out", "{tmp}/notes.txt"],
        EXIT_USAGE,
        "rdlmpc: error: --out: {tmp}/notes.txt exists and is not a directory",
    ),
    (["router", "--port", "70000"], EXIT_USAGE, "rdlmpc: error: --port: expected 0..65535, got 70000"),
    (["router", "--listen", "7447"], EXIT_USAGE, "rdlmpc: error: --listen: '7447': Endpoints must be of the form ..."),
    (
        ["router", "--zenoh-config", "{tmp}/missing.json5"],
        EXIT_USAGE,
        "rdlmpc: error: --zenoh-config: no such file: {tmp}/missing.json5",
    ),
    (
        ["agent", "--config", "{tmp}/missing.json", "--run", "r", "--connect", "tcp/127.0.0.1:1", "--link", "0"],
        EXIT_USAGE,
        "rdlmpc: error: --config: no such file: {tmp}/missing.json",
    ),
    (
        ["plant", "--config", "{tmp}/bad.json", "--run", "r", "--connect", "tcp/127.0.0.1:1"],
        EXIT_USAGE,
        "rdlmpc: error: --config: {tmp}/bad.json is not valid JSON: ...",
    ),
    (
        ["config", "show", "--preset", "fast", "--config", "{tmp}/ok.toml"],
        EXIT_USAGE,
        "rdlmpc: error: --config and --preset: give one of them ...",
    ),
    (["config", "show", "--config", "{tmp}/unknown.toml"], EXIT_USAGE, "rdlmpc: error: run.speed: unknown key ..."),
]


def _check(stderr: str, code: int, expect_code: int, expect: str, tmp: Path) -> None:
    assert "Traceback" not in stderr and "panicked" not in stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, lines
    want = expect.format(tmp=tmp)
    if want.endswith("..."):
        assert lines[0].startswith(want[:-3]), (lines[0], want)
    else:
        assert lines[0] == want
    assert code == expect_code


@pytest.mark.parametrize("argv, code, message", CASES, ids=[" ".join(c[0])[:60] or "(none)" for c in CASES])
def test_bad_invocation_is_one_line_with_its_exit_code(tmp_path: Path, capsys, argv, code, message) -> None:
    _setup(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    rc = main([a.format(tmp=tmp_path) for a in argv])
    err = capsys.readouterr().err
    _check(err, rc, code, message, tmp_path)
    # nothing started: no run directory, no recording beside the inputs
    assert not [p for p in tmp_path.iterdir() if p.name not in before and p.suffix in (".mcap", ".logs")]
    assert (tmp_path / "exists.mcap").read_bytes() == b"an earlier run"


@pytest.fixture
def busy_port():
    """A TCP port on 127.0.0.1 that something already listens on."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    try:
        yield s.getsockname()[1]
    finally:
        s.close()


def test_router_on_a_busy_port_says_so(capsys, busy_port: int) -> None:
    rc = main(["router", "--port", str(busy_port)])
    _check(
        capsys.readouterr().err,
        rc,
        EXIT_FAILED,
        f"rdlmpc: error: router: 127.0.0.1:{busy_port} is already in use ...",
        Path(),
    )


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    "argv, code, message",
    [
        (["replay", "{tmp}/adir"], EXIT_USAGE, "rdlmpc: error: replay: {tmp}/adir is a directory, not a file"),
        (
            ["run", "--connect", "127.0.0.1:7447", "--out", "{tmp}/x.mcap"],
            EXIT_USAGE,
            "rdlmpc: error: --connect: '127.0.0.1:7447': Endpoints must be of the form ...",
        ),
    ],
)
def test_the_entry_point_prints_no_python_or_rust_trace(tmp_path: Path, argv, code, message) -> None:
    _setup(tmp_path)
    env = {**os.environ, "RUST_BACKTRACE": "1"}
    env.pop("RDLMPC_DEBUG", None)
    p = subprocess.run(
        [sys.executable, "-m", "rdlmpc.launch.cli", *[a.format(tmp=tmp_path) for a in argv]],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        env=env,
        stdin=subprocess.DEVNULL,
    )
    _check(p.stderr, p.returncode, code, message, tmp_path)
    assert p.stdout == ""


#: ``--export parquet`` where pyarrow is not installed (simulated in-process: see the test).
PYARROW_MISSING_CASE = (
    ["replay", "{tmp}/other.mcap", "--export", "parquet", "{tmp}/pq"],
    EXIT_USAGE,
    "rdlmpc: error: --export parquet needs pyarrow: pip install 'rdlmpc[parquet]'",
)


def test_parquet_export_without_pyarrow_is_one_line_and_does_nothing(tmp_path: Path, capsys, monkeypatch) -> None:
    """pyarrow is an extra: without it, one line naming the extra, before anything is read or made.
    ``sys.modules[name] = None`` makes ``import name`` raise ImportError, as for a missing package."""
    _setup(tmp_path)
    for name in ("pyarrow", "pyarrow.parquet"):
        monkeypatch.setitem(sys.modules, name, None)
    argv, code, message = PYARROW_MISSING_CASE
    rc = main([a.format(tmp=tmp_path) for a in argv])
    _check(capsys.readouterr().err, rc, code, message, tmp_path)
    assert not (tmp_path / "pq").exists()


def test_the_overwrite_flag_passes_the_existence_check(tmp_path: Path) -> None:
    # `--overwrite` only waives "exists"; the lock and the directory checks still apply.
    from rdlmpc.launch.run import claim_out
    from rdlmpc.plant.validate import ConfigError

    out = tmp_path / "run.mcap"
    out.write_bytes(b"old")
    with pytest.raises(ConfigError, match="exists; give --overwrite"):
        claim_out(out)
    lock = claim_out(out, overwrite=True)
    try:
        with pytest.raises(ConfigError, match="another run is writing"):
            claim_out(out, overwrite=True)
    finally:
        lock.close()


def test_zenoh_config_from_the_environment_is_honoured_and_checked(tmp_path: Path, capsys, monkeypatch) -> None:
    """``$ZENOH_CONFIG`` (Zenoh's convention) is the base of every session when no
    ``--zenoh-config`` is given; a missing one is one line naming the variable."""
    from rdlmpc.protocol.zenohcfg import ZENOH_CONFIG_ENV, client_config

    conf = tmp_path / "site.json5"
    conf.write_text('{ transport: { auth: { usrpwd: { user: "site-user", password: "pw" } } } }')
    monkeypatch.setenv(ZENOH_CONFIG_ENV, str(conf))
    assert client_config(["tcp/127.0.0.1:1"]).get_json("transport/auth/usrpwd/user") == '"site-user"'
    monkeypatch.setenv(ZENOH_CONFIG_ENV, str(tmp_path / "nope.json5"))
    rc = main(["run", "--out", str(tmp_path / "x.mcap")])
    _check(
        capsys.readouterr().err,
        rc,
        EXIT_USAGE,
        f"rdlmpc: error: ZENOH_CONFIG: no such file: {tmp_path / 'nope.json5'}",
        tmp_path,
    )
