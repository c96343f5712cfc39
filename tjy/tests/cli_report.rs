//! `tjy report` on a small demo output folder made with the CLI from the shipped test
//! world (the drive labelled from its truth, subsampled; the UAV cloud, subsampled; fused,
//! reconstructed) plus a bag with the demo graph's topics and known delays: every section
//! is named, the pictures are embedded and decode, the figures are what the inputs say
//! (truth labels score OA ≈ 1, the lags are the bag's), the page is the same bytes twice,
//! missing inputs are named in the page, and headless Chromium renders it to a screenshot
//! that is not blank.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use tjy_graph::bag::{BagOptions, BagWriter};
use tjy_msgs::{Header, LaserScan, PointCloud2, RosMessage, StringMsg, Time};

const CHROMIUM: &str = "/usr/bin/chromium";

/// The section titles the page must carry.
const SECTIONS: [&str; 10] = [
    "Inputs",
    "Segmentation",
    "Pictures",
    "Label accuracy",
    "Registration",
    "Reconstruction",
    "Assets",
    "Node timings",
    "Topics",
    "Launch",
];

fn tjy() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tjy"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tjy_cli_report_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run_ok(c: &mut Command) -> Vec<u8> {
    let o = c.output().unwrap();
    assert!(o.status.success(), "{c:?}: {}", String::from_utf8_lossy(&o.stderr));
    o.stdout
}

/// Every `step`-th point of `src` into `dst`.
fn subsample(src: &Path, dst: &Path, step: usize) {
    let mut c = tjy_cloud::read(src).unwrap();
    c.retain_indices(|i| i % step == 0);
    tjy_cloud::write(dst, &c, tjy_cloud::Encoding::Binary).unwrap();
}

const MS: u64 = 1_000_000;
const T0: u64 = 1_700_000_000_000_000_000;

fn stamped_cloud(stamp_ns: u64) -> Vec<u8> {
    PointCloud2 {
        header: Header { stamp: Time::from_nanos(stamp_ns as i64), frame_id: "map".into() },
        ..Default::default()
    }
    .to_cdr()
}

/// A bag with the demo graph's topics: 10 scans, 5 laser tiles each labelled 40 ms later
/// with the same stamp, one UAV cloud labelled 250 ms later, the fused cloud and the
/// fuser's report 500 ms after the last labelled input, the reconstructor's report
/// 800 ms after the fused cloud.
fn write_bag(dir: &Path) {
    let mut w = BagWriter::create(dir, BagOptions::default()).unwrap();
    let d_cloud = PointCloud2::DESCRIPTOR;
    for k in 0..10u64 {
        let t = T0 + k * 50 * MS;
        let scan = LaserScan {
            header: Header { stamp: Time::from_nanos(t as i64), frame_id: "left".into() },
            ..Default::default()
        };
        w.write("/ips2/scan_left", LaserScan::DESCRIPTOR, t, &scan.to_cdr()).unwrap();
        if k % 2 == 1 {
            // A tile 20 ms after the scan that completes it.
            w.write("/lidar/cloud", d_cloud, t + 20 * MS, &stamped_cloud(t)).unwrap();
            w.write("/lidar/cloud_labeled", d_cloud, t + 60 * MS, &stamped_cloud(t)).unwrap();
        }
    }
    let tu = T0 + 100 * MS;
    w.write("/uav/cloud", d_cloud, tu, &stamped_cloud(tu)).unwrap();
    w.write("/uav/cloud_labeled", d_cloud, tu + 250 * MS, &stamped_cloud(tu)).unwrap();
    // The last labelled input: the laser tile of k = 9, logged at T0 + 450 + 60 ms.
    let tf = T0 + 510 * MS + 500 * MS;
    w.write("/fused/cloud_labeled", d_cloud, tf, &stamped_cloud(T0 + 450 * MS)).unwrap();
    let report = StringMsg { data: "{\"degenerate\": false}".into() };
    w.write("/fuser/report", StringMsg::DESCRIPTOR, tf, &report.to_cdr()).unwrap();
    let recon = StringMsg { data: "{\"input_points\": 5}".into() };
    w.write("/recon/report", StringMsg::DESCRIPTOR, tf + 800 * MS, &recon.to_cdr()).unwrap();
    w.finish().unwrap();
}

