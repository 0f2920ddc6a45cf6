# A set of coordinate frame transforms (the tf2 /tf topic). Same definition (and so the same
# type hash) as tf2_msgs/msg/TFMessage of ROS 2 Jazzy, so viewers (Foxglove, RViz) take it.
geometry_msgs/TransformStamped[] transforms
