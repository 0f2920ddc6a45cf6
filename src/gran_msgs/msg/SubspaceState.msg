# A particle cloud projected into the PCA subspace ("reduced particles"), or the learned
# model's prediction of it.
#
# Projection (one row of x and one row of y per frame, as in the paper):
#   z_x = (q_x - mu) W,  z_y = (q_y - mu) W      with q_x, q_y of shape [n_particles]
#   (box frame, metres), mu of shape [n_particles], W of shape [n_particles, n_modes].
#
# header.stamp    : simulation time of frame `step`.
# header.frame_id : "box" (reduced-particle coordinates live in the box frame).
std_msgs/Header header

uint32 step            # frame index k this state describes
bool predicted         # false: projection of the simulator cloud of frame k;
                       # true: model prediction of frame k made from frames k-C-1..k-1
                       #       and the command of step k-1
uint32 num_modes       # n_modes, number of PCA modes (reduced particles)

# Reduced-particle coordinates [m], row-major [n_modes, 2]: x_0, y_0, x_1, y_1, ...
float64[] coords

# Box coordinate of frame k, the stacked-state box entry (gran_model.stacked_state):
# p = b + (frame_dt / 2) v with b, v the world-frame position [m] and velocity [m/s] of the
# box bottom centre (BoxState x, vx); p = b for a box at rest.
float64 box_x          # [m] p_x at frame k
float64 box_y          # [m] p_y at frame k

# [m] root-mean-square distance between the cloud and its reconstruction
# z W^T + mu (per particle Euclidean distance); NaN for predictions.
float64 reconstruction_rmse
uint32 num_particles   # n_particles of the full cloud behind the projection
string model_id        # identifier (hash) of the PCA / model that produced this state
