# A DDP / iLQR plan over a horizon of N steps for a state of dimension n and a control of
# dimension m.
#
# Sign convention (fixed, and the one the planner node applies):
#     u_k = u_bar_k + K_k (X_k - X_bar_k)
# where u_bar are `nominal_controls` (the feed-forward terms of the last iteration are
# already folded into them), X_bar are `nominal_states`, X_k is the measured state and K_k
# is the [m, n] gain matrix with K_k = -Quu^-1 Qux (Quu regularised). Note that the paper
# writes the feedback term as K [p* - W^T (q - mu)], i.e. with the opposite sign; this
# message follows the derivation, not that formula.
#
# header.stamp    : time the plan was computed (wall or sim time of the planner node).
# header.frame_id : "box" (states hold subspace coordinates in the box frame and the box
#                   position in the world frame, see BoxCommand.nominal_state).
std_msgs/Header header

uint32 horizon         # N, number of control steps
uint32 state_dim       # n
uint32 control_dim     # m
uint32 start_step      # simulator frame index of X_bar_0 (the plan's first state)
uint32 num_modes       # n_modes of the subspace the states are expressed in
uint32 history         # C: the stacked state holds C+1 frames

float64[] nominal_controls   # [m/s^2] u_bar, row-major [N, m]
float64[] nominal_states     # X_bar, row-major [N+1, n]
float64[] feedforward        # [m/s^2] k of the last backward pass, row-major [N, m]
float64[] gains              # K, row-major [N, m, n] (K_k is m x n, row-major)

float64 control_min          # [m/s^2] lower control bound used (-inf if none)
float64 control_max          # [m/s^2] upper control bound used (+inf if none)

float64 final_cost           # total cost J of the nominal trajectory (dimensionless)
uint32 iterations            # number of iLQR iterations performed
float64[] cost_per_iteration # J after each iteration; element 0 is the initial rollout
bool converged               # true if a convergence criterion (not the iteration cap) stopped it
string termination           # which criterion stopped the solver
string target_name           # target preset name or file the plan drives toward
string model_id              # identifier (hash) of the learned model planned through
