# tf2_msgs/TFMessage only: ROS 2 Jazzy's tf2_msgs is not published as a PyPI wheel, so the
# project builds the one message it publishes (/tf) with the identical definition. Where a
# system ROS 2 provides tf2_msgs (docker/, ros:jazzy), this package is skipped (setup.sh).
cmake_minimum_required(VERSION 3.8)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
