<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>kc_ros</name>
  <version>0.1.0</version>
  <description>
    Kinematically consistent motion-capture kinematics: causal Newmark
    smoothing-differentiation and projection of positions, velocities and
    accelerations onto a multibody model's constraint manifolds.
  </description>
  <maintainer email="kc_ros@example.org">kc_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Each key below is a ROS package of Jazzy or a key of rosdistro's rosdep/python.yaml,
       except python3-mcap-pip and python3-ezc3d-pip, defined in rosdep/kc_ros.yaml
       (README, Install with rosdep). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2launch</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-threadpoolctl-pip</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-mcap-pip</exec_depend>
  <test_depend>python3-ezc3d-pip</test_depend>

  <!-- The tests run with pytest and check the style with flake8 (test/test_lint.py);
       ament_flake8, ament_pep257 and ament_copyright are not used. -->
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-flake8</test_depend>
  <test_depend>mcap-ros2-support</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
