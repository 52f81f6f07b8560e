"""The stress study's command line and report (``rdlmpc compare --stress``; the study is
:mod:`~rdlmpc.launch.stress`): its options, the robustness table (per preset and method, the largest spread held
at each variation and what failed first), the cost table, the figure of cost against spread, and the study
written to and read back from ``OUT/stress.{md,json,png}``."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..plant.validate import ConfigError
from ..protocol.config import RunConfig
from .stress import (
    CENTRAL_VERTICES,
    DEFAULT_SPREADS,
    DEFAULT_VARIATIONS,
    Level,
    Outcome,
    Study,
    Variation,
    run_study,
    verdict,
)
from .variants import COMPARE_METHODS


def _spread(s: float | None, top: float) -> str:
    return "none" if s is None else (f"≥ {s:g}" if s >= top else f"{s:g}")


def stress_table(study: Study) -> str:
    """Per preset and method: the largest spread held at each variation, the fastest variation held at the
    smallest spread, and what failed first (at which level)."""
    top = max(study.spreads)
    head = " | ".join(f"largest spread held, {v}" for v in study.variations)
    lines = [
        f"| preset | method | {head} | fastest λ(t) held at × {min(study.spreads):g} | failed first |",
        "|---|---|" + "---|" * len(study.variations) + "---|---|",
    ]
    from .figstyle import LABELS

    for name, by_method in study.levels.items():
        for method, levels in by_method.items():
            v = verdict(levels, study.variations)
            if v.skipped:
                na = "n/a | " * (len(study.variations) + 1)
                lines.append(f"| {name} | {LABELS[method]} | {na}{v.skipped} |")
                continue
            cells = " | ".join(_spread(v.held[x], top) for x in study.variations)
            f = v.first_failure
            first = f"{f.variation} × {f.spread:g}: {'; '.join(f.failures)}" if f else "nothing (held every level)"
            lines.append(f"| {name} | {LABELS[method]} | {cells} | {v.fastest or 'none'} | {first} |")
    return "\n".join(lines)


def cost_table(study: Study) -> str:
    """Per preset, variation and method: the cost ``J`` (mean over seeds) at each spread run; ``*``: not held."""
    lines = []
    from .figstyle import LABELS

    for name, by_method in study.levels.items():
        for v in study.variations:
            spreads = sorted({lv.spread for lvs in by_method.values() for lv in lvs if lv.variation == v})
            if not spreads:
                continue
            lines += [
                "",
                f"{name}, λ(t) {v}: cost J (mean over seeds; * not held)",
                "",
                "| method | " + " | ".join(f"× {s:g}" for s in spreads) + " |",
                "|---|" + "---|" * len(spreads),
            ]
            for method, levels in by_method.items():
                at = {lv.spread: lv for lv in levels if lv.variation == v}
                cells = []
                for s in spreads:
                    lv = at.get(s)
                    if lv is None or lv.skipped:
                        cells.append("")
                        continue
                    c = float(np.mean([o.cost for o in lv.outcomes]))
                    cells.append(f"{c:.4g}{'' if lv.held else ' *'}")
                lines.append(f"| {LABELS[method]} | " + " | ".join(cells) + " |")
    return "\n".join(lines).lstrip("\n")


def stress_figure(study: Study, path: Path) -> list[Path]:
    """Cost against spread, one panel per preset and variation, one line per method; a cross where it failed."""
    from . import figstyle as fs

    presets = list(study.levels)
    with fs.style() as plt:
        fig, axes = plt.subplots(
            len(presets),
            len(study.variations),
            squeeze=False,
            figsize=(max(3.6 * len(study.variations), 6.0), 2.9 * len(presets) + 0.6),
        )
        for r, name in enumerate(presets):
            for col, v in enumerate(study.variations):
                ax = axes[r][col]
                for method, levels in study.levels[name].items():
                    pts = sorted(
                        (lv for lv in levels if lv.variation == v and not lv.skipped), key=lambda lv: lv.spread
                    )
                    if not pts:
                        continue
                    s = [lv.spread for lv in pts]
                    c = [min(float(np.mean([o.cost for o in lv.outcomes])), 1e30) for lv in pts]
                    ax.loglog(s, c, "-o", ms=3, color=fs.COLOURS[method], label=fs.LABELS[method])
                    bad = [(a, b) for a, b, lv in zip(s, c, pts) if not lv.held]
                    if bad:
                        ax.loglog(*zip(*bad), "x", ms=9, mew=2, color=fs.COLOURS[method])
                ax.set_xscale("log", base=2)
                ax.set_xticks(study.spreads, [f"{s:g}" for s in study.spreads])
                ax.minorticks_off()
                ax.set_title(f"{name}, λ(t) {v}")
                ax.set_xlabel("spread factor s [-]")
                ax.set_ylabel("cost J [-]")
        fig.suptitle("Cost against the spread (x: not held)")
        fs.finish(fig, [ax for row in axes for ax in row])
        return fs.save(fig, path.with_suffix(""), ("png",))


def write_study(study: Study, out: Path, command: str) -> Path:
    text = [
        "# Stress study: what robustness buys",
        "",
        f"`{command}`",
        "",
        f"{study.duration:g} s per run, seeds {', '.join(map(str, study.seeds))}; spreads "
        f"{', '.join(f'{s:g}' for s in study.spreads)}; λ(t) {', '.join(study.variations)} (slowest first).",
        "",
        stress_table(study),
        "",
        cost_table(study),
        "",
        "![cost against spread](stress.png)",
        "",
    ]
    meta = {
        "spreads": study.spreads,
        "variations": study.variations,
        "duration": study.duration,
        "seeds": study.seeds,
        "command": command,
    }
    levels = {
        name: {
            m: [
                {
                    "variation": lv.variation,
                    "spread": lv.spread,
                    "held": lv.held,
                    "outcomes": [{**asdict(o), "failures": list(o.failures)} for o in lv.outcomes],
                }
                for lv in lvs
            ]
            for m, lvs in bm.items()
        }
        for name, bm in study.levels.items()
    }
    (out / "stress.json").write_text(json.dumps({"study": meta, "levels": levels}, indent=1))
    stress_figure(study, out / "stress.png")
    path = out / "stress.md"
    path.write_text("\n".join(text))
    return path


def load_study(paths: list[Path]) -> Study:
    """The studies written as ``stress.json`` (:func:`write_study`) back in one (e.g. presets run apart)."""
    study: Study | None = None
    for path in paths:
        data = json.loads(Path(path).read_text())
        meta, levels = data["study"], data["levels"]
        if study is None:
            study = Study(tuple(meta["spreads"]), tuple(meta["variations"]), meta["duration"], tuple(meta["seeds"]))
        for name, by_method in levels.items():
            study.levels[name] = {
                m: [
                    Level(
                        lv["variation"],
                        lv["spread"],
                        tuple(Outcome(**{k: v for k, v in o.items() if k != "failures"}) for o in lv["outcomes"]),
                    )
                    for lv in lvs
                ]
                for m, lvs in by_method.items()
            }
    if study is None:
        raise ConfigError("load_study: no stress.json given")
    return study


# -- the command line ---------------------------------------------------------------------------------------------
def add_options(c: argparse.ArgumentParser) -> None:
    """``compare``'s stress-study options (``--stress`` and its settings)."""
    c.add_argument(
        "--stress",
        nargs="*",
        metavar="PRESET",
        default=None,
        help="the stress study (launch/stress.py) on these presets (none: --preset/--config): each method's "
        "uncertainty widened and sped up until it first fails; OUT/stress.md, .json, .png",
    )
    c.add_argument(
        "--spreads",
        type=float,
        nargs="+",
        default=list(DEFAULT_SPREADS),
        help="--stress: factors on the vertices' spread about the centre (default 1 2 4 8 16)",
    )
    c.add_argument(
        "--variations",
        nargs="+",
        default=list(DEFAULT_VARIATIONS),
        metavar="KIND:HOLD",
        help="--stress: lambda(t) kinds and holds [ticks], slowest first "
        "(default random:20 random:5 random:1 switching:1)",
    )
    c.add_argument("--keep-going", action="store_true", help="--stress: every spread, not only up to the first failure")
    c.add_argument(
        "--central-vertices",
        type=int,
        default=CENTRAL_VERTICES,
        metavar="V",
        help=f"--stress: C-MPC where the whole system has at most V vertices (default {CENTRAL_VERTICES})",
    )
    c.add_argument(
        "--runtime",
        action="store_true",
        help="--stress: each run through the real processes (default: the in-process reference loop)",
    )


