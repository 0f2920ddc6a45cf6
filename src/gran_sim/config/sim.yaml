# Defaults of `ros2 run gran_sim sim_node` (pass with --ros-args --params-file).
sim_node:
  ros__parameters:
    material: ngf              # ngf (paper) | dp (Drucker-Prager)
    n_particles: 1000          # sand particles
    box_width: 0.40            # [m] inner box width
    seed: 0                    # particle sampling seed
    arch: cpu                  # taichi backend; cuda only when asked for
    mode: lockstep             # lockstep | free_run
    command_timeout: 2.0       # [s] then the safe (braking) command is held
    max_accel: 20.0            # [m/s^2] larger |a| is rejected
    brake_time: 0.25           # [s] safe command a = -v / brake_time
    settle_frames: 6           # C+1 uncontrolled frames
    controlled_steps: 90       # N
    autostart: true            # false: idle until /gran/sim/reset with start=true
    start_subscribers: 0       # a start waits for this many /gran/box_state subscribers
    start_cloud_subscribers: 0 # and for this many /gran/cloud subscribers
    start_delay: 0.5           # [s] and then this long (the subscribers' side of matching)
    accel_file: ""             # free_run: accelerations (.npy/.csv/.json or a bag)
    free_run_rate: 60.0        # free_run: frames per second, 0 = as fast as possible
    exit_on_done: false        # shut down after the last frame
    config_json: ""            # JSON overrides of the SimConfig
    episode_id: ""             # default: sim-<seed>-<unix time>
