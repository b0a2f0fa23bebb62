<?xml version="1.0" encoding="UTF-8" ?>
<!-- The recorder's Fast DDS profile (hiflpc_ros.nodes.dds_profile), Fast DDS 2 (ROS 2 Jazzy): the element is heartbeatPeriod.
     Its readers allocate a sample's memory when it arrives and free it once taken (DYNAMIC),
     so that a backlog it drains (a fast plant on a busy host) does not leave the largest
     backlog's memory held for the rest of the recording, as rmw_fastrtps' default
     (PREALLOCATED_WITH_REALLOC) does; that needs RMW_FASTRTPS_USE_QOS_FROM_XML=1, so its
     writers' policy is named too (rmw_fastrtps' default). Its reliable writers (`recorded`,
     /diagnostics) send their periodic heartbeat every 0.1 s, as the other nodes' do
     (fastdds2_node.xml). Used only when the user names no Fast DDS profile of their own. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_reader profile_name="hiflpc_recorder_reader" is_default_profile="true">
      <historyMemoryPolicy>DYNAMIC</historyMemoryPolicy>
    </data_reader>
    <data_writer profile_name="hiflpc_recorder_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
      </times>
      <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
    </data_writer>
  </profiles>
</dds>
