//! The `ouster_driver` node: an Ouster lidar's UDP lidar packets, live, → one organised
//! PointCloud2 per rotation on `/ouster/points` (frame `os_sensor`), decoded by
//! [`tjy_cloud::io::ouster`] exactly as `tjy ingest` decodes a capture of them, so a
//! recorded capture and the live sensor give the same clouds.
//!
//! The sensor's metadata JSON (beam angles, data profile: saved from the sensor's HTTP API
//! or by the Ouster SDK) is a file; this node does not configure the sensor. Each cloud
//! is stamped (`timestamp_mode`) with the node clock's time of its rotation's first
//! packet (`ros_time`, the default: receive time, like ouster-ros's `TIME_FROM_ROS_TIME`),
//! or with the sensor's own time of its first column (`sensor`, for a sensor synchronised
//! by PTP or a GNSS sync pulse, as ouster-ros's `TIME_FROM_PTP_1588` /
//! `TIME_FROM_SYNC_PULSE_IN`; `sensor_time_offset_s` shifts it, e.g. −37 s for a PTP
//! grandmaster on TAI). The per-column sensor time is in the `t` field either way. A rotation is published when packets of the rotation after next arrive, or
//! when the sensor falls silent for `idle_flush_s` (so at most two rotations are held).
//! Datagrams that are not lidar packets of the metadata's profile (another profile,
//! another sensor session, a truncated datagram) are counted, logged and skipped; the
//! node keeps receiving.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use std::net::UdpSocket;
use std::path::Path;
use std::time::{Duration, Instant};
use tjy_cloud::io::ouster::{
    frame_cloud, frame_stamp, sensor_stamp, CaptureStats, Decoder, Frame, Returns, SensorInfo,
};
use tjy_cloud::XyzType;
use tjy_graph::launch::{NodeKind, RunError, Stop};
use tjy_graph::{Node, Publisher, Qos};
use tjy_msgs::{Header, PointCloud2};

fn any() -> String {
    "0.0.0.0".into()
}
fn points() -> String {
    "/ouster/points".into()
}
fn sensor_frame() -> String {
    "os_sensor".into()
}
fn first() -> String {
    "first".into()
}
fn yes() -> bool {
    true
}
fn rcvbuf() -> usize {
    8 << 20
}
fn idle() -> f64 {
    0.5
}
fn ros_time() -> String {
    "ros_time".into()
}

/// Params of the `ouster_driver` node.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct OusterDriverParams {
    /// The sensor's metadata JSON (flat firmware ≤ 2.3 layout or the nested later one).
    pub metadata: String,
    /// Address the lidar packets are received on.
    #[serde(default = "any")]
    pub bind: String,
    /// UDP port; 0: the metadata's `udp_port_lidar` (7502 when it has none).
    #[serde(default)]
    pub port: u16,
    #[serde(default = "points")]
    pub topic: String,
    #[serde(default = "sensor_frame")]
    pub frame_id: String,
    /// Returns of a dual-return profile that become points: first, second or both.
    #[serde(default = "first")]
    pub returns: String,
    /// float32 x/y/z (ouster-ros's layout) instead of float64.
    #[serde(default = "yes")]
    pub xyz_f32: bool,
    /// Socket receive buffer in bytes (the kernel caps it at `net.core.rmem_max`: a warning
    /// names the sysctl when it does).
    #[serde(default = "rcvbuf")]
    pub recv_buffer: usize,
    /// Seconds without packets after which the rotations held are published.
    #[serde(default = "idle")]
    pub idle_flush_s: f64,
    /// The clouds' stamp: `ros_time` (the node clock when the rotation's first packet
    /// arrived) or `sensor` (the sensor's time of the rotation's first column).
    #[serde(default = "ros_time")]
    pub timestamp_mode: String,
    /// Seconds added to the sensor's time in `sensor` mode (−37 for a PTP grandmaster
    /// that serves TAI, to stamp in UTC).
    #[serde(default)]
    pub sensor_time_offset_s: f64,
}

fn parse_returns(s: &str) -> Option<Returns> {
    match s {
        "first" => Some(Returns::First),
        "second" => Some(Returns::Second),
        "both" => Some(Returns::Both),
        _ => None,
    }
}

/// Asks for a receive buffer of `bytes`; returns what the kernel granted (Linux reports
/// twice the usable size).
fn set_recv_buffer(sock: &UdpSocket, bytes: usize) -> Option<usize> {
    use std::os::fd::AsRawFd;
    let fd = sock.as_raw_fd();
    let want = libc::c_int::try_from(bytes).unwrap_or(libc::c_int::MAX);
    let len = std::mem::size_of::<libc::c_int>() as libc::socklen_t;
    // SAFETY: `fd` is an open socket; the option value is a c_int of the stated length.
    let set =
        unsafe { libc::setsockopt(fd, libc::SOL_SOCKET, libc::SO_RCVBUF, (&want as *const libc::c_int).cast(), len) };
    if set != 0 {
        return None;
    }
    let mut got: libc::c_int = 0;
    let mut got_len = len;
    // SAFETY: as above; the kernel writes a c_int and its length.
    let read = unsafe {
        libc::getsockopt(fd, libc::SOL_SOCKET, libc::SO_RCVBUF, (&mut got as *mut libc::c_int).cast(), &mut got_len)
    };
    (read == 0).then_some(usize::try_from(got).unwrap_or(0) / 2)
}

