"""Ctrl-C during an executable's start-up (gran_common.node_params.quiet_interrupt and
spin_node): it ends the process with "<prog>: interrupted" and exit code 130 even when
library code in the start-up swallows the KeyboardInterrupt, and it is raised normally once
the node runs.

Each case is a child Python process that sends itself SIGINT at a chosen point, so the
phase is exact (the fuzz test in tests/test_fuzz_nodes.py hits the phases at random). With a
KeyboardInterrupt raised into the start-up, a bare ``except:`` of a library kept the process
going (exit 0, "started" printed) or left a half-imported module behind (exit 1).
"""
from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

PRELUDE = textwrap.dedent("""
    import os, signal, sys, time
    from gran_common.node_params import quiet_interrupt, spin_node

    def swallowing_library_call():
        # a library's broad except, e.g. around an optional import
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)  # the handler runs here
        except BaseException:
            pass
""")


def run_child(body: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    code = PRELUDE + textwrap.dedent(body)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=timeout)


def test_ctrl_c_in_swallowing_import_code_ends_the_process():
    res = run_child("""
        @quiet_interrupt("prog")
        def main():
            swallowing_library_call()   # while "importing"
            print("started", flush=True)
            return 0
        sys.exit(main())
    """)
    assert res.returncode == 130, (res.returncode, res.stdout, res.stderr)
    assert "prog: interrupted" in res.stderr, res.stderr
    assert "started" not in res.stdout and "Traceback" not in res.stderr, (res.stdout,
                                                                           res.stderr)


def test_previous_handler_is_restored_after_main_returns():
    """The caller's own disposition comes back, whichever it was: Python's default handler
    (KeyboardInterrupt), or SIG_IGN (inherited by a process started in the background of a
    non-interactive shell, e.g. `nohup ... &`; the test sets both explicitly, so it does not
    depend on how pytest itself was started)."""
    res = run_child("""
        @quiet_interrupt("prog")
        def main():
            return 0
        signal.signal(signal.SIGINT, signal.default_int_handler)
        main()
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)
        except KeyboardInterrupt:
            print("caller's handler", flush=True)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        main()
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.5)
        print("still ignored", flush=True)
    """)
    assert res.returncode == 0 and res.stdout.split() == [
        "caller's", "handler", "still", "ignored"], (res.returncode, res.stdout, res.stderr)


@pytest.mark.parametrize("phase", ["building", "spinning"])
def test_ctrl_c_while_a_node_is_built_or_spins(phase):
    """In the node's constructor (model loading, scripting) a swallowed Ctrl-C still ends
    the process at once (130); while spinning it ends spin() and the normal clean-up runs
    (destroy_node, exit 0)."""
    res = run_child(f"""
        import threading
        from rclpy.node import Node

        class N(Node):
            def __init__(self):
                super().__init__("interrupt_probe")
                if {phase!r} == "building":
                    swallowing_library_call()
                    print("built", flush=True)
                else:
                    self.create_timer(0.2, lambda: os.kill(os.getpid(), signal.SIGINT))

            def destroy_node(self):
                print("destroyed", flush=True)
                super().destroy_node()

        @quiet_interrupt("probe")
        def main():
            return spin_node(N, "probe", args=["--ros-args", "--log-level", "error"])
        sys.exit(main())
    """)
    if phase == "building":
        assert res.returncode == 130, (res.returncode, res.stdout, res.stderr)
        assert "probe: interrupted" in res.stderr and "built" not in res.stdout, (
            res.stdout, res.stderr)
    else:
        assert res.returncode == 0, (res.returncode, res.stdout, res.stderr)
        assert "destroyed" in res.stdout, (res.stdout, res.stderr)
    assert "Traceback" not in res.stderr, res.stderr
