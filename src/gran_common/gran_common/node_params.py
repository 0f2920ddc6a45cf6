"""Declaring node parameters from one table: name, default, description, range, read-only.

A node lists its parameters once (`ParamSpec`s), declares them with descriptors, and reads
them back into a plain dict that its frozen config dataclass is built from.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: Any
    description: str
    lo: float | None = None          # inclusive numeric range (None: unbounded)
    hi: float | None = None
    choices: tuple[str, ...] = ()    # allowed values of a string parameter
    read_only: bool = True


def declare(node: Any, specs: list[ParamSpec]) -> dict[str, Any]:
    """Declare every spec on `node` with a ParameterDescriptor; return {name: value}.

    Raises ValueError naming the parameter if a value is outside its range or choices, or of
    another type (rclpy's own exceptions become that ValueError: no traceback).
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
    from rclpy.exceptions import ParameterException, ParameterUninitializedException
    values = {}
    for s in specs:
        desc = ParameterDescriptor(description=s.description, read_only=s.read_only)
        if s.choices:
            desc.additional_constraints = f"one of {list(s.choices)}"
        if s.lo is not None and s.hi is not None and not isinstance(s.default, bool):
            if isinstance(s.default, int):
                desc.integer_range = [IntegerRange(from_value=int(s.lo), to_value=int(s.hi),
                                                   step=0)]
            elif isinstance(s.default, float):
                desc.floating_point_range = [FloatingPointRange(from_value=float(s.lo),
                                                                to_value=float(s.hi), step=0.0)]
        try:
            value = node.declare_parameter(s.name, s.default, desc).value
        except (ParameterException, ParameterUninitializedException) as err:
            # out of the descriptor's range, or a value of another type: one clear line
            rng = f" in [{s.lo}, {s.hi}]" if s.lo is not None else ""
            raise ValueError(f"parameter {s.name}: {err}; expected a "
                             f"{type(s.default).__name__}{rng}") from None
        if s.choices and value not in s.choices:
            raise ValueError(f"parameter {s.name} = {value!r} is not allowed: choose one of "
                             f"{list(s.choices)}")
        if s.lo is not None and not isinstance(value, (bool, str)) and not (
                s.lo <= value <= (s.hi if s.hi is not None else float("inf"))):
            raise ValueError(f"parameter {s.name} = {value!r} is outside [{s.lo}, {s.hi}]")
        values[s.name] = value
    return values


def help_text(prog: str, summary: str, specs: list[ParamSpec]) -> str:
    """usage text listing the parameters (for `ros2 run <pkg> <node> --help`)."""
    lines = [f"usage: ros2 run {prog} [--ros-args -p NAME:=VALUE ... "
             "--params-file FILE.yaml]", "", summary, "", "parameters:"]
    for s in specs:
        rng = f" [{s.lo}, {s.hi}]" if s.lo is not None else ""
        ch = f" {{{', '.join(s.choices)}}}" if s.choices else ""
        lines.append(f"  {s.name} (default {s.default!r}{rng}{ch}): {s.description}")
    return "\n".join(lines)


def wants_help(args: list[str] | None) -> bool:
    """True if the non-ROS command-line arguments ask for --help / -h."""
    import sys

    from rclpy.utilities import remove_ros_args
    argv = remove_ros_args(args if args is not None else sys.argv)[1:]
    return "-h" in argv or "--help" in argv


def spin_node(make_node: Any, prog: str, errors: tuple[type[BaseException], ...] = (ValueError,),
              args: list[str] | None = None, threads: int = 1) -> int:
    """rclpy.init, build the node, spin until Ctrl-C / SIGTERM / shutdown, clean up; return
    the exit code (0; 2 with a one-line message on stderr for a configuration error in
    `errors`; the code of a SystemExit raised by the node, e.g. when its episode is done).
    `threads` > 1 spins a MultiThreadedExecutor (callback groups of the node run in
    parallel, e.g. a long plan beside the state handling)."""
    import signal
    import sys
    import threading

    import rclpy
    from rclpy.executors import (
        ExternalShutdownException,
        MultiThreadedExecutor,
        SingleThreadedExecutor,
    )
    # While the node is built (loading a model, scripting it, compiling Taichi) a Ctrl-C ends
    # the process at once (`_exit_interrupted`): raised as a KeyboardInterrupt inside library
    # code it was swallowed or left a half-imported module behind (exit 1 with a traceback) or
    # a hung process (tests/test_fuzz_nodes.py). Once the node is built it is raised, and the
    # normal clean-up runs.
    started = threading.Event()

    def on_sigint(signum: int, frame: Any) -> None:
        if not started.is_set():
            _exit_interrupted(prog)
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, on_sigint)
    rclpy.init(args=args)
    # The executor exists before the node is built: rclpy's signal handler only notifies the
    # executors that exist, so a Ctrl-C / SIGTERM during a long start-up (loading a model,
    # compiling TorchScript or Taichi) was lost and the node then spun on (found by
    # tests/test_fuzz_nodes.py); now spin() sees the pending signal and raises at once.
    executor = (MultiThreadedExecutor(num_threads=threads) if threads > 1
                else SingleThreadedExecutor())
    node = None
    try:
        node = make_node()
        started.set()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SystemExit as done:
        return int(done.code or 0)
    except errors as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    except Exception as err:
        # a Ctrl-C / SIGTERM that shut the context down while the node was still starting
        # (e.g. publishing its first frame): rcl raises "context is invalid" there; that is
        # the same interrupt, not a crash. Anything else is a real error and propagates.
        if rclpy.ok() or "context" not in str(err):
            raise
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _exit_interrupted(prog: str) -> None:
    """End the process now with "<prog>: interrupted" on stderr and exit code 130, without
    unwinding: for a Ctrl-C while imports or a node's start-up run, where nothing has been
    recorded yet and a KeyboardInterrupt raised inside library code can be swallowed or leave
    a module half imported."""
    import os
    import sys

    try:
        sys.stdout.flush()
        sys.stderr.write(f"{prog}: interrupted\n")
        sys.stderr.flush()
    finally:
        os._exit(130)


def quiet_interrupt(prog: str) -> Any:
    """Decorator of an executable's main: Ctrl-C at any moment (also while its imports or
    start-up run, before spin_node or the executable's own handler takes over) ends it with
    "<prog>: interrupted" on stderr and exit code 130, not a traceback.

    Until main installs its own SIGINT handler (spin_node, a recorder's stop flag), a Ctrl-C
    ends the process at once (`_exit_interrupted`); the previous handler is restored when
    main returns, so an in-process caller keeps its own."""
    import functools
    import signal
    import sys
    import threading

    def wrap(main: Any) -> Any:
        @functools.wraps(main)
        def run(*args: Any, **kwargs: Any) -> int:
            previous = None
            if threading.current_thread() is threading.main_thread():
                previous = signal.signal(signal.SIGINT,
                                         lambda signum, frame: _exit_interrupted(prog))
            try:
                return main(*args, **kwargs)
            except KeyboardInterrupt:
                print(f"{prog}: interrupted", file=sys.stderr)
                return 130
            finally:
                if previous is not None:
                    signal.signal(signal.SIGINT, previous)
        return run
    return wrap