struct Out<'a> {
    publisher: Publisher<PointCloud2>,
    lut: tjy_cloud::io::ouster::XyzLut,
    returns: Returns,
    xyz: XyzType,
    frame_id: &'a str,
    /// `Some(offset_ns)`: stamp with the sensor's time plus the offset.
    sensor_time: Option<i64>,
    published: u64,
}

impl Out<'_> {
    fn send(&mut self, frames: Vec<Frame>) -> Result<(), RunError> {
        for f in frames {
            let cloud = frame_cloud(&f, &self.lut, self.returns);
            let stamp = match self.sensor_time {
                Some(offset) => i64::try_from(sensor_stamp(&f)).unwrap_or(i64::MAX).saturating_add(offset),
                None => i64::try_from(frame_stamp(&f)).unwrap_or(i64::MAX),
            };
            let msg = tjy_cloud::to_pointcloud2(&cloud, Header::new(stamp, self.frame_id), self.xyz);
            self.publisher.publish(msg)?;
            self.published += 1;
        }
        Ok(())
    }
}

fn run(node: &Node, stop: &Stop) -> Result<(), RunError> {
    let p: OusterDriverParams = node.config()?;
    let name = node.fully_qualified_name();
    let returns = parse_returns(&p.returns)
        .ok_or_else(|| format!("{name}: returns '{}': expected first, second or both", p.returns))?;
    if !(p.idle_flush_s > 0.0 && p.idle_flush_s <= 60.0) {
        return Err(format!("{name}: idle_flush_s {} is out of range (0, 60]", p.idle_flush_s).into());
    }
    let sensor_time = match p.timestamp_mode.as_str() {
        "ros_time" => None,
        "sensor" if p.sensor_time_offset_s.is_finite() && p.sensor_time_offset_s.abs() <= 86_400.0 => {
            Some((p.sensor_time_offset_s * 1e9).round() as i64)
        }
        "sensor" => {
            return Err(format!(
                "{name}: sensor_time_offset_s {} is out of range [-86400, 86400]",
                p.sensor_time_offset_s
            )
            .into())
        }
        other => return Err(format!("{name}: timestamp_mode '{other}': expected ros_time or sensor").into()),
    };
    let info = SensorInfo::read(Path::new(&p.metadata)).map_err(|e| format!("{name}: metadata: {e}"))?;
    let port = if p.port != 0 { p.port } else { info.udp_port_lidar.unwrap_or(7502) };
    let sock = UdpSocket::bind((p.bind.as_str(), port)).map_err(|e| format!("{name}: bind {}:{port}: {e}", p.bind))?;
    match set_recv_buffer(&sock, p.recv_buffer) {
        Some(got) if got < p.recv_buffer => tracing::warn!(
            parent: node.span(),
            asked = p.recv_buffer,
            got,
            "the kernel caps the socket receive buffer (raise net.core.rmem_max); packets may be lost at full rate"
        ),
        Some(_) => {}
        None => tracing::warn!(parent: node.span(), "could not set the socket receive buffer"),
    }
    sock.set_read_timeout(Some(Duration::from_millis(50)))?;
    let mut out = Out {
        publisher: node.publisher::<PointCloud2>(&p.topic, Qos::reliable(4))?,
        lut: info.xyz_lut(),
        returns,
        xyz: if p.xyz_f32 { XyzType::F32 } else { XyzType::F64 },
        frame_id: &p.frame_id,
        sensor_time,
        published: 0,
    };
    tracing::info!(
        parent: node.span(),
        port,
        profile = info.profile.name(),
        sensor = %info.prod_line,
        topic = out.publisher.topic(),
        "receiving"
    );
    let mut dec = Decoder::new(&info);
    let mut buf = vec![0u8; 65_536];
    let mut last = Instant::now();
    let mut counted = CaptureStats::default();
    let idle = Duration::from_secs_f64(p.idle_flush_s);
    while !stop.is_stopped() {
        match sock.recv_from(&mut buf) {
            Ok((n, _)) => {
                dec.push(&buf[..n], u64::try_from(node.now_ns()).unwrap_or(0));
                last = Instant::now();
                out.send(dec.take_done())?;
                let st = &dec.stats;
                if st.wrong_size + st.id_mismatch > counted.wrong_size + counted.id_mismatch {
                    tracing::warn!(
                        parent: node.span(),
                        wrong_size = st.wrong_size,
                        other_session = st.id_mismatch,
                        expected_bytes = info.lidar_packet_bytes(),
                        got_bytes = n,
                        "skipped a datagram that is not a lidar packet of the metadata's sensor and profile"
                    );
                    counted = st.clone();
                }
            }
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                if last.elapsed() >= idle {
                    // The sensor fell silent: publish what is held.
                    out.send(dec.flush())?;
                    last = Instant::now();
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(format!("{name}: receiving on port {port}: {e}").into()),
        }
    }
    out.send(dec.flush())?;
    tracing::info!(parent: node.span(), published = out.published, "stopped");
    Ok(())
}

/// The node kind, for launch files and `tjy node run ouster_driver`.
pub fn kind() -> NodeKind {
    NodeKind::new::<OusterDriverParams>(
        "ouster_driver",
        "an Ouster lidar's UDP packets, live → one organised PointCloud2 per rotation",
        run,
    )
}
