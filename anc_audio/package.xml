<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>anc_audio</name>
  <version>0.1.0</version>
  <description>JACK audio node: runs the ANC control loop in the JACK process cycle and publishes telemetry; a virtual cabin JACK client for tests and demos.</description>
  <maintainer email="anc@example.org">DecNet-LMS ANC team</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>anc_core</exec_depend>
  <exec_depend>anc_bringup</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>jackd2</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