/// The demo output folder, built once for every test here.
fn demo_folder() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let root = tjy_graph::testing::workspace_root();
        let work = tmp("work");
        let out = work.join("out");
        std::fs::create_dir_all(&out).unwrap();
        let laser = work.join("laser.ply");
        run_ok(
            tjy()
                .args(["ingest", "--drive"])
                .arg(root.join("bags/demo_drive"))
                .arg("--truth")
                .arg(root.join("bags/demo_truth"))
                .args(["--map-origin", "31.2865,121.215,4.0", "--out"])
                .arg(&laser),
        );
        let (l8, u8) = (work.join("laser8.ply"), work.join("uav8.ply"));
        subsample(&laser, &l8, 8);
        subsample(&root.join("bags/demo_truth/uav_cloud.ply"), &u8, 8);
        // The fine steps from a GNSS-like start (the true transform): the coarse step on a
        // cloud this thin is a test of the fuser, not of the report.
        let t: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(root.join("bags/demo_truth/uav_cloud_transform.json")).unwrap(),
        )
        .unwrap();
        let init: Vec<String> = t["t_map_uavmap"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().clone())
            .map(|x| x.to_string())
            .collect();
        run_ok(
            tjy()
                .args(["fuse", "--per-class", "--no-coarse", "--init", &init.join(",")])
                .arg("--source")
                .arg(&u8)
                .arg("--target")
                .arg(&l8)
                .arg("--out")
                .arg(out.join("fused.ply"))
                .arg("--report")
                .arg(out.join("fuser_report.json")),
        );
        run_ok(tjy().args(["reconstruct", "--in"]).arg(out.join("fused.ply")).arg("--out").arg(&out));
        write_bag(&out.join("bag"));
        let launch = serde_json::json!({
            "file": "launch_configs/demo.launch.yaml", "composition": "processes", "shutdown_s": 0.4, "ok": true,
            "nodes": [{"name": "/fuser", "kind": "fuser", "starts": 1, "last_exit": "ok", "killed_at_shutdown": false}]
        });
        std::fs::write(out.join("launch.json"), launch.to_string()).unwrap();
        out
    })
}

fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("not base64: {c}"),
    };
    let b: Vec<u8> = s.bytes().filter(|&c| c != b'=').map(val).collect();
    let mut out = Vec::new();
    for c in b.chunks(4) {
        let n = c.iter().enumerate().fold(0u32, |n, (i, &v)| n | (u32::from(v) << (18 - 6 * i)));
        out.extend_from_slice(&n.to_be_bytes()[1..c.len()]);
    }
    out
}

fn distinct_colours(img: &image::RgbImage) -> usize {
    img.pixels().map(|p| p.0).collect::<std::collections::BTreeSet<_>>().len()
}

