# The message part of ROS 2's tf2_msgs (geometry2, Apache-2.0), with the upstream
# definitions, for a venv of ROS 2 wheels that has no tf2_msgs wheel: knee-contact replay
# publishes a bag's /tf with it. Its service and action (FrameGraph, LookupTransform) are
# left out; the messages' type hashes are those of upstream tf2_msgs.
cmake_minimum_required(VERSION 3.19)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TF2Error.msg"
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
