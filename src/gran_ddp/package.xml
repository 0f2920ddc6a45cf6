<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>gran_ddp</name>
  <version>0.1.0</version>
  <description>DDP / iLQR on the learned subspace dynamics: solver, granular system, targets, offline planner and planner node.</description>
  <maintainer email="maintainers@granular-control.org">Granular Control Maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>gran_msgs</exec_depend>
  <exec_depend>gran_common</exec_depend>
  <exec_depend>gran_model</exec_depend>
  <exec_depend>gran_sim</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-torch</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
