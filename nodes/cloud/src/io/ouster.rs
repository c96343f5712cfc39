//! Ouster lidar packet captures: a pcap or pcapng file of the sensor's UDP lidar packets
//! plus its metadata JSON → one organised cloud per rotation (frame).
//!
//! **What is decoded.** The lidar data profiles `LEGACY`, `RNG19_RFL8_SIG16_NIR16`
//! (single return), `RNG19_RFL8_SIG16_NIR16_DUAL`, `RNG15_RFL8_NIR8` (low data) and
//! `RNG15_RFL8_NIR8_DUAL`, with the `STANDARD` packet header; the metadata in both the
//! flat layout of firmware ≤ 2.3 (`beam_altitude_angles`, `data_format`, … at the top) and
//! the nested one of later firmware and of the Ouster SDK (`beam_intrinsics`,
//! `lidar_data_format`, `lidar_intrinsics`, `config_params`, `sensor_info`). Other
//! profiles and header types are refused by name, never guessed.
//!
//! **Packets.** The capture's frames are read with `pcap-file` (classic pcap in either
//! byte order and time resolution, and pcapng); Ethernet (with VLAN tags), Linux cooked
//! (SLL, SLL2), raw IP and BSD loopback links are sliced with `etherparse`, which also
//! reassembles IPv4 / IPv6 fragments: a sensor's 6–8 kB packets are fragmented on any link
//! with a 1500-byte MTU. A datagram is a lidar packet when it goes to the metadata's
//! lidar port (any port when the metadata has none) and has exactly the size the profile
//! gives; everything else is counted in [`CaptureStats`], not decoded. Packets whose
//! initialisation id or serial number differ from the metadata's belong to another
//! sensor session (other beam angles) and are dropped and counted; if every lidar packet
//! is dropped so, reading fails with both ids named.
//!
//! **Frames.** Columns go to the frame their packet names, at the index their measurement
//! id gives, so a lost packet leaves its columns empty (no return) rather than shifting
//! the others. A frame is [`Frame::complete`] when every column of the metadata's column
//! window arrived; incomplete frames (a capture starts and ends mid-rotation) are kept
//! and counted. Columns whose status says invalid are skipped.
//!
//! **Points.** Range to x, y, z follows the sensor manual's beam model: each pixel's
//! direction from the encoder angle of its column (`2π (1 − m / columns_per_frame)`), the
//! beam's azimuth offset and altitude; the beam origin `lidar_origin_to_beam_origin_mm`
//! (or `beam_to_lidar_transform`) off the axis; then `lidar_to_sensor_transform`, in
//! metres, in the sensor frame. A pixel without a return (range 0, or a missing column) is
//! a NaN point, so the cloud stays organised (`width` = columns, `height` = beams) as PCL
//! and ouster-ros lay it out. Attributes: intensity = signal photons (the profiles without
//! signal give reflectivity), and extras `t` (column time, s, the sensor's clock),
//! `ring` (beam), `range` (m), `reflectivity`, `near_ir` and, for both returns of a dual
//! profile, `return` (1 or 2).
//!
//! The decoder is checked against the Ouster SDK (`ouster-sdk` from PyPI) on the real
//! capture in `../shared/data/bags/ouster` and on the SDK's own re-encoding of it into
//! every profile here (`nodes/cloud/tests/ouster_peer.rs`).

use super::error::{At, IoError};
use crate::cloud::{Cloud, Extra, Organised, Scalar};
use etherparse::{defrag::IpDefragPool, EtherType, IpNumber, SlicedPacket};
use pcap_file::pcap::PcapParser;
use pcap_file::pcapng::{Block, PcapNgParser};
use pcap_file::DataLink;
use serde_json::Value;
use std::io::Read;
use std::path::{Path, PathBuf};

/// A lidar data profile (`udp_profile_lidar`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Profile {
    Legacy,
    /// `RNG19_RFL8_SIG16_NIR16`: single return.
    Single,
    /// `RNG19_RFL8_SIG16_NIR16_DUAL`.
    Dual,
    /// `RNG15_RFL8_NIR8`: low data rate.
    LowData,
    /// `RNG15_RFL8_NIR8_DUAL`.
    LowDataDual,
}

impl Profile {
    const ALL: [Profile; 5] = [Profile::Legacy, Profile::Single, Profile::Dual, Profile::LowData, Profile::LowDataDual];

    /// The metadata's name of the profile.
    pub fn name(self) -> &'static str {
        match self {
            Profile::Legacy => "LEGACY",
            Profile::Single => "RNG19_RFL8_SIG16_NIR16",
            Profile::Dual => "RNG19_RFL8_SIG16_NIR16_DUAL",
            Profile::LowData => "RNG15_RFL8_NIR8",
            Profile::LowDataDual => "RNG15_RFL8_NIR8_DUAL",
        }
    }

    fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }

    /// Bytes per pixel.
    fn pixel_bytes(self) -> usize {
        match self {
            Profile::Legacy | Profile::Single => 12,
            Profile::Dual => 16,
            Profile::LowData => 4,
            Profile::LowDataDual => 8,
        }
    }

    /// Whether the profile carries a second return.
    pub fn dual(self) -> bool {
        matches!(self, Profile::Dual | Profile::LowDataDual)
    }

    /// Whether the profile carries signal photons.
    pub fn has_signal(self) -> bool {
        matches!(self, Profile::Legacy | Profile::Single | Profile::Dual)
    }

    /// (packet header, column header, column footer, packet footer) bytes.
    fn framing(self) -> (usize, usize, usize, usize) {
        match self {
            Profile::Legacy => (0, 16, 4, 0),
            _ => (32, 12, 0, 32),
        }
    }

    /// One pixel's channels: (range mm, reflectivity, signal, near-IR) of the first
    /// return and (range, reflectivity, signal) of the second (0 where the profile has
    /// none), as the Ouster packet format lays them out.
    fn pixel(self, b: &[u8]) -> ([u32; 4], [u32; 3]) {
        let u16_at = |o: usize| u32::from(u16::from_le_bytes([b[o], b[o + 1]]));
        let u32_at = |o: usize| u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        match self {
            Profile::Legacy => ([u32_at(0) & 0x000F_FFFF, u32::from(b[4]), u16_at(6), u16_at(8)], [0; 3]),
            Profile::Single => ([u32_at(0) & 0x0007_FFFF, u32::from(b[4]), u16_at(6), u16_at(8)], [0; 3]),
            Profile::Dual => (
                [u32_at(0) & 0x0007_FFFF, u32::from(b[3]), u16_at(8), u16_at(12)],
                [u32_at(4) & 0x0007_FFFF, u32::from(b[7]), u16_at(10)],
            ),
            // Range in units of 8 mm, near-IR in units of 16.
            Profile::LowData => ([(u16_at(0) & 0x7FFF) << 3, u32::from(b[2]), 0, u32::from(b[3]) << 4], [0; 3]),
            Profile::LowDataDual => (
                [(u16_at(0) & 0x7FFF) << 3, u32::from(b[2]), 0, u32::from(b[3]) << 4],
                [(u16_at(4) & 0x7FFF) << 3, u32::from(b[6]), 0],
            ),
        }
    }
}

