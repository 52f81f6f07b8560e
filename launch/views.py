"""``rdlmpc views RUN.mcap [--out COPY] [--overwrite]``: a recording's JSON views made afterwards.

The recorder makes the views once the run is over (launch/recorder.py); a file cut by SIGKILL has
none, nor one whose run kept more than the recorder's view memory (it says so in one line, and in
its ``rdlmpc.views`` metadata). This writes a complete copy (default ``RUN.views.mcap`` beside it):
every raw record as it is, each with its views (:func:`~rdlmpc.protocol.mcaplog.write_views`).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable

from ..plant.validate import ConfigError
from ..protocol.mcapcheck import DAMAGED
from .delivery import file_exit


def add_parser(sub) -> None:
    """The ``views`` subcommand's arguments (``sub``: the CLI's subparsers)."""
    vw = sub.add_parser(
        "views",
        help="a recording's JSON views (Foxglove) made afterwards, as a complete copy: "
        "for a file cut by SIGKILL, or one the recorder closed without them",
    )
    vw.add_argument("file")
    vw.add_argument("--out", help="the copy to write (default: FILE's name with .views.mcap)")
    vw.add_argument("--overwrite", action="store_true", help="replace --out if it exists (default: refuse)")


def command(args: argparse.Namespace, recording: Callable[[str, str], Path]) -> int:
    """``rdlmpc views``; ``recording(path, cmd)`` checks the file is (the start of) an MCAP file."""
    from ..protocol.mcaplog import write_views

    src = recording(args.file, "views")
    out = Path(args.out) if args.out else src.with_name(src.name.removesuffix(".mcap") + ".views.mcap")
    if out.resolve() == src.resolve():
        raise ConfigError(f"views: --out {out} is the recording itself: write the copy elsewhere")
    if out.exists() and not args.overwrite:
        raise ConfigError(f"views: {out} exists (--overwrite replaces it)")
    if not out.parent.is_dir():
        raise ConfigError(f"views: --out {out}: no such directory {out.parent}")
    try:
        rec = write_views(src, out)
    except ValueError as exc:  # ProtocolError: a file that is not an rdlmpc recording
        raise ConfigError(f"views: {args.file}: {exc}") from None
    if rec.failed is not None:
        raise OSError(rec.failed)  # the disk filled: one line, exit 1
    print(f"wrote {out}: {rec.written} messages, {rec.views} views, {rec.rejected} rejected")
    integ = rec.source_integrity
    if integ is None or integ.status != DAMAGED:  # a truncated file is what views are made afterwards for
        return 0
    for d in integ.damage:
        print(f"  not copied: {d.line()}")
    return file_exit(integ.status, args.file)
