<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>sls_graph</name>
  <version>0.1.0</version>
  <description>The SLS loop's graph contract: topics, message types and QoS, parameter helpers, stamp and tick rules, image conversion, camera and print-job geometry, and the /sls/uq/* wire format.</description>
  <maintainer email="maintainers@sls-uq.example.org">SLS-UQ maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