/// What the metadata JSON says about the sensor (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct SensorInfo {
    pub prod_line: String,
    /// `prod_sn`, when the metadata has one (checked against non-legacy packets).
    pub prod_sn: Option<u64>,
    /// `initialization_id`, when the metadata has one (likewise).
    pub init_id: Option<u32>,
    pub profile: Profile,
    pub pixels_per_column: usize,
    pub columns_per_packet: usize,
    pub columns_per_frame: usize,
    /// First and last column the sensor sends (inclusive).
    pub column_window: (usize, usize),
    /// `udp_port_lidar`; `None` (or 0 in the file): any port.
    pub udp_port_lidar: Option<u16>,
    pub beam_altitude_deg: Vec<f64>,
    pub beam_azimuth_deg: Vec<f64>,
    /// Row-major 4×4, millimetres.
    pub beam_to_lidar: [f64; 16],
    /// Row-major 4×4, millimetres.
    pub lidar_to_sensor: [f64; 16],
}

const IDENTITY: [f64; 16] = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];

impl SensorInfo {
    /// Reads a metadata JSON file.
    ///
    /// # Errors
    /// [`IoError`] naming the file and the key that is missing or wrong.
    pub fn read(path: &Path) -> Result<Self, IoError> {
        let text = std::fs::read_to_string(path).map_err(|error| IoError::Io { path: path.to_path_buf(), error })?;
        Self::parse(path, &text)
    }

    /// Parses metadata JSON text (`path` names it in errors).
    ///
    /// # Errors
    /// [`IoError::BadHeader`] naming the key that is missing or wrong,
    /// [`IoError::Unsupported`] for a profile or header type this decoder does not know.
    pub fn parse(path: &Path, text: &str) -> Result<Self, IoError> {
        let v: Value = serde_json::from_str(text).map_err(|e| IoError::BadHeader {
            path: path.to_path_buf(),
            at: At::Line(e.line()),
            what: format!("not JSON: {e}"),
        })?;
        let m = Meta { path, v: &v };
        let nested = v.get("lidar_data_format").is_some();
        let (fmt_key, beams, lidar, config, sensor) = if nested {
            ("lidar_data_format", "beam_intrinsics", "lidar_intrinsics", "config_params", "sensor_info")
        } else {
            ("data_format", "", "", "", "")
        };
        let fmt = m.object(&[fmt_key])?;
        let f = Meta { path, v: fmt };
        let profile_name = f.opt_str("udp_profile_lidar").unwrap_or("LEGACY");
        let profile = Profile::from_name(profile_name).ok_or_else(|| IoError::Unsupported {
            path: path.to_path_buf(),
            what: format!(
                "{fmt_key}.udp_profile_lidar '{profile_name}' (this decoder reads {})",
                Profile::ALL.map(Profile::name).join(", ")
            ),
        })?;
        if let Some(h) = f.opt_str("header_type") {
            if h != "STANDARD" {
                return Err(IoError::Unsupported {
                    path: path.to_path_buf(),
                    what: format!("{fmt_key}.header_type '{h}' (only STANDARD)"),
                });
            }
        }
        // Bounds well above any sensor's (128 beams, 2048 columns), so that a corrupt
        // file cannot size a frame of billions of pixels.
        let pixels_per_column = f.count("pixels_per_column", fmt_key, 512)?;
        let columns_per_frame = f.count("columns_per_frame", fmt_key, 8192)?;
        let columns_per_packet = f.count("columns_per_packet", fmt_key, columns_per_frame)?;
        let window = match fmt.get("column_window") {
            None => (0, columns_per_frame - 1),
            Some(w) => {
                let w: Option<Vec<usize>> =
                    w.as_array().map(|a| a.iter().filter_map(|x| x.as_u64().map(|x| x as usize)).collect());
                match w.as_deref() {
                    Some(&[a, b]) if a < columns_per_frame && b < columns_per_frame => (a, b),
                    _ => {
                        return Err(
                            m.bad(&format!("{fmt_key}.column_window"), "two column indices below columns_per_frame")
                        )
                    }
                }
            }
        };
        let at = |group: &str, key: &str| if group.is_empty() { key.to_string() } else { format!("{group}.{key}") };
        let group = |g: &str| if g.is_empty() { Ok(&v) } else { m.object(&[g]) };
        let b = Meta { path, v: group(beams)? };
        let beam_altitude_deg =
            b.numbers(&at(beams, "beam_altitude_angles"), "beam_altitude_angles", pixels_per_column)?;
        let beam_azimuth_deg =
            b.numbers(&at(beams, "beam_azimuth_angles"), "beam_azimuth_angles", pixels_per_column)?;
        let beam_to_lidar = match b.v.get("beam_to_lidar_transform") {
            Some(_) => b.matrix(&at(beams, "beam_to_lidar_transform"), "beam_to_lidar_transform")?,
            None => {
                let n =
                    b.v.get("lidar_origin_to_beam_origin_mm")
                        .and_then(Value::as_f64)
                        .ok_or_else(|| m.bad(&at(beams, "lidar_origin_to_beam_origin_mm"), "a number (mm)"))?;
                let mut t = IDENTITY;
                t[3] = n;
                t
            }
        };
        let l = Meta { path, v: group(lidar)? };
        let lidar_to_sensor = match l.v.get("lidar_to_sensor_transform") {
            Some(_) => l.matrix(&at(lidar, "lidar_to_sensor_transform"), "lidar_to_sensor_transform")?,
            None => IDENTITY,
        };
        let c = if config.is_empty() { Some(&v) } else { v.get(config) };
        let udp_port_lidar = c
            .and_then(|c| c.get("udp_port_lidar"))
            .and_then(Value::as_u64)
            .and_then(|p| u16::try_from(p).ok())
            .filter(|&p| p != 0);
        let s = if sensor.is_empty() { Some(&v) } else { v.get(sensor) };
        let text_or_number = |x: &Value| x.as_u64().or_else(|| x.as_str().and_then(|s| s.trim().parse().ok()));
        let prod_sn = s.and_then(|s| s.get("prod_sn")).and_then(text_or_number).filter(|&n| n != 0);
        let init_id = s
            .and_then(|s| s.get("initialization_id"))
            .and_then(text_or_number)
            .and_then(|n| u32::try_from(n).ok())
            .filter(|&n| n != 0);
        let prod_line = s.and_then(|s| s.get("prod_line")).and_then(Value::as_str).unwrap_or("").to_string();
        Ok(Self {
            prod_line,
            prod_sn,
            init_id,
            profile,
            pixels_per_column,
            columns_per_packet,
            columns_per_frame,
            column_window: window,
            udp_port_lidar,
            beam_altitude_deg,
            beam_azimuth_deg,
            beam_to_lidar,
            lidar_to_sensor,
        })
    }

