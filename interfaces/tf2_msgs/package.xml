<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.4</version>
  <description>
    The TFMessage of ROS 2 Jazzy's tf2_msgs (geometry_msgs/TransformStamped[] transforms), kept in
    surfemb-ros and built into its virtual environment when no tf2_msgs package is installed, so
    the node can publish object frames on /tf. Only TFMessage: the services and actions of the
    full package are not needed here.
  </description>
  <maintainer email="surfemb-ros@users.noreply.github.com">surfemb-ros developers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
