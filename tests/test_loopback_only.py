"""DDS traffic of project processes stays on loopback: every datagram a ROS process sends and
every connection it opens goes to 127.0.0.0/8 or ::1 (checked with strace on the syscalls).
"""
from __future__ import annotations

import ipaddress
import re
import shutil
import subprocess
import sys

import pytest

from rosutil import node_env

PROBE = """
import time, rclpy
from gran_msgs.msg import BoxState
rclpy.init()
node = rclpy.create_node("loopback_probe")
got = []
node.create_subscription(BoxState, "/gran/probe", got.append, 10)
pub = node.create_publisher(BoxState, "/gran/probe", 10)
t0 = time.monotonic()
while time.monotonic() - t0 < 3.0:
    pub.publish(BoxState(step=len(got)))
    rclpy.spin_once(node, timeout_sec=0.05)
print("received", len(got), flush=True)
"""

ADDR = re.compile(r'inet_addr\("([0-9.]+)"\)|inet_pton\(AF_INET6, "([^"]+)"')


def destinations(trace: str) -> list[str]:
    """Destination addresses of sendto/sendmsg/connect calls in an strace log."""
    out = []
    for line in trace.splitlines():
        if re.search(r"\b(sendto|sendmsg|sendmmsg|connect)\(", line):
            out += [a or b for a, b in ADDR.findall(line)]
    return out


@pytest.mark.skipif(shutil.which("strace") is None, reason="strace is not installed")
def test_ros_process_sends_only_to_loopback(tmp_path):
    log = tmp_path / "strace.txt"
    res = subprocess.run(
        ["strace", "-f", "-qq", "-e", "trace=sendto,sendmsg,sendmmsg,connect", "-o", str(log),
         sys.executable, "-c", PROBE],
        env=node_env(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert int(res.stdout.split()[-1]) > 0, "probe did not receive its own messages"
    dests = destinations(log.read_text())
    assert dests, "strace saw no network traffic at all (is DDS running?)"
    outside = sorted({d for d in dests if not ipaddress.ip_address(d).is_loopback})
    assert not outside, f"traffic to non-loopback addresses: {outside}"
