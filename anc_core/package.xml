<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>anc_core</name>
  <version>0.1.0</version>
  <description>Neural path-decoupling ANC core: plant, controllers (DecNet-LMS, FxLMS baselines), metrics, experiments. No ROS imports.</description>
  <maintainer email="anc@example.org">DecNet-LMS ANC team</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
