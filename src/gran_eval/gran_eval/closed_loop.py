"""`ros2 run gran_eval closed_loop`: the main job, one closed-loop episode end to end.

Starts the simulator, model, planner and recorder as separate `ros2 run` processes (no
launch files), requests a plan toward the target (action /gran/plan_to_target, cost of every
iteration shown), resets the simulator with start=true, runs the episode in lock-step while
showing progress, closes the bag and evaluates it into a report. Every process gets this
run's ROS_DOMAIN_ID and loopback-only discovery.

  ros2 run gran_eval closed_loop --model models/reference --target example1 --out runs/demo
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

MODES = {"open_loop": 0, "feedback": 1, "mpc": 2}


class Proc:
    """A `ros2 run` child process with its log file."""

    def __init__(self, name: str, cmd: list[str], log_dir: Path, env: dict[str, str]) -> None:
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "w")  # noqa: SIM115  (closed in stop())
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGINT, timeout: float = 30.0) -> int | None:
        if self.alive():
            os.killpg(self.proc.pid, sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        self._log.close()
        return self.proc.returncode


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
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
    p.add_argument("--max-iterations", type=int, default=10)
    p.add_argument("--material", default="ngf", choices=["ngf", "dp"])
    p.add_argument("--timeout", type=float, default=900.0, help="[s] for the whole episode")
    p.add_argument("--command-timeout", type=float, default=10.0,
                   help="[s] simulator wait for a command before its safe hold (longer than "
                   "the planner's own state_timeout of 3 s)")
    p.add_argument("--no-evaluate", action="store_true")
    p.add_argument("--kill-planner-at", type=int, default=-1,
                   help="fault injection: SIGKILL the planner when this step is reached")
    return p


def main(argv: list[str] | None = None) -> int:
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    if (out / "bag").exists():
        print(f"closed_loop: {out / 'bag'} exists already; choose another --out",
              file=sys.stderr)
        return 2
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    from gran_model.model_io import read_metadata
    meta = read_metadata(args.model)
    n = args.n_particles or int(meta.get("num_particles") or meta["pca"]["num_particles"])
    from gran_ddp.targets import TargetError, load_target
    try:
        target = load_target(args.target)
        target.check(n)
    except TargetError as err:
        print(f"closed_loop: {err}", file=sys.stderr)
        return 2
    # the simulator starts from the target's initial frames: same width and seed
    width = target.box_width or 0.4
    seed = int(target.meta.get("seed", 0))
    env = child_env()
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
    t_start = time.monotonic()
    procs: dict[str, Proc] = {}

    def ros2run(name: str, *cmd: str) -> None:
        procs[name] = Proc(name, ["ros2", "run", *cmd], logs, env)

    ros2run("record", "gran_eval", "record", "--out", str(out / "bag"))
    ros2run("sim", "gran_sim", "sim_node", "--ros-args", "-p", f"n_particles:={n}",
            "-p", f"box_width:={width}", "-p", f"seed:={seed}",
            "-p", f"material:={args.material}", "-p", f"controlled_steps:={args.steps}",
            "-p", "autostart:=false", "-p", f"command_timeout:={args.command_timeout}")
    ros2run("model", "gran_model", "model_node", "--ros-args", "-p",
            f"model_dir:={args.model}")
    ros2run("ddp", "gran_ddp", "ddp_node", "--ros-args", "-p", f"model_dir:={args.model}",
            "-p", f"mode:={args.mode}", "-p", f"horizon:={args.steps}",
            "-p", f"max_iterations:={args.max_iterations}")
    summary: dict = {"mode": args.mode, "target": args.target, "model": args.model,
                     "domain_id": env["ROS_DOMAIN_ID"]}
    rc = 1
    try:
        rc = _drive(args, procs, summary, t_start)
    finally:
        for name in ("ddp", "model", "sim", "record"):
            if name in procs:
                procs[name].stop()
        summary["wall_time_s"] = round(time.monotonic() - t_start, 1)
    if rc == 0 and not args.no_evaluate:
        from gran_eval.evaluate_cli import main as evaluate
        rc = evaluate([str(out / "bag"), "--target", args.target, "--model", args.model,
                       "--out", str(out / "report")])
        summary["report"] = str(out / "report")
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary))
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

    rclpy.init()
    node = rclpy.create_node("closed_loop_driver")
    states: dict[int, BoxState] = {}
    commands: dict[int, BoxCommand] = {}
    node.create_subscription(BoxState, topics.BOX_STATE, lambda m: states.__setitem__(m.step, m),
                             qos(topics.BOX_STATE, 200))
    node.create_subscription(BoxCommand, topics.BOX_COMMAND,
                             lambda m: commands.__setitem__(m.step, m),
                             qos(topics.BOX_COMMAND, 200))
    deadline = t_start + args.timeout

    def spin_until(cond, what: str, limit: float | None = None) -> None:
        end = min(deadline, time.monotonic() + (limit or args.timeout))
        while not cond():
            for p in procs.values():
                if not p.alive() and p.name != "ddp":
                    raise RuntimeError(f"{p.name} exited (code {p.proc.returncode}) while "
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
        send = client.send_goal_async(goal, feedback_callback=on_feedback)
        spin_until(send.done, "sending the plan goal", 60)
        handle = send.result()
        if not handle.accepted:
            bar.close()
            raise RuntimeError("the planner refused the goal (see logs/ddp.log)")
        res = handle.get_result_async()
        spin_until(res.done, "planning", 600)
        bar.close()
        result = res.result().result
        if not result.success:
            raise RuntimeError(f"planning failed: {result.message}")
        print(result.message, flush=True)
        summary["plan"] = {"iterations": result.plan.iterations,
                           "final_cost": result.plan.final_cost,
                           "initial_cost": result.plan.cost_per_iteration[0],
                           "termination": result.plan.termination}
        # The recorder must have matched every volatile topic before the first frame, or the
        # first messages could be lost (DDS matching is asynchronous on the two sides).
        volatile = (topics.CLOUD, topics.BOX_STATE, topics.SUBSPACE_STATE,
                    topics.SUBSPACE_PREDICTION, topics.BOX_COMMAND)
        rec_log = procs["record"].log_path
        spin_until(lambda: all(f"matched {t}" in rec_log.read_text() for t in volatile),
                   "waiting for the recorder to match every topic", 60)
        fut = reset.call_async(ResetSim.Request(start=True))
        spin_until(fut.done, "resetting the simulator", 60)
        if not fut.result().success:
            raise RuntimeError(f"simulator reset refused: {fut.result().message}")
        summary["episode_id"] = fut.result().episode_id
        last = 5 + args.steps  # settle_frames - 1 + N
        ep = tqdm(total=last, desc=f"episode ({args.mode})", unit="frame")
        killed = False
        while True:
            spin_until(lambda: bool(states) and max(states) > ep.n, "running the episode")
            ep.update(max(states) - ep.n)
            if (args.kill_planner_at >= 0 and not killed and max(states) >= args.kill_planner_at):
                procs["ddp"].proc.send_signal(signal.SIGKILL)
                killed = True
                summary["planner_killed_at"] = max(states)
            if max(states) >= last:
                break
        ep.close()
        _pause(node, 1.0)  # let the last messages reach the recorder
        safe = sum(1 for c in commands.values() if c.mode == BoxCommand.MODE_SAFE)
        summary.update(frames=len(states), commands=len(commands), safe_commands=safe)
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def _pause(node, seconds: float) -> None:
    import rclpy
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)


if __name__ == "__main__":
    sys.exit(main())
