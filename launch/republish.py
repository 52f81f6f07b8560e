"""``rdlmpc replay RUN.mcap --republish``: a recording's raw samples back on Zenoh, with their original timing.

Split from :mod:`~rdlmpc.launch.replay` (which reads a recording; this puts one back on the wire).
"""

from __future__ import annotations


def republish(
    path: str,
    connect: str | None,
    *,
    speed: float = 1.0,
    zenoh_config: str | None = None,
    limit_s: float = 3600.0,
    match_timeout: float = 0.3,
) -> int:
    """Put every recorded raw sample back on Zenoh, on its original key, with the original timing.

    ``speed`` scales time (2.0: twice as fast; 0: as fast as possible). Without ``connect`` an
    embedded router on a free localhost port is opened and its endpoint printed, so a viewer can
    attach. The replay is bounded by ``limit_s`` wall seconds. Returns the number of samples sent.
    """
    import sys
    import time

    import zenoh
    from mcap.reader import make_reader
    from mcap.well_known import MessageEncoding

    from ..protocol.zenohcfg import EmbeddedRouter, client_config, wait_matching

    if speed < 0:
        raise ValueError(f"--speed: must be >= 0, got {speed}")
    router = None if connect else EmbeddedRouter().open()
    sent = 0
    try:
        endpoint = connect or router.endpoint  # type: ignore[union-attr]
        print(f"republishing {path} on {endpoint} at speed {speed:g}", file=sys.stderr, flush=True)
        with zenoh.open(client_config([endpoint], zenoh_config_file=zenoh_config)) as session, open(path, "rb") as f:
            pubs: dict = {}
            t_wall0 = time.monotonic()
            t_log0 = None
            for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
                if channel.message_encoding != MessageEncoding.MessagePack or channel.topic.startswith("/"):
                    continue  # raw samples only: the JSON views are derived
                t_log0 = message.log_time if t_log0 is None else t_log0
                if speed > 0:
                    due = t_wall0 + (message.log_time - t_log0) / 1e9 / speed
                    wait = due - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)  # pacing the replay, not waiting for readiness
                if time.monotonic() - t_wall0 > limit_s:
                    break
                pub = pubs.get(channel.topic)
                if pub is None:
                    # BLOCK: a replay is not real time, and at --speed 0 it outruns a subscriber's queue,
                    # which DROP (Zenoh's default) would empty by losing samples
                    pub = pubs[channel.topic] = session.declare_publisher(
                        channel.topic, congestion_control=zenoh.CongestionControl.BLOCK
                    )
                    try:  # a put right after declaring can be lost: give subscribers a moment to match
                        wait_matching(pub, match_timeout)
                    except TimeoutError:
                        pass  # nobody listens to this key: send anyway
                pub.put(message.data)
                sent += 1
    finally:
        if router is not None:
            router.close()
    return sent
