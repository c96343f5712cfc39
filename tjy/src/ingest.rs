//! `tjy ingest`: point-cloud files in (LAS/LAZ, PCD, PLY, KITTI/nuScenes `.bin`, `.npy`),
//! one cloud out: a file (PLY, PCD, LAS/LAZ by extension), a PointCloud2 message in an
//! MCAP bag, and/or one PointCloud2 published on a topic.
//!
//! Several inputs are concatenated in the order given. An attribute present in only some
//! inputs is kept; the points of the other inputs get a fill value (intensity 0, colour
//! black, label 255 = ignore, normals and extras NaN): see [`tjy_cloud::Cloud::concat`].
//! NaN points (PCL's invalid pixels) are kept unless `--drop-non-finite`; LAS output needs
//! them dropped.

use crate::parse_backend;
use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;
use std::path::PathBuf;
use std::time::Duration;
use tjy_cloud::{Cloud, Encoding, ReadOptions, XyzType};
use tjy_graph::bag::{BagOptions, BagWriter};
use tjy_graph::{Backend, GraphContext, Qos};
use tjy_msgs::{Header, PointCloud2, RosMessage};

#[derive(Args, Debug)]
pub struct IngestArgs {
    /// Input files (.las .laz .pcd .ply .bin .npy; Ouster lidar packets in .pcap/.pcapng
    /// captures or ROS 1 bags of ouster-ros; the PointCloud2 messages of a ROS 1 bag, an
    /// .mcap file or a rosbag2 folder, one cloud each; the format is read from the magic
    /// bytes, else the extension), or with --drive, drive bags.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// The inputs are drive recordings (IP-S2 scans, GNSS, IMU, odometry, /tf_static):
    /// georeference them through lidar_ingest's core, as the node would live.
    #[arg(long)]
    pub drive: bool,
    /// With --drive: the map frame's WGS-84 origin `LAT,LON,ALT` (default: the first fix).
    #[arg(long, value_parser = parse_origin, requires = "drive")]
    pub map_origin: Option<tjy_lidar_ingest::geo::MapOrigin>,
    /// With --drive: a test-world truth folder (`tjy world generate`'s `truth/`): label
    /// every point with the class and instance of the surface its ray truly hit, matched
    /// by (scanner, scan, ray). Makes labelled laser clouds for training the segmenter.
    #[arg(long, requires = "drive")]
    pub truth: Option<PathBuf>,
    /// Output file: .ply, .pcd, .las or .laz. With `{}` in its name (`frames/{}.pcd`), each
    /// frame or bag message is written to a file of its own as it is read (`{}` becomes
    /// its index, 000000 on), instead of one file of everything.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The sensor_msgs/PointCloud2 topic of bag inputs (default: the bag's only one).
    #[arg(long)]
    pub bag_topic: Option<String>,
    /// Write PLY/PCD output as text instead of binary.
    #[arg(long)]
    pub ascii: bool,
    /// Write the cloud as one sensor_msgs/msg/PointCloud2 into a new MCAP bag folder.
    #[arg(long, requires = "topic")]
    pub to_bag: Option<PathBuf>,
    /// Topic of the message in --to-bag.
    #[arg(long)]
    pub topic: Option<String>,
    /// Publish the cloud once on this topic (reliable + transient local).
    #[arg(long)]
    pub publish: Option<String>,
    /// Transport for --publish.
    #[arg(long, default_value = "dds", value_parser = parse_backend)]
    pub transport: Backend,
    /// Seconds to wait for a first subscriber before publishing (it publishes anyway).
    #[arg(long, default_value_t = 2.0)]
    pub wait: f64,
    /// Seconds to stay up after publishing, so that late subscribers get the message
    /// (transient local is served by a live publisher).
    #[arg(long, default_value_t = 2.0)]
    pub linger: f64,
    /// frame_id of the PointCloud2 header.
    #[arg(long, default_value = "map")]
    pub frame: String,
    /// float32 instead of float64 x/y/z in the PointCloud2.
    #[arg(long)]
    pub xyz_f32: bool,
    /// Drop points whose x, y or z is NaN or infinite.
    #[arg(long)]
    pub drop_non_finite: bool,
    /// float32 values per point of .bin inputs (default: 5 for *.pcd.bin, else 4).
    #[arg(long)]
    pub bin_columns: Option<usize>,
    /// Do not attach SemanticKITTI labels found beside the inputs.
    #[arg(long)]
    pub no_sidecar_labels: bool,
    /// Metadata JSON of Ouster captures (default: NAME.json beside each NAME.pcap).
    #[arg(long)]
    pub ouster_meta: Option<PathBuf>,
    /// Which returns of a dual-return Ouster profile become points: first, second or both.
    #[arg(long, default_value = "first", value_parser = parse_returns)]
    pub ouster_returns: tjy_cloud::io::ouster::Returns,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

fn parse_returns(s: &str) -> Result<tjy_cloud::io::ouster::Returns, String> {
    use tjy_cloud::io::ouster::Returns;
    match s {
        "first" => Ok(Returns::First),
        "second" => Ok(Returns::Second),
        "both" => Ok(Returns::Both),
        _ => Err(format!("'{s}': expected first, second or both")),
    }
}

/// Where an input's Ouster packets are, if it holds them: told by its first bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Packets {
    /// A pcap or pcapng capture.
    Capture,
    /// A ROS 1 bag (of ouster-ros packets, or of PointCloud2 messages).
    Ros1Bag,
    /// An MCAP bag (a `.mcap` file or a rosbag2 folder) of PointCloud2 messages.
    Mcap,
}

