cmake_minimum_required(VERSION 3.8)
project(gran_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(action_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/BoxState.msg"
  "msg/BoxCommand.msg"
  "msg/SubspaceState.msg"
  "msg/Plan.msg"
  "msg/EpisodeInfo.msg"
  "srv/ResetSim.srv"
  "action/PlanToTarget.action"
  DEPENDENCIES std_msgs builtin_interfaces action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
