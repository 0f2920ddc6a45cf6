"""Replay every box-guard action of a suite through another BoxGuard implementation.

  python scripts/guard_replay.py --suite runs/reproduce/suite --old OLD_box_guard.py

For each run, the guarded steps logged by ddp_node ("step N: box guard (...): A -> B") are
re-applied from the bag's box states (b = (p_k + p_{k-1}) / 2, v = (p_k - p_{k-1}) / T on the
box coordinates of gran_model.stacked_state.box_coordinate, as gran_ddp.controller does,
and the guard limits of the planner defaults) by the guard of this tree and
by the one in OLD; runs where the two give different commands are printed. A run with no
differing guarded step gets the same commands from both guards (an unguarded command is
admissible for both: the margined workspace is tried first in each).
"""
from __future__ import annotations

import argparse
import glob
import importlib.util
import os
import re
import sys

PAT = re.compile(r"step (\d+): box guard \((\w+)\): (-?[\d.]+) -> (-?[\d.]+)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", required=True)
    p.add_argument("--old", required=True, help="path of the other box_guard.py")
    p.add_argument("--last-step", type=int, default=94)
    a = p.parse_args()
    from gran_common import topics
    from gran_common.bagio import read_messages
    from gran_ddp.box_guard import BoxGuard
    from gran_ddp.planner import PlannerConfig
    from gran_model.stacked_state import box_coordinate

    spec = importlib.util.spec_from_file_location("old_guard", a.old)
    old_mod = importlib.util.module_from_spec(spec)
    sys.modules["old_guard"] = old_mod  # dataclasses look their module up
    spec.loader.exec_module(old_mod)
    T = 1 / 60  # the suite's frame time (gran_sim SolverConfig.frame_dt)
    cfg = PlannerConfig()  # the guard limits ddp_node builds from the planner defaults
    kw = dict(T=T, u_max=cfg.u_max, x_min=cfg.weights.workspace_min_x,
              x_max=cfg.weights.workspace_max_x, terminal_speed=cfg.terminal_speed)
    new, old = BoxGuard(**kw), old_mod.BoxGuard(**kw)
    n, differ = 0, {}
    for d in sorted(glob.glob(os.path.join(a.suite, "runs", "*"))):
        st = {}
        for topic, _, _, msg in read_messages(os.path.join(d, "bag")):
            if topic == topics.BOX_STATE:
                st[msg.step] = (msg.x, msg.vx)
        with open(os.path.join(d, "logs", "ddp.log")) as fh:
            for line in fh:
                m = PAT.search(line)
                if not m:
                    continue
                s, u = int(m.group(1)), float(m.group(3))
                p1, p0 = (float(box_coordinate([st[j][0], 0.0], [st[j][1], 0.0], T)[0])
                          for j in (s, s - 1))
                b, v, rem = 0.5 * (p1 + p0), (p1 - p0) / T, a.last_step - s + 1
                n += 1
                if abs(old.apply(u, b, v, rem).a - new.apply(u, b, v, rem).a) > 1e-12:
                    differ.setdefault(os.path.basename(d), []).append(s)
    print(f"{n} guarded steps; runs whose guarded commands differ: {differ or 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