    /// Bytes of one lidar packet.
    pub fn lidar_packet_bytes(&self) -> usize {
        let (ph, ch, cf, pf) = self.profile.framing();
        ph + self.columns_per_packet * (ch + self.pixels_per_column * self.profile.pixel_bytes() + cf) + pf
    }

    /// Columns of the column window.
    fn window_columns(&self) -> usize {
        let (a, b) = self.column_window;
        if a <= b {
            b - a + 1
        } else {
            self.columns_per_frame - a + b + 1
        }
    }

    fn in_window(&self, col: usize) -> bool {
        let (a, b) = self.column_window;
        if a <= b {
            (a..=b).contains(&col)
        } else {
            col >= a || col <= b
        }
    }

    /// Each pixel's unit direction and offset (metres, sensor frame), row-major
    /// `pixels_per_column × columns_per_frame`: the point is `direction · range + offset`.
    pub fn xyz_lut(&self) -> XyzLut {
        let (w, h) = (self.columns_per_frame, self.pixels_per_column);
        let b = &self.beam_to_lidar;
        let (bx, bz) = (b[3], b[11]);
        let dist = if bz != 0.0 { bx.hypot(bz) } else { bx };
        let t = &self.lidar_to_sensor;
        let rot = |v: [f64; 3]| -> [f64; 3] {
            std::array::from_fn(|r| t[4 * r] * v[0] + t[4 * r + 1] * v[1] + t[4 * r + 2] * v[2])
        };
        let mut dirs = Vec::with_capacity(w * h);
        let mut offs = Vec::with_capacity(w * h);
        for row in 0..h {
            let az = -self.beam_azimuth_deg[row].to_radians();
            let alt = self.beam_altitude_deg[row].to_radians();
            for col in 0..w {
                let enc = std::f64::consts::TAU * (1.0 - col as f64 / w as f64);
                let d = [(enc + az).cos() * alt.cos(), (enc + az).sin() * alt.cos(), alt.sin()];
                let o = [bx * enc.cos() - d[0] * dist, bx * enc.sin() - d[1] * dist, -d[2] * dist + bz];
                let (d, o) = (rot(d), rot(o));
                dirs.push(d.map(|x| x * 1e-3));
                offs.push([(o[0] + t[3]) * 1e-3, (o[1] + t[7]) * 1e-3, (o[2] + t[11]) * 1e-3]);
            }
        }
        (dirs, offs)
    }
}

/// A JSON object being read, for errors that name the file and the key.
struct Meta<'a> {
    path: &'a Path,
    v: &'a Value,
}

impl<'a> Meta<'a> {
    fn bad(&self, key: &str, want: &str) -> IoError {
        IoError::BadHeader {
            path: self.path.to_path_buf(),
            at: At::Byte(0),
            what: format!("metadata '{key}': expected {want}"),
        }
    }