fn packets_in(p: &std::path::Path) -> Option<Packets> {
    use std::io::Read;
    if p.is_dir() && p.join("metadata.yaml").exists() {
        return Some(Packets::Mcap);
    }
    let mut head = Vec::new();
    if let Ok(f) = std::fs::File::open(p) {
        let _ = f.take(16).read_to_end(&mut head);
    }
    if tjy_cloud::io::ouster::is_capture(&head) {
        Some(Packets::Capture)
    } else if tjy_graph::bag::ros1::is_ros1_bag(&head) {
        Some(Packets::Ros1Bag)
    } else if head.starts_with(b"\x89MCAP0\r\n") {
        Some(Packets::Mcap)
    } else {
        None
    }
}

/// Where the frames of Ouster inputs go as they are decoded: each becomes a message at
/// once (into the bag as it is written, or kept for --publish), and its cloud is kept
/// only when --out wants one file of everything. A long capture so streams into a bag in
/// bounded memory.
struct FrameSink<'a> {
    a: &'a IngestArgs,
    xyz: XyzType,
    bag: Option<BagWriter>,
    publish: Vec<PointCloud2>,
    clouds: Vec<Cloud>,
    frames: usize,
    points: usize,
    fields: Vec<String>,
    error: Option<anyhow::Error>,
}

impl FrameSink<'_> {
    fn take_frame(&mut self, f: &tjy_cloud::io::ouster::Frame, lut: &tjy_cloud::io::ouster::XyzLut) {
        let cloud = tjy_cloud::io::ouster::frame_cloud(f, lut, self.a.ouster_returns);
        self.take(cloud, tjy_cloud::io::ouster::frame_stamp(f));
    }

    fn take(&mut self, c: Cloud, stamp: u64) {
        if self.error.is_some() {
            return;
        }
        self.frames += 1;
        self.points += c.len();
        if self.fields.is_empty() {
            self.fields = fields(&c);
        }
        let stamp = i64::try_from(stamp).unwrap_or(i64::MAX);
        if self.bag.is_some() || self.a.publish.is_some() {
            let msg = tjy_cloud::to_pointcloud2(&c, Header::new(stamp, &self.a.frame), self.xyz);
            if let (Some(w), Some(topic)) = (&mut self.bag, self.a.topic.as_deref()) {
                if let Err(e) = w.write(topic, PointCloud2::DESCRIPTOR, stamp.max(0) as u64, &msg.to_cdr()) {
                    self.error = Some(e.into());
                }
            }
            if self.a.publish.is_some() {
                self.publish.push(msg);
            }
        }
        match self.a.out.as_deref().and_then(per_frame_path) {
            Some(path) => {
                let path = path(self.frames - 1);
                let enc = if self.a.ascii { Encoding::Ascii } else { Encoding::Binary };
                if let Err(e) = tjy_cloud::write(&path, &c, enc) {
                    self.error = Some(anyhow::Error::new(e).context(format!("writing {}", path.display())));
                }
            }
            None if self.a.out.is_some() => self.clouds.push(c),
            None => {}
        }
    }
}

