//! Every real file in `shared/data/las`, `shared/data/pcd` (recursively), `kitti`,
//! `semantickitti` and `nuscenes` reads with the right point count and attribute values,
//! checked against the header and against an independent reader: Python `laspy` (with
//! `lazrs`) for LAS/LAZ, numpy for `.npy`/`.bin`/PCD (with a pure-Python LZF decoder for
//! `binary_compressed`), run through the peer venv (`tests/peers/summarise.py`).
//!
//! Needs the peer venv: run the README's test command (`scripts/test.sh`), or set
//! `TJY_PYTHON` to a python with `laspy`, `lazrs` and `numpy`.

mod common;

use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use tjy_cloud::{label, Cloud};

fn summaries(files: &[PathBuf]) -> BTreeMap<PathBuf, Value> {
    let script = tjy_graph::testing::manifest_dir().join("tests/peers/summarise.py");
    let out = std::process::Command::new(common::python()).arg(&script).args(files).output().expect("run python peer");
    assert!(out.status.success(), "peer failed: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).expect("utf8");
    let mut m = BTreeMap::new();
    for line in text.lines() {
        let v: Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"));
        m.insert(PathBuf::from(v["path"].as_str().expect("path")), v);
    }
    assert_eq!(m.len(), files.len(), "peer summarised {} of {} files", m.len(), files.len());
    m
}

fn close(a: f64, b: f64, what: &str, path: &Path) {
    let tol = 1e-9 * a.abs().max(b.abs()).max(1.0);
    assert!((a - b).abs() <= tol, "{}: {what}: ours {a}, peer {b}", path.display());
}

/// Count, coordinate sums and sample points against the peer.
fn check_xyz(path: &Path, c: &Cloud, peer: &Value) {
    assert_eq!(c.len() as u64, peer["n"].as_u64().expect("n"), "{}: point count", path.display());
    if let Some(h) = peer["header_count"].as_u64() {
        assert_eq!(c.len() as u64, h, "{}: count vs header", path.display());
    }
    for k in 0..3 {
        let ours: f64 = c.xyz.iter().map(|p| p[k]).filter(|v| !v.is_nan()).sum();
        close(ours, peer["xyz_sum"][k].as_f64().expect("sum"), &format!("sum of axis {k}"), path);
    }
    for s in peer["samples"].as_array().expect("samples") {
        let i = s[0].as_u64().expect("index") as usize;
        for k in 0..3 {
            match s[k + 1].as_f64() {
                Some(v) => close(c.xyz[i][k], v, &format!("point {i} axis {k}"), path),
                None => assert!(c.xyz[i][k].is_nan(), "{}: point {i} should be NaN", path.display()),
            }
        }
    }
}

/// Sum of an extra's finite values (below 1e300: some files use a huge no-data value).
fn extra_sum(c: &Cloud, name: &str) -> f64 {
    let e = c.extra(name).unwrap_or_else(|| panic!("no extra '{name}'"));
    e.values.iter().filter(|v| v.is_finite() && v.abs() < 1e300).sum()
}

#[test]
fn every_las_and_laz_matches_laspy() {
    let files = common::files(&common::data_dir().join("las"), &["las", "laz"]);
    assert!(files.len() >= 30, "expected the LAS test files, found {}", files.len());
    let peer = summaries(&files);
    let mut formats = std::collections::BTreeSet::new();
    for f in &files {
        let c = tjy_cloud::read(f).unwrap_or_else(|e| panic!("{e}"));
        let p = &peer[f];
        check_xyz(f, &c, p);
        let sums = &p["sums"];
        let intensity: f64 = c.intensity.as_ref().expect("intensity").iter().map(|v| f64::from(*v)).sum();
        close(intensity, sums["intensity"].as_f64().expect("intensity"), "intensity sum", f);
        for name in ["return_number", "number_of_returns", "point_source_id", "user_data", "gps_time"] {
            if let Some(v) = sums[name].as_f64() {
                close(extra_sum(&c, name), v, name, f);
            }
        }
        if let Some(rgb) = sums["rgb"].as_array() {
            let ours = c.rgb.as_ref().expect("rgb");
            for (k, v) in rgb.iter().enumerate() {
                let s: f64 = ours.iter().map(|p| f64::from(p[k])).sum();
                close(s, v.as_f64().expect("rgb"), "rgb sum", f);
            }
        }
        for (key, v) in sums.as_object().expect("sums") {
            if let Some(name) = key.strip_prefix("extra:") {
                if name.starts_with("ExtraBytes") {
                    continue; // laspy's name for undescribed bytes, which we skip
                }
                close(extra_sum(&c, name), v.as_f64().expect("extra"), name, f);
            }
        }
        // Classes: the raw histogram, and the label mapped exactly as the data README says.
        let class = &c.extra("classification").expect("classification").values;
        let mut hist = BTreeMap::<String, u64>::new();
        for v in class {
            *hist.entry((*v as u8).to_string()).or_default() += 1;
        }
        let peer_hist: BTreeMap<String, u64> = p["class_hist"]
            .as_object()
            .expect("hist")
            .iter()
            .map(|(k, v)| (k.clone(), v.as_u64().expect("count")))
            .collect();
        assert_eq!(hist, peer_hist, "{}: classification histogram", f.display());
        let labels = c.label.as_ref().expect("labels");
        for (l, k) in labels.iter().zip(class) {
            assert_eq!(*l, label::from_asprs(*k as u8));
        }
        formats.insert(std::fs::read(f).map(|b| b[104] & 0x3F).unwrap_or(255));
    }
    for want in [1, 3, 4, 6, 7, 8, 10] {
        assert!(formats.contains(&want), "point format {want} not covered: {formats:?}");
    }
}

#[test]
fn las_extra_bytes_and_labels_are_what_the_files_hold() {
    let d = common::data_dir().join("las");
    let c = tjy_cloud::read(d.join("lidR/MixedConifer.laz")).expect("read");
    let tree = c.extra("treeID").expect("treeID extra");
    assert!(tree.values.iter().any(|v| *v > 0.0));
    let c = tjy_cloud::read(d.join("laspy/file_with_both_wkt_and_geotiff_vlrs.las")).expect("read");
    let labels = c.label.expect("labels");
    for want in [label::ROAD_SURFACE, label::TREE, label::BUILDING, label::IGNORE] {
        assert!(labels.contains(&want), "label {want} missing");
    }
}

/// `POINTS` (or `WIDTH * HEIGHT`) read from the header text by the test itself.
fn header_points(path: &Path) -> u64 {
    let bytes = std::fs::read(path).expect("read");
    let head = String::from_utf8_lossy(&bytes[..bytes.len().min(4096)]).into_owned();
    let key = |k: &str| head.lines().find_map(|l| l.strip_prefix(k).map(|v| v.trim().parse::<u64>().expect("number")));
    key("POINTS ").unwrap_or_else(|| key("WIDTH ").expect("WIDTH") * key("HEIGHT ").unwrap_or(1))
}

#[test]
fn every_pcd_matches_its_header_and_numpy() {
    let d = common::data_dir();
    let mut files = common::files(&d.join("pcd"), &["pcd"]);
    files.extend(common::files(&d.join("las"), &["pcd"]));
    assert!(files.len() >= 40, "expected the PCD test files, found {}", files.len());
    let peer = summaries(&files);
    for f in &files {
        let c = tjy_cloud::read(f).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(c.len() as u64, header_points(f), "{}: POINTS", f.display());
        check_xyz(f, &c, &peer[f]);
    }
}

#[test]
fn pcd_known_values() {
    let d = common::data_dir().join("pcd");
    // Organised, with NaN pixels kept and colour.
    let office = tjy_cloud::read(d.join("pcl/office1.pcd")).expect("office1");
    assert_eq!(office.organised, Some(tjy_cloud::Organised { width: 640, height: 480 }));
    let nan = office.xyz.iter().filter(|p| p[0].is_nan()).count();
    assert!(nan > 0 && nan < office.len(), "{nan} NaN points");
    assert!(office.rgb.as_ref().expect("rgb").iter().any(|c| c != &[0, 0, 0]));
    let table = tjy_cloud::read(d.join("pcl/table_scene_mug_stereo_textured.pcd")).expect("table");
    assert!(table.rgb.as_ref().expect("rgba").iter().any(|c| c != &[0, 0, 0]));
    // Normals and curvature.
    let bun = tjy_cloud::read(d.join("pcl/bun0.pcd")).expect("bun0");
    let n = bun.normals.as_ref().expect("normals");
    assert!(n.iter().all(|v| ((v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() - 1.0).abs() < 1e-3));
    assert!(bun.extra("curvature").is_some());
    // Every ground reference point of an ISPRS sample is a point of the full sample.
    for s in ["samp11", "samp24", "samp54"] {
        let all = tjy_cloud::read(d.join(format!("isprs-terrain/{s}-utm.pcd"))).expect("full");
        let ground = tjy_cloud::read(d.join(format!("isprs-terrain/{s}-utm-ground.pcd"))).expect("ground");
        let key = |p: &[f64; 3]| p.map(|v| v.to_bits());
        let set: std::collections::HashSet<_> = all.xyz.iter().map(key).collect();
        assert!(ground.len() < all.len());
        assert!(ground.xyz.iter().all(|p| set.contains(&key(p))), "{s}: ground not a subset");
        // UTM 32U: eastings 0.1–0.9 M, northings 5.3–5.5 M.
        let (lo, hi) = all.bounds().expect("bounds");
        assert!(lo[0] > 1e5 && hi[0] < 9e5 && lo[1] > 5.3e6 && hi[1] < 5.5e6, "{s}: {lo:?} {hi:?}");
    }
}

#[test]
fn kitti_nuscenes_and_semantickitti_match_numpy() {
    let d = common::data_dir();
    let mut files = common::files(&d.join("kitti"), &["bin"]);
    files.extend(common::files(&d.join("nuscenes"), &["bin"]));
    files.extend(common::files(&d.join("semantickitti"), &["bin", "npy"]));
    assert!(files.len() >= 9, "{files:?}");
    let peer = summaries(&files);
    for f in &files {
        let p = &peer[f];
        let sums = &p["sums"];
        if f.parent().is_some_and(|d| d.ends_with("labels")) {
            // A label array: read beside its points below.
            continue;
        }
        let c = tjy_cloud::read(f).unwrap_or_else(|e| panic!("{e}"));
        check_xyz(f, &c, p);
        if let Some(v) = sums["col3"].as_f64() {
            let s: f64 = c.intensity.as_ref().expect("intensity").iter().map(|v| f64::from(*v)).sum();
            close(s, v, "intensity sum", f);
        }
        if let Some(v) = sums["col4"].as_f64() {
            close(extra_sum(&c, "ring"), v, "ring sum", f);
        }
        // Points in `points/` carry their labels from `labels/`.
        if f.parent().is_some_and(|d| d.ends_with("points")) {
            let lf = f.parent().and_then(Path::parent).expect("up").join("labels").join(f.file_name().expect("name"));
            let l = tjy_cloud::read_with(&lf, &Default::default());
            assert!(l.is_err(), "a label array alone is not a cloud");
            let peer_sum = peer[&lf]["sums"]["col0"].as_f64().expect("labels");
            close(extra_sum(&c, "learning_id"), peer_sum, "learning ids", f);
            let labels = c.label.as_ref().expect("labels");
            let ids = &c.extra("learning_id").expect("ids").values;
            assert!(labels.iter().zip(ids).all(|(l, i)| *l == label::from_semantickitti(*i as i64)));
            assert!(labels.contains(&label::ROAD_SURFACE) && labels.contains(&label::CAR));
        }
    }
    // The raw SemanticKITTI pair: 50 points, labels split into semantic and instance ids.
    let raw = tjy_cloud::read(d.join("semantickitti/raw/velodyne/000000.bin")).expect("raw");
    assert_eq!(raw.len(), 50);
    let bytes = std::fs::read(d.join("semantickitti/raw/labels/000000.label")).expect("label");
    let sem = &raw.extra("semantic_id").expect("semantic").values;
    for (i, b) in bytes.chunks_exact(4).enumerate() {
        let v = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        assert_eq!(sem[i], f64::from(v & 0xFFFF));
    }
}

#[test]
fn ply_files_match_their_header() {
    let d = common::data_dir().join("registration/small_gicp");
    for (f, n) in [("source.ply", 69_792), ("target.ply", 69_088)] {
        let c = tjy_cloud::read(d.join(f)).expect("ply");
        assert_eq!(c.len(), n);
        assert!(c.intensity.is_some(), "scalar_intensity becomes intensity");
    }
}