    fn object(&self, keys: &[&str]) -> Result<&'a Value, IoError> {
        let mut v = self.v;
        for k in keys {
            v = v.get(*k).filter(|x| x.is_object()).ok_or_else(|| self.bad(&keys.join("."), "an object"))?;
        }
        Ok(v)
    }

    fn opt_str(&self, key: &str) -> Option<&'a str> {
        self.v.get(key).and_then(Value::as_str)
    }

    fn count(&self, key: &str, group: &str, max: usize) -> Result<usize, IoError> {
        self.v
            .get(key)
            .and_then(Value::as_u64)
            .filter(|&n| (1..=max as u64).contains(&n))
            .map(|n| n as usize)
            .ok_or_else(|| self.bad(&format!("{group}.{key}"), &format!("a count from 1 to {max}")))
    }

    fn numbers(&self, name: &str, key: &str, n: usize) -> Result<Vec<f64>, IoError> {
        let v: Option<Vec<f64>> =
            self.v.get(key).and_then(Value::as_array).map(|a| a.iter().filter_map(Value::as_f64).collect());
        match v {
            Some(v) if v.len() == n && v.iter().all(|x| x.is_finite()) => Ok(v),
            _ => Err(self.bad(name, &format!("{n} finite numbers (one per pixel of a column)"))),
        }
    }

    fn matrix(&self, name: &str, key: &str) -> Result<[f64; 16], IoError> {
        let v = self.numbers(name, key, 16)?;
        Ok(std::array::from_fn(|i| v[i]))
    }
}

/// One rotation's pixels, row-major `height × width` (row = beam, column = measurement
/// id), as the packets gave them.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub frame_id: u16,
    /// When the capture recorded the frame's first packet (ns since the epoch, the
    /// capturing host's clock); 0 when the capture has no timestamps.
    pub capture_ns: u64,
    pub width: usize,
    pub height: usize,
    /// Per column: its timestamp (ns, the sensor's clock); 0 for a column not received.
    pub timestamp_ns: Vec<u64>,
    /// Per column: whether it arrived (valid).
    pub received: Vec<bool>,
    pub range_mm: Vec<u32>,
    pub reflectivity: Vec<u16>,
    /// Signal photons (`None` for the low-data profiles).
    pub signal: Option<Vec<u16>>,
    pub near_ir: Vec<u16>,
    /// The second return of a dual profile: range, reflectivity, signal.
    pub second: Option<SecondReturn>,
    /// Whether every column of the metadata's column window arrived.
    pub complete: bool,
}

impl Frame {
    fn new(frame_id: u16, info: &SensorInfo) -> Self {
        let (w, h) = (info.columns_per_frame, info.pixels_per_column);
        let p = info.profile;
        Self {
            frame_id,
            capture_ns: 0,
            width: w,
            height: h,
            timestamp_ns: vec![0; w],
            received: vec![false; w],
            range_mm: vec![0; w * h],
            reflectivity: vec![0; w * h],
            signal: p.has_signal().then(|| vec![0; w * h]),
            near_ir: vec![0; w * h],
            second: p.dual().then(|| (vec![0; w * h], vec![0; w * h], p.has_signal().then(|| vec![0; w * h]))),
            complete: false,
        }
    }

    /// Columns received.
    pub fn columns(&self) -> usize {
        self.received.iter().filter(|&&r| r).count()
    }
}

/// The second return of a dual profile: range (mm), reflectivity, signal (`None` for
/// the low-data profile).
pub type SecondReturn = (Vec<u32>, Vec<u16>, Option<Vec<u16>>);

/// Per pixel, its direction and offset: [`SensorInfo::xyz_lut`].
pub type XyzLut = (Vec<[f64; 3]>, Vec<[f64; 3]>);

/// A frame's cloud and its time (ns since the epoch).
pub type FrameCloud = (Cloud, u64);

/// Which returns of a dual profile become points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Returns {
    /// The first (strongest) return: one point per pixel, organised.
    #[default]
    First,
    /// The second return: one point per pixel, organised.
    Second,
    /// Both, the second after the first (not organised), with a `return` extra.
    Both,
}

/// What a capture held besides the frames.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct CaptureStats {
    /// Link-layer frames in the file.
    pub captured: usize,
    /// UDP datagrams (after reassembly).
    pub datagrams: usize,
    /// Datagrams put together from IP fragments.
    pub reassembled: usize,
    pub lidar_packets: usize,
    /// Datagrams on the lidar port of another size than the profile's packet (another
    /// profile, a truncated capture).
    pub wrong_size: usize,
    /// Datagrams on other ports (IMU packets among them).
    pub other_port: usize,
    /// Frames that are not UDP over IP (ARP, TCP, …) or that do not parse.
    pub not_udp: usize,
    /// Lidar packets of another sensor session (initialisation id or serial number).
    pub id_mismatch: usize,
    /// Columns flagged invalid by the sensor, or with a measurement id outside the window.
    pub bad_columns: usize,
    /// Columns that came twice (the later copy is kept).
    pub duplicate_columns: usize,
    pub frames: usize,
    pub incomplete_frames: usize,
    /// Where the file ends inside a record (the records before it are decoded).
    pub truncated_at: Option<u64>,
}

/// Whether `head` starts a pcap or pcapng file.
pub fn is_capture(head: &[u8]) -> bool {
    const MAGICS: [[u8; 4]; 5] = [
        [0xd4, 0xc3, 0xb2, 0xa1],
        [0xa1, 0xb2, 0xc3, 0xd4],
        [0x4d, 0x3c, 0xb2, 0xa1],
        [0xa1, 0xb2, 0x3c, 0x4d],
        [0x0a, 0x0d, 0x0d, 0x0a],
    ];
    MAGICS.iter().any(|m| head.starts_with(m))
}

/// The metadata file beside a capture: `NAME.json` for `NAME.pcap` (or `.pcapng`).
pub fn default_metadata(capture: &Path) -> PathBuf {
    capture.with_extension("json")
}

/// Decodes every frame of a capture (see the module docs).
///
/// # Errors
/// [`IoError`] for a file that is not a capture, a corrupt record header, a link type
/// this reader does not slice, or a capture whose every lidar packet belongs to another
/// sensor session than `info`'s.
pub fn read_capture(path: &Path, bytes: &[u8], info: &SensorInfo) -> Result<(Vec<Frame>, CaptureStats), IoError> {
    let mut frames = Vec::new();
    let stats = read_capture_with(path, bytes, info, &mut |f| frames.push(f))?;
    Ok((frames, stats))
}

