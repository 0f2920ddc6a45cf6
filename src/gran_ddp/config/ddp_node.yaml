# Defaults of `ros2 run gran_ddp ddp_node` (pass with --ros-args --params-file).
ddp_node:
  ros__parameters:
    model_dir: ""          # required, e.g. models/reference
    device: cpu
    mode: feedback         # open_loop | feedback | mpc
    horizon: 90            # N
    max_iterations: 20     # iLQR cap of a full plan (over all AL outer iterations)
    mpc_iterations: 5      # iLQR cap of one MPC re-plan
    plan_starts: 0         # library starts besides the zero command (gran_ddp.plan_starts)
    mpc_plan_starts: 3     # the same for the mpc mode's first plan (tuning targets)
    replan_interval: 1     # MPC: a real-time iteration every this many steps
    rti_iterations: 1      # MPC: Gauss-Newton iterations per tick
    rti_resolve_every: 0   # MPC: weigh a warm-started solve every this many steps (0: never)
    u_max: 8.0             # [m/s^2] control bound
    control_weight: 0.03   # [s^4/m^2] R of open_loop and feedback plans
    mpc_control_weight: 0.03  # [s^4/m^2] R of mpc plans and re-plans (tuning targets)
    feedback_gain: 1.0     # scale of K (X - X_bar) in feedback and mpc (0: open loop)
    max_feedback: 2.0      # [m/s^2] bound on |K (X - X_bar)| in feedback mode (0: none)
    state_timeout: 3.0     # [s] then the safe command is sent
    max_step_jump: 120     # states further past the newest one are dropped (0: new episode)
    brake_time: 0.25       # [s] safe command a = -v / brake_time
    publish_replans_every: 1  # MPC: every re-plan on /gran/plan (0: only the first plan)
    box_guard: true        # keep |v_N| and the workspace satisfiable (exact box kinematics)
    rti_pipeline: true     # MPC: prepare each tick after the previous command, beside the plant
    mpc_guarded_rollouts: false  # MPC: ticks' rollouts clipped by the guard's terminal speed
    mpc_open_loop_shift: true    # MPC: ticks also try the shifted plan open loop
    target: ""             # plan at start-up toward this target ('' : wait for a goal)
