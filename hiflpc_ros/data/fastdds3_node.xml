<?xml version="1.0" encoding="UTF-8" ?>
<!-- The Fast DDS profile of every hiflpc node but the recorder (hiflpc_ros.nodes.dds_profile),
     Fast DDS 3 (ROS 2 Kilted): the element is heartbeat_period. Its reliable writers send their periodic heartbeat every 0.1 s
     (Fast DDS' default: 3 s), so that a reader that missed a writer's last samples before it
     paused (a fast plant held by its recorder) has them repaired within about that, not after
     up to 3 s, longer than the lockstep's timeouts. Everything else is rmw_fastrtps' own choice
     (RMW_FASTRTPS_USE_QOS_FROM_XML is not set). Used only when the user names no Fast DDS
     profile of their own. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_writer profile_name="hiflpc_node_writer" is_default_profile="true">
      <times>
        <heartbeat_period><sec>0</sec><nanosec>100000000</nanosec></heartbeat_period>
      </times>
    </data_writer>
  </profiles>
</dds>
