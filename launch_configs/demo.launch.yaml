# yaml-language-server: $schema=schema/launch.schema.json
# The demo pipeline: replays the shipped test-world drive (IP-S2 line scans + GNSS/IMU/
# odometry) and UAV survey cloud through the whole graph over iceoryx2 and writes out/:
#   lidar_ingest   → /lidar/cloud          georeferenced laser tiles
#   tjy_segmenter  → /lidar/cloud_labeled, /uav/cloud_labeled   TJYRoad-Net labels
#   fuser          → /fused/cloud_labeled, /fuser/report, /tf   (+ out/fused.{ply,las},
#                                                                  out/fuser_report.json)
#   reconstructor  → /recon/mesh/*, /recon/assets, /recon/lanes, /recon/report
#                    (+ out/*.obj, out/scene.glb, out/assets.json, out/report.json)
# and records every topic into out/bag. The graph ends by itself: the reconstructor exits
# after its first reconstruction (exit_after: 1) and its `on_exit: shutdown` stops the
# rest in order (player, nodes, recorder last).
#   tjy launch launch_configs/demo.launch.yaml      (scripts/demo.sh runs it, then the report)
transport: iceoryx2
shutdown_timeout_s: 10
bag_play:
  - { path: bags/demo_drive, rate: 1.0 }
  - { path: bags/demo_uav_cloud, rate: 1.0 }
bag_record:
  dir: out/bag
  topics:
    - /ips2/scan/left:sensor_msgs/msg/LaserScan
    - /ips2/scan/right:sensor_msgs/msg/LaserScan
    - /ips2/scan/rear:sensor_msgs/msg/LaserScan
    - /ips2/gnss/fix:sensor_msgs/msg/NavSatFix
    - /ips2/imu:sensor_msgs/msg/Imu
    - /ips2/odom:nav_msgs/msg/Odometry
    - /ips2/truth/odom:nav_msgs/msg/Odometry
    - /tf_static:tf2_msgs/msg/TFMessage
    - /lidar/map_origin:sensor_msgs/msg/NavSatFix
    - /lidar/cloud:sensor_msgs/msg/PointCloud2
    - /uav/cloud:sensor_msgs/msg/PointCloud2
    - /lidar/cloud_labeled:sensor_msgs/msg/PointCloud2
    - /uav/cloud_labeled:sensor_msgs/msg/PointCloud2
    - /fused/cloud_labeled:sensor_msgs/msg/PointCloud2
    - /fuser/report:tjy_msgs/msg/RegistrationReport
    - /tf:tf2_msgs/msg/TFMessage
    - /recon/mesh/road:tjy_msgs/msg/LabeledMesh
    - /recon/mesh/markings:tjy_msgs/msg/LabeledMesh
    - /recon/mesh/buildings:tjy_msgs/msg/LabeledMesh
    - /recon/mesh/vegetation:tjy_msgs/msg/LabeledMesh
    - /recon/mesh/poles:tjy_msgs/msg/LabeledMesh
    - /recon/assets:tjy_msgs/msg/AssetArray
    - /recon/lanes:tjy_msgs/msg/LaneArray
    - /recon/report:std_msgs/msg/String
nodes:
  - node: lidar_ingest
    name: lidar_ingest
    params:
      # The test world's map origin (bags/demo_truth/world.json).
      ingest: { map_origin: { latitude_deg: 31.2865, longitude_deg: 121.215, altitude_m: 4.0 } }
  - node: tjy_segmenter
    name: tjy_segmenter
  - node: fuser
    name: fuser
    params:
      # Tiles carry no end-of-stream mark: the inputs count as complete when neither
      # has had a tile for this long. The segmenter takes 5-20 s a tile on 2 cores,
      # so shorter would fuse before the last labelled tiles are in.
      idle_flush_s: 30.0
      out_files:
        - out/fused.ply
        - out/fused.las
      report_file: out/fuser_report.json
  - node: reconstructor
    name: reconstructor
    on_exit: shutdown
    # Killed mid-reconstruction, it comes back and takes the fuser's latched cloud again.
    respawn: true
    respawn_delay_s: 0.5
    params:
      latched_input: true
      idle_flush_s: 2.0
      out_dir: out
      exit_after: 1
