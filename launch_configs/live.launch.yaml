# yaml-language-server: $schema=schema/launch.schema.json
# Live mode: the same graph as demo.launch.yaml, but the drive comes from `drive_sim`
# publishing the IP-S2 topics in real time, as the vehicle's drivers would (no drive bag;
# the test world of the demo: preset small, seed 1). The UAV survey, flown before the
# drive, is played from bags/demo_uav_cloud. Writes out/live/ (the demo's files and a bag
# of every topic); `tjy report --dir out/live` shows each node's lag behind its input.
#   tjy launch launch_configs/live.launch.yaml
transport: iceoryx2
shutdown_timeout_s: 10
bag_play: { path: bags/demo_uav_cloud, rate: 1.0 }
bag_record:
  dir: out/live/bag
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
  - node: drive_sim
    name: drive_sim
    params: { preset: small, seed: 1, rate: 1.0,
      # Start when lidar_ingest and the recorder read every raw topic (none missed).
      expect: { /ips2/scan/left: 2, /ips2/scan/right: 2, /ips2/scan/rear: 2, /ips2/gnss/fix: 2,
                /ips2/imu: 2, /ips2/odom: 2, /ips2/truth/odom: 1 } }
  - node: lidar_ingest
    name: lidar_ingest
    params:
      # The test world's map origin (bags/demo_truth/world.json).
      ingest: { map_origin: { latitude_deg: 31.2865, longitude_deg: 121.215, altitude_m: 4.0 } }
  - node: tjy_segmenter
    name: tjy_segmenter
    params:
      # The drive makes ~25 k points/s. The laser stream comes first and is served
      # first; the UAV survey (flown before the drive) is labelled in the gaps between
      # laser tiles. Every laser point is inferred at the default cover: with the fused
      # engine (session 24) that runs ~100 k points/s on 2 cores, and each tile is
      # labelled 0.8-1.5 s after it arrives, over 3 laps too (BENCHMARKS.md). Before it,
      # the laser model saw one point per 10 cm voxel in cells of 0.85 x 4,096 points
      # (voxel: 0.1, leaf: 0.85) to keep up, at a cost in thin classes (markings).
      schedule: priority
      streams:
        - { input: /lidar/cloud, output: /lidar/cloud_labeled, model: laser }
        - { input: /uav/cloud, output: /uav/cloud_labeled, model: image }
  - node: fuser
    name: fuser
    params:
      # Tiles carry no end-of-stream mark: the inputs count as complete when neither
      # has had a tile for this long. The segmenter takes 5-20 s a tile on 2 cores,
      # so shorter would fuse before the last labelled tiles are in.
      idle_flush_s: 30.0
      out_files: [out/live/fused.ply, out/live/fused.las]
      report_file: out/live/fuser_report.json
  - node: reconstructor
    name: reconstructor
    on_exit: shutdown
    # Killed mid-reconstruction, it comes back and takes the fuser's latched cloud again.
    respawn: true
    respawn_delay_s: 0.5
    params:
      latched_input: true
      idle_flush_s: 2.0
      out_dir: out/live
      exit_after: 1
