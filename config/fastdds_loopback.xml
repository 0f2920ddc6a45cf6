<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile of the project (set by env.sh through FASTRTPS_DEFAULT_PROFILES_FILE):
  every participant uses shared memory and UDPv4 on 127.0.0.1 only, so no socket of any
  node is bound to 0.0.0.0 or to an external address, and discovery is unicast to the
  loopback peers (participant ids 0..31 of the domain; no multicast). env.sh pairs it with
  ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT, which leaves this configuration as it is
  (LOCALHOST makes rmw_fastrtps add UDP sockets on every interface; SUBNET adds multicast
  announcements). Multi-host runs: source env.sh with GRAN_DDS_MULTIHOST=1 (see README,
  "Reliability").
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>gran_loopback_udp</transport_id>
        <type>UDPv4</type>
        <maxInitialPeersRange>32</maxInitialPeersRange>
        <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>gran_shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="gran_loopback" is_default_profile="true">
      <rtps>
        <useBuiltinTransports>false</useBuiltinTransports>
        <userTransports>
          <transport_id>gran_shm</transport_id>
          <transport_id>gran_loopback_udp</transport_id>
        </userTransports>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </initialPeersList>
        </builtin>
        <defaultUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </defaultUnicastLocatorList>
      </rtps>
    </participant>
  </profiles>
</dds>