/// [`read_capture`] handing each frame to `sink` as soon as it is closed (at most two are
/// held at once), so that a long capture streams in bounded memory.
///
/// # Errors
/// As [`read_capture`].
pub fn read_capture_with(
    path: &Path,
    bytes: &[u8],
    info: &SensorInfo,
    sink: &mut dyn FnMut(Frame),
) -> Result<CaptureStats, IoError> {
    read_capture_from(path, &mut &bytes[..], info, sink)
}

/// [`read_capture_with`] reading the capture from `reader` a window at a time (a few MB
/// held, whatever the file's size).
///
/// # Errors
/// As [`read_capture`], and [`IoError::Io`] when reading fails.
pub fn read_capture_from(
    path: &Path,
    reader: &mut dyn Read,
    info: &SensorInfo,
    sink: &mut dyn FnMut(Frame),
) -> Result<CaptureStats, IoError> {
    let mut dec = Decoder::new(info);
    let mut pool = IpDefragPool::<(), ()>::new();
    let mut on_frame =
        |link: DataLink, data: &[u8], at: std::time::Duration, dec: &mut Decoder<'_>| -> Result<(), IoError> {
            dec.stats.captured += 1;
            let (port, whole);
            let payload: &[u8] = match udp_payload(link, data, &mut pool, path)? {
                Udp::Whole(p, body) => {
                    port = p;
                    body
                }
                Udp::Reassembled(p, body) => {
                    dec.stats.reassembled += 1;
                    port = p;
                    whole = body;
                    &whole
                }
                Udp::Pending => return Ok(()),
                Udp::Other => {
                    dec.stats.not_udp += 1;
                    return Ok(());
                }
            };
            dec.stats.datagrams += 1;
            if info.udp_port_lidar.is_some_and(|p| p != port) {
                dec.stats.other_port += 1;
                return Ok(());
            }
            if payload.len() != info.lidar_packet_bytes() && info.udp_port_lidar.is_none() {
                // Without a lidar port, a datagram of another size is not taken for one.
                dec.stats.other_port += 1;
                return Ok(());
            }
            dec.push(payload, u64::try_from(at.as_nanos()).unwrap_or(u64::MAX));
            for f in dec.take_done() {
                sink(f);
            }
            Ok(())
        };
    let mut win = Window { reader, buf: Vec::new(), pos: 0, base: 0, eof: false, chunk: 64 << 10 };
    win.more(path)?;
    let incomplete = |e: &pcap_file::PcapError| matches!(e, pcap_file::PcapError::IncompleteBuffer);
    if win.data().starts_with(&[0x0a, 0x0d, 0x0d, 0x0a]) {
        let mut parser = loop {
            match PcapNgParser::new(win.data()) {
                Ok((rest, parser)) => {
                    let used = win.data().len() - rest.len();
                    win.pos += used;
                    break parser;
                }
                Err(e) if incomplete(&e) && !win.eof => win.more(path)?,
                Err(e) => return Err(corrupt(path, 0, &format!("pcapng header: {e}"))),
            }
        };
        loop {
            if win.done(path)? {
                break;
            }
            let offset = win.offset();
            let data = win.data();
            let (rest, block) = match parser.next_block(data) {
                Ok(x) => x,
                Err(e) if incomplete(&e) => {
                    if win.eof {
                        dec.stats.truncated_at = Some(offset);
                        break;
                    }
                    win.more(path)?;
                    continue;
                }
                Err(e) => return Err(corrupt(path, offset, &format!("pcapng block: {e}"))),
            };
            let used = data.len() - rest.len();
            let packet = match &block {
                Block::EnhancedPacket(p) => Some((p.interface_id as usize, &p.data[..], p.timestamp)),
                Block::SimplePacket(p) => Some((0, &p.data[..], std::time::Duration::ZERO)),
                Block::Packet(p) => {
                    Some((usize::from(p.interface_id), &p.data[..], std::time::Duration::from_micros(p.timestamp)))
                }
                _ => None,
            };
            if let Some((iface, data, at)) = packet {
                let link = parser.interfaces().get(iface).map(|i| i.linktype).ok_or_else(|| {
                    corrupt(path, offset, &format!("packet of interface {iface}, which no interface block describes"))
                })?;
                on_frame(link, data, at, &mut dec)?;
            }
            win.pos += used;
        }
    } else {
        let parser = loop {
            match PcapParser::new(win.data()) {
                Ok((rest, parser)) => {
                    let used = win.data().len() - rest.len();
                    win.pos += used;
                    break parser;
                }
                Err(e) if incomplete(&e) && !win.eof => win.more(path)?,
                Err(e) => return Err(corrupt(path, 0, &format!("pcap header: {e}"))),
            }
        };
        let link = parser.header().datalink;
        loop {
            if win.done(path)? {
                break;
            }
            let offset = win.offset();
            let data = win.data();
            match parser.next_packet(data) {
                Ok((rest, pkt)) => {
                    let used = data.len() - rest.len();
                    on_frame(link, &pkt.data, pkt.timestamp, &mut dec)?;
                    win.pos += used;
                }
                Err(e) if incomplete(&e) => {
                    if win.eof {
                        dec.stats.truncated_at = Some(offset);
                        break;
                    }
                    win.more(path)?;
                }
                Err(e) => return Err(corrupt(path, offset, &format!("pcap record: {e}"))),
            }
        }
    }
    let (rest, stats) = dec.finish(path)?;
    for f in rest {
        sink(f);
    }
    Ok(stats)
}

/// Turns lidar packets into frames, whatever carried them (a capture's UDP datagrams, a
/// bag's packet messages): checks each packet's size and sensor session, and assembles
/// its columns.
pub struct Decoder<'a> {
    info: &'a SensorInfo,
    asm: Assembler<'a>,
    /// What the packets held so far.
    pub stats: CaptureStats,
    seen_ids: Option<(u32, u64)>,
}

