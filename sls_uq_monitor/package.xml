<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>sls_uq_monitor</name>
  <version>0.1.0</version>
  <description>Distribution-propagation core, online uncertainty monitor, MCAP recorder, bag replay, offline Monte Carlo comparison and the sls-uq command line.</description>
  <maintainer email="maintainers@sls-uq.example.org">SLS-UQ maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>sls_graph</exec_depend>
  <exec_depend>sls_thermal_plant</exec_depend>
  <exec_depend>sls_pid_controller</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
