"""Topic, service and action names, their types, frame ids and the frame period.

See docs/ARCHITECTURE.md for who publishes what and the lock-step protocol.
"""
from __future__ import annotations

FRAME_WORLD = "world"
FRAME_BOX = "box"
FRAME_DT = 1.0 / 60.0  # [s] default time between simulator frames

CLOUD = "/gran/cloud"
BOX_STATE = "/gran/box_state"
CLOCK = "/clock"
WALLS = "/gran/walls"
EPISODE_INFO = "/gran/episode_info"
SUBSPACE_STATE = "/gran/subspace_state"
SUBSPACE_PREDICTION = "/gran/subspace_prediction"
BOX_COMMAND = "/gran/box_command"
PLAN = "/gran/plan"
TF = "/tf"  # world -> box of every frame (tf2_msgs/TFMessage), for viewers

RESET_SERVICE = "/gran/sim/reset"
PLAN_ACTION = "/gran/plan_to_target"

#: Message type (ROS 2 "pkg/msg/Name" form) of every project topic.
TOPIC_TYPES: dict[str, str] = {
    CLOUD: "sensor_msgs/msg/PointCloud2",
    BOX_STATE: "gran_msgs/msg/BoxState",
    CLOCK: "rosgraph_msgs/msg/Clock",
    WALLS: "sensor_msgs/msg/PointCloud2",
    EPISODE_INFO: "gran_msgs/msg/EpisodeInfo",
    SUBSPACE_STATE: "gran_msgs/msg/SubspaceState",
    SUBSPACE_PREDICTION: "gran_msgs/msg/SubspaceState",
    BOX_COMMAND: "gran_msgs/msg/BoxCommand",
    PLAN: "gran_msgs/msg/Plan",
    TF: "tf2_msgs/msg/TFMessage",
}

#: Topics published once per episode with a transient-local ("latched") depth-1 QoS.
LATCHED_TOPICS = frozenset({WALLS, EPISODE_INFO, PLAN})
#: Topics published best-effort (high rate, only the newest matters).
BEST_EFFORT_TOPICS = frozenset({CLOCK})