impl<'a> Decoder<'a> {
    pub fn new(info: &'a SensorInfo) -> Self {
        Self {
            info,
            asm: Assembler { info, open: Vec::new(), done: Vec::new() },
            stats: CaptureStats::default(),
            seen_ids: None,
        }
    }

    /// One lidar packet (the UDP payload), recorded at `capture_ns` (ns since the epoch; 0:
    /// unknown). A packet of another size than the profile's is counted, not decoded.
    pub fn push(&mut self, payload: &[u8], capture_ns: u64) {
        let info = self.info;
        if payload.len() != info.lidar_packet_bytes() {
            self.stats.wrong_size += 1;
            return;
        }
        if info.profile != Profile::Legacy {
            let init = u32::from_le_bytes([payload[4], payload[5], payload[6], 0]);
            let sn = u64::from_le_bytes([payload[7], payload[8], payload[9], payload[10], payload[11], 0, 0, 0]);
            let init_bad = info.init_id.is_some_and(|i| i != init);
            let sn_bad = info.prod_sn.is_some_and(|s| s != sn);
            if init_bad || sn_bad {
                self.stats.id_mismatch += 1;
                self.seen_ids.get_or_insert((init, sn));
                return;
            }
        }
        self.stats.lidar_packets += 1;
        self.asm.packet(payload, capture_ns, &mut self.stats);
    }

    /// The frames closed since the last call, oldest first: a frame closes when packets of
    /// a third rotation arrive.
    pub fn take_done(&mut self) -> Vec<Frame> {
        let done = std::mem::take(&mut self.asm.done);
        self.stats.frames += done.len();
        self.stats.incomplete_frames += done.iter().filter(|f| !f.complete).count();
        done
    }

    /// Closes every open frame and returns the frames not yet taken, oldest first: what a
    /// silent sensor has sent so far.
    pub fn flush(&mut self) -> Vec<Frame> {
        self.asm.close_all();
        self.take_done()
    }

    /// The frames not yet taken, oldest first (every frame still open is closed), and
    /// the counts.
    ///
    /// # Errors
    /// [`IoError::BadHeader`] (naming `path`) when every lidar packet came from another
    /// sensor session than the metadata's: its beam angles would place the points wrong.
    pub fn finish(mut self, path: &Path) -> Result<(Vec<Frame>, CaptureStats), IoError> {
        let frames = self.flush();
        let (info, st) = (self.info, self.stats);
        if st.lidar_packets == 0 && st.id_mismatch > 0 {
            let (init, sn) = self.seen_ids.unwrap_or_default();
            return Err(IoError::BadHeader {
                path: path.to_path_buf(),
                at: At::Byte(0),
                what: format!(
                    "every lidar packet ({}) is from another sensor session than the metadata's: packets have initialization_id {init}, prod_sn {sn}; metadata {}, {}",
                    st.id_mismatch,
                    info.init_id.map_or("none".into(), |i| i.to_string()),
                    info.prod_sn.map_or("none".into(), |s| s.to_string()),
                ),
            });
        }
        Ok((frames, st))
    }
}

/// Clouds of frames, each with its time ([`frame_stamp`]).
pub fn frame_clouds(frames: &[Frame], info: &SensorInfo, returns: Returns) -> Vec<FrameCloud> {
    let lut = info.xyz_lut();
    frames.iter().map(|f| (frame_cloud(f, &lut, returns), frame_stamp(f))).collect()
}

/// A frame's time (ns since the epoch): when the capture recorded its first packet, else
/// the sensor's time of its first column ([`sensor_stamp`]).
pub fn frame_stamp(f: &Frame) -> u64 {
    if f.capture_ns > 0 {
        f.capture_ns
    } else {
        sensor_stamp(f)
    }
}

/// The sensor's own time of a frame's first received column (ns; 0 when no column
/// arrived): on the sensor's clock, which is the epoch's time when the sensor is
/// synchronised by PTP (TAI, not UTC, on most grandmasters) or by a GNSS sync pulse, and
/// the time since its boot otherwise.
pub fn sensor_stamp(f: &Frame) -> u64 {
    f.received.iter().position(|&r| r).map_or(0, |c| f.timestamp_ns[c])
}

/// The part of a capture being parsed: `buf[pos..]` is unparsed, `buf[0]` is at file
/// offset `base`.
struct Window<'r> {
    reader: &'r mut dyn Read,
    buf: Vec<u8>,
    pos: usize,
    base: u64,
    eof: bool,
    /// Bytes the next read asks for: from 64 KiB, doubling to [`WINDOW`].
    chunk: usize,
}

/// Bytes read at a time, at most.
const WINDOW: usize = 4 << 20;
/// A record (pcap) or block (pcapng) larger than this is corrupt: no capture holds one.
const MAX_RECORD: usize = 64 << 20;

impl Window<'_> {
    fn data(&self) -> &[u8] {
        &self.buf[self.pos..]
    }

    fn offset(&self) -> u64 {
        self.base + self.pos as u64
    }

    /// Whether the input is used up; refills an empty window while more may come.
    fn done(&mut self, path: &Path) -> Result<bool, IoError> {
        while self.data().is_empty() {
            if self.eof {
                return Ok(true);
            }
            self.more(path)?;
        }
        Ok(false)
    }

    /// Reads more: drops what was parsed, appends up to `chunk` bytes; at the end of the
    /// input, sets `eof`.
    fn more(&mut self, path: &Path) -> Result<(), IoError> {
        if self.pos > 0 {
            self.buf.drain(..self.pos);
            self.base += self.pos as u64;
            self.pos = 0;
        }
        if self.buf.len() > MAX_RECORD {
            return Err(corrupt(path, self.base, &format!("a record of more than {} MiB", MAX_RECORD >> 20)));
        }
        let (have, want) = (self.buf.len(), self.chunk);
        self.chunk = (self.chunk * 2).min(WINDOW);
        self.buf.resize(have + want, 0);
        let mut got = 0;
        while got < want {
            match self.reader.read(&mut self.buf[have + got..]) {
                Ok(0) => break,
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(error) => return Err(IoError::Io { path: path.to_path_buf(), error }),
            }
        }
        self.buf.truncate(have + got);
        if got == 0 {
            self.eof = true;
        }
        Ok(())
    }
}

