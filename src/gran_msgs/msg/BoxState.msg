# State of the rigid open-top box at one simulator frame.
#
# header.stamp    : simulation time of the frame, t = step * frame_dt (the /clock time).
# header.frame_id : "world". The box only translates, so the box frame ("box") has the
#                   same axes as "world" and its origin at the bottom centre of the box.
std_msgs/Header header

uint32 step            # frame index k within the episode (0 = first frame after reset)

float64 x              # [m] world-frame x of the bottom centre of the box
float64 y              # [m] world-frame y of the bottom centre of the box (constant)
float64 vx             # [m/s] world-frame x velocity of the box
float64 vy             # [m/s] world-frame y velocity (always 0: the box moves horizontally)
float64 ax             # [m/s^2] x acceleration applied over the frame that ends at this one
                       #         (held constant over that frame; 0 for step 0)
float64 ay             # [m/s^2] y acceleration (always 0)

float64 width          # [m] inner width of the box
float64 height         # [m] inner height of the walls
