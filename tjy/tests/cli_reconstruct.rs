//! `tjy reconstruct` on the shipped demo UAV cloud (a labelled PLY): every documented file
//! is written and the summary line names them; bad input is a named error with a non-zero
//! exit and no output reported as a success.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;
use std::process::Command;

fn tjy() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tjy"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tjy_cli_recon_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn demo_uav_cloud_is_reconstructed_into_every_file() {
    let input = tjy_graph::testing::workspace_root().join("bags/demo_truth/uav_cloud.ply");
    let out = tmp("uav");
    let o = tjy()
        .args(["reconstruct", "--in"])
        .arg(&input)
        .arg("--out")
        .arg(&out)
        .args(["--voxel-m", "0.12"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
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
        assert!(out.join(f).is_file(), "{f} missing");
    }
    assert!(summary["bytes"]["scene.glb"].as_u64().unwrap() > 0, "{summary}");
    assert!(summary["assets"]["buildings"].as_u64().unwrap() > 0, "{summary}");
    let assets: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("assets.json")).unwrap()).unwrap();
    let first = &assets.as_array().unwrap()[0];
    for k in ["id", "class", "type", "min", "max", "bottom_center", "template"] {
        assert!(first.get(k).is_some(), "asset key {k} missing: {first}");
    }
}

#[test]
fn bad_input_is_named() {
    let root = tjy_graph::testing::workspace_root();
    // No label column.
    let out = tmp("nolabel");
    let o = tjy()
        .args(["reconstruct", "--in"])
        .arg(root.join("bags/demo_truth/height_grid.ply"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("label"), "{e}");
    assert!(!out.join("scene.glb").exists());
    // A missing file and a bad parameter.
    let o = tjy().args(["reconstruct", "--in", "/nonexistent/x.ply", "--out"]).arg(tmp("missing")).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("x.ply"));
    let o = tjy()
        .args(["reconstruct", "--in"])
        .arg(root.join("bags/demo_truth/uav_cloud.ply"))
        .arg("--out")
        .arg(tmp("badparam"))
        .arg("--voxel-m=-1")
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("voxel_m"), "{}", String::from_utf8_lossy(&o.stderr));
}
