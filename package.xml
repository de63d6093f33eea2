<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ulel</name>
  <version>0.1.0</version>
  <description>Adaptive super-twisting sliding-mode control (PSO-tuned gains, Tiaiba, Daachi and Madani, Robotica 2024) of the 2-DOF ULEL upper-limb rehabilitation exoskeleton, as a ROS 2 node graph with plant simulator, controller, PSO gain server, reference generator and session recorder.</description>
  <maintainer email="maintainers@users.noreply.ulel.example">ULEL maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
