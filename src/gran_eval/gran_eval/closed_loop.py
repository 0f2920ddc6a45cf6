"""`ros2 run gran_eval closed_loop`: the main job, one closed-loop episode end to end.

Starts the simulator, model, planner and recorder as separate `ros2 run` processes (no
launch files), requests a plan toward the target (action /gran/plan_to_target, cost of every
iteration shown), resets the simulator with start=true, runs the episode in lock-step while
showing progress, closes the bag and evaluates it into a report. Every process gets this
run's ROS_DOMAIN_ID and loopback-only discovery.

Faults: the children die with this process (PR_SET_PDEATHSIG, also after a SIGKILL of
closed_loop) and are stopped in reverse order on any exit (Ctrl-C and SIGTERM during the
clean-up are ignored until it is done); the plan goal is re-sent when its response is lost;
every failure ends with a one-line reason on stderr and summary.json holding it ("failure"),
never a traceback (a provisional summary.json says so if closed_loop itself is SIGKILLed).
`--inject-fault PROC:SIG:STEP` sends a signal to a child mid-episode (fault tests).

  ros2 run gran_eval closed_loop --model models/reference --target example1 --out runs/demo
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from gran_common.node_params import quiet_interrupt
from gran_common.process import die_with_parent

MODES = {"open_loop": 0, "feedback": 1, "mpc": 2}
PROCS = ("record", "sim", "model", "ddp")


def parse_fault(text: str) -> tuple[str, signal.Signals, int]:
    """"PROC:SIG:STEP" -> (proc, signal, step); raises ValueError naming what is allowed."""
    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in PROCS or parts[1] not in ("KILL", "INT", "TERM"):
        raise ValueError(f"--inject-fault {text!r}: expected PROC:SIG:STEP with PROC one of "
                         f"{list(PROCS)} and SIG one of KILL, INT, TERM")
    try:
        step = int(parts[2])
    except ValueError:
        raise ValueError(f"--inject-fault {text!r}: STEP must be an integer") from None
    return parts[0], signal.Signals[f"SIG{parts[1]}"], step


class RunFailed(RuntimeError):
    """A closed-loop run that cannot go on (the message is the reason for summary.json)."""


class Proc:
    """A `ros2 run` child process with its log file; it dies with its parent."""

    def __init__(self, name: str, cmd: list[str], log_dir: Path, env: dict[str, str]) -> None:
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "w")  # noqa: SIM115  (closed in stop())
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True, preexec_fn=die_with_parent)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGINT, timeout: float = 30.0) -> int | None:
        if self.alive():
            try:
                os.killpg(self.proc.pid, sig)
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
            except ProcessLookupError:
                pass
        if not self._log.closed:
            self._log.close()
        return self.proc.returncode


def child_env() -> dict[str, str]:
    from gran_common.dds import dds_env
    env = dds_env()  # loopback-only DDS (unless GRAN_DDS_MULTIHOST=1)
    env.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 101))
    env["PYTHONUNBUFFERED"] = "1"
    return env


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="closed_loop", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="model directory")
    p.add_argument("--target", default="example1", help="preset name or target .npz")
    p.add_argument("--mode", default="feedback", choices=sorted(MODES))
    p.add_argument("--out", required=True, help="run directory (bag/, report/, logs/)")
    p.add_argument("--n-particles", type=int, default=None,
                   help="simulator particles (default: the model's)")
    p.add_argument("--steps", type=int, default=90, help="controlled steps N")
    p.add_argument("--max-iterations", type=int, default=PLAN_ITERATIONS,
                   help="iteration cap of the first plan (default: the planner's, "
                   f"{PLAN_ITERATIONS}; gran_ddp.planner.PlannerConfig.max_iterations)")
    p.add_argument("--material", default="ngf", choices=["ngf", "dp"])
    p.add_argument("--timeout", type=float, default=900.0, help="[s] for the whole episode")
    p.add_argument("--command-timeout", type=float, default=10.0,
                   help="[s] simulator wait for a command before its safe hold (longer than "
                   "the planner's own state_timeout of 3 s)")
    p.add_argument("--start-delay", type=float, default=1.0,
                   help="[s] the simulator starts this long after its publishers have "
                   "matched every subscriber (the subscribers' side of matching may lag)")
    p.add_argument("--drain-time", type=float, default=20.0,
                   help="[s] after the last frame, wait at most this long for the recorder to "
                   "confirm the episode's last messages before it is stopped")
    p.add_argument("--no-evaluate", action="store_true")
    p.add_argument("--kill-planner-at", type=int, default=-1,
                   help="fault injection: SIGKILL the planner when this step is reached")
    p.add_argument("--inject-fault", action="append", default=[], metavar="PROC:SIG:STEP",
                   help="fault injection: send signal SIG (KILL, INT, TERM) to process PROC "
                   f"({', '.join(PROCS)}) when frame STEP is reached; repeatable")
    p.add_argument("--ddp-param", action="append", default=[], metavar="NAME:=VALUE",
                   help="extra ddp_node parameter, e.g. rti_pipeline:=true; repeatable")
    p.add_argument("--goal-attempts", type=int, default=3,
                   help="send the plan goal up to this many times when its response is lost")
    return p


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


_MATCHED = re.compile(r"record: (?:un)?matched (\S+): (\d+) publisher")


def recorded_publishers() -> dict[str, int]:
    """Publishers the recorder must have matched before an episode starts: topic -> count."""
    from gran_common import topics
    return {topics.CLOUD: 1, topics.BOX_STATE: 1, topics.SUBSPACE_STATE: 1,
            topics.SUBSPACE_PREDICTION: 1, topics.BOX_COMMAND: 2}


def recorder_ready(log_text: str, expected: dict[str, int] | None = None) -> bool:
    """True once the recorder's log (its `record: matched TOPIC: K publisher(s)` lines) shows
    at least the expected publisher count on every topic (the latest line per topic)."""
    counts: dict[str, int] = {}
    for topic, k in _MATCHED.findall(log_text):
        counts[topic] = int(k)
    want = recorded_publishers() if expected is None else expected
    return all(counts.get(t, 0) >= n for t, n in want.items())


SETTLE_FRAMES = 6  # the simulator's uncontrolled frames 0..C (C + 1, sim_node settle_frames)


def last_frame(steps: int) -> int:
    """Index of an episode's last frame: settle frames 0..C, then `steps` controlled ones."""
    return SETTLE_FRAMES - 1 + steps


