<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>visdyn_bringup</name>
  <version>0.1.0</version>
  <description>Launch files of visdyn: the simulator bridge and the Rust nodes as one graph.</description>
  <maintainer email="visdyn-dev@example.com">visdyn developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>visdyn_msgs</exec_depend>
  <exec_depend>visdyn_bridge</exec_depend>
  <exec_depend>visdyn_nodes</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