#[test]
fn report_names_every_section_embeds_the_pictures_and_measures_the_bag() {
    let out = demo_folder();
    let root = tjy_graph::testing::workspace_root();
    let stdout =
        run_ok(tjy().args(["report", "--json", "--dir"]).arg(out).arg("--truth").arg(root.join("bags/demo_truth")));
    let r: serde_json::Value = serde_json::from_slice(&stdout).unwrap();
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();

    for s in SECTIONS {
        assert!(html.contains(&format!(">{s}</h2>")), "section {s} missing");
    }
    assert!(!html.contains("<script"), "no script expected");
    assert!(!html.contains("src=\"http"), "nothing may be fetched");
    assert!(html.contains("<svg"), "charts are inline SVG");
    // Three pictures, each a PNG that decodes and is not blank.
    let pngs: Vec<&str> = html.split("data:image/png;base64,").skip(1).map(|s| &s[..s.find('"').unwrap()]).collect();
    assert_eq!(pngs.len(), 3, "top view by class, by source, rendered scene");
    for p in &pngs {
        let img = image::load_from_memory(&base64_decode(p)).unwrap().to_rgb8();
        assert!(img.width() > 100 && img.height() > 50);
        assert!(distinct_colours(&img) >= 3, "a blank picture");
    }

    // Segmentation: every point counted, both sources present.
    let seg = &r["segmentation"]["ok"];
    let total: u64 = seg["classes"].as_array().unwrap().iter().map(|c| c["points"].as_u64().unwrap()).sum();
    assert_eq!(total, seg["points"].as_u64().unwrap());
    assert!(seg["laser"].as_u64().unwrap() > 0 && seg["uav"].as_u64().unwrap() > 0, "{seg}");
    // Truth labels against the truth: near-perfect where matched, most points matched.
    let acc = &r["accuracy"]["ok"];
    let matched = acc["matched"].as_f64().unwrap() / acc["points"].as_f64().unwrap();
    assert!(matched > 0.5, "matched {matched}: {acc}");
    assert!(acc["oa"].as_f64().unwrap() > 0.95, "{acc}");
    assert!(acc["miou"].as_f64().unwrap() > 0.8, "{acc}");
    // Registration: the fine steps' curves.
    let reg = &r["registration"]["ok"];
    assert_eq!(reg["steps"].as_array().unwrap().len(), 3, "all, road, façades: {reg}");
    assert_eq!(reg["degenerate"], false, "{reg}");
    assert!(reg["rotation_deg"].as_f64().unwrap() < 3.0, "{reg}");
    // Against the truth's t_map_uavmap: the fine steps started there and stay near it, while
    // the transform itself turns 2.4°.
    let err = &reg["error_vs_truth"];
    assert!(err["rotation_deg"].as_f64().unwrap() < 0.3, "{err}");
    assert!(err["translation_m"].as_f64().unwrap() < 0.1, "{err}");
    assert!(html.contains("rotation error against the truth"));
    assert!(html.contains("RMSE per iteration"));
    // Reconstruction and assets from report.json / assets.json.
    assert!(r["reconstruction"]["ok"]["report"]["input_points"].as_u64().unwrap() > 0);
    let assets = &r["assets"]["ok"];
    assert!(assets["total"].as_u64().unwrap() > 0);
    assert!(assets["rows"].as_array().unwrap().iter().any(|a| a["class"] == "building"), "{assets}");
    // The centre lines scored against the truth's lanes (this thinned cloud may give none).
    let lanes = &r["lanes"]["ok"];
    assert_eq!(lanes["score"]["true_lanes"], 6, "{lanes}");
    assert!(lanes["score"]["samples"].as_u64().unwrap() > 0, "{lanes}");
    assert!(html.contains("Lane centre lines against the truth"));
    // The bag: counts per topic and the lags written into it.
    let bag = &r["bag"]["ok"];
    let topic = |t: &str| bag["topics"].as_array().unwrap().iter().find(|x| x["topic"] == t).unwrap().clone();
    assert_eq!(topic("/ips2/scan_left")["messages"], 10);
    assert_eq!(topic("/lidar/cloud")["stamped"], 5);
    assert_eq!(topic("/fuser/report")["stamped"], 0);
    let node = |n: &str| bag["nodes"].as_array().unwrap().iter().find(|x| x["node"] == n).unwrap().clone();
    let close = |v: &serde_json::Value, want: f64| (v.as_f64().unwrap() - want).abs() < 1e-6;
    let seg_l = node("segmenter (laser)");
    assert_eq!(seg_l["lag"]["n"], 5, "{seg_l}");
    assert!(close(&seg_l["lag"]["median_ms"], 40.0) && close(&seg_l["lag"]["max_ms"], 40.0), "{seg_l}");
    assert_eq!(seg_l["unanswered_inputs"], 0);
    assert!(close(&node("segmenter (UAV)")["lag"]["mean_ms"], 250.0));
    let ingest = node("lidar_ingest");
    assert!(close(&ingest["lag"]["max_ms"], 20.0), "{ingest}");
    let fuser = node("fuser");
    assert_eq!(fuser["outputs"], serde_json::json!(["/fused/cloud_labeled"]));
    assert!(close(&fuser["lag"]["mean_ms"], 500.0), "{fuser}");
    // The window: from the first labelled input (the laser tile at 110 ms) to 1010 ms.
    assert!(close(&fuser["window"]["mean_ms"], 1010.0 - 110.0), "{fuser}");
    assert!(close(&node("reconstructor")["lag"]["mean_ms"], 800.0));
    assert!(html.contains("1:1 by header stamp") && html.contains("last input"));
    // The launch report.
    assert_eq!(r["launch"]["ok"]["nodes"][0]["kind"], "fuser");

    // The same inputs give the same page.
    let again = out.join("again.html");
    run_ok(
        tjy()
            .args(["report", "--dir"])
            .arg(out)
            .arg("--truth")
            .arg(root.join("bags/demo_truth"))
            .arg("--html")
            .arg(&again),
    );
    assert!(std::fs::read(&again).unwrap() == html.as_bytes(), "the page is not deterministic");
}