/// What a streamed input reports in `--json`: under which key (`ouster`, `bag`), and what.
type Summary = (&'static str, serde_json::Value);

/// `--out` with `{}`: the file of frame `k`.
fn per_frame_path(out: &std::path::Path) -> Option<impl Fn(usize) -> PathBuf + '_> {
    let s = out.to_str()?;
    s.contains("{}").then_some(move |k: usize| PathBuf::from(s.replacen("{}", &format!("{k:06}"), 1)))
}

/// The PointCloud2 topic to read of a bag with these (topic, type) pairs.
fn cloud_topic(a: &IngestArgs, p: &std::path::Path, topics: &[(String, String)], ros1: bool) -> Result<String> {
    let is_cloud = |t: &str| t == "sensor_msgs/msg/PointCloud2" || t == "sensor_msgs/PointCloud2";
    let clouds: Vec<&str> = topics.iter().filter(|(_, t)| is_cloud(t)).map(|(n, _)| n.as_str()).collect();
    let all = || topics.iter().map(|(n, t)| format!("{n} ({t})")).collect::<Vec<_>>().join(", ");
    match (&a.bag_topic, clouds.as_slice()) {
        (Some(t), _) if clouds.contains(&t.as_str()) => Ok(t.clone()),
        (Some(t), _) => bail!("{}: no PointCloud2 topic {t} (topics: {})", p.display(), all()),
        (None, [one]) => Ok((*one).to_string()),
        (None, []) => {
            let what = if ros1 { "Ouster lidar packets or PointCloud2 messages" } else { "PointCloud2 messages" };
            bail!("{}: a bag without {what} (topics: {})", p.display(), all())
        }
        (None, many) => {
            bail!("{}: several PointCloud2 topics ({}): choose one with --bag-topic", p.display(), many.join(", "))
        }
    }
}

/// A PointCloud2 message's cloud and stamp (its header's, else the bag's record time).
fn bag_cloud(msg: &PointCloud2, record_ns: u64) -> Result<(Cloud, u64), tjy_msgs::PointCloudError> {
    let c = tjy_cloud::from_pointcloud2(msg)?;
    let stamp = u64::try_from(msg.header.stamp.as_nanos()).ok().filter(|&s| s > 0).unwrap_or(record_ns);
    Ok((c, stamp))
}

/// The PointCloud2 messages of an MCAP bag into `sink`, one cloud each; returns its
/// summary.
fn read_mcap_clouds(a: &IngestArgs, p: &std::path::Path, sink: &mut FrameSink<'_>) -> Result<Summary> {
    let reader = tjy_graph::bag::BagReader::open(p)?;
    let topics: Vec<(String, String)> = reader.topics().into_iter().map(|t| (t.name, t.type_name)).collect();
    let topic = cloud_topic(a, p, &topics, false)?;
    let (before, mut malformed) = (sink.frames, 0usize);
    let mut stream = reader.messages();
    for m in &mut stream {
        if *m.topic != *topic {
            continue;
        }
        match PointCloud2::from_cdr(&m.data)
            .map_err(|e| e.to_string())
            .and_then(|msg| bag_cloud(&msg, m.log_time_ns).map_err(|e| e.to_string()))
        {
            Ok((c, stamp)) => sink.take(c, stamp),
            Err(e) => {
                malformed += 1;
                tracing::warn!(bag = %p.display(), topic, log_time_ns = m.log_time_ns, "skipped a malformed PointCloud2: {e}");
            }
        }
        if sink.error.is_some() {
            break;
        }
    }
    let damage = stream.damage();
    if !damage.is_empty() {
        tracing::warn!(bag = %p.display(), "the bag is damaged; every intact message was read: {damage:?}");
    }
    Ok((
        "bag",
        json!({"topic": topic, "clouds": sink.frames - before, "malformed": malformed, "damaged": !damage.is_empty()}),
    ))
}

