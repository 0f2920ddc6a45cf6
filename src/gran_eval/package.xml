<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>gran_eval</name>
  <version>0.1.0</version>
  <description>Recording, replay and evaluation (RMSE, Chamfer, EMD, report) of granular-control runs, and the closed-loop demo.</description>
  <maintainer email="maintainers@granular-control.org">Granular Control Maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>gran_msgs</exec_depend>
  <exec_depend>gran_common</exec_depend>
  <!-- gran_model.pca and gran_model.stacked_state only: numpy modules, no torch import -->
  <exec_depend>gran_model</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