fn corrupt(path: &Path, offset: u64, what: &str) -> IoError {
    IoError::Corrupt { path: path.to_path_buf(), at: At::Byte(offset), what: what.to_string() }
}

/// What one link-layer frame holds.
enum Udp<'a> {
    /// A whole datagram: destination port, payload.
    Whole(u16, &'a [u8]),
    /// The last fragment of a datagram, which is now whole.
    Reassembled(u16, Vec<u8>),
    /// A fragment still waiting for the rest of its datagram.
    Pending,
    /// Not UDP over IP, or not parseable.
    Other,
}

/// Slices a link-layer frame down to its UDP datagram, through the fragment pool.
fn udp_payload<'a>(
    link: DataLink,
    data: &'a [u8],
    pool: &mut IpDefragPool<(), ()>,
    path: &Path,
) -> Result<Udp<'a>, IoError> {
    let sliced = match link {
        DataLink::ETHERNET => SlicedPacket::from_ethernet(data),
        // Linux cooked headers are read by hand: the protocol field is an EtherType
        // whatever the ARPHRD type says (recorders, the Ouster SDK's among them, write 0).
        DataLink::LINUX_SLL => match data.get(14..) {
            Some([a, b, rest @ ..]) => SlicedPacket::from_ether_type(EtherType(u16::from_be_bytes([*a, *b])), rest),
            _ => return Ok(Udp::Other),
        },
        DataLink::RAW | DataLink::IPV4 | DataLink::IPV6 => SlicedPacket::from_ip(data),
        DataLink::LINUX_SLL2 => match data.get(20..) {
            Some(rest) => SlicedPacket::from_ether_type(EtherType(u16::from_be_bytes([data[0], data[1]])), rest),
            None => return Ok(Udp::Other),
        },
        DataLink::NULL | DataLink::LOOP => match data.get(4..) {
            Some(rest) => SlicedPacket::from_ip(rest),
            None => return Ok(Udp::Other),
        },
        other => {
            return Err(IoError::Unsupported {
                path: path.to_path_buf(),
                what: format!("capture link type {other:?} (Ethernet, Linux cooked, raw IP and loopback are read)"),
            })
        }
    };
    let Ok(sliced) = sliced else { return Ok(Udp::Other) };
    let Some(ip) = sliced.net.as_ref().and_then(|n| n.ip_payload_ref()) else { return Ok(Udp::Other) };
    if ip.ip_number != IpNumber::UDP {
        return Ok(Udp::Other);
    }
    if ip.fragmented {
        return Ok(match pool.process_sliced_packet(&sliced, (), ()) {
            Ok(Some(whole)) if whole.ip_number == IpNumber::UDP && whole.payload.len() >= 8 => {
                let port = u16::from_be_bytes([whole.payload[2], whole.payload[3]]);
                let len = usize::from(u16::from_be_bytes([whole.payload[4], whole.payload[5]]));
                let end = if (8..=whole.payload.len()).contains(&len) { len } else { whole.payload.len() };
                let body = whole.payload[8..end].to_vec();
                pool.return_buf(whole);
                Udp::Reassembled(port, body)
            }
            Ok(Some(_)) | Err(_) => Udp::Other,
            Ok(None) => Udp::Pending,
        });
    }
    Ok(match &sliced.transport {
        Some(etherparse::TransportSlice::Udp(u)) => Udp::Whole(u.destination_port(), u.payload()),
        _ => Udp::Other,
    })
}

/// Puts columns into frames: at most two frames are open at once (packets of the next
/// rotation can overtake the last ones of this one); a third closes the oldest.
struct Assembler<'a> {
    info: &'a SensorInfo,
    /// Open frames, oldest first.
    open: Vec<Frame>,
    done: Vec<Frame>,
}

impl Assembler<'_> {
    fn frame(&mut self, id: u16) -> &mut Frame {
        let at = match self.open.iter().position(|f| f.frame_id == id) {
            Some(at) => at,
            None => {
                if self.open.len() >= 2 {
                    let old = self.open.remove(0);
                    self.close(old);
                }
                self.open.push(Frame::new(id, self.info));
                self.open.len() - 1
            }
        };
        &mut self.open[at]
    }

    /// Only columns of the window are ever received ([`Assembler::packet`]).
    fn close(&mut self, mut f: Frame) {
        f.complete = f.columns() == self.info.window_columns();
        self.done.push(f);
    }

    fn close_all(&mut self) {
        for f in std::mem::take(&mut self.open) {
            self.close(f);
        }
    }

    fn packet(&mut self, p: &[u8], capture_ns: u64, st: &mut CaptureStats) {
        let info = self.info;
        let prof = info.profile;
        let (ph, ch, cf, _) = prof.framing();
        let (h, px) = (info.pixels_per_column, prof.pixel_bytes());
        let col_bytes = ch + h * px + cf;
        // A legacy packet's frame id is in each column header; the SDK reads the first
        // column's (and writes only that one), as for the packet header of the others.
        let packet_frame = match prof {
            Profile::Legacy => u16::from_le_bytes([p[10], p[11]]),
            _ => u16::from_le_bytes([p[2], p[3]]),
        };
        for c in 0..info.columns_per_packet {
            let col = &p[ph + c * col_bytes..ph + (c + 1) * col_bytes];
            let ts = u64::from_le_bytes(std::array::from_fn(|i| col[i]));
            let mid = usize::from(u16::from_le_bytes([col[8], col[9]]));
            let (frame_id, valid) = match prof {
                // The sensor writes 0xFFFFFFFF for a good column; the SDK, bit 0.
                Profile::Legacy => {
                    let status = u32::from_le_bytes(std::array::from_fn(|i| col[col_bytes - 4 + i]));
                    (packet_frame, status & 1 == 1)
                }
                _ => (packet_frame, u16::from_le_bytes([col[10], col[11]]) & 1 == 1),
            };
            if !valid || mid >= info.columns_per_frame || !info.in_window(mid) {
                st.bad_columns += 1;
                continue;
            }
            let f = self.frame(frame_id);
            if f.capture_ns == 0 {
                f.capture_ns = capture_ns;
            }
            if f.received[mid] {
                st.duplicate_columns += 1;
            }
            f.received[mid] = true;
            f.timestamp_ns[mid] = ts;
            let w = f.width;
            for row in 0..h {
                let (a, b) = prof.pixel(&col[ch + row * px..ch + (row + 1) * px]);
                let i = row * w + mid;
                f.range_mm[i] = a[0];
                f.reflectivity[i] = a[1] as u16;
                if let Some(s) = &mut f.signal {
                    s[i] = a[2] as u16;
                }
                f.near_ir[i] = a[3] as u16;
                if let Some((r2, refl2, s2)) = &mut f.second {
                    r2[i] = b[0];
                    refl2[i] = b[1] as u16;
                    if let Some(s2) = s2 {
                        s2[i] = b[2] as u16;
                    }
                }
            }
        }
    }
}