/// The PointCloud2 messages of a ROS 1 bag (`conns`: every connection, from a first
/// pass), each rewritten as CDR along the bag's own definition, into `sink`.
fn read_ros1_clouds(
    a: &IngestArgs,
    p: &std::path::Path,
    conns: &std::collections::BTreeMap<u32, tjy_graph::bag::ros1::Ros1Connection>,
    sink: &mut FrameSink<'_>,
) -> Result<Summary> {
    use tjy_graph::bag::ros1::Ros1Bag;
    let topics: Vec<(String, String)> = conns.values().map(|c| (c.topic.clone(), c.msgtype.clone())).collect();
    let topic = cloud_topic(a, p, &topics, true)?;
    let mut types: std::collections::HashMap<u32, tjy_msgs::ros1::Ros1Type> = std::collections::HashMap::new();
    for c in conns.values().filter(|c| c.topic == topic) {
        let t = tjy_msgs::ros1::Ros1Type::new(&c.msgtype, &c.definition)
            .with_context(|| format!("{}: {topic}: its message definition", p.display()))?;
        types.insert(c.id, t);
    }
    let (before, mut malformed) = (sink.frames, 0usize);
    Ros1Bag::stream(p, &mut |_, conn, time_ns, data| {
        let Some(t) = types.get(&conn) else { return std::ops::ControlFlow::Continue(()) };
        let cloud = t
            .to_cdr(data)
            .map_err(|e| e.to_string())
            .and_then(|cdr| PointCloud2::from_cdr(&cdr).map_err(|e| e.to_string()))
            .and_then(|msg| bag_cloud(&msg, time_ns).map_err(|e| e.to_string()));
        match cloud {
            Ok((c, stamp)) => sink.take(c, stamp),
            Err(e) => {
                malformed += 1;
                tracing::warn!(bag = %p.display(), topic, time_ns, "skipped a malformed PointCloud2: {e}");
            }
        }
        if sink.error.is_some() {
            std::ops::ControlFlow::Break(())
        } else {
            std::ops::ControlFlow::Continue(())
        }
    })?;
    Ok(("bag", json!({"topic": topic, "clouds": sink.frames - before, "malformed": malformed})))
}

/// An Ouster capture, its frames into `sink`; returns its summary.
fn read_capture(a: &IngestArgs, p: &std::path::Path, sink: &mut FrameSink<'_>) -> Result<Summary> {
    let meta = a.ouster_meta.clone().unwrap_or_else(|| tjy_cloud::io::ouster::default_metadata(p));
    let before = sink.frames;
    let (stats, info) =
        tjy_cloud::io::ouster::read_frames_with(p, &meta, a.ouster_returns, &mut |c, t| sink.take(c, t)).with_context(
            || format!("{}: reading it as an Ouster capture with metadata {}", p.display(), meta.display()),
        )?;
    Ok(("ouster", ouster_summary(p, &meta.display().to_string(), &info, sink.frames - before, &stats)?))
}

