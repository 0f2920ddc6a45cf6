# Parameters of one simulated episode (recorded once per episode in every bag).
#
# header.stamp    : simulation time at reset (0).
# header.frame_id : "world".
std_msgs/Header header

string episode_id      # unique name of the episode within its dataset or run
string material        # "ngf" or "drucker_prager"
uint32 num_particles   # sand particles in every cloud of the episode
uint32 num_frames      # frames in the episode, including the C+1 settling frames
uint32 settle_frames   # leading uncontrolled frames (zero box acceleration)
float64 frame_dt       # [s] time between frames (1/60 by default)
float64 box_width      # [m] inner width of the box
float64 box_height     # [m] inner height of the walls
float64 frequency      # [Hz] frequency of the scripted box motion (0 if not scripted)
float64 amplitude      # [m] amplitude of the scripted box motion (0 if not scripted)
uint32 seed            # random seed of the particle sampling
string config_json     # the full simulator configuration as JSON
