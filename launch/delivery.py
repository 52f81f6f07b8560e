"""What the nodes published against what a recording holds, and what the file itself lost.

Each node says in its last ``stopped`` event how many messages of each type it published
(``sent.<Type>``). :func:`delivery` compares those with the messages *of the nodes that said so* in
the file (each message's sender is its key's: the access-control list makes the key true), so a run
where only some nodes reported (the others were killed) compares like with like instead of the
reporting nodes' counts against everybody's messages. What the damaged chunks of a file held
(:mod:`~rdlmpc.protocol.mcapcheck`) is lost in the file, not in transit, and counted apart.
"""

from __future__ import annotations

from collections import Counter

from ..protocol.fields import ProtocolError
from ..protocol.keys import agent_node, message_type_for_key, parse_key
from ..protocol.mcapcheck import EXIT_CODES, TRUNCATED
from ..protocol.mcapread import RunLog
from ..protocol.messages import NodeLog, RunEvent
from ..protocol.nodes import CENTRAL, PLANT

__all__ = ["delivery", "lost_in_file", "sender_of", "delivery_line", "integrity_lines", "file_exit", "replay_exit"]


def sender_of(key: str, central: bool = False) -> str | None:
    """The node that publishes on ``key`` (None: not a node's key)."""
    try:
        info = parse_key(key)
    except ProtocolError:
        return None
    if info.kind == "node":
        return key.split("/")[4]
    if info.kind == "link":
        if info.topic == "measurement":
            return PLANT
        if central and info.topic in ("control", "certificate"):
            return CENTRAL
        return agent_node(info.link)  # type: ignore[arg-type]
    return {"plant": PLANT, "central": CENTRAL}.get(info.kind)


def delivery(log: RunLog, central: bool = False) -> tuple[dict[str, int], dict[str, int], tuple[str, ...]]:
    """``(published, recorded, nodes)``: the reporting nodes' own ``sent.<Type>`` counts (from their last
    ``stopped`` event, which counts itself) against the messages of those nodes in the file, by type.

    Node log records (``NodeLog``) are in neither: they are best effort (capped by their sender, dropped
    under congestion, and a node may log after its ``stopped`` event), so they are counted apart; the
    launcher's own events are in no node's count and so not compared either.
    """
    stopped: dict[str, dict[str, int]] = {}
    for _, _, m in log.of_type(RunEvent):
        if m.event == "stopped":
            stopped[m.node] = m.sent()
    published: Counter = Counter()
    for sent in stopped.values():
        published.update(sent)
    recorded = Counter(
        type(m).__name__
        for key, _, m in log.messages
        if not isinstance(m, NodeLog) and sender_of(key, central) in stopped
    )
    return dict(published), dict(recorded), tuple(sorted(stopped))


def lost_in_file(log: RunLog) -> dict[str, int]:
    """Messages per type that the file's damaged chunks held (from their message indexes)."""
    out: Counter = Counter()
    for topic, n in log.integrity.lost_in_file().items():
        try:
            cls = message_type_for_key(topic)
        except ProtocolError:  # a view (/link/0/estimate, /log) or a foreign key: not a node's message
            continue
        if cls is not None and cls is not NodeLog:
            out[cls.__name__] += n
    return dict(out)


def delivery_line(
    published: dict[str, int],
    recorded: dict[str, int],
    in_file: dict[str, int],
    reporting: tuple[str, ...],
    expected: tuple[str, ...],
) -> str:
    """The summary's delivery line: lost in transit and lost in the file apart, and whose counts they are."""
    transit = sum(max(0, n - recorded.get(t, 0) - in_file.get(t, 0)) for t, n in published.items())
    missing = [n for n in expected if n not in reporting]
    whose = (
        f"{len(reporting)} nodes reported their counts"
        if not missing
        else f"only {len(reporting)} of {len(expected)} nodes reported their counts, these are theirs "
        f"(not reported: {', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''})"
    )
    return (
        f"delivery: published {sum(published.values())}, recorded {sum(recorded.values())}, lost in transit "
        f"{transit}, lost in the file {sum(in_file.values())} ({whose})"
    )


def integrity_lines(log: RunLog) -> list[str]:
    """What is wrong with the file, one line each (nothing for an intact one)."""
    integ = log.integrity
    if not integ.damage:
        return []
    lines = [
        f"DAMAGED recording: {len(integ.damage)} damaged part(s), nothing in them used (their messages are "
        "lost in the file, not in transit):"
    ]
    return lines + [f"  {d.line()}" for d in integ.damage]


def file_exit(status: str, path: str) -> int:
    """A recording's own exit code (``rdlmpc replay``, ``views``): 0 intact; truncated (7) and damaged (8) say so
    in a last line on stderr (:data:`~rdlmpc.protocol.mcapcheck.EXIT_CODES`)."""
    import sys

    code = EXIT_CODES[status]
    if code:
        sys.stdout.flush()
        why = (
            "it was cut short (its recorder stopped before closing it): every complete chunk was read"
            if status == TRUNCATED
            else "parts of it do not match their CRCs (listed above): nothing in them was used"
        )
        print(f"rdlmpc: the recording {path} is {status}: {why} (exit {code})", file=sys.stderr)
    return code


def replay_exit(summary, path: str) -> int:
    """``rdlmpc replay``'s exit code: the recorded run's control verdict (0, 4-6; its line) and the file's own (0,
    7, 8; its line), the largest: the verdict of a file that is not whole is not the run's."""
    from .outcome import control_exit

    code = control_exit(summary.verdict, summary.config.run.on_control_failure)
    return max(code, file_exit(summary.integrity, path))
