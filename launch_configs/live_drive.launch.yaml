# yaml-language-server: $schema=schema/launch.schema.json
# Live mode without a vehicle: the drive simulator publishes the IP-S2 topics in real
# time over iceoryx2 (watch with `tjy topic hz /ips2/imu --type sensor_msgs/msg/Imu --transport iceoryx2`).
#   tjy launch launch_configs/live_drive.launch.yaml
transport: iceoryx2
nodes:
  - node: drive_sim
    name: drive_sim
    params: { preset: small, seed: 1, rate: 1.0 }