/// A ROS 1 bag of ouster-ros packets (`*/PacketMsg` on a lidar packet topic), with the
/// metadata from `--ouster-meta` or the bag's own metadata topic (a `std_msgs/String`);
/// its frames into `sink`; returns its summary.
fn read_ros1_ouster(a: &IngestArgs, p: &std::path::Path, sink: &mut FrameSink<'_>) -> Result<Summary> {
    use tjy_cloud::io::ouster::{Decoder, SensorInfo};
    use tjy_graph::bag::ros1::{ros1_bytes, Ros1Bag, Ros1Connection};
    let is_lidar = |c: &Ros1Connection| c.msgtype.ends_with("/PacketMsg") && c.topic.contains("lidar");
    let is_meta = |c: &Ros1Connection| c.msgtype == "std_msgs/String" && c.topic.ends_with("metadata");
    // The bag is streamed twice (a chunk held at a time): the metadata first, which
    // ouster-ros may record after the first packets, then the packets.
    let mut meta_text: Option<(String, Option<String>)> = None;
    let conns = Ros1Bag::stream(p, &mut |conns, conn, _, data| {
        if meta_text.is_none() && conns.get(&conn).is_some_and(is_meta) && a.ouster_meta.is_none() {
            let text = ros1_bytes(data).and_then(|b| std::str::from_utf8(b).ok()).map(str::to_string);
            meta_text = Some((conns[&conn].topic.clone(), text));
        }
        std::ops::ControlFlow::Continue(())
    })?;
    let topics: Vec<String> = conns.values().map(|c| format!("{} ({})", c.topic, c.msgtype)).collect();
    if !conns.values().any(is_lidar) || a.bag_topic.is_some() {
        // Not Ouster packets: the bag's PointCloud2 messages.
        return read_ros1_clouds(a, p, &conns, sink);
    }
    let (info, meta) = match (&a.ouster_meta, meta_text) {
        (Some(m), _) => (SensorInfo::read(m)?, m.display().to_string()),
        (None, Some((topic, Some(text)))) => {
            let name = format!("{}:{topic}", p.display());
            (SensorInfo::parse(std::path::Path::new(&name), &text)?, name)
        }
        (None, Some((topic, None))) => bail!("{}: {topic}: not a UTF-8 string message", p.display()),
        (None, None) => {
            bail!("{}: no metadata topic in the bag (topics: {}); give --ouster-meta", p.display(), topics.join(", "))
        }
    };
    let lut = info.xyz_lut();
    let before = sink.frames;
    let mut dec = Decoder::new(&info);
    let (mut messages, mut malformed) = (0usize, 0usize);
    Ros1Bag::stream(p, &mut |conns, conn, time_ns, data| {
        messages += 1;
        if !conns.get(&conn).is_some_and(is_lidar) {
            return std::ops::ControlFlow::Continue(());
        }
        match ros1_bytes(data) {
            Some(buf) => dec.push(buf, time_ns),
            None => malformed += 1,
        }
        for f in dec.take_done() {
            sink.take_frame(&f, &lut);
        }
        std::ops::ControlFlow::Continue(())
    })?;
    let (rest, mut stats) = dec.finish(p)?;
    for f in rest {
        sink.take_frame(&f, &lut);
    }
    stats.captured = messages;
    stats.not_udp = malformed;
    Ok(("ouster", ouster_summary(p, &meta, &info, sink.frames - before, &stats)?))
}

fn ouster_summary(
    p: &std::path::Path,
    meta: &str,
    info: &tjy_cloud::io::ouster::SensorInfo,
    frames: usize,
    stats: &tjy_cloud::io::ouster::CaptureStats,
) -> Result<serde_json::Value> {
    if frames == 0 {
        bail!(
            "{}: no {} lidar frame in it (metadata {meta}: {} packets of {} bytes expected on port {}): {}",
            p.display(),
            info.profile.name(),
            info.prod_line,
            info.lidar_packet_bytes(),
            info.udp_port_lidar.map_or("any".into(), |p| p.to_string()),
            serde_json::to_string(stats)?
        );
    }
    Ok(json!({
        "metadata": meta,
        "prod_line": info.prod_line,
        "profile": info.profile.name(),
        "columns": info.columns_per_frame,
        "beams": info.pixels_per_column,
        "frames": frames,
        "capture": stats,
    }))
}

fn parse_origin(s: &str) -> Result<tjy_lidar_ingest::geo::MapOrigin, String> {
    let v: Vec<f64> =
        s.split(',').map(|x| x.trim().parse::<f64>().map_err(|e| format!("'{x}': {e}"))).collect::<Result<_, _>>()?;
    match v[..] {
        [lat, lon, alt] if lat.abs() <= 90.0 && lon.abs() <= 180.0 && alt.is_finite() => {
            Ok(tjy_lidar_ingest::geo::MapOrigin { latitude_deg: lat, longitude_deg: lon, altitude_m: alt })
        }
        _ => Err(format!("'{s}': expected LAT,LON,ALT (degrees, degrees, metres)")),
    }
}

