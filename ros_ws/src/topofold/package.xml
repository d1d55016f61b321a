<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>topofold</name>
  <version>0.1.0</version>
  <description>TopoFold tools: the topofold command (launch, topic, bag) and demo nodes</description>
  <maintainer email="team@topofold.dev">TopoFold team</maintainer>
  <license>Apache-2.0</license>
    <exec_depend>rclpy</exec_depend>
    <exec_depend>std_msgs</exec_depend>
    <exec_depend>sensor_msgs</exec_depend>
    <exec_depend>msgs_json</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
