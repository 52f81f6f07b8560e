"""Regenerate docs/performance.md's tables from their benchmarks.

Run::

    python benchmarks/report.py --list                 # the sections and their commands
    python benchmarks/report.py schedule messages      # rerun these, rewrite their tables
    python benchmarks/report.py --check                # every section's table is marked once in the doc
    python benchmarks/report.py --old-tree /tmp/old wire-tick wire-runtime   # old against new

Each table that a benchmark makes sits in docs/performance.md between ``<!-- report: NAME -->`` and
``<!-- /report -->``. Rerunning NAME replaces what is between the two markers with the command, the
machine it ran on and the benchmark's own printed output, so the table in the doc is always the last
one measured; the prose around it says how to read it and is kept. Some commands take long (the C-MPC
sweep: half an hour; ``netns`` needs root): run them one at a time, on a machine as quiet as you can get.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "performance.md"
BEGIN = "<!-- report: {name} -->"
END = "<!-- /report -->"


@dataclass(frozen=True)
class Section:
    """A table of docs/performance.md: the heading it sits under and the command that makes it."""

    heading: str
    command: tuple[str, ...]


def _ab_runtime(runtime_args: str) -> tuple[str, ...]:
    """``benchmarks/ab_runtime.py``, the old tree's interpreter against this one's, 3 runs each, with these
    arguments of ``runtime.py``."""
    return ("benchmarks/ab_runtime.py", "--old-python", "OLD-PYTHON", "--repeat", "3", "--", *runtime_args.split())


SECTIONS: dict[str, Section] = {
    "control-step": Section("The control step", ("benchmarks/control_step.py",)),
    "startup": Section("Problem cache", ("benchmarks/runtime.py", "--startup", "5")),
    "cmpc": Section(
        "C-MPC step vs N",
        (
            "benchmarks/control_step.py",
            "--cmpc-only",
            "--cmpc-n",
            "3",
            "4",
            "5",
            "6",
            "7",
            "8",
            "--cmpc-steps",
            "1",
            "--cmpc-budget",
            "3000",
        ),
    ),
    "presets": Section("Every method on every preset", ("benchmarks/presets.py", "--duration", "10")),
    "runtime": Section(
        "The runtime",
        (
            "benchmarks/runtime.py",
            "--agents",
            "32",
            "64",
            "--duration",
            "10",
            "--preset",
            "fast",
            "--cpu",
            "--agents-per-process",
            "1",
            "8",
        ),
    ),
    "hosts": Section(
        "Several agents per process",
        (
            "benchmarks/runtime.py",
            "--agents",
            "32",
            "--duration",
            "20",
            "--preset",
            "fast",
            "--cpu",
            "--agents-per-process",
            "1",
            "4",
            "8",
            "8",
            "4",
            "1",
        ),
    ),
    "schedule": Section("Scheduled decisions", ("benchmarks/schedule.py", "--rounds", "2")),
    "transport-floor": Section(
        "The floor of Python and Zenoh",
        (
            "benchmarks/transport_floor.py",
            "--messages",
            "4000",
            "--rounds",
            "5",
            "--variants",
            "bare",
            "bare-direct",
            "bare-direct-pinned",
            "ours",
        ),
    ),
    "agent-messages": Section(
        "An agent's CPU besides the maths",
        ("benchmarks/wire_tick.py", "--ab", "OLD-TREE", "--agents", "32", "--duration", "10", "--preset", "fast"),
    ),
    "agent-runtime": Section(
        "An agent's CPU besides the maths",
        _ab_runtime("--agents 32 --duration 8 --preset fast --cpu --agents-per-process 8"),
    ),
    "agent-profile": Section(
        "An agent's CPU besides the maths",
        (
            "benchmarks/agent_profile.py",
            "--agents",
            "32",
            "--duration",
            "10",
            "--agents-per-process",
            "8",
            "--link",
            "9",
        ),
    ),
    "agent-sections": Section(
        "An agent's CPU besides the maths",
        (
            "benchmarks/agent_profile.py",
            "--sections",
            "--agents",
            "32",
            "--duration",
            "10",
            "--preset",
            "fast",
            "--agents-per-process",
            "8",
        ),
    ),
    "messages": Section("The message codec", ("benchmarks/messages.py", "--reps", "3000")),
    "recorder": Section("The recorder", ("benchmarks/recorder.py", "RUN.mcap", "--reps", "3")),
    "recorder-rx": Section("The recorder", ("benchmarks/recorder_rx.py", "--rounds", "3")),
    "netns": Section(
        "Two network namespaces",
        (
            "benchmarks/netns_routers.py",
            "--agents",
            "128",
            "--per-process",
            "8",
            "--duration",
            "5",
            "--repeat",
            "2",
            "--pin",
        ),
    ),
    "flood": Section("A flood from one agent's credentials", ("benchmarks/flood.py",)),
    "wire-tick": Section(
        "An agent's messages per tick",
        ("benchmarks/wire_tick.py", "--ab", "OLD-TREE", "--agents", "64", "--duration", "10", "--preset", "fast"),
    ),
    "wire-runtime": Section(
        "An agent's messages per tick",
        _ab_runtime("--agents 64 --duration 8 --preset fast --agents-per-process 16 --pause 8 --pause-at 4"),
    ),
}
#: What ``--old-tree`` replaces in a command: the old checkout, and the interpreter of its venv.
OLD_TREE, OLD_PYTHON = "OLD-TREE", "OLD-PYTHON"


def machine() -> str:
    """One line about where a table was measured: cores, CPU model, memory, the load at the start."""
    model = ""
    try:
        model = next(
            (
                line.split(":", 1)[1].strip()
                for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")
            ),
            "",
        )
    except OSError:
        pass
    try:
        mem_kb = next(
            int(line.split()[1])
            for line in Path("/proc/meminfo").read_text().splitlines()
            if line.startswith("MemTotal:")
        )
        mem = f", {mem_kb / 2**20:.0f} GiB"
    except (OSError, StopIteration, ValueError):
        mem = ""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{os.cpu_count()} cores{f' ({model})' if model else ''}{mem}; load average {load:.1f} at the start"


def block(name: str, command: list[str], output: str) -> str:
    """What goes between the markers of section ``name``."""
    return "\n".join(
        [
            BEGIN.format(name=name),
            f"`python {shlex.join(command)}` on {machine()}:",
            "",
            "```text",
            output.rstrip(),
            "```",
            END,
        ]
    )


def replace(doc: str, name: str, text: str) -> str:
    """``doc`` with section ``name``'s marked table replaced by ``text`` (ValueError if it is not marked once)."""
    pattern = re.compile(re.escape(BEGIN.format(name=name)) + r".*?" + re.escape(END), re.S)
    if len(pattern.findall(doc)) != 1:
        raise ValueError(f"docs/performance.md: section {name!r} is not marked exactly once")
    return pattern.sub(lambda _: text, doc)