# the planner's default iteration cap (a test checks it equals PlannerConfig.max_iterations;
# not imported here, which would load torch for `--help`)
PLAN_ITERATIONS = 20
_RECEIVED = re.compile(r"^record: received (\d+) messages on (\S+)$", re.M)


def expected_messages(frames: int, steps: int) -> dict[str, int]:
    """Messages one episode of `frames` frames and `steps` commands puts on each topic the
    recorder confirms (cloud, box state and subspace state per frame, one command per step)."""
    from gran_common import topics
    return {topics.CLOUD: frames, topics.BOX_STATE: frames, topics.SUBSPACE_STATE: frames,
            topics.BOX_COMMAND: steps}


def recorder_received(log_text: str, wanted: dict[str, int]) -> bool:
    """True once the recorder's log confirms (`record: received N messages on TOPIC`) at
    least the wanted count on every topic."""
    got = {t: int(n) for n, t in _RECEIVED.findall(log_text)}
    return all(got.get(t, 0) >= n for t, n in wanted.items())


@quiet_interrupt("closed_loop")
def main(argv: list[str] | None = None) -> int:
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    if (out / "bag").exists():
        print(f"closed_loop: {out / 'bag'} exists already; choose another --out",
              file=sys.stderr)
        return 2
    if args.steps < 1 or args.max_iterations < 0 or args.goal_attempts < 1:
        print(f"closed_loop: --steps ({args.steps}) and --goal-attempts "
              f"({args.goal_attempts}) must be >= 1, --max-iterations "
              f"({args.max_iterations}) >= 0", file=sys.stderr)
        return 2
    from gran_ddp.targets import TargetError, load_target
    from gran_model.model_io import ModelLoadError, read_metadata
    try:
        args.faults = [parse_fault(f) for f in args.inject_fault]
        for item in args.ddp_param:
            name, sep, value = item.partition(":=")
            if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name) or not value:
                raise ValueError(f"--ddp-param {item!r} must be NAME:=VALUE with NAME a "
                                 "ddp_node parameter (ros2 run gran_ddp ddp_node --help)")
        if args.kill_planner_at >= 0:
            args.faults.append(("ddp", signal.SIGKILL, args.kill_planner_at))
        meta = read_metadata(args.model)
        n = args.n_particles or int(meta.get("num_particles") or meta["pca"]["num_particles"])
        target = load_target(args.target)
        target.check(n)
    except (ModelLoadError, TargetError, KeyError, TypeError, ValueError) as err:
        print(f"closed_loop: {err}", file=sys.stderr)
        return 2
    logs = out / "logs"
    try:
        logs.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        print(f"closed_loop: cannot create {logs}: {err}", file=sys.stderr)
        return 2
    # from here on Ctrl-C and SIGTERM end the run through its clean-up (children stopped,
    # summary.json written); before, quiet_interrupt ends it at once (nothing started)
    signal.signal(signal.SIGINT, _raise_interrupt)
    signal.signal(signal.SIGTERM, _raise_interrupt)
    # the simulator starts from the target's initial frames: same width and seed
    width = target.box_width or 0.4
    seed = int(target.meta.get("seed", 0))
    env = child_env()
    os.environ.update({k: v for k, v in env.items()
                       if k.startswith(("ROS_", "FASTRTPS_", "FASTDDS_"))})
    t_start = time.monotonic()
    procs: dict[str, Proc] = {}

    def ros2run(name: str, *cmd: str) -> None:
        procs[name] = Proc(name, ["ros2", "run", *cmd], logs, env)

    summary: dict = {"mode": args.mode, "target": args.target, "model": args.model,
                     "domain_id": env["ROS_DOMAIN_ID"]}
    # provisional: what a SIGKILL of closed_loop itself leaves (overwritten at the end)
    (out / "summary.json").write_text(json.dumps(dict(
        summary, success=False, failure="closed_loop ended before the run finished (killed "
        "with SIGKILL?); its children were stopped with it (see logs/)"), indent=1))
    rc = 1
    try:
        expect = expected_messages(last_frame(args.steps) + 1, args.steps)
        ros2run("record", "gran_eval", "record", "--out", str(out / "bag"),
                *(f"--expect={t}={k}" for t, k in expect.items()))
        ros2run("sim", "gran_sim", "sim_node", "--ros-args", "-p", f"n_particles:={n}",
                "-p", f"box_width:={width}", "-p", f"seed:={seed}",
                "-p", f"material:={args.material}", "-p", f"controlled_steps:={args.steps}",
                "-p", "autostart:=false", "-p", f"command_timeout:={args.command_timeout}",
                # the start waits until the sim's publishers have matched every subscriber
                # (box_state: model, recorder, this driver; cloud: model, recorder): under
                # load the publisher's side lagged and frame 0 was lost (a safe command)
                "-p", "start_subscribers:=3", "-p", "start_cloud_subscribers:=2",
                "-p", f"start_delay:={args.start_delay}")
        ros2run("model", "gran_model", "model_node", "--ros-args", "-p",
                f"model_dir:={args.model}")
        ros2run("ddp", "gran_ddp", "ddp_node", "--ros-args", "-p", f"model_dir:={args.model}",
                "-p", f"mode:={args.mode}", "-p", f"horizon:={args.steps}",
                "-p", f"max_iterations:={args.max_iterations}",
                *[a for item in args.ddp_param for a in ("-p", item)])
        rc = _drive(args, procs, summary, t_start)
    except KeyboardInterrupt as why:
        summary["failure"] = f"interrupted ({why or 'SIGINT'})"
        rc = 130
    except (RunFailed, TimeoutError, OSError) as err:
        summary["failure"] = str(err)
    except Exception as err:  # noqa: BLE001 - reported in summary.json, not as a traceback
        if type(err).__name__ == "ExternalShutdownException":
            # rclpy's own SIGINT handler shut the context down while spinning (it races
            # with ours under load): the same Ctrl-C
            summary["failure"] = "interrupted (SIGINT: rclpy shutdown)"
            rc = 130
        else:
            summary["failure"] = f"{type(err).__name__}: {err}"
    finally:
        # a second Ctrl-C / SIGTERM must not cut the clean-up short (orphans, open bag)
        old = signal.signal(signal.SIGINT, signal.SIG_IGN), \
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        for name in ("ddp", "model", "sim", "record"):
            if name in procs:
                procs[name].stop()
        signal.signal(signal.SIGINT, old[0])
        signal.signal(signal.SIGTERM, old[1])
        summary["wall_time_s"] = round(time.monotonic() - t_start, 1)
        summary["exit_codes"] = {k: p.proc.returncode for k, p in procs.items()}
    if rc == 0:  # a recorder stopped during the episode leaves a bag without its end
        why = _bag_incomplete(out / "bag", summary.get("frames", 0))
        if why:
            summary["failure"], rc = why, 1
    if rc == 0 and not args.no_evaluate:
        from gran_eval.evaluate_cli import main as evaluate
        rc = evaluate([str(out / "bag"), "--target", args.target, "--model", args.model,
                       "--out", str(out / "report")])
        summary["report"] = str(out / "report")
        if rc != 0:
            summary["failure"] = f"evaluation failed (exit code {rc})"
    summary["success"] = rc == 0
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary))
    if "failure" in summary:
        print(f"closed_loop: {summary['failure']} (logs in {logs}, summary in "
              f"{out / 'summary.json'})", file=sys.stderr)
    return rc


