"""A node's log handler (protocol/nodelog.py), without Zenoh: its rate cap and its drop summary
(exact counts under a fake clock), no recursion, never blocking, never raising; and the log key
inside every node's access-control rule."""

from __future__ import annotations

import inspect
import logging
import threading

import pytest
import zenoh

from rdlmpc.protocol.keys import log_key
from rdlmpc.protocol.messages import NodeLog
from rdlmpc.protocol.nodelog import MAX_TEXT, QUEUE_SIZE, SUMMARY_LOGGER, NodeLogHandler
from rdlmpc.protocol.nodes import node_names
from rdlmpc.protocol.ratelimit import LOG_BURST, LOG_RATE
from rdlmpc.protocol.security import access_control

RUN = "r1"


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def logger(request):
    """A logger of its own, outside the logging manager's tree (no parent, and no handler but the
    test's: pytest 9.2 attaches its capture handlers to managed loggers, and a handler that formats
    a record first would log the record's arguments outside ours)."""
    lg = logging.Logger(f"test_nodelog.{request.node.name}", logging.DEBUG)
    yield lg
    for h in list(lg.handlers):
        lg.removeHandler(h)
        h.close()


def attach(logger: logging.Logger, **kw) -> tuple[NodeLogHandler, list[NodeLog]]:
    got: list[NodeLog] = []
    h = NodeLogHandler("plant", RUN, kw.pop("publish", got.append), **kw)
    logger.addHandler(h)
    return h, got


def test_the_cap_forwards_a_burst_then_its_rate_and_says_how_many_it_dropped(logger) -> None:
    """1000 warnings at one instant: LOG_BURST go out, the rest are counted; one second later the
    first record after the storm is preceded by one summary with the exact number dropped. Every
    record logged is either forwarded or in a summary's ``dropped`` (exact, integer counts)."""
    clock = Clock()
    h, got = attach(logger, clock=clock)
    for n in range(1000):
        logger.warning("storm %d", n)
    assert h.forwarded == int(LOG_BURST) and h.dropped == 1000 - int(LOG_BURST)
    clock.t += 1.0  # LOG_RATE tokens: the summary takes one, the next record another
    logger.error("after the storm")
    logger.info("below WARNING: never forwarded")
    h.close()
    assert [m.text for m in got[:3]] == ["storm 0", "storm 1", "storm 2"]
    summary, last = got[-2:]
    assert summary.dropped == 1000 - int(LOG_BURST) and summary.logger == SUMMARY_LOGGER
    assert summary.level == logging.WARNING and f"{summary.dropped} log records not forwarded" in summary.text
    assert (last.text, last.level, last.dropped) == ("after the storm", logging.ERROR, 0)
    assert len(got) == int(LOG_BURST) + 2
    assert sum(m.dropped for m in got) + sum(1 for m in got if not m.dropped) == 1000 + 1
    assert LOG_RATE >= 2  # the summary and the record fit in the tokens of that second


def test_close_sends_the_last_drop_summary(logger) -> None:
    clock = Clock()
    h, got = attach(logger, clock=clock, rate=1.0, burst=2.0)
    for n in range(5):
        logger.warning("w%d", n)
    h.close()
    assert [m.text for m in got[:2]] == ["w0", "w1"] and got[2].dropped == 3 and len(got) == 3
    logger.warning("after close")  # a closed handler forwards nothing and does not raise
    assert len(got) == 3


def test_a_log_call_inside_the_publish_path_is_not_forwarded(logger) -> None:
    """The publish callable logs (as a Zenoh put could, or a local subscriber called back on
    the sender thread): that record is skipped, not forwarded again and again."""

    def publish(msg: NodeLog) -> None:
        logger.warning("inside publish of %r", msg.text)
        got.append(msg)

    got: list[NodeLog] = []
    h, _ = attach(logger, publish=publish)
    logger.warning("one")
    logger.warning("two")
    h.close()
    assert [m.text for m in got] == ["one", "two"] and h.skipped == 2