/// A drive bag georeferenced into one cloud: x y z (map), intensity, and extras `t`
/// (seconds since the epoch), `scanner`, `ring`.
fn read_drive(
    p: &std::path::Path,
    origin: Option<tjy_lidar_ingest::geo::MapOrigin>,
    truth: Option<&std::path::Path>,
) -> Result<(Cloud, serde_json::Value)> {
    use tjy_cloud::cloud::{Extra, Scalar};
    let cfg = tjy_lidar_ingest::IngestConfig { map_origin: origin, ..Default::default() };
    let (tiles, stats) = tjy_lidar_ingest::offline::ingest_bag(p, cfg, &tjy_lidar_ingest::offline::Topics::default())
        .map_err(anyhow::Error::msg)?;
    let pts: Vec<&tjy_lidar_ingest::GeoPoint> = tiles.iter().flat_map(|t| &t.points).collect();
    if pts.is_empty() {
        bail!("{}: no point could be georeferenced ({})", p.display(), serde_json::to_string(&stats.dropped)?);
    }
    let mut c = Cloud::from_xyz(pts.iter().map(|g| g.xyz).collect());
    c.intensity = Some(pts.iter().map(|g| g.intensity).collect());
    let extra = |name: &str, datatype, values| Extra { name: name.into(), datatype, values };
    c.extra = vec![
        extra("t", Scalar::F64, pts.iter().map(|g| g.t_ns as f64 * 1e-9).collect()),
        extra("scanner", Scalar::U8, pts.iter().map(|g| f64::from(g.scanner)).collect()),
        extra("ring", Scalar::U16, pts.iter().map(|g| f64::from(g.ray)).collect()),
    ];
    let mut stats = serde_json::to_value(&stats)?;
    if let Some(dir) = truth {
        let (label, instance, unmatched) = truth_labels(dir, &pts)?;
        c.label = Some(label);
        c.extra.push(extra("instance", Scalar::U32, instance));
        stats["truth_unmatched"] = json!(unmatched);
    }
    Ok((c, stats))
}

/// Class and instance of each point's true hit from a test-world truth folder; points
/// without a truth ray (none, in a drive of the same world) get label 255.
fn truth_labels(dir: &std::path::Path, pts: &[&tjy_lidar_ingest::GeoPoint]) -> Result<(Vec<u8>, Vec<f64>, usize)> {
    let world_path = dir.join("world.json");
    let text = std::fs::read_to_string(&world_path).with_context(|| format!("{}", world_path.display()))?;
    let world: tjy_drive_sim::WorldConfig = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a test-world description", world_path.display()))?;
    let rays = tjy_drive_sim::common::read_ply(&dir.join("drive_rays.ply"))?;
    let col =
        |n: &str| rays.get(n).with_context(|| format!("{}: no '{n}' column", dir.join("drive_rays.ply").display()));
    let (sc, scan, ray, label, inst) = (col("scanner")?, col("scan")?, col("ray")?, col("label")?, col("instance")?);
    let truth: std::collections::HashMap<(u8, u32, u16), (u8, u32)> = (0..rays.len())
        .map(|i| ((sc[i] as u8, scan[i] as u32, ray[i] as u16), (label[i] as u8, inst[i] as u32)))
        .collect();
    let rates: Vec<f64> = world.drive.scanners.iter().map(|s| s.rate_hz).collect();
    let mut unmatched = 0;
    let (labels, instances) = pts
        .iter()
        .map(|g| {
            let rate = rates.get(usize::from(g.scanner)).copied().unwrap_or(f64::NAN);
            let scan = ((g.scan_ns - world.drive.start_time_ns) as f64 * 1e-9 * rate).round() as u32;
            match truth.get(&(g.scanner, scan, g.ray)) {
                Some(&(l, i)) => (l, f64::from(i)),
                None => {
                    unmatched += 1;
                    (255, 0.0)
                }
            }
        })
        .unzip();
    Ok((labels, instances, unmatched))
}

