<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>visdyn_view</name>
  <version>0.1.0</version>
  <description>visdyn's live view: view_node serves the graph to Foxglove (WebSocket, loopback by default); bag_view serves or converts a recorded bag.</description>
  <maintainer email="visdyn-dev@example.com">visdyn developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>visdyn_msgs</exec_depend>

  <export>
    <build_type>ament_cargo</build_type>
  </export>
</package>
