//! The whole demo graph (`launch_configs/demo.launch.yaml`: the shipped drive and UAV
//! cloud through lidar_ingest → tjy_segmenter → fuser → reconstructor) run by `tjy launch`
//! as a user runs it, its paths pointed at a temporary folder:
//!
//! - the outputs are the same bytes over iceoryx2 (processes), inproc (one process) and
//!   dds (processes);
//! - the lane centre lines, reconstructed from the predicted labels, follow the test
//!   world's true lanes (within 5 cm RMS, every lane found), and the marking meshes overlap
//!   its true markings;
//! - a second iceoryx2 replay, with a corrupt bag played beside the real ones
//!   (undecodable messages on every input topic of every node, inconsistent clouds on
//!   every cloud topic), counts and logs the corrupt messages, skips them and gives the
//!   same outputs (replay determinism, under faults);
//! - the reconstructor SIGKILLed mid-reconstruction is respawned, takes
//!   the fuser's latched cloud again and the outputs are complete and the same;
//! - the graph split over two network namespaces joined by a veth pair (ingest +
//!   segmenter on one "host", fuser + reconstructor on the other) talking DDS gives the
//!   same outputs as one host.
//!
//! Each run is a whole graph on the machine's cores (~3 minutes on 2): the runs take one
//! lock, and the reference run is shared.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

use tjy_graph::bag::{BagOptions, BagWriter};
use tjy_msgs::{
    Header, Imu, LaserScan, MsgDescriptor, NavSatFix, Odometry, PointCloud2, PointField, RosMessage, StringMsg,
    TFMessage, Time,
};

/// The files a demo run writes whose bytes must not depend on the transport or the run
/// (reports carry timings and are compared by their figures elsewhere).
const OUTPUTS: [&str; 18] = [
    "fused.ply",
    "fused.las",
    "road.obj",
    "road.mtl",
    "markings.obj",
    "markings.mtl",
    "buildings.obj",
    "buildings.mtl",
    "vegetation.obj",
    "vegetation.mtl",
    "poles.obj",
    "poles.mtl",
    "scene.glb",
    "assets.json",
    "centerlines.json",
    "fuser_report.json",
    "report.json",
    "bag/metadata.yaml",
];

/// Files compared by bytes; the two reports and the bag index only for existence (they
/// hold timings).
fn compared() -> impl Iterator<Item = &'static str> {
    OUTPUTS.iter().copied().filter(|f| !f.ends_with("report.json") && !f.starts_with("bag/"))
}

/// No run may take longer than this (a hung graph fails the test instead of CI).
const RUN_LIMIT: Duration = Duration::from_secs(900);

fn lock() -> MutexGuard<'static, ()> {
    static L: Mutex<()> = Mutex::new(());
    L.lock().unwrap_or_else(|e| e.into_inner())
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tjy_graph_demo_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `text` with every `from` replaced, which must occur.
fn replace(text: &str, from: &str, to: &str) -> String {
    assert!(text.contains(from), "demo.launch.yaml no longer has '{from}'");
    text.replace(from, to)
}

/// The demo launch file with its bags taken from the repository and its outputs written
/// under `out`, plus `extra_bags` played beside the shipped ones.
fn demo_launch(out: &Path, extra_bags: &[&Path]) -> PathBuf {
    let text = std::fs::read_to_string(repo().join("launch_configs/demo.launch.yaml")).unwrap();
    let bags = repo().join("bags");
    let mut t = replace(&text, "path: bags/", &format!("path: {}/", bags.display()));
    t = replace(&t, " out/", &format!(" {}/", out.display()));
    t = replace(&t, "out_dir: out\n", &format!("out_dir: {}\n", out.display()));
    for b in extra_bags {
        let first = format!("  - {{ path: {}/demo_drive, rate: 1.0 }}\n", bags.display());
        t = replace(&t, &first, &format!("{first}  - {{ path: {}, rate: 1.0 }}\n", b.display()));
    }
    let f = out.join("demo.launch.yaml");
    std::fs::write(&f, t).unwrap();
    f
}

/// What one run left: its folder, the launch report and everything the launch logged.
struct Run {
    out: PathBuf,
    report: serde_json::Value,
    log: String,
}

