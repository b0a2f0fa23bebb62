<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hiflpc_ros</name>
  <version>0.1.0</version>
  <description>
    ROS 2 emulator of the propane high-inertance free-liquid-piston compressor
    (HIFLPC, Willhite 2010, Vanderbilt): a plant node publishing pressures
    at 10 kHz, a controller mirroring the Real-Time Workshop diagram,
    rosbag recording and sim-to-real gap diagnosis.
  </description>
  <maintainer email="hiflpc-maintainers@example.com">HIFLPC maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
