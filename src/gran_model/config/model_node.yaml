# Defaults of `ros2 run gran_model model_node` (pass with --ros-args --params-file).
model_node:
  ros__parameters:
    model_dir: ""            # required: a model directory (e.g. models/reference)
    device: cpu              # cuda only when asked for
    frame_id: box            # clouds in another frame are dropped
    use_walls_topic: true    # box particles from /gran/walls of the running episode