/// Starts `tjy launch FILE --json` (wrapped by `prefix`, e.g. `ip netns exec NS`) with
/// its own shared-memory domain; stdout and stderr go to files in `out`.
fn spawn_launch(prefix: &[&str], file: &Path, args: &[&str], out: &Path, tag: &str) -> Child {
    let exe = env!("CARGO_BIN_EXE_tjy");
    let mut c = match prefix.split_first() {
        Some((p, rest)) => {
            let mut c = Command::new(p);
            c.args(rest).arg(exe);
            c
        }
        None => Command::new(exe),
    };
    c.arg("launch").arg(file).args(args).arg("--json");
    c.env("TJY_SHM_DOMAIN", format!("tjy_gd_{}_{tag}", std::process::id()));
    c.env("RUST_LOG", "info,rustdds=warn");
    // DDS runs of this file keep to their own domain (other tests' participants may be
    // about on the default one).
    c.env("ROS_DOMAIN_ID", "61");
    c.stdin(Stdio::null());
    c.stdout(std::fs::File::create(out.join(format!("launch_{tag}.json"))).unwrap());
    c.stderr(std::fs::File::create(out.join(format!("launch_{tag}.log"))).unwrap());
    c.current_dir(out);
    c.spawn().unwrap()
}

/// Waits for `child` (killing it past `limit`); whether it exited 0.
fn wait(child: &mut Child, limit: Duration) -> bool {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s.success();
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            return false;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn finish(out: &Path, tag: &str, ok: bool) -> Run {
    let log = std::fs::read_to_string(out.join(format!("launch_{tag}.log"))).unwrap_or_default();
    let json = std::fs::read_to_string(out.join(format!("launch_{tag}.json"))).unwrap_or_default();
    let report = serde_json::from_str(&json).unwrap_or(serde_json::Value::Null);
    let tail: String = log.lines().rev().take(60).collect::<Vec<_>>().into_iter().rev().collect::<Vec<_>>().join("\n");
    assert!(ok, "tjy launch ({tag}) failed; report {report}\nlast log lines:\n{tail}");
    assert_eq!(report["ok"], true, "launch report ({tag}): {report}");
    Run { out: out.to_path_buf(), report, log }
}

/// One demo run with `args` (`--transport`, `--composition`) into a fresh folder.
fn demo(name: &str, args: &[&str], extra_bags: &[&Path]) -> Run {
    let out = tmp(name);
    let file = demo_launch(&out, extra_bags);
    let mut child = spawn_launch(&[], &file, args, &out, "main");
    let ok = wait(&mut child, RUN_LIMIT);
    finish(&out, "main", ok)
}

/// The reference run: iceoryx2 processes, the shipped launch file as it is.
fn reference() -> &'static Run {
    static R: OnceLock<Run> = OnceLock::new();
    R.get_or_init(|| demo("reference", &[], &[]))
}

/// Every output of `run` is there, and the compared ones are the reference's bytes.
fn assert_same_outputs(run: &Run, what: &str) {
    let r = reference();
    for f in OUTPUTS {
        assert!(run.out.join(f).is_file(), "{what}: {f} missing in {}", run.out.display());
    }
    let mut differ = Vec::new();
    for f in compared() {
        let (a, b) = (std::fs::read(r.out.join(f)).unwrap(), std::fs::read(run.out.join(f)).unwrap());
        if a != b {
            differ.push(format!("{f} ({} vs {} bytes)", a.len(), b.len()));
        }
    }
    assert!(differ.is_empty(), "{what}: outputs differ from the iceoryx2 reference: {differ:?}");
    // Not only the same bytes, but a real model: the reconstruction found its parts.
    let rep: serde_json::Value = serde_json::from_slice(&std::fs::read(run.out.join("report.json")).unwrap()).unwrap();
    assert!(rep["triangles"]["road"].as_u64().unwrap_or(0) > 1000, "{what}: {rep}");
}

fn node_report<'a>(run: &'a Run, name: &str) -> &'a serde_json::Value {
    run.report["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|n| n["name"] == name)
        .unwrap_or_else(|| panic!("{name} in {}", run.report))
}

#[test]
fn demo_outputs_are_the_same_over_iceoryx2_and_inproc() {
    let _l = lock();
    let r = reference();
    let clouds = ["fused.ply", "fused.las"].map(|f| std::fs::metadata(r.out.join(f)).unwrap().len());
    assert!(clouds.iter().all(|&b| b > 1_000_000), "fused clouds {clouds:?}");
    let fr: serde_json::Value =
        serde_json::from_slice(&std::fs::read(r.out.join("fuser_report.json")).unwrap()).unwrap();
    assert_eq!(fr["degenerate"], false, "{fr}");

    let inproc = demo("inproc", &["--transport", "inproc", "--composition", "single_process"], &[]);
    assert_same_outputs(&inproc, "inproc, one process");
}

