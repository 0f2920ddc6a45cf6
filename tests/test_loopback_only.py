"""DDS stays on loopback: no socket of any node is bound outside 127.0.0.0/8 or ::1
(checked with `ss` while the nodes run), and every datagram a ROS process sends and every
connection it opens goes to loopback (checked with strace on the syscalls). The project's
Fast DDS profile (config/fastdds_loopback.xml, set by env.sh and gran_common.dds) does it;
GRAN_DDS_MULTIHOST=1 turns it off for multi-host runs.
"""
from __future__ import annotations

import ipaddress
import re
import shutil
import subprocess
import sys

import pytest

from rosutil import RosRun, node_env
from tiny_model import make_tiny_model_dir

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


def bound_addresses(pids: set[int]) -> list[tuple[int, str]]:
    """(pid, local address) of every TCP/UDP socket of `pids`, from `ss -tulpnH`."""
    out = subprocess.run(["ss", "-tulpnH"], capture_output=True, text=True, check=True).stdout
    found = []
    for line in out.splitlines():
        cols = line.split()
        for pid in map(int, re.findall(r"pid=(\d+),", line)):
            if pid in pids:
                found.append((pid, cols[4].rsplit(":", 1)[0].strip("[]")))
    return found


def _loopback(addr: str) -> bool:
    return addr not in ("*", "0.0.0.0", "::") and ipaddress.ip_address(addr.split("%")[0]) \
        .is_loopback


@pytest.mark.skipif(shutil.which("ss") is None, reason="ss (iproute2) is not installed")
def test_no_socket_of_any_node_is_bound_outside_loopback(tmp_path):
    from gran_common.dds import dds_env, profile_path
    assert profile_path() is not None, "config/fastdds_loopback.xml is missing"
    assert dds_env({})["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    multi = dds_env({"GRAN_DDS_MULTIHOST": "1", "FASTRTPS_DEFAULT_PROFILES_FILE": "x/"
                     "fastdds_loopback.xml"})
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in multi  # the documented switch
    model = make_tiny_model_dir(tmp_path / "model", num_particles=40)
    nodes = [RosRun("gran_model", "model_node", "--ros-args", "-p", f"model_dir:={model}",
                    log_dir=tmp_path),
             RosRun("gran_ddp", "ddp_node", "--ros-args", "-p", f"model_dir:={model}",
                    log_dir=tmp_path),
             RosRun("gran_eval", "record", "--out", str(tmp_path / "bag"), log_dir=tmp_path)]
    try:
        import time
        deadline = time.monotonic() + 60
        pids = {n.proc.pid for n in nodes}
        seen: list[tuple[int, str]] = []
        while time.monotonic() < deadline:  # wait until every node has its DDS sockets
            seen = bound_addresses(pids)
            if {p for p, _ in seen} == pids and "record: recording" in nodes[2].log():
                break
            time.sleep(0.5)
        time.sleep(1.0)
        seen = bound_addresses(pids)
        assert {p for p, _ in seen} == pids, (seen, [n.log()[-500:] for n in nodes])
        outside = sorted({(p, a) for p, a in seen if not _loopback(a)})
        assert not outside, f"sockets bound outside loopback: {outside}"
        assert all(n.alive() for n in nodes)
        # the nodes talk over these sockets: the recorder matches the other nodes' publishers
        deadline = time.monotonic() + 60
        while "record: matched" not in nodes[2].log() and time.monotonic() < deadline:
            time.sleep(0.5)
        assert "record: matched" in nodes[2].log(), nodes[2].log()[-2000:]
    finally:
        for n in nodes:
            n.stop()
