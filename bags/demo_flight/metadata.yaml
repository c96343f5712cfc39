rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 457321686221
  starting_time:
    nanoseconds_since_epoch: 1718000000000000000
  message_count: 240
  topics_with_message_count:
    - topic_metadata:
        name: /uav/camera_info
        type: sensor_msgs/msg/CameraInfo
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 60
    - topic_metadata:
        name: /uav/fix
        type: sensor_msgs/msg/NavSatFix
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 60
    - topic_metadata:
        name: /uav/image
        type: sensor_msgs/msg/CompressedImage
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 60
    - topic_metadata:
        name: /uav/truth/pose
        type: geometry_msgs/msg/PoseStamped
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 60
  compression_format: ""
  compression_mode: ""
  relative_file_paths:
    - flight_0.mcap
  files:
    - path: flight_0.mcap
      starting_time:
        nanoseconds_since_epoch: 1718000000000000000
      duration:
        nanoseconds: 457321686221
      message_count: 240
  custom_data: ~
  ros_distro: jazzy
