rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 8
  starting_time:
    nanoseconds_since_epoch: 1718003600000000000
  message_count: 9
  topics_with_message_count:
    - topic_metadata:
        name: /uav/cloud
        type: sensor_msgs/msg/PointCloud2
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 9
  compression_format: ""
  compression_mode: ""
  relative_file_paths:
    - uav_cloud_0.mcap
  files:
    - path: uav_cloud_0.mcap
      starting_time:
        nanoseconds_since_epoch: 1718003600000000000
      duration:
        nanoseconds: 8
      message_count: 9
  custom_data: ~
  ros_distro: jazzy
