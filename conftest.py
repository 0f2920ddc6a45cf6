"""Project-wide pytest set-up: loopback-only DDS, a ROS_DOMAIN_ID of this run, slow marker."""
from __future__ import annotations

import os
import random

import pytest

# Everything a test starts inherits these: DDS stays on loopback (the project's Fast DDS
# profile, see gran_common.dds; LOCALHOST discovery where it is missing), and this run's
# domain id is not shared with a concurrent run (scripts/run_tests.sh picks one too).
os.environ.pop("GRAN_DDS_MULTIHOST", None)
try:
    from gran_common.dds import dds_env
    os.environ.update(dds_env())
except ImportError:  # the workspace is not sourced: plain pytest of pure modules
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 101)))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--run-slow", action="store_true", default=False,
                     help="also run tests marked slow (larger validation cases)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--run-slow") or os.environ.get("GRAN_RUN_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow validation case: run with --run-slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
