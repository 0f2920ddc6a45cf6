"""docs/foxglove_layout.json (Foxglove layout for viewing a recorded bag) is valid JSON,
every panel of its layout tree is configured, and every topic and field it shows exists in
the project's topics and message definitions."""
from __future__ import annotations

import json

from gran_common import topics
from gran_common.typestore import typestore
from rosutil import ROOT


def _leaves(node):
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


def test_foxglove_layout_references_real_topics_and_fields():
    layout = json.loads((ROOT / "docs" / "foxglove_layout.json").read_text())
    panels = _leaves(layout["layout"])
    assert sorted(panels) == sorted(layout["configById"])
    store = typestore()
    paths = []
    for cfg in layout["configById"].values():
        paths += [p["value"] for p in cfg.get("paths", [])]
        if cfg.get("topicPath"):
            paths.append(cfg["topicPath"])
        for topic in cfg.get("topics", {}):
            assert topic in topics.TOPIC_TYPES, topic
    assert paths
    for path in paths:
        topic, field = path.split(".", 1)
        assert topic in topics.TOPIC_TYPES, path
        fields = store.types[topics.TOPIC_TYPES[topic]].__dataclass_fields__
        assert field in fields, (path, sorted(fields))
    assert layout["configById"]["3D!gran"]["followTf"] == topics.FRAME_WORLD
