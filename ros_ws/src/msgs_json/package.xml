<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>msgs_json</name>
  <version>0.1.0</version>
  <description>TopoFold message contracts: JSON Schemas, dataclasses and a validating codec</description>
  <maintainer email="team@topofold.dev">TopoFold team</maintainer>
  <license>Apache-2.0</license>
    <exec_depend>python3-jsonschema</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
