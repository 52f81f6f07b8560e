"""``ruff check`` and ``ruff format --check`` on the tree, with pyproject.toml's ``[tool.ruff]`` (ruff is in the
``test`` extra)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.timeout(60)


def test_ruff_check_is_clean() -> None:
    pytest.importorskip("ruff", reason="ruff is in the test extra: pip install -e '.[test]'")
    p = subprocess.run(
        [sys.executable, "-m", "ruff", "check", "--no-cache", "--output-format", "concise", "."],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=50,
    )
    assert p.returncode == 0, p.stdout + p.stderr


def test_ruff_format_leaves_the_tree_as_it_is() -> None:
    """Every file in the formatter's layout (``[tool.ruff.format]``): run ``ruff format .`` before committing."""
    pytest.importorskip("ruff", reason="ruff is in the test extra: pip install -e '.[test]'")
    p = subprocess.run(
        [sys.executable, "-m", "ruff", "format", "--check", "--no-cache", "."],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=50,
    )
    assert p.returncode == 0, p.stdout + p.stderr


def test_every_benchmark_table_of_the_performance_doc_is_marked_once() -> None:
    """benchmarks/report.py rewrites each table between its markers; a table it cannot find it cannot rewrite."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import report
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    assert report.check(report.DOC.read_text()) == []
    broken = report.DOC.read_text().replace(report.BEGIN.format(name="schedule"), "", 1)
    assert report.check(broken) == ["schedule: marked 0 times", "a marker without its end"]