/// A frame's points (see the module docs for the layout and attributes); `lut` is
/// [`SensorInfo::xyz_lut`].
pub fn frame_cloud(frame: &Frame, lut: &XyzLut, returns: Returns) -> Cloud {
    let (dirs, offs) = lut;
    let n = frame.width * frame.height;
    type Layer<'f> = (u8, &'f [u32], &'f [u16], Option<&'f Vec<u16>>);
    let layers: Vec<Layer<'_>> = {
        let first = (1u8, &frame.range_mm[..], &frame.reflectivity[..], frame.signal.as_ref());
        let second = frame.second.as_ref().map(|(r, f, s)| (2u8, &r[..], &f[..], s.as_ref()));
        match (returns, second) {
            (Returns::First, _) | (_, None) => vec![first],
            (Returns::Second, Some(s)) => vec![s],
            (Returns::Both, Some(s)) => vec![first, s],
        }
    };
    let total = n * layers.len();
    let mut xyz = Vec::with_capacity(total);
    let mut intensity = Vec::with_capacity(total);
    let (mut t, mut ring, mut range, mut refl, mut nir, mut ret) = (
        Vec::with_capacity(total),
        Vec::with_capacity(total),
        Vec::with_capacity(total),
        Vec::with_capacity(total),
        Vec::with_capacity(total),
        Vec::new(),
    );
    for &(which, r, f, s) in &layers {
        for i in 0..n {
            let col = i % frame.width;
            let mm = r[i];
            if mm == 0 || !frame.received[col] || i >= dirs.len() {
                xyz.push([f64::NAN; 3]);
            } else {
                let (d, o) = (dirs[i], offs[i]);
                let m = f64::from(mm);
                xyz.push([d[0] * m + o[0], d[1] * m + o[1], d[2] * m + o[2]]);
            }
            intensity.push(f32::from(s.map_or(f[i], |s| s[i])));
            t.push(frame.timestamp_ns[col] as f64 * 1e-9);
            ring.push((i / frame.width) as f64);
            range.push(f64::from(mm) * 1e-3);
            refl.push(f64::from(f[i]));
            nir.push(f64::from(frame.near_ir[i]));
            if layers.len() > 1 {
                ret.push(f64::from(which));
            }
        }
    }
    let extra = |name: &str, datatype, values| Extra { name: name.into(), datatype, values };
    let mut cloud = Cloud::from_xyz(xyz);
    cloud.intensity = Some(intensity);
    cloud.extra = vec![
        extra("t", Scalar::F64, t),
        extra("ring", Scalar::U16, ring),
        extra("range", Scalar::F32, range),
        extra("reflectivity", Scalar::U16, refl),
        extra("near_ir", Scalar::U16, nir),
    ];
    if layers.len() > 1 {
        cloud.extra.push(extra("return", Scalar::U8, ret));
    } else {
        cloud.organised = Some(Organised { width: frame.width as u32, height: frame.height as u32 });
    }
    cloud
}

/// Reads a capture and its metadata into one cloud per frame, each with its time
/// ([`frame_stamp`]), and what the capture held.
///
/// # Errors
/// As [`SensorInfo::read`] and [`read_capture`].
pub fn read_frames(
    capture: &Path,
    metadata: &Path,
    returns: Returns,
) -> Result<(Vec<FrameCloud>, CaptureStats, SensorInfo), IoError> {
    let mut clouds = Vec::new();
    let (stats, info) = read_frames_with(capture, metadata, returns, &mut |c, t| clouds.push((c, t)))?;
    Ok((clouds, stats, info))
}

/// [`read_frames`] handing each frame's cloud to `sink` as it is decoded (bounded memory
/// whatever the capture's length).
///
/// # Errors
/// As [`read_frames`].
pub fn read_frames_with(
    capture: &Path,
    metadata: &Path,
    returns: Returns,
    sink: &mut dyn FnMut(Cloud, u64),
) -> Result<(CaptureStats, SensorInfo), IoError> {
    let info = SensorInfo::read(metadata)?;
    let mut file = std::fs::File::open(capture).map_err(|error| IoError::Io { path: capture.to_path_buf(), error })?;
    let lut = info.xyz_lut();
    let stats =
        read_capture_from(capture, &mut file, &info, &mut |f| sink(frame_cloud(&f, &lut, returns), frame_stamp(&f)))?;
    Ok((stats, info))
}
