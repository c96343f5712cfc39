//! The whole reconstruction of the shipped demo scene: the demo drive (georeferenced by
//! lidar_ingest, labelled from the per-ray truth) fused with the demo UAV cloud (true
//! transform, truth labels): every output file is written, `scene.glb` is light
//! and passes the Khronos glTF validator with 0 errors, the OBJ files load in Python
//! `trimesh` with the reported counts, the run is deterministic, and bad input is named.

mod common;

use std::process::Command;

use tjy_cloud::Cloud;
use tjy_reconstructor::{reconstruct, ReconConfig};

/// The demo scene as the fuser hands it over, and its size as a PointCloud2 would carry
/// it.
fn demo_cloud() -> (Cloud, u64) {
    let d = common::demo_drive();
    let tdir = d.truth_dir.clone();
    let mut cloud = Cloud::from_xyz(d.estimated.iter().map(|(p, _)| p.xyz).collect());
    cloud.label = Some(d.estimated.iter().map(|(_, l)| *l).collect());
    // The UAV cloud moved into the map with the true transform: the fused cloud the fuser
    // hands over, with its `fused_from` column (0 laser, 1 image).
    let uav = tjy_cloud::read(tdir.join("uav_cloud.ply")).expect("uav_cloud.ply");
    let tf: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tdir.join("uav_cloud_transform.json")).expect("transform"))
            .expect("json");
    let t = |r: usize, c: usize| tf["t_map_uavmap"][r][c].as_f64().expect("matrix");
    let laser_n = cloud.len();
    let mut moved = uav.clone();
    for p in &mut moved.xyz {
        let q = *p;
        *p = [0, 1, 2].map(|r| t(r, 0) * q[0] + t(r, 1) * q[1] + t(r, 2) * q[2] + t(r, 3));
    }
    let mut fused = Cloud::from_xyz(cloud.xyz.iter().chain(&moved.xyz).copied().collect());
    fused.label = Some(
        cloud
            .label
            .as_ref()
            .expect("labels")
            .iter()
            .chain(moved.label.as_ref().expect("uav labels"))
            .copied()
            .collect(),
    );
    let from: Vec<f64> = (0..fused.len()).map(|i| if i < laser_n { 0.0 } else { 1.0 }).collect();
    fused.set_extra("fused_from", tjy_cloud::Scalar::U8, from);
    // As a PointCloud2: x, y, z float64, label and fused_from uint8 (26 bytes a point).
    let bytes = fused.len() as u64 * 26;
    (fused, bytes)
}

fn temp_dir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("tjy_recon_{tag}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn demo_scene_outputs_are_complete_light_and_valid() {
    let (cloud, cloud_bytes) = demo_cloud();
    let rec = reconstruct(&cloud, &ReconConfig::default()).expect("reconstruct");
    let dir = temp_dir("scene");
    let report = rec.write(&dir).expect("write");
    eprintln!("{}", serde_json::to_string_pretty(&report).unwrap_or_default());
    for f in [
        "road.obj",
        "road.mtl",
        "markings.obj",
        "buildings.obj",
        "vegetation.obj",
        "poles.obj",
        "scene.glb",
        "assets.json",
        "report.json",
    ] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    assert!(!dir.read_dir().expect("dir").any(|e| e.expect("entry").file_name().to_string_lossy().ends_with(".part")));
    let glb = std::fs::metadata(dir.join("scene.glb")).expect("glb").len();
    eprintln!("scene.glb {glb} bytes = 1/{:.0} of the {cloud_bytes}-byte input cloud", cloud_bytes as f64 / glb as f64);
    assert!(glb * 50 <= cloud_bytes, "scene.glb {glb} B > 1/50 of the {cloud_bytes} B cloud");
    assert!(report["assets"]["trees"].as_u64().unwrap_or(0) > 0, "no trees");
    assert!(report["assets"]["buildings"].as_u64().unwrap_or(0) > 0, "no buildings");

    // Khronos validator (npm gltf-validator, installed by scripts/setup_peers.sh).
    let repo = tjy_graph::testing::workspace_root();
    let out = Command::new("node")
        .arg(repo.join("scripts/validate_gltf.js"))
        .arg(dir.join("scene.glb"))
        .output()
        .expect("node runs");
    assert!(out.status.success(), "validator: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("validator JSON");
    eprintln!("validator issues: {}", v["issues"]);
    assert_eq!(v["issues"]["numErrors"], 0, "glTF validator errors: {}", v["issues"]["messages"]);

    // trimesh loads each OBJ with the reported triangle counts.
    let py = tjy_graph::testing::peer_python();
    for part in ["road", "markings", "buildings", "vegetation", "poles"] {
        let want = report["triangles"][part].as_u64().expect("count");
        if want == 0 {
            continue;
        }
        let script =
            "import trimesh,sys; m=trimesh.load(sys.argv[1], force='mesh', process=False); print(len(m.faces))";
        let out = Command::new(&py).args(["-c", script]).arg(dir.join(format!("{part}.obj"))).output().expect("python");
        assert!(out.status.success(), "trimesh {part}: {}", String::from_utf8_lossy(&out.stderr));
        let got: u64 = String::from_utf8_lossy(&out.stdout).trim().parse().expect("count");
        assert_eq!(got, want, "{part}.obj: trimesh sees {got} faces, the report says {want}");
    }

    // Deterministic: the same input gives the same scene, byte for byte.
    let again = reconstruct(&cloud, &ReconConfig::default()).expect("again");
    let dir2 = temp_dir("scene2");
    again.write(&dir2).expect("write");
    for f in ["scene.glb", "road.obj", "assets.json"] {
        assert!(std::fs::read(dir.join(f)).ok() == std::fs::read(dir2.join(f)).ok(), "{f} differs between runs");
    }
}

#[test]
fn bad_input_is_named() {
    let e = reconstruct(&Cloud::from_xyz(vec![[0.0; 3]; 10]), &ReconConfig::default()).unwrap_err();
    assert!(e.to_string().contains("label"), "{e}");
    // NaNs and unlabelled points are counted, an empty class is no error.
    let mut c = Cloud::from_xyz(vec![[f64::NAN, 0.0, 0.0], [1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    c.label = Some(vec![1, 255, 5]);
    let r = reconstruct(&c, &ReconConfig::default()).expect("tiny cloud");
    assert_eq!(r.report["non_finite"], 1);
    assert_eq!(r.report["unlabelled"], 1);
    assert!(r.road.is_none());
    // A bad parameter is named.
    let mut cfg = ReconConfig::default();
    cfg.surface.voxel_m = -1.0;
    let mut c = Cloud::from_xyz((0..100).map(|i| [i as f64 * 0.1, (i % 10) as f64 * 0.1, 0.0]).collect());
    c.label = Some(vec![1; 100]);
    let e = reconstruct(&c, &cfg).unwrap_err();
    assert!(e.to_string().contains("voxel_m"), "{e}");
}
