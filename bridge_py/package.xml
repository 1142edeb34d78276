<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>visdyn_bridge</name>
  <version>0.1.0</version>
  <description>visdyn's simulator bridge (PyBullet world as ROS 2 topics), its message types for Cyclone DDS, and the launcher.</description>
  <maintainer email="visdyn-dev@example.com">visdyn developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>visdyn_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
