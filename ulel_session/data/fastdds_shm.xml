<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of ULEL_TRANSPORT=shm (the transport before the loopback-UDP one of
  fastdds.xml; kept to measure it against, see bench/bench_transport.py): rmw_fastrtps's own
  transports for ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (shared memory + UDPv4), which a
  foreign reader that dies while processing can stall (see fastdds.xml).

  Only the reliable writers' heartbeat period changes (Fast DDS default: 3 s). A reader
  acknowledges what it received when a heartbeat asks, so with 3 s a node that waits at the
  end of a session until its last samples are acknowledged (Publisher.wait_for_all_acked,
  so the recorder has them before the writer's process is gone) waited out its whole budget
  (1 s) in every session. At 100 ms it returns within about one period. Best-effort
  writers (the real-time data streams) send no heartbeats; QoS is still set by the nodes.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_writer profile_name="ulel_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>100000000</nanosec>
        </heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>
