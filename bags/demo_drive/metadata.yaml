rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 14995000000
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  message_count: 8026
  topics_with_message_count:
    - topic_metadata:
        name: /ips2/gnss/fix
        type: sensor_msgs/msg/NavSatFix
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 150
    - topic_metadata:
        name: /ips2/imu
        type: sensor_msgs/msg/Imu
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 3000
    - topic_metadata:
        name: /ips2/odom
        type: nav_msgs/msg/Odometry
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 750
    - topic_metadata:
        name: /ips2/scan/left
        type: sensor_msgs/msg/LaserScan
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 1125
    - topic_metadata:
        name: /ips2/scan/rear
        type: sensor_msgs/msg/LaserScan
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 1125
    - topic_metadata:
        name: /ips2/scan/right
        type: sensor_msgs/msg/LaserScan
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 1125
    - topic_metadata:
        name: /ips2/truth/odom
        type: nav_msgs/msg/Odometry
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 750
    - topic_metadata:
        name: /tf_static
        type: tf2_msgs/msg/TFMessage
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 1
  compression_format: ""
  compression_mode: ""
  relative_file_paths:
    - drive_0.mcap
  files:
    - path: drive_0.mcap
      starting_time:
        nanoseconds_since_epoch: 1700000000000000000
      duration:
        nanoseconds: 14995000000
      message_count: 8026
  custom_data: ~
  ros_distro: jazzy
