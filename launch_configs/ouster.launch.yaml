# yaml-language-server: $schema=schema/launch.schema.json
# An Ouster lidar on the vehicle: `ouster_driver` receives its UDP lidar packets and
# publishes one organised PointCloud2 per rotation on /ouster/points (frame os_sensor),
# which the recorder writes into out/ouster/bag. The sensor sends to this host's port
# 7502 (its udp_dest / udp_port_lidar settings); its metadata JSON is saved beside this
# file as os_sensor.json (from the sensor's HTTP API, http://SENSOR/api/v1/sensor/metadata,
# or by the Ouster SDK). A recorded capture of the same packets decodes to the same
# clouds: tjy ingest CAPTURE.pcap --ouster-meta os_sensor.json --to-bag B --topic /ouster/points
#   tjy launch launch_configs/ouster.launch.yaml
transport: dds
shutdown_timeout_s: 5
bag_record:
  dir: out/ouster/bag
  topics:
    - /ouster/points:sensor_msgs/msg/PointCloud2
nodes:
  - node: ouster_driver
    name: ouster_driver
    params: { metadata: launch_configs/os_sensor.json, port: 7502, returns: first }
