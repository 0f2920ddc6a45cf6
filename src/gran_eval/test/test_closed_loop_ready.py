"""closed_loop starts an episode only once the recorder matched every publisher."""
from __future__ import annotations

from gran_common import topics
from gran_eval.closed_loop import (
    expected_messages,
    recorded_publishers,
    recorder_ready,
    recorder_received,
)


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


def test_recorder_stops_only_after_confirming_the_last_messages():
    want = expected_messages(36, 30)
    assert want == {topics.CLOUD: 36, topics.BOX_STATE: 36, topics.SUBSPACE_STATE: 36,
                    topics.BOX_COMMAND: 30}
    lines = {t: f"record: received {n} messages on {t}\n" for t, n in want.items()}
    assert recorder_received("".join(lines.values()), want)
    for t in want:  # any one topic unconfirmed: keep waiting
        assert not recorder_received("".join(v for k, v in lines.items() if k != t), want)
    assert not recorder_received(f"record: received 35 messages on {topics.CLOUD}\n",
                                 {topics.CLOUD: 36})
    assert recorder_received("", {})


def test_closed_loop_plans_with_the_planners_iteration_cap():
    from gran_ddp.planner import PlannerConfig
    from gran_eval.closed_loop import PLAN_ITERATIONS, build_parser
    assert PLAN_ITERATIONS == PlannerConfig.max_iterations
    args = build_parser().parse_args(["--model", "m", "--target", "t", "--out", "o"])
    assert args.max_iterations == PlannerConfig.max_iterations
