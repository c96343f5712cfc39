# yaml-language-server: $schema=schema/launch.schema.json
# Replays the shipped test-world drive into the graph over iceoryx2: lidar_ingest turns
# the three line scanners + GNSS/IMU/odometry into georeferenced /lidar/cloud tiles, which
# are recorded into out/demo_lidar (the pipeline nodes join this file as they land).
#   tjy launch launch_configs/demo_replay.launch.yaml
transport: iceoryx2
shutdown_timeout_s: 5
bag_play: { path: bags/demo_drive, rate: 1.0 }
bag_record: { dir: out/demo_lidar, topics: ['/lidar/cloud:sensor_msgs/msg/PointCloud2'] }
nodes:
  - node: lidar_ingest
    name: lidar_ingest
    params:
      # The test world's map origin (bags/demo_truth/world.json).
      ingest: { map_origin: { latitude_deg: 31.2865, longitude_deg: 121.215, altitude_m: 4.0 } }
