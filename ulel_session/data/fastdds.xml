<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of every ulel process (ULEL_TRANSPORT=udp, the default; loaded by
  ulel_session.rosenv through FASTRTPS_DEFAULT_PROFILES_FILE unless the user named a profile
  file of their own).

  Transport: UDPv4 on the loopback interface only, no shared memory. Fast DDS 2.14's
  shared-memory transport cannot recover a port whose reader died while processing a message
  (the writer's recovery spins with the participant's send lock held, so every writer of the
  process stalls: eProsima/Fast-DDS#6485, fix in PR 6497, not in the Jazzy wheels).
  Over UDP a dead or frozen reader shares no state with our writers: datagrams to it are
  dropped by the kernel, and non_blocking_send makes a full socket buffer drop a datagram
  (recovered by reliability) instead of making publish() wait.

  A receive socket holds 4 MB (capped by net.core.rmem_max; the kernel's default 208 KB is
  about 0.2 s of the real-time streams, which a niced recorder on a loaded machine overran:
  it lost 35-80 % of the states of a 3 s bridge session where shared memory's port queue had
  kept them).

  Discovery stays on this machine without multicast: sockets bind 127.0.0.1 only (the
  white list), participants announce 127.0.0.1 locators and send their announcements to the
  127.0.0.1 ports of participant ids 0..31 (as rmw_fastrtps does for LOCALHOST). A foreign
  participant with default transports (ros2 topic echo) hears them on its unicast port and
  sends to us over UDP on 127.0.0.1.

  rmw_fastrtps replaces the transports of this file when ROS_AUTOMATIC_DISCOVERY_RANGE is
  LOCALHOST (shared memory + UDPv4 on every interface), so rosenv sets SYSTEM_DEFAULT for a
  process that runs with this file; this file confines discovery to loopback instead.

  Reliable writers send a heartbeat every 100 ms instead of Fast DDS's 3 s: a node that waits
  at the end of a session until its last samples are acknowledged (wait_for_all_acked, so the
  recorder has them before the writer's process is gone) would otherwise wait out its whole
  budget (1 s) in every session.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>ulel_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
        <maxInitialPeersRange>32</maxInitialPeersRange>
        <receiveBufferSize>4194304</receiveBufferSize>
        <non_blocking_send>true</non_blocking_send>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="ulel_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>ulel_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <defaultUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </defaultUnicastLocatorList>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </initialPeersList>
        </builtin>
      </rtps>
    </participant>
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