/// The demo's lane centre lines, from predicted labels on the fused cloud, against the
/// test world's true lanes, scored as `tjy report` scores them.
#[test]
fn demo_lanes_follow_the_true_lanes() {
    let _l = lock();
    let r = reference();
    let out = Command::new(env!("CARGO_BIN_EXE_tjy"))
        .args(["report", "--json", "--dir"])
        .arg(&r.out)
        .arg("--truth")
        .arg(repo().join("bags/demo_truth"))
        .output()
        .unwrap();
    assert!(out.status.success(), "tjy report: {}", String::from_utf8_lossy(&out.stderr));
    let rep: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let s = &rep["lanes"]["ok"]["score"];
    eprintln!("demo lanes: {s}");
    let f = |k: &str| s[k].as_f64().unwrap_or(f64::NAN);
    assert!(f("rms_m") <= 0.05, "centre-line RMS over 5 cm: {s}");
    assert!(f("coverage") >= 0.75, "coverage: {s}");
    assert_eq!(s["true_lanes_found"], s["true_lanes"], "every true lane found: {s}");
    assert_eq!(s["unmatched"], 0, "no lane off the true ones: {s}");
    // The marking meshes, on the same predicted labels: 0.792 measured (0.805 on the
    // drive's true labels, the reconstructor's `markings` test); a floor against regressions.
    let m = &rep["markings"]["ok"]["score"];
    eprintln!("demo markings: {m}");
    assert!(m["iou"].as_f64().unwrap_or(0.0) >= 0.75, "markings IoU: {m}");
}

#[test]
fn demo_outputs_over_dds_are_the_iceoryx2_ones() {
    let _l = lock();
    reference();
    let dds = demo("dds", &["--transport", "dds"], &[]);
    assert_same_outputs(&dds, "dds, processes");
}

/// Undecodable CDR (a string length far past the buffer's end).
const GARBAGE: [u8; 12] = [0, 1, 0, 0, 0xff, 0xff, 0xff, 0x7f, 1, 2, 3, 4];

/// A cloud that decodes but whose data is shorter than row_step · height.
fn inconsistent_cloud(stamp_ns: u64) -> Vec<u8> {
    let f = |name: &str, offset| PointField { name: name.into(), offset, datatype: PointField::FLOAT32, count: 1 };
    PointCloud2 {
        header: Header { stamp: Time::from_nanos(stamp_ns as i64), frame_id: "map".into() },
        height: 1,
        width: 100,
        fields: vec![f("x", 0), f("y", 4), f("z", 8)],
        point_step: 12,
        row_step: 1200,
        data: vec![0; 600],
        ..Default::default()
    }
    .to_cdr()
}