def test_a_record_whose_arguments_log_is_forwarded_once(logger) -> None:
    class Loud:
        def __str__(self) -> str:
            logger.warning("formatting logs too")
            return "loud"

    h, got = attach(logger)
    logger.warning("value %s", Loud())
    h.close()
    assert [m.text for m in got] == ["value loud"] and h.skipped == 1


def test_failures_are_counted_never_raised(logger) -> None:
    def publish(msg: NodeLog) -> None:
        raise RuntimeError("session closed")

    h, _ = attach(logger, publish=publish, tick=lambda: 1 // 0)
    logger.warning("bad %d args", "x")  # a formatting error: the template is sent
    logger.warning("x" * (3 * MAX_TEXT))
    try:
        raise ValueError("boom")
    except ValueError:
        logger.exception("it failed")
    h.close()
    assert h.errors == 3 and h.forwarded == 3  # each publish failed on the sender thread, counted


def test_text_file_line_exception_and_tick_are_carried(logger) -> None:
    h, got = attach(logger, tick=lambda: 17)
    logger.warning("x" * (3 * MAX_TEXT))
    try:
        raise ValueError("boom")
    except ValueError:
        line = inspect.currentframe().f_lineno + 1
        logger.exception("it failed")
    h.close()
    long, exc = got
    assert len(long.text) == MAX_TEXT and long.text.endswith("…")
    assert exc.text == "it failed (ValueError: boom)" and exc.level == logging.ERROR and exc.k == 17
    assert exc.file == __file__ and exc.line == line and exc.node == "plant" and exc.run == RUN
    assert NodeLog.decode(exc.encode()) == exc


def test_a_stalled_publisher_never_blocks_the_logging_thread(logger) -> None:
    """The publish call hangs (a stalled network): logging goes on at once; the queue fills and
    the rest is dropped and counted. Deterministic: the sender is inside its first publish
    before the other records are logged. (No wall-clock limit: a blocking emit would hang the
    test, which its pytest timeout then fails.)"""
    inside, release = threading.Event(), threading.Event()
    got: list[NodeLog] = []

    def publish(msg: NodeLog) -> None:
        inside.set()
        release.wait()
        got.append(msg)

    h, _ = attach(logger, publish=publish, rate=1e9, burst=1e9)
    logger.warning("first")
    assert inside.wait(60)
    for n in range(QUEUE_SIZE + 50):
        logger.warning("queued %d", n)
    assert h.dropped == 50 and h.forwarded == 1 + QUEUE_SIZE
    release.set()
    h.close()  # waits for room for the last summary, then for the sender
    assert len(got) == 2 + QUEUE_SIZE and got[-1].dropped == 50


def test_every_nodes_acl_rule_lets_it_publish_its_log_records() -> None:
    acl = access_control(RUN, 3, central=False)
    rules = {r["id"]: r["key_exprs"] for r in acl["rules"]}
    for node in node_names(3, central=False):
        key = zenoh.KeyExpr(log_key(RUN, node))
        assert any(zenoh.KeyExpr(k).includes(key) for k in rules[node]), node
        others = [n for n in rules if n not in (node, "subscribe", "deliver")]
        assert not any(zenoh.KeyExpr(k).includes(key) for n in others for k in rules[n]), node


def test_python_levels_map_to_foxglove_levels() -> None:
    from rdlmpc.protocol.mcapview import foxglove_level

    # foxglove.LogLevel: UNKNOWN 0, DEBUG 1, INFO 2, WARNING 3, ERROR 4, FATAL 5
    assert [
        foxglove_level(v) for v in (logging.DEBUG, logging.INFO, logging.WARNING, logging.ERROR, logging.CRITICAL)
    ] == [1, 2, 3, 4, 5]
    assert (foxglove_level(35), foxglove_level(60), foxglove_level(5)) == (3, 5, 0)  # between levels: the lower
