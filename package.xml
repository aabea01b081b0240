<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>uwb_relpose</name>
  <version>0.2.0</version>
  <description>
    Relative 6-DOF pose of two robots from UWB tag-anchor ranges, without GNSS or fixed anchors:
    nonlinear least squares (Levenberg-Marquardt on SE(3)) with the Cramer-Rao lower bound as
    covariance, a range simulator, and a deployment planner for anchor and tag layouts.
    Follows X. Li, S. Zheng, P. Zheng, H. Zhang, Z. Li and X. Zou, "Analysis on Multi-robot
    Relative 6-DOF Pose Estimation Error Based on UWB Range" (see CITATION.cff).
  </description>
  <maintainer email="maintainers@uwb-relpose.org">uwb_relpose maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