def check(doc: str) -> list[str]:
    """What is wrong with the doc's markers: a section marked other than once, a marker of no section, a
    section under another heading than its own."""
    problems = []
    for name, sec in SECTIONS.items():
        n = doc.count(BEGIN.format(name=name))
        if n != 1:
            problems.append(f"{name}: marked {n} times")
            continue
        before = doc[: doc.index(BEGIN.format(name=name))]
        heading = re.findall(r"^## (.+)$", before, re.M)
        if not heading or heading[-1] != sec.heading:
            problems.append(f"{name}: under {heading[-1] if heading else 'no heading'!r}, not {sec.heading!r}")
    unknown = set(re.findall(r"<!-- report: (\S+) -->", doc)) - set(SECTIONS)
    problems += [f"{name}: marked, but no such section" for name in sorted(unknown)]
    if doc.count("<!-- report: ") != doc.count(END):
        problems.append("a marker without its end")
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sections", nargs="*", metavar="SECTION", help="sections to rerun (see --list)")
    ap.add_argument("--list", action="store_true", help="the sections and their commands")
    ap.add_argument("--check", action="store_true", help="check the doc's markers, run nothing")
    ap.add_argument("--recording", help="the recording benchmarks/recorder.py replays (its RUN.mcap)")
    ap.add_argument(
        "--old-tree",
        help="the old checkout the A/B sections compare with (OLD-TREE; OLD-PYTHON is its "
        ".venv/bin/python, rdlmpc installed there)",
    )
    args = ap.parse_args(argv)
    if args.list:
        for name, sec in SECTIONS.items():
            print(f"{name:16s} ## {sec.heading}: python {shlex.join(sec.command)}")
        return 0
    doc = DOC.read_text()
    if args.check or not args.sections:
        problems = check(doc)
        print("\n".join(problems) or "docs/performance.md: every section marked once")
        return 1 if problems else 0
    for name in args.sections:
        if name not in SECTIONS:
            ap.error(f"no section {name!r} (see --list)")
        old = {OLD_TREE: args.old_tree, OLD_PYTHON: args.old_tree and str(Path(args.old_tree) / ".venv/bin/python")}
        command = [args.recording or a if a == "RUN.mcap" else old.get(a) or a for a in SECTIONS[name].command]
        print(f"{name}: python {shlex.join(command)}", file=sys.stderr, flush=True)
        p = subprocess.run([sys.executable, *command], cwd=ROOT, capture_output=True, text=True)
        if p.returncode != 0:
            print(p.stdout + p.stderr, file=sys.stderr)
            print(f"{name}: the benchmark failed (exit {p.returncode}); the doc is unchanged", file=sys.stderr)
            return 1
        doc = replace(doc, name, block(name, command, p.stdout))
        DOC.write_text(doc)
        print(f"{name}: rewrote its table in {DOC.relative_to(ROOT)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
