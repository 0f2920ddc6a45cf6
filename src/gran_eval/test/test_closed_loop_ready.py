"""closed_loop starts an episode only once the recorder matched every publisher."""
from __future__ import annotations

from gran_common import topics
from gran_eval.closed_loop import recorded_publishers, recorder_ready


def _line(topic: str, k: int, what: str = "matched") -> str:
    return f"record: {what} {topic}: {k} publisher(s)\n"


def test_waits_for_both_command_publishers():
    base = "".join(_line(t, 1) for t in recorded_publishers())
    assert not recorder_ready(base)  # /gran/box_command: the planner's publisher is missing
    assert recorder_ready(base + _line(topics.BOX_COMMAND, 2))
    # the latest line of a topic counts: a publisher that went away is missing again
    assert not recorder_ready(base + _line(topics.BOX_COMMAND, 2)
                              + _line(topics.BOX_COMMAND, 1, "unmatched"))
    assert not recorder_ready("")
