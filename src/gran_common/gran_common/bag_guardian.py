"""Bag guardian: makes the bag of a killed recorder readable by a plain rosbags Reader.

The recorder starts `python -m gran_common.bag_guardian BAG` in a session of its own with a
pipe on its standard input and keeps the write end open for its whole life. When the
recorder exits in any way (SIGKILL included: the kernel closes the pipe) the guardian reads
end-of-file; if the bag has no metadata.yaml then (the recorder did not close it), it is
recovered in place with gran_common.bagio.recover_bag (an MCAP footer and metadata.yaml are
written; the cut-off file is kept as <name>.mcap.cutoff). The guardian imports no rclpy,
survives a SIGKILL of the recorder's process group, and ignores SIGINT / SIGTERM until its
job is done.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path


def start(bag: str | Path) -> subprocess.Popen:
    """Start the guardian of `bag` (call before the first message is written)."""
    return subprocess.Popen([sys.executable, "-m", "gran_common.bag_guardian", str(bag)],
                            stdin=subprocess.PIPE, start_new_session=True)


def guard(bag: Path, wait_for_dir: float = 30.0) -> int:
    """Block until stdin closes, then recover `bag` if needed; return the exit code."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    while sys.stdin.buffer.read(4096):  # the recorder never writes; EOF = it is gone
        pass
    from gran_common.bagio import BagError, is_complete, recover_bag
    deadline = time.monotonic() + wait_for_dir
    while not bag.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    if not bag.exists() or is_complete(bag):
        return 0
    try:
        n = recover_bag(bag)
    except (BagError, OSError, ValueError) as err:
        print(f"bag_guardian: {bag} could not be recovered: {err}", file=sys.stderr)
        return 1
    print(f"bag_guardian: recorder gone; recovered {n} messages into {bag}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m gran_common.bag_guardian BAG_DIR", file=sys.stderr)
        return 2
    return guard(Path(argv[0]))


if __name__ == "__main__":
    sys.exit(main())
