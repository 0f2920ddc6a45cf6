"""DDS environment of every process the project starts: loopback-only by default.

Default: the Fast DDS profile config/fastdds_loopback.xml (shared memory plus UDPv4 on
127.0.0.1, unicast discovery of the loopback peers) through FASTRTPS_DEFAULT_PROFILES_FILE
(and FASTDDS_DEFAULT_PROFILES_FILE, its Fast DDS 3 name), with
ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT so that rmw_fastrtps keeps the profile as it is
(with LOCALHOST it adds UDP sockets on 0.0.0.0 and on the external address; with SUBNET it
adds multicast announcements to 239.255.0.1). No socket of a
node is then bound outside 127.0.0.0/8 (tests/test_loopback_only.py checks it with `ss`).
Without the profile file (a stripped install) it falls back to LOCALHOST discovery.

Multi-host runs: GRAN_DDS_MULTIHOST=1 drops the profile and uses
ROS_AUTOMATIC_DISCOVERY_RANGE=${GRAN_DISCOVERY_RANGE:-SUBNET} (plain ROS 2 behaviour).
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

PROFILE_NAME = "fastdds_loopback.xml"
PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def profile_path(env: Mapping[str, str] | None = None) -> Path | None:
    """The loopback profile: $GRAN_ROOT/config/fastdds_loopback.xml, else the one of this
    source tree (src/gran_common/gran_common/ -> repo root); None if neither exists."""
    env = os.environ if env is None else env
    candidates = []
    if env.get("GRAN_ROOT"):
        candidates.append(Path(env["GRAN_ROOT"]) / "config" / PROFILE_NAME)
    candidates.append(Path(__file__).resolve().parents[3] / "config" / PROFILE_NAME)
    return next((p for p in candidates if p.is_file()), None)


def dds_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """A copy of `env` (default os.environ) with the project's DDS settings (module doc)."""
    out = dict(os.environ if env is None else env)
    if out.get("GRAN_DDS_MULTIHOST") == "1":
        for var in PROFILE_VARS:
            if out.get(var, "").endswith(PROFILE_NAME):
                out.pop(var)
        out["ROS_AUTOMATIC_DISCOVERY_RANGE"] = out.get("GRAN_DISCOVERY_RANGE") or "SUBNET"
        return out
    profile = profile_path(out)
    if profile is None:
        out["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        return out
    for var in PROFILE_VARS:
        out[var] = str(profile)
    out["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
    return out
