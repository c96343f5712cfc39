//! `tjy fuse` on the real small_gicp pair: the fused cloud holds every input point (or the
//! report counts it as dropped), the report has the documented keys, and the transform is
//! near the pair's truth; bad arguments are named errors with a non-zero exit.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;
use std::process::Command;

fn tjy() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tjy"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tjy_cli_fuse_{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("tmp dir");
    d.join(name)
}

fn pair() -> (PathBuf, PathBuf) {
    let d = tjy_graph::testing::data_dir().join("registration/small_gicp");
    (d.join("source.ply"), d.join("target.ply"))
}

#[test]
fn small_gicp_pair_is_fused_with_every_point_and_a_full_report() {
    let (src, tgt) = pair();
    let (out, report) = (tmp("fused.ply"), tmp("R.json"));
    let o = tjy()
        .args(["fuse", "--source"])
        .arg(&src)
        .arg("--target")
        .arg(&tgt)
        .arg("--out")
        .arg(&out)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    for key in ["transform_target_from_source", "coarse", "fine", "degenerate", "timings_s", "dropped", "points"] {
        assert!(r.get(key).is_some(), "R.json has no '{key}': {r}");
    }
    assert_eq!(r["degenerate"], false, "{}", r["reason"]);
    let fine = r["fine"].as_array().unwrap();
    assert_eq!(fine[0]["class"], "all");
    for key in ["class", "iterations", "curve_m", "rmse_m", "fitness"] {
        assert!(fine[0].get(key).is_some(), "fine step has no '{key}'");
    }
    let curve = fine[0]["curve_m"].as_array().unwrap();
    assert_eq!(curve.len() as u64, fine[0]["iterations"].as_u64().unwrap() + 1);
    for stage in ["coarse", "fine_all", "total", "read", "write"] {
        assert!(r["timings_s"][stage].as_f64().is_some(), "no timing '{stage}'");
    }

    // Nothing lost.
    let (s, t) = (tjy_cloud::read(&src).unwrap(), tjy_cloud::read(&tgt).unwrap());
    let fused = tjy_cloud::read(&out).unwrap();
    let dropped =
        r["dropped"]["source_non_finite"].as_u64().unwrap() + r["dropped"]["target_non_finite"].as_u64().unwrap();
    assert_eq!(fused.len() as u64 + dropped, (s.len() + t.len()) as u64);
    assert_eq!(r["points"]["output"].as_u64(), Some(fused.len() as u64));
    let from = &fused.extra("fused_from").unwrap().values;
    assert_eq!(from.iter().filter(|v| **v == 1.0).count(), s.len());
    assert!(fused.intensity.is_some(), "attributes are kept");

    // The transform is near the truth (the accuracy test is nodes/fuser/tests/real_pairs.rs).
    let m: Vec<f64> = r["transform_target_from_source"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|row| row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
        .collect();
    let got = tjy_fuser::transform::from_row_major(&m.try_into().unwrap()).unwrap();
    let txt = std::fs::read_to_string(src.with_file_name("T_target_source.txt")).unwrap();
    let v: Vec<f64> = txt.split_whitespace().map(|x| x.parse().unwrap()).collect();
    let truth = tjy_fuser::transform::from_row_major(&v.try_into().unwrap()).unwrap();
    let dr = tjy_fuser::transform::rotation_difference_rad(&got, &truth).to_degrees();
    let dt = tjy_fuser::transform::translation_difference_m(&got, &truth);
    println!("tjy fuse on the small_gicp pair (defaults): {dr:.3} deg, {:.1} mm from the truth", dt * 1e3);
    assert!(dr < 1.0 && dt < 0.1, "{dr} deg, {dt} m");
}

#[test]
fn bad_arguments_are_named_errors() {
    let (src, tgt) = pair();
    let run = |extra: &[&str], source: &std::path::Path| {
        tjy()
            .args(["fuse", "--source"])
            .arg(source)
            .arg("--target")
            .arg(&tgt)
            .arg("--out")
            .arg(tmp("x.ply"))
            .arg("--report")
            .arg(tmp("x.json"))
            .args(extra)
            .output()
            .unwrap()
    };
    let o = run(&["--init", "1,0,0"], &src);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("16 expected"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&["--method", "icp9"], &src);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown method"));
    let o = run(&[], &tmp("missing.ply"));
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("missing.ply"), "{}", String::from_utf8_lossy(&o.stderr));
}
