#!/usr/bin/env bash
# ROS 1 bag → ROS 2 MCAP bag: `tjy bag convert` beside `rosbags-convert --dst-typestore
# ros2_jazzy` (the peer venv .venv, made by scripts/setup_peers.sh), runs alternating on
# the same bag, /usr/bin/time around each. The bag, written by rosbags' rosbag1 writer
# (uncompressed, as lidar recorders write): SECONDS s of a drive's topics, a
# sensor_msgs/PointCloud2 of 100,000 points (x, y, z, intensity float32) at 10 Hz, an
# IMU at 200 Hz and a NavSatFix at 10 Hz.
#
#   scripts/bench_convert.sh [RUNS] [SECONDS]     (default 3 runs, 20 s)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
runs="${1:-3}"
secs="${2:-20}"
source scripts/tjy_bin.sh
py=".venv/bin/python"
[[ -x "$py" ]] || scripts/setup_peers.sh >/dev/null
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
"$py" - "$tmp/drive.bag" "$secs" <<'PY'
import sys
import numpy as np
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_typestore
ts = get_typestore(Stores.ROS1_NOETIC)
T = ts.types
rng = np.random.default_rng(1)
w = Writer(sys.argv[1]); w.open()
pc = w.add_connection('/velodyne_points', 'sensor_msgs/msg/PointCloud2', typestore=ts)
imu = w.add_connection('/imu/data', 'sensor_msgs/msg/Imu', typestore=ts)
fix = w.add_connection('/gps/fix', 'sensor_msgs/msg/NavSatFix', typestore=ts)
fields = [T['sensor_msgs/msg/PointField'](name=n, offset=4 * k, datatype=7, count=1) for k, n in enumerate('xyzi')]
t0, n = 1_700_000_000_000_000_000, 100_000
cov = np.zeros(9)
def header(t, frame):
    return T['std_msgs/msg/Header'](seq=0, stamp=T['builtin_interfaces/msg/Time'](sec=t // 10**9, nanosec=t % 10**9), frame_id=frame)
for k in range(int(sys.argv[2]) * 200):
    t = t0 + k * 5_000_000
    v = T['geometry_msgs/msg/Vector3'](x=0.1, y=0.2, z=9.8)
    q = T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0)
    m = T['sensor_msgs/msg/Imu'](header=header(t, 'imu'), orientation=q, orientation_covariance=cov, angular_velocity=v,
                                 angular_velocity_covariance=cov, linear_acceleration=v, linear_acceleration_covariance=cov)
    w.write(imu, t, ts.serialize_ros1(m, 'sensor_msgs/msg/Imu'))
    if k % 20 == 0:
        data = rng.random(n * 4, dtype=np.float32).view(np.uint8)
        m = T['sensor_msgs/msg/PointCloud2'](header=header(t, 'velodyne'), height=1, width=n, fields=fields,
                                             is_bigendian=False, point_step=16, row_step=16 * n, data=data, is_dense=True)
        w.write(pc, t, ts.serialize_ros1(m, 'sensor_msgs/msg/PointCloud2'))
        st = T['sensor_msgs/msg/NavSatStatus'](status=0, service=1)
        m = T['sensor_msgs/msg/NavSatFix'](header=header(t, 'gps'), status=st, latitude=31.28, longitude=121.21,
                                           altitude=4.0, position_covariance=cov, position_covariance_type=2)
        w.write(fix, t, ts.serialize_ros1(m, 'sensor_msgs/msg/NavSatFix'))
w.close()
PY
ls -l "$tmp/drive.bag"
for r in $(seq "$runs"); do
  rm -rf "$tmp/ours" "$tmp/theirs"
  /usr/bin/time -f "run $r tjy: %e s wall, %M kB peak" "$TJY" bag convert "$tmp/drive.bag" "$tmp/ours" --compression none >/dev/null
  /usr/bin/time -f "run $r rosbags-convert: %e s wall, %M kB peak" .venv/bin/rosbags-convert --src "$tmp/drive.bag" \
    --dst "$tmp/theirs" --dst-storage mcap --dst-typestore ros2_jazzy >/dev/null
done
du -sb "$tmp/ours" "$tmp/theirs"
