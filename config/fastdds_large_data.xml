<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for large point clouds between processes on one machine.

  Fast DDS's default shared-memory segment (512 KB) and 64 KB messages cut every 2 MB
  PointCloud2 into about 32 fragments, and with reliable QoS a lost fragment holds back every
  later cloud until it is repaired. This profile uses shared memory only, with a 64 MB segment
  and messages up to 8 MB, so a cloud travels whole. Use it in every process of the pipeline
  (driver or bag player, registration_node, consumers):

    export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix regformer_ros)/share/regformer_ros/config/fastdds_large_data.xml
    export RMW_IMPLEMENTATION=rmw_fastrtps_cpp

  Shared memory only: nodes on other machines are not reached with it. Measured with
  benchmarks/soak.py (docs/reliability/README.md, "Large clouds need a Fast DDS profile").
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large_data</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
      <maxMessageSize>8388608</maxMessageSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="regformer_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large_data</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