def command(
    args: argparse.Namespace, config: Callable[[argparse.Namespace], RunConfig], output_dir: Callable[[str, str], Path]
) -> int:
    """``rdlmpc compare --stress [PRESET ...]``; ``config`` and ``output_dir`` are the CLI's own checks.
    Exit 0 once the study is written: a method failing is what the study measures, not an error."""
    if args.seeds < 1:
        raise ConfigError(f"--seeds: need at least 1, got {args.seeds}")
    if any(not (math.isfinite(s) and s >= 0) for s in args.spreads):
        raise ConfigError(f"--spreads: every factor must be a finite number >= 0, got {args.spreads}")
    variations = tuple(Variation.parse(v) for v in args.variations)
    names = args.stress or [None]
    cfgs = {
        (n or getattr(args, "preset", None) or ("config" if args.config else "paper")): config(
            argparse.Namespace(**{**vars(args), "preset": n or args.preset})
        )
        for n in names
    }
    out = output_dir(args.out, "--out")
    methods = tuple(m for m in COMPARE_METHODS if m in args.methods)
    study = run_study(
        cfgs,
        methods,
        tuple(sorted(set(args.spreads))),
        variations,
        tuple(range(args.seeds)),
        out,
        runtime=args.runtime,
        keep_going=args.keep_going,
        progress=not args.quiet,
        central_vertices=args.central_vertices,
    )
    print(stress_table(study))
    print(f"wrote {write_study(study, out, _command_line(args, list(cfgs), methods, study))}")
    return 0


def _command_line(args: argparse.Namespace, presets: list[str], methods: tuple[str, ...], study: Study) -> str:
    """The command that re-makes this study (every setting spelled out)."""
    src = f"--config {args.config}" if args.config else f"--stress {' '.join(presets)}"
    return (
        f"rdlmpc compare {src}{' --stress' if args.config else ''} --seeds {len(study.seeds)} --duration "
        f"{study.duration:g} --methods {' '.join(methods)} --spreads {' '.join(f'{s:g}' for s in study.spreads)} "
        f"--variations {' '.join(args.variations)}{' --keep-going' if args.keep_going else ''}"
        f"{' --runtime' if args.runtime else ''} --central-vertices {args.central_vertices} --out {args.out}"
    )


__all__ = ["add_options", "command", "cost_table", "load_study", "stress_figure", "stress_table", "write_study"]
