# Horizontal box acceleration command for one frame (held constant over the frame).
#
# Gain sign convention (see Plan.msg): accel_x = feedforward + feedback with
#   feedforward = u_bar_k                        (nominal control of the plan)
#   feedback    = K_k (X_k - X_bar_k)           (X_k measured stacked state, X_bar_k nominal)
# then clipped to the planner's bounds; `clipped` says whether clipping changed it. The box
# guard (gran_ddp.box_guard) may then move accel_x to keep the final box speed and the
# workspace reachable: then clipped is true and accel_x differs from the clipped sum.
#
# header.stamp    : simulation time of frame `step` (the state the command was computed from).
# header.frame_id : "world".
std_msgs/Header header

uint32 step            # frame index k: applied while the simulator advances frame k -> k+1

float64 accel_x        # [m/s^2] commanded world-frame x acceleration of the box (after clipping)
float64 feedforward    # [m/s^2] feed-forward part u_bar_k
float64 feedback       # [m/s^2] feedback part K_k (X_k - X_bar_k), before clipping
bool clipped           # true if accel_x differs from feedforward + feedback because of bounds

uint8 MODE_OPEN_LOOP=0 # plan replayed without feedback (the paper's validation)
uint8 MODE_FEEDBACK=1  # u = u_bar + K (X - X_bar)
uint8 MODE_MPC=2       # feedback on a plan that is re-optimised every few steps
uint8 MODE_SAFE=3      # safe hold issued because a state was missing or late
uint8 MODE_SCRIPTED=4  # a given acceleration sequence (dataset generation, free-running sim)
uint8 mode

# Nominal stacked state X_bar_k the feedback was computed against (empty if none).
# Layout: C+1 blocks, oldest first (frames k-C .. k); block j = [x_0, y_0, x_1, y_1, ...,
# x_{n_modes-1}, y_{n_modes-1}, box_x, box_y] in metres: the reduced-particle coordinates
# (row-major [n_modes, 2], box frame, as in SubspaceState.coords) followed by the box
# bottom centre in the world frame. Length (C+1) * (2 * n_modes + 2).
float64[] nominal_state
