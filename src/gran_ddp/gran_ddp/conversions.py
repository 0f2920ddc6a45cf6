"""Plans and commands <-> gran_msgs (the only gran_ddp module that builds messages)."""
from __future__ import annotations

from typing import Any

import numpy as np

from gran_common import topics
from gran_common.conversions import header
from gran_common.timing import step_to_ns

MODE_CODES = {"open_loop": 0, "feedback": 1, "mpc": 2, "safe": 3}


def plan_msg(result: Any, layout: Any, start_step: int, target_name: str, model_id: str,
             u_max: float, stamp_ns: int) -> Any:
    """gran_msgs/Plan of an ILQRResult (row-major arrays, sign convention in Plan.msg)."""
    from gran_msgs.msg import Plan
    return Plan(
        header=header(stamp_ns, topics.FRAME_BOX), horizon=int(result.horizon),
        state_dim=int(layout.n), control_dim=1, start_step=int(start_step),
        num_modes=int(layout.num_modes), history=int(layout.history),
        nominal_controls=np.ascontiguousarray(result.U, dtype=np.float64).reshape(-1),
        nominal_states=np.ascontiguousarray(result.X, dtype=np.float64).reshape(-1),
        feedforward=np.ascontiguousarray(result.k, dtype=np.float64).reshape(-1),
        gains=np.ascontiguousarray(result.K, dtype=np.float64).reshape(-1),
        control_min=-float(u_max), control_max=float(u_max), final_cost=float(result.cost),
        iterations=int(result.iterations),
        cost_per_iteration=np.asarray(result.cost_history, dtype=np.float64),
        converged=bool(result.converged), termination=str(result.termination),
        target_name=target_name, model_id=model_id)


def command_msg(cmd: Any, mode: str, frame_dt: float, nominal_state: np.ndarray | None) -> Any:
    """gran_msgs/BoxCommand of an execution Command (mode "safe" if the command is safe)."""
    from gran_msgs.msg import BoxCommand
    code = MODE_CODES["safe"] if cmd.source == "safe" else MODE_CODES[mode]
    return BoxCommand(
        header=header(step_to_ns(cmd.step, frame_dt), topics.FRAME_WORLD), step=int(cmd.step),
        accel_x=float(cmd.u[0]), feedforward=float(cmd.feedforward[0]),
        feedback=float(cmd.feedback[0]), clipped=bool(cmd.clipped), mode=code,
        nominal_state=np.asarray([] if nominal_state is None else nominal_state,
                                 dtype=np.float64))
