# yaml-language-server: $schema=schema/launch.schema.json
# The soak: live mode (launch_configs/live.launch.yaml) for 30 minutes of wall time.
# drive_sim drives the small test world's closed circuit lap after lap at a quarter of
# real time; the fuser keeps a 10 cm voxel map per input, so laps add only voxels that no
# earlier lap's scan lines hit (a 5 cm map was still filling after 30 min: BENCHMARKS.md).
# Run by scripts/soak.sh, which samples every node's RSS and checks that no message on a
# reliable topic was lost; not part of CI. Writes out/soak/.
#   scripts/soak.sh
transport: iceoryx2
shutdown_timeout_s: 10
bag_play: { path: bags/demo_uav_cloud, rate: 1.0 }
bag_record:
  dir: out/soak/bag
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
    # A quarter of real time: on 2 cores the segmenter labels ~14 k points/s and the
    # drive makes ~25 k/s (BENCHMARKS.md); 30 min of wall time = 7.5 simulated minutes,
    # about 7 laps of the circuit.
    params: { preset: small, seed: 1, rate: 0.25, laps: 10, duration_s: 450.0,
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
  - node: fuser
    name: fuser
    params:
      # Tiles carry no end-of-stream mark: the inputs count as complete when neither
      # has had a tile for this long. The segmenter takes 5-20 s a tile on 2 cores,
      # so shorter would fuse before the last labelled tiles are in.
      idle_flush_s: 30.0
      # A voxel map: a point adds nothing where an earlier one took its voxel. At 10 cm
      # the circuit's surfaces are mapped within ~2 laps (5 cm: 3.3 M points still
      # growing ~9 k a tile after 7 laps; 10 cm: 1.17 M, ~2 k a tile).
      map_voxel_m: 0.1
      out_files: [out/soak/fused.ply, out/soak/fused.las]
      report_file: out/soak/fuser_report.json
  - node: reconstructor
    name: reconstructor
    on_exit: shutdown
    # Killed mid-reconstruction, it comes back and takes the fuser's latched cloud again.
    respawn: true
    respawn_delay_s: 0.5
    params:
      latched_input: true
      idle_flush_s: 2.0
      out_dir: out/soak
      exit_after: 1