#[test]
fn missing_inputs_are_named_in_the_page() {
    let dir = tmp("sparse");
    // Only a registration report.
    std::fs::copy(demo_folder().join("fuser_report.json"), dir.join("fuser_report.json")).unwrap();
    let stdout = run_ok(tjy().args(["report", "--dir"]).arg(&dir).arg("--truth").arg(dir.join("nowhere")));
    let summary: serde_json::Value = serde_json::from_slice(&stdout).unwrap();
    assert!(summary["missing"].as_array().unwrap().iter().any(|m| m == "bag"), "{summary}");
    let html = std::fs::read_to_string(dir.join("report.html")).unwrap();
    for s in SECTIONS {
        assert!(html.contains(&format!(">{s}</h2>")), "section {s} missing");
    }
    for why in [
        "no bag found",
        "no fused cloud found",
        "no report.json found",
        "no assets.json found",
        "no meshes found",
        "no launch.json found",
    ] {
        assert!(html.contains(why), "{why} not said");
    }
    assert!(html.contains("RMSE per iteration"), "the registration is still shown");
    // An empty bag folder and broken files are named too, not fatal.
    std::fs::create_dir_all(dir.join("bag")).unwrap();
    std::fs::write(dir.join("fused.ply"), b"ply\nthis is not a cloud\n").unwrap();
    std::fs::write(dir.join("road.obj"), b"v 0 0 nan\nf 1 1 1\n").unwrap();
    run_ok(tjy().args(["report", "--dir"]).arg(&dir));
    let html = std::fs::read_to_string(dir.join("report.html")).unwrap();
    assert!(html.contains("bag unreadable") && html.contains("fused.ply:"), "broken inputs named");
    // Only a missing output folder is an error.
    let o = tjy().args(["report", "--dir", "/nonexistent/tjy_out"]).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/tjy_out"));
}

#[test]
fn headless_chromium_renders_the_page() {
    assert!(
        Path::new(CHROMIUM).is_file(),
        "{CHROMIUM} is missing: run scripts/setup_peers.sh (it installs chromium) before this test"
    );
    let out = demo_folder();
    let page = tmp("chromium").join("page.html");
    run_ok(tjy().args(["report", "--dir"]).arg(out).arg("--html").arg(&page));
    let profile = tmp("chromium_profile");
    let shot = profile.parent().unwrap().join(format!("tjy_cli_report_{}_shot.png", std::process::id()));
    let _ = std::fs::remove_file(&shot);
    let mut child = Command::new(CHROMIUM)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--screenshot={}", shot.display()))
        .arg("--window-size=1280,2000")
        .arg(format!("file://{}", page.display()))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("chromium did not finish the screenshot in 120 s");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(status.success(), "chromium: {status}");
    let img = image::open(&shot).unwrap().to_rgb8();
    assert_eq!((img.width(), img.height()), (1280, 2000));
    let n = distinct_colours(&img);
    assert!(n >= 50, "the screenshot looks blank: {n} distinct colours");
    let _ = std::fs::remove_dir_all(&profile);
    let _ = std::fs::remove_file(&shot);
}