/// The input topics of every node of the demo graph, with their types and the node
/// that reads them.
fn inputs() -> [(&'static str, &'static MsgDescriptor, &'static str); 12] {
    [
        ("/ips2/scan/left", LaserScan::DESCRIPTOR, "/lidar_ingest"),
        ("/ips2/scan/right", LaserScan::DESCRIPTOR, "/lidar_ingest"),
        ("/ips2/scan/rear", LaserScan::DESCRIPTOR, "/lidar_ingest"),
        ("/ips2/gnss/fix", NavSatFix::DESCRIPTOR, "/lidar_ingest"),
        ("/ips2/imu", Imu::DESCRIPTOR, "/lidar_ingest"),
        ("/ips2/odom", Odometry::DESCRIPTOR, "/lidar_ingest"),
        ("/tf_static", TFMessage::DESCRIPTOR, "/lidar_ingest"),
        ("/lidar/cloud", PointCloud2::DESCRIPTOR, "/tjy_segmenter"),
        ("/uav/cloud", PointCloud2::DESCRIPTOR, "/tjy_segmenter"),
        ("/lidar/cloud_labeled", PointCloud2::DESCRIPTOR, "/fuser"),
        ("/uav/cloud_labeled", PointCloud2::DESCRIPTOR, "/fuser"),
        ("/fused/cloud_labeled", PointCloud2::DESCRIPTOR, "/reconstructor"),
    ]
}

/// A bag of corrupt messages on every input topic, 8-9.2 s into the run (every node is
/// subscribed by then): two undecodable ones each, and an inconsistent cloud on each
/// cloud topic. Its first message (a valid one on a topic nobody reads) marks the start.
fn corrupt_bag(dir: &Path) {
    let mut w = BagWriter::create(dir, BagOptions::default()).unwrap();
    let t0: u64 = 1_700_000_000_000_000_000;
    let start = StringMsg { data: "corrupt bag".into() };
    w.write("/tjy_test/start", StringMsg::DESCRIPTOR, t0, &start.to_cdr()).unwrap();
    for (k, (topic, d, _)) in inputs().into_iter().enumerate() {
        let t = t0 + 8_000_000_000 + k as u64 * 100_000_000;
        w.write(topic, d, t, &GARBAGE).unwrap();
        w.write(topic, d, t + 50_000_000, &GARBAGE[..6]).unwrap();
        if d.name == PointCloud2::DESCRIPTOR.name {
            w.write(topic, d, t + 70_000_000, &inconsistent_cloud(t)).unwrap();
        }
    }
    w.finish().unwrap();
}

#[test]
fn corrupt_messages_on_every_input_are_reported_and_skipped_and_the_outputs_stay_whole() {
    let _l = lock();
    reference();
    let out = tmp("corrupt");
    let bag = out.join("corrupt_bag");
    corrupt_bag(&bag);
    let file = demo_launch(&out, &[&bag]);
    let mut child = spawn_launch(&[], &file, &[], &out, "main");
    let ok = wait(&mut child, RUN_LIMIT);
    let run = finish(&out, "main", ok);
    assert_same_outputs(&run, "corrupt inputs");
    // Each corrupt message was seen by its subscriber, logged (and counted) by topic.
    let malformed: Vec<&str> = run.log.lines().filter(|l| l.contains("malformed")).collect();
    for (topic, _, node) in inputs() {
        let (by, on) = (format!("[{node}]"), format!(" on {topic}:"));
        let n = malformed.iter().filter(|l| l.starts_with(&by) && l.contains(&on)).count();
        // Two undecodable messages each (and an inconsistent cloud on cloud topics).
        assert!(n >= 2, "{node} reported {n} malformed messages on {topic}:\n{}", malformed.join("\n"));
    }
}

#[test]
fn a_killed_reconstructor_is_respawned_and_the_outputs_are_whole() {
    let _l = lock();
    reference();
    let out = tmp("kill");
    let file = demo_launch(&out, &[]);
    let mut child = spawn_launch(&[], &file, &[], &out, "main");
    // SIGKILL the reconstructor once the fuser has written its cloud (the reconstructor
    // is then at work on it).
    let t0 = Instant::now();
    while !out.join("fused.las").is_file() && t0.elapsed() < RUN_LIMIT && child.try_wait().unwrap().is_none() {
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(1500));
    let pattern = format!("{} --entry /reconstructor", file.display());
    let killed = Command::new("pkill").args(["-KILL", "-f", &pattern]).status().unwrap();
    assert!(killed.success(), "no reconstructor process matched '{pattern}'");
    let ok = wait(&mut child, RUN_LIMIT);
    let run = finish(&out, "main", ok);
    let recon = node_report(&run, "/reconstructor");
    assert_eq!(recon["starts"], 2, "the killed reconstructor was respawned once: {recon}");
    assert_eq!(recon["last_exit"], "ok", "{recon}");
    assert_same_outputs(&run, "killed reconstructor");
}

/// `ip` with `args`, which must succeed.
fn ip(args: &[&str]) {
    let s = Command::new("ip").args(args).status().unwrap();
    assert!(s.success(), "ip {args:?} failed");
}

/// Two network namespaces joined by a veth pair (10.77.x.1 and .2, multicast routed over
/// it), removed on drop.
struct TwoHosts {
    ns: [String; 2],
}

impl TwoHosts {
    fn new() -> Self {
        let id = std::process::id() % 100_000;
        let ns = [format!("tjyA{id}"), format!("tjyB{id}")];
        let veth = [format!("tva{id}"), format!("tvb{id}")];
        for n in &ns {
            let _ = Command::new("ip").args(["netns", "del", n]).status();
            ip(&["netns", "add", n]);
        }
        ip(&["link", "add", &veth[0], "type", "veth", "peer", "name", &veth[1]]);
        for (k, (n, v)) in ns.iter().zip(&veth).enumerate() {
            ip(&["link", "set", v, "netns", n]);
            ip(&["-n", n, "addr", "add", &format!("10.77.{}.{}/16", id % 250, k + 1), "dev", v]);
            ip(&["-n", n, "link", "set", v, "up", "multicast", "on"]);
            ip(&["-n", n, "link", "set", "lo", "up"]);
            ip(&["-n", n, "route", "add", "224.0.0.0/4", "dev", v]);
        }
        Self { ns }
    }
}

impl Drop for TwoHosts {
    fn drop(&mut self) {
        for n in &self.ns {
            let _ = Command::new("ip").args(["netns", "del", n]).status();
        }
    }
}

/// The entries of `text`'s `nodes:` list whose `node:` kind is in `keep`.
fn nodes_of(text: &str, keep: &[&str]) -> String {
    let nodes = text.split_once("\nnodes:\n").unwrap().1;
    let mut out = String::new();
    for entry in nodes.split("  - node: ").filter(|e| !e.trim().is_empty()) {
        if keep.contains(&entry.split_whitespace().next().unwrap_or_default()) {
            out.push_str("  - node: ");
            out.push_str(entry.trim_end());
            out.push('\n');
        }
    }
    out
}

#[test]
fn the_graph_split_over_two_hosts_on_dds_gives_the_same_outputs() {
    assert!(is_root(), "this test makes network namespaces and needs root (scripts/test.sh runs as root in CI)");
    let _l = lock();
    reference();
    let out = tmp("two_hosts");
    let hosts = TwoHosts::new();
    let full = std::fs::read_to_string(demo_launch(&out, &[])).unwrap();
    let full = replace(&full, "transport: iceoryx2", "transport: dds");
    // Host A: the bags, ingest and segmenter, and a recorder of the raw sensor topics.
    // Host B: fuser, reconstructor and the recorder of everything else. Raw topics are
    // recorded where they are produced, as on a vehicle: recorded from B, every scan
    // would cross the 1500-byte link as 256-byte RTPS fragments, and the player's
    // reliable writers, held to the remote reader's pace, would deliver the scans to the
    // ingest on A past its reorder window (late, dropped).
    let (before_record, rest) = full.split_once("bag_record:\n").unwrap();
    let record = rest.split_once("\nnodes:\n").unwrap().0;
    let head = full.split_once("bag_play:\n").unwrap().0;
    let raw = |l: &str| l.contains("- /ips2/") || l.contains("- /tf_static:");
    let keep = |want_raw: bool| -> String {
        let lines = record.lines().filter(|l| !l.trim_start().starts_with("- ") || raw(l) == want_raw);
        lines
            .map(
                |l| if want_raw && l.trim_start().starts_with("dir:") { l.replace("/bag", "/bag_a") } else { l.into() },
            )
            .collect::<Vec<_>>()
            .join("\n")
    };
    let a_text = format!(
        "{before_record}bag_record:\n{}\nnodes:\n{}",
        keep(true),
        nodes_of(&full, &["lidar_ingest", "tjy_segmenter"])
    );
    let b_text =
        format!("{head}bag_record:\n{}\nnodes:\n{}", keep(false), nodes_of(&full, &["fuser", "reconstructor"]));
    let (fa, fb) = (out.join("host_a.launch.yaml"), out.join("host_b.launch.yaml"));
    std::fs::write(&fa, a_text).unwrap();
    std::fs::write(&fb, b_text).unwrap();

    let pre = |n: &str| vec!["ip".to_string(), "netns".into(), "exec".into(), n.to_string()];
    let (pa, pb) = (pre(&hosts.ns[0]), pre(&hosts.ns[1]));
    let pa: Vec<&str> = pa.iter().map(String::as_str).collect();
    let pb: Vec<&str> = pb.iter().map(String::as_str).collect();
    // B first, so that its readers are discovered before A's first labelled tile.
    let mut b = spawn_launch(&pb, &fb, &[], &out, "b");
    std::thread::sleep(Duration::from_secs(3));
    let mut a = spawn_launch(&pa, &fa, &[], &out, "a");
    let ok_b = wait(&mut b, RUN_LIMIT);
    // Host A has no node that ends it: stop it as a user would (SIGTERM, ordered).
    unsafe { libc::kill(a.id() as i32, libc::SIGTERM) };
    let ok_a = wait(&mut a, Duration::from_secs(60));
    let run = finish(&out, "b", ok_b);
    finish(&out, "a", ok_a);
    assert_same_outputs(&run, "two hosts over dds");
    drop(hosts);
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}
