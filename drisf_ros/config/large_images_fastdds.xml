<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS (2.x, rmw_fastrtps_cpp) profile for large images: a 16 MB shared-memory segment and
  4 MB UDP socket buffers, for every participant, publisher and subscriber of the process.

  When: a BEST_EFFORT subscription (e.g. -p qos_overrides./left/image_rect.subscription.reliability:=best_effort,
  or RViz / SensorDataQoS consumers of the node's outputs) of full-resolution images from
  another process. With Fast DDS defaults, measured on this machine, best effort lost every
  1.4 MB frame (0 of 2 received); with this profile on BOTH sides all arrived. The node's
  default RELIABLE inputs do not need it.

  Use it in the camera driver's process AND in the node's (both sides):
      export FASTRTPS_DEFAULT_PROFILES_FILE=$(python -c "import drisf_ros, pathlib; \
          print(pathlib.Path(drisf_ros.__file__).parent / 'config/large_images_fastdds.xml')")
      # (installed with colcon: share/drisf_ros/config/large_images_fastdds.xml)
  The kernel caps socket buffers: allow 4 MB with
      sudo sysctl -w net.core.rmem_max=4194304 net.core.wmem_max=4194304
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <!-- Same-host traffic: one 16 MB segment holds several full stereo sets (4 x 1.4 MB each). -->
      <transport_descriptor>
        <transport_id>drisf_shm_16mb</transport_id>
        <type>SHM</type>
        <segment_size>16777216</segment_size>
        <port_queue_capacity>512</port_queue_capacity>
      </transport_descriptor>
      <!-- Other hosts (and the fallback): 4 MB send and receive buffers. -->
      <transport_descriptor>
        <transport_id>drisf_udp_4mb</transport_id>
        <type>UDPv4</type>
        <sendBufferSize>4194304</sendBufferSize>
        <receiveBufferSize>4194304</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="drisf_large_images_participant" is_default_profile="true">
      <rtps>
        <sendSocketBufferSize>4194304</sendSocketBufferSize>
        <listenSocketBufferSize>4194304</listenSocketBufferSize>
        <userTransports>
          <transport_id>drisf_shm_16mb</transport_id>
          <transport_id>drisf_udp_4mb</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>

    <!-- Publishers and subscribers: grow sample buffers as needed for multi-MB images. -->
    <data_writer profile_name="drisf_large_images_writer" is_default_profile="true">
      <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
    </data_writer>
    <data_reader profile_name="drisf_large_images_reader" is_default_profile="true">
      <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
    </data_reader>
  </profiles>
</dds>