pub fn run(a: IngestArgs) -> Result<()> {
    let opts = ReadOptions { bin_columns: a.bin_columns, sidecar_labels: !a.no_sidecar_labels };
    let mut clouds = Vec::with_capacity(a.inputs.len());
    let mut per_input = Vec::new();
    let needs_msg = a.to_bag.is_some() || a.publish.is_some();
    let xyz = if a.xyz_f32 { XyzType::F32 } else { XyzType::F64 };
    // Ouster inputs give one message per frame (with --to-bag / --publish), streamed.
    // What each input is, read once.
    let kinds: Vec<Option<Packets>> = a.inputs.iter().map(|p| if a.drive { None } else { packets_in(p) }).collect();
    let captures = kinds.iter().flatten().count();
    if needs_msg && captures > 0 && captures < a.inputs.len() {
        bail!("--to-bag / --publish with Ouster captures or bags writes one message per frame: give only those, or convert the other files apart");
    }
    let per_frame = a.out.as_deref().and_then(per_frame_path).is_some();
    if per_frame && captures < a.inputs.len() {
        bail!("--out with {{}} writes one file per frame of Ouster captures or bags: give only those");
    }
    let bag = match (&a.to_bag, captures > 0) {
        (Some(dir), true) => {
            a.topic.as_deref().context("--to-bag needs --topic")?;
            Some(BagWriter::create(dir, BagOptions::default())?)
        }
        _ => None,
    };
    let mut sink = FrameSink {
        a: &a,
        xyz,
        bag,
        publish: Vec::new(),
        clouds: Vec::new(),
        frames: 0,
        points: 0,
        fields: Vec::new(),
        error: None,
    };
    for (p, kind) in a.inputs.iter().zip(&kinds) {
        if let Some(kind) = kind {
            let points0 = sink.points;
            let read = match kind {
                Packets::Ros1Bag => read_ros1_ouster(&a, p, &mut sink),
                Packets::Capture => read_capture(&a, p, &mut sink),
                Packets::Mcap => read_mcap_clouds(&a, p, &mut sink),
            };
            let failed = match (read, sink.error.take()) {
                (Err(e), _) => Some(e),
                (Ok(_), Some(e)) => Some(e.context(format!("{}: writing its frames", p.display()))),
                (Ok((key, summary)), None) => {
                    per_input.push(json!({"path": p.display().to_string(), "points": sink.points - points0, "fields": sink.fields, key: summary}));
                    None
                }
            };
            if let Some(e) = failed {
                // The bag was begun for this run: a half-written one is removed, not left
                // to be taken for a whole recording.
                if let (Some(w), Some(dir)) = (sink.bag.take(), &a.to_bag) {
                    drop(w);
                    let _ = std::fs::remove_dir_all(dir);
                }
                return Err(e);
            }
            continue;
        }
        if a.drive {
            let (c, stats) = read_drive(p, a.map_origin, a.truth.as_deref())?;
            per_input.push(
                json!({"path": p.display().to_string(), "points": c.len(), "fields": fields(&c), "ingest": stats}),
            );
            clouds.push(c);
            continue;
        }
        let c = tjy_cloud::read_with(p, &opts)?;
        per_input.push(json!({"path": p.display().to_string(), "points": c.len(), "fields": fields(&c)}));
        clouds.push(c);
    }
    clouds.append(&mut sink.clouds);
    let mut cloud = Cloud::concat(clouds);
    // Points of Ouster frames that went straight into messages (no --out).
    let streamed = if a.out.is_none() || per_frame { sink.points } else { 0 };
    let dropped = if a.drop_non_finite { cloud.remove_non_finite() } else { 0 };
    if let Some(out) = a.out.as_ref().filter(|_| !per_frame) {
        let enc = if a.ascii { Encoding::Ascii } else { Encoding::Binary };
        tjy_cloud::write(out, &cloud, enc)?;
    }
    let stamp_ns = tjy_graph::clock::wall_ns();
    let messages = if captures > 0 { sink.frames } else { usize::from(needs_msg) };
    let one =
        (captures == 0 && needs_msg).then(|| tjy_cloud::to_pointcloud2(&cloud, Header::new(stamp_ns, &a.frame), xyz));
    if let Some(w) = sink.bag.take() {
        w.finish()?;
    } else if let (Some(dir), Some(msg)) = (&a.to_bag, &one) {
        let topic = a.topic.as_deref().context("--to-bag needs --topic")?;
        let mut w = BagWriter::create(dir, BagOptions::default())?;
        w.write(topic, PointCloud2::DESCRIPTOR, stamp_ns.max(0) as u64, &msg.to_cdr())?;
        w.finish()?;
    }
    if let Some(topic) = &a.publish {
        let msgs = if captures > 0 { std::mem::take(&mut sink.publish) } else { one.into_iter().collect() };
        publish(&a, topic, msgs)?;
    }
    let bounds = cloud.bounds();
    if a.json {
        let v = json!({
            "points": cloud.len() + streamed,
            "fields": if cloud.is_empty() && !sink.fields.is_empty() { sink.fields.clone() } else { fields(&cloud) },
            "bounds": bounds.map(|(lo, hi)| json!({"min": lo, "max": hi})),
            "organised": cloud.organised.map(|o| json!({"width": o.width, "height": o.height})),
            "dropped_non_finite": dropped,
            "inputs": per_input,
            "out": a.out.as_ref().map(|p| p.display().to_string()),
            "bag": a.to_bag.as_ref().map(|p| p.display().to_string()),
            "topic": a.topic.clone().or(a.publish.clone()),
            "messages": if needs_msg { json!(messages) } else { json!(null) },
        });
        println!("{v}");
    } else {
        let b = match bounds {
            Some((lo, hi)) => {
                format!("[{:.3}, {:.3}, {:.3}]..[{:.3}, {:.3}, {:.3}]", lo[0], lo[1], lo[2], hi[0], hi[1], hi[2])
            }
            None => "none".into(),
        };
        let dest: Vec<String> = [
            a.out.as_ref().map(|p| p.display().to_string()),
            a.to_bag.as_ref().map(|p| format!("bag {}", p.display())),
            a.publish.as_ref().map(|t| format!("topic {t}")),
        ]
        .into_iter()
        .flatten()
        .collect();
        println!(
            "{} points from {} file(s); fields {}; bounds {b}{}{}",
            cloud.len(),
            a.inputs.len(),
            fields(&cloud).join(" "),
            if dropped > 0 { format!("; dropped {dropped} non-finite") } else { String::new() },
            if dest.is_empty() { String::new() } else { format!(" -> {}", dest.join(", ")) },
        );
    }
    Ok(())
}

fn fields(c: &Cloud) -> Vec<String> {
    let mut v = vec!["x".to_string(), "y".into(), "z".into()];
    v.extend(c.attribute_names());
    v
}

/// Publishes the messages in order (reliable, transient local: the last 64 stay for late
/// subscribers while the publisher lingers).
fn publish(a: &IngestArgs, topic: &str, msgs: Vec<PointCloud2>) -> Result<()> {
    if !topic.starts_with('/') {
        bail!("topic '{topic}' must start with '/'");
    }
    let ctx = GraphContext::with_backend(a.transport);
    let node = ctx.node("tjy_ingest").build()?;
    let publisher = node.publisher::<PointCloud2>(topic, Qos::transient_local(msgs.len().clamp(1, 64)))?;
    if !publisher.wait_for_subscribers(1, Duration::from_secs_f64(a.wait.max(0.0))) {
        tracing::warn!("no subscriber on {topic} after {}s; publishing anyway (transient local)", a.wait);
    }
    for msg in msgs {
        publisher.publish(msg)?;
    }
    std::thread::sleep(Duration::from_secs_f64(a.linger.max(0.0)));
    Ok(())
}