def _drive(args, procs, summary, t_start) -> int:
    import rclpy
    from gran_msgs.action import PlanToTarget
    from gran_msgs.msg import BoxCommand, BoxState
    from gran_msgs.srv import ResetSim
    from rclpy.action import ActionClient
    from tqdm import tqdm

    from gran_common import topics
    from gran_common.conversions import qos

    # not sys.argv: rcl would read this driver's own options, e.g. `--ddp-param NAME:=V`, as
    # (deprecated) remap rules of the driver node
    rclpy.init(args=["closed_loop"])
    node = rclpy.create_node("closed_loop_driver")
    states: dict[int, BoxState] = {}
    commands: dict[int, BoxCommand] = {}
    last = last_frame(args.steps)

    def keep(table, m) -> None:  # a stray message with an absurd step cannot end the run
        if 0 <= m.step <= last:
            table[m.step] = m

    node.create_subscription(BoxState, topics.BOX_STATE, lambda m: keep(states, m),
                             qos(topics.BOX_STATE, 200))
    node.create_subscription(BoxCommand, topics.BOX_COMMAND, lambda m: keep(commands, m),
                             qos(topics.BOX_COMMAND, 200))
    deadline = t_start + args.timeout

    def spin_until(cond, what: str, limit: float | None = None,
                   tolerate: tuple[str, ...] = ()) -> None:
        """Spin until cond(); fail if a process not in `tolerate` exits (the simulator
        brakes without the model or planner, so the episode can still finish)."""
        end = min(deadline, time.monotonic() + (limit or args.timeout))
        while not cond():
            for p in procs.values():
                if not p.alive() and p.name in tolerate:
                    summary.setdefault("exited", {})[p.name] = p.proc.returncode
                elif not p.alive():
                    raise RunFailed(f"{p.name} exited (code {p.proc.returncode}) while "
                                    f"{what}; see {p.log_path}")
            if time.monotonic() > end:
                raise TimeoutError(f"timed out while {what}")
            rclpy.spin_once(node, timeout_sec=0.05)

    try:
        client = ActionClient(node, PlanToTarget, topics.PLAN_ACTION)
        reset = node.create_client(ResetSim, topics.RESET_SERVICE)
        print("waiting for the nodes (simulator, model, planner, recorder) ...", flush=True)
        spin_until(lambda: client.server_is_ready() and reset.service_is_ready(),
                   "waiting for the planner action and the simulator service", 300)
        bar = tqdm(total=args.max_iterations, desc="planning (iLQR)", unit="it")
        costs = []

        def on_feedback(fb):
            costs.append(fb.feedback.cost)
            bar.set_postfix(cost=f"{fb.feedback.cost:.4g}")
            bar.update(1)

        goal = PlanToTarget.Goal(target=args.target, mode=MODES[args.mode],
                                 horizon=args.steps, max_iterations=args.max_iterations)
        result = None
        for attempt in range(1, args.goal_attempts + 1):
            send = client.send_goal_async(goal, feedback_callback=on_feedback)
            try:
                spin_until(send.done, "sending the plan goal", 30)
            except TimeoutError:
                print(f"plan goal response lost (attempt {attempt}); sending it again",
                      flush=True)
                continue
            handle = send.result()
            if not handle.accepted:
                bar.close()
                raise RunFailed("the planner refused the goal (see logs/ddp.log)")
            res = handle.get_result_async()
            try:
                spin_until(res.done, "planning", 600)
            except TimeoutError:
                print(f"plan result lost (attempt {attempt}); sending the goal again",
                      flush=True)
                continue
            result = res.result().result
            break
        bar.close()
        if result is None:
            raise RunFailed(f"no plan after {args.goal_attempts} goal attempts")
        summary["goal_attempts"] = attempt
        if not result.success:
            raise RunFailed(f"planning failed: {result.message}")
        print(result.message, flush=True)
        summary["plan"] = {"iterations": result.plan.iterations,
                           "final_cost": result.plan.final_cost,
                           "initial_cost": result.plan.cost_per_iteration[0],
                           "termination": result.plan.termination}
        # The recorder must have matched every publisher of every volatile topic before the
        # first frame, or the first messages could be lost (DDS matching is asynchronous on
        # the two sides). /gran/box_command has two: the planner's and the simulator's echo
        # publisher (free_run); matching only one of them lost the first command under load.
        rec_log = procs["record"].log_path
        spin_until(lambda: recorder_ready(rec_log.read_text()),
                   "waiting for the recorder to match every publisher", 60)
        fut = reset.call_async(ResetSim.Request(start=True))
        spin_until(fut.done, "resetting the simulator", 60)
        if not fut.result().success:
            raise RunFailed(f"simulator reset refused: {fut.result().message}")
        summary["episode_id"] = fut.result().episode_id
        ep = tqdm(total=last, desc=f"episode ({args.mode})", unit="frame")
        while True:
            spin_until(lambda: bool(states) and max(states) > ep.n, "running the episode",
                       tolerate=("ddp", "model"))
            ep.update(max(states) - ep.n)
            for fault in [f for f in args.faults if max(states) >= f[2]]:
                name, sig, _ = fault
                args.faults.remove(fault)
                procs[name].proc.send_signal(sig)
                summary.setdefault("faults", []).append(
                    {"process": name, "signal": sig.name, "frame": max(states)})
                if name == "ddp" and sig == signal.SIGKILL:
                    summary["planner_killed_at"] = max(states)
            if max(states) >= last:
                break
        ep.close()
        # stop the recorder only once it confirms the episode's last messages (its
        # "received N messages on TOPIC" lines); a fixed pause lost the last cloud under load.
        # Topics of a dead model / planner are not awaited (fault runs).
        wanted = expected_messages(last + 1, args.steps)
        if not procs["model"].alive():
            wanted.pop(topics.SUBSPACE_STATE)
        if not procs["ddp"].alive():
            wanted.pop(topics.BOX_COMMAND)
        rec_log = procs["record"].log_path
        try:
            spin_until(lambda: recorder_received(rec_log.read_text(), wanted),
                       "waiting for the recorder to confirm the last messages",
                       args.drain_time, tolerate=("ddp", "model"))
        except TimeoutError:  # what is missing is reported by the bag check
            summary["recorder_unconfirmed"] = sorted(
                t for t in wanted if not recorder_received(rec_log.read_text(), {t: wanted[t]}))
        for name in ("record", "sim"):
            if not procs[name].alive():
                raise RunFailed(f"{name} exited (code {procs[name].proc.returncode}) during "
                                f"the episode; see {procs[name].log_path}")
        safe = sum(1 for c in commands.values() if c.mode == BoxCommand.MODE_SAFE)
        summary.update(frames=len(states), commands=len(commands), safe_commands=safe)
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def _bag_incomplete(bag: Path, frames: int) -> str:
    """'' if the bag holds a box state of every one of the episode's `frames`, else why."""
    from gran_common import topics
    from gran_common.bagio import BagError, is_complete
    try:
        from rosbags.rosbag2 import Reader
        if not is_complete(bag):
            return f"the bag {bag} was not closed (the recorder was killed?)"
        with Reader(bag) as reader:
            n = sum(c.msgcount for c in reader.connections if c.topic == topics.BOX_STATE)
    except (BagError, OSError, ValueError) as err:
        return f"the bag {bag} cannot be read: {err}"
    except Exception as err:  # noqa: BLE001 - rosbags raises its own types
        return f"the bag {bag} cannot be read: {type(err).__name__}: {err}"
    if n < frames:
        return (f"the bag holds {n} of the episode's {frames} frames (the recorder stopped "
                "during the episode?)")
    return ""


if __name__ == "__main__":
    sys.exit(main())
