"""The README and the tutorials run as written, and the documentation site builds.

Every fenced block of README.md, of docs/tutorials/*.md, docs/howto.md and docs/index.md is run, page by page,
in one working directory (the tutorials come after the quick start, as a reader would: they read its recording):

* ``bash``: each command of each line (``&&`` splits them). ``rdlmpc ...`` goes to the CLI in this
  process; ``run`` and ``simulate`` without a ``--duration`` get :data:`DOC_DURATION` (the
  README's main job is 20 simulated seconds; the commands are what is checked, not the run's
  length). ``pip install`` is what made this environment and is not run again; the README's test
  command is the one ``.ci/run`` runs (checked), not run from inside the suite it starts.
* ``python``: exec'd, one namespace per page.
* ``toml title="NAME"``: written to NAME (the pages say "save this as NAME"); other ``toml`` blocks
  must parse.
* ``console``: commands that serve until stopped (a router, the live view): parsed by the CLI's
  own parser, so every option they use exists, not run (tests/test_deployment.py and
  tests/test_live.py run those paths).
* ``text``: output shown, not run.

The site (``mkdocs build --strict``: every warning an error) is built when mkdocs and mkdocstrings
are installed (the ``docs`` extra), else skipped.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
#: The pages whose code runs after the README's, in the README's directory (the how-tos: checked commands).
TUTORIALS = [
    *sorted((ROOT / "docs" / "tutorials").glob("*.md")),
    ROOT / "docs" / "howto.md",
    ROOT / "docs" / "index.md",
]
#: Simulated seconds of a documented ``rdlmpc run`` / ``simulate`` that gives no ``--duration``.
DOC_DURATION = "0.5"
#: The install commands a page may show (they made this environment: not run here).
INSTALLS = {
    ("python3", "-m", "pip", "install", "."),
    ("python3", "-m", "pip", "install", ".[test]"),
    ("pip", "install", ".[live]"),
    ("pip", "install", ".[parquet]"),
    ("pip", "install", ".[docs]"),
}
#: The README's line is .ci/run's: CI runs the README's test command.
TEST_COMMAND = ("python3", "-m", "pytest", "-q")
FENCE = re.compile(r"^```([a-z]*)([^\n]*)\n(.*?)^```\s*$", re.S | re.M)


def blocks(path: Path) -> list[tuple[str, str, str]]:
    """``(language, info after it, code)`` of each fenced block of ``path``, in order."""
    return [(m.group(1), m.group(2).strip(), m.group(3)) for m in FENCE.finditer(path.read_text())]


def commands(code: str) -> list[list[str]]:
    """The commands of a shell block: one per ``&&``-separated part of each line, comments dropped."""
    out = []
    for line in code.replace("\\\n", " ").splitlines():
        words = shlex.split(line, comments=True)
        while words:
            cut = words.index("&&") if "&&" in words else len(words)
            out.append(words[:cut])
            words = words[cut + 1 :]
    return out


def _rdlmpc(argv: list[str], where: str) -> None:
    from rdlmpc.launch.cli import main

    if argv and argv[0] in ("run", "simulate") and "--duration" not in argv and "-h" not in argv:
        argv = [*argv, "--duration", DOC_DURATION]
    code = main(argv)
    assert code == 0, f"{where}: rdlmpc {shlex.join(argv)} exited {code}"


def _shell(code: str, where: str) -> None:
    for cmd in commands(code):
        if tuple(cmd) in INSTALLS:
            continue
        if tuple(cmd) == TEST_COMMAND:
            ci = (ROOT / ".ci" / "run").read_text()
            assert "python -m pytest -q\n" in ci, f"{where}: .ci/run must run the README's test command"
            continue
        assert cmd[0] == "rdlmpc", f"{where}: a documented command the test does not know: {shlex.join(cmd)}"
        _rdlmpc(cmd[1:], where)


def _console(code: str, where: str) -> None:
    from rdlmpc.launch.parser import parser

    for cmd in commands(code):
        if tuple(cmd) in INSTALLS or not cmd or cmd[0] != "rdlmpc":
            continue
        argv = cmd[1 : cmd.index(">")] if ">" in cmd else cmd[1:]  # a redirect is the shell's, not the CLI's
        try:
            parser().parse_args(argv)
        except SystemExit:
            pytest.fail(f"{where}: the CLI does not take {shlex.join(cmd)}")


def run_page(path: Path) -> int:
    """Run every block of ``path`` in the current directory; how many ran or were checked."""
    namespace: dict = {"__name__": "__doc__"}
    for n, (lang, info, code) in enumerate(blocks(path)):
        where = f"{path.relative_to(ROOT)} block {n + 1} ({lang})"
        if lang == "bash":
            _shell(code, where)
        elif lang == "console":
            _console(code, where)
        elif lang == "python":
            exec(compile(code, where, "exec"), namespace)  # noqa: S102 - the page's own code
        elif lang == "toml":
            tomllib.loads(code)
            title = re.fullmatch(r'title="([^"/]+)"', info)
            if title:
                Path(title.group(1)).write_text(code)
        else:
            assert lang == "text", f"{where}: a block in a language the test does not run"
    return len(blocks(path))


@pytest.fixture(scope="module")
def quickstart(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The README's blocks, run in a fresh directory (which the tutorials then use)."""
    work = tmp_path_factory.mktemp("docs")
    os.environ.setdefault("MPLBACKEND", "Agg")
    here = Path.cwd()
    os.chdir(work)
    try:
        assert run_page(README) >= 5
    finally:
        os.chdir(here)
    return work


@pytest.mark.network
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_readme_runs_as_written(quickstart: Path) -> None:
    assert (quickstart / "runs" / "paper.mcap").stat().st_size > 0
    assert sorted(p.name for p in (quickstart / "runs" / "csv").iterdir()) == ["paper.columns.csv", "paper.csv"]
    header = (quickstart / "runs" / "csv" / "paper.csv").read_text().splitlines()[0].split(",")
    assert "x.link0.angle [rad]" in header and "u.link0.torque [N m]" in header


def test_the_readme_is_a_quick_start() -> None:
    text = README.read_text()
    lines = text.splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines: the quick start, the rest in docs/"
    first = blocks(README)[0]
    assert first[0] == "bash" and [c[-4:] for c in commands(first[2])][-1] == list(TEST_COMMAND)
    assert commands(first[2])[1] == ["rdlmpc", "run", "--out", "runs/paper.mcap"]
    assert "math notes" not in text and "sys = " not in text


@pytest.mark.network
@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("page", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_each_tutorial_runs_as_written(quickstart: Path, page: Path) -> None:
    here = Path.cwd()
    os.chdir(quickstart)
    try:
        assert run_page(page) >= 1
    finally:
        os.chdir(here)


def test_the_system_file_reference_has_every_key() -> None:
    from rdlmpc.plant.system import _AGENT_KEYS, _COUPLING_KEYS, _SYSTEM_KEYS

    text = (ROOT / "docs" / "system-file.md").read_text()
    for key in (*_SYSTEM_KEYS, *_AGENT_KEYS, *_COUPLING_KEYS):
        assert f"| `{key}` |" in text, f"docs/system-file.md: no row for `{key}`"


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_site_builds_without_a_warning(tmp_path: Path) -> None:
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings_handlers.python")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "site" / "api" / "index.html").read_text().count("rdlmpc.launch.api") > 0
