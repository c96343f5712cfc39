//! `tjy segment` end to end on a small synthetic labelled scene: train (tiny network, a few
//! steps), infer (every input point kept, plus label and confidence), eval (the JSON the
//! issue names), finetune (new head, decoder layer 4), resume, and named errors.

// A failed unwrap in a test is a failed test.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;
use tjy_cloud::{Cloud, Encoding};

fn tjy() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tjy"))
}

fn scene(path: &Path, seed: u64, n: usize) {
    let mut s = seed;
    let mut r = move || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((s >> 33) as f64) / (1u64 << 31) as f64
    };
    let mut xyz = Vec::new();
    let mut label = Vec::new();
    let mut inten = Vec::new();
    for _ in 0..n {
        let u = r();
        let (p, l, i) = if u < 0.6 {
            ([r() * 30.0 - 15.0, r() * 30.0 - 15.0, r() * 0.02], 1u8, 20.0)
        } else if u < 0.7 {
            ([r() * 30.0 - 15.0, r() * 0.15, 0.01], 0u8, 200.0)
        } else {
            ([if r() < 0.5 { -6.0 } else { 6.0 }, r() * 30.0 - 15.0, r() * 5.0], 6u8, 60.0)
        };
        xyz.push(p);
        label.push(l);
        inten.push(i as f32 + r() as f32 * 5.0);
    }
    let mut c = Cloud::from_xyz(xyz);
    c.label = Some(label);
    c.intensity = Some(inten);
    tjy_cloud::write(path, &c, Encoding::Binary).unwrap();
}

fn ok(c: &mut Command) -> String {
    let o = c.output().unwrap();
    assert!(o.status.success(), "{:?} failed:\n{}", c, String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

const TINY: [&str; 10] = [
    "--set",
    "dims=[4,8,16,32]",
    "--set",
    "k=8",
    "--set",
    "msns_k=[4,8]",
    "--set",
    "dilations=[2,3]",
    "--points",
    "512",
];

#[test]
fn train_infer_eval_finetune() {
    let dir: PathBuf = std::env::temp_dir().join(format!("tjy_cli_segment_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (train, val) = (dir.join("train.ply"), dir.join("val.ply"));
    scene(&train, 1, 6000);
    scene(&val, 2, 3000);
    let run = dir.join("run");
    let common = |c: &mut Command| {
        c.args(["--data"]).arg(&train).arg("--val").arg(&val).arg("--out").arg(&run);
        c.args(["--batch", "2", "--steps", "3", "--val-crops", "2", "--seed", "3"]);
    };
    let mut c = tjy();
    c.args(["segment", "train"]).args(TINY).args(["--epochs", "1"]);
    common(&mut c);
    ok(&mut c);
    assert!(run.join("model.json").exists() && run.join("model.bpk").exists());
    // Resume for one more epoch: metrics.csv gains a row.
    let mut c = tjy();
    c.args(["segment", "train"]).args(TINY).args(["--epochs", "2", "--resume"]);
    common(&mut c);
    ok(&mut c);
    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    assert!(csv.starts_with("epoch,lr,loss,train_oa,val_oa,val_miou,iou_road_marking"));

    // `tjy segment infer|calibrate --model M --in|--val V --out O --points 512 --json`.
    let on_val_with = |what: &str, input: &str, model: &Path, out: &Path, extra: &[&str]| {
        ok(tjy()
            .args(["segment", what, "--model"])
            .arg(model)
            .arg(input)
            .arg(&val)
            .arg("--out")
            .arg(out)
            .args(["--points", "512", "--json"])
            .args(extra))
    };
    let on_val = |what: &str, input: &str, model: &Path, out: &Path| on_val_with(what, input, model, out, &[]);
    // Infer: every input point, label + confidence, input label kept as label_in.
    let pred = dir.join("pred.ply");
    let s = on_val("infer", "--in", &run.join("model"), &pred);
    let summary: serde_json::Value = serde_json::from_str(&s).unwrap();
    assert_eq!(summary["points"], 3000);
    let out = tjy_cloud::read(&pred).unwrap();
    assert_eq!(out.len(), 3000);
    assert!(out.extra("confidence").is_some() && out.extra("label_in").is_some());
    let input = tjy_cloud::read(&val).unwrap();
    assert_eq!(out.xyz, input.xyz);
    assert_eq!(summary["network"], "fused");
    // burn's tensor forward pass (`--network burn`) computes the same function: the same
    // labels, confidences equal to float rounding.
    let burn_pred = dir.join("pred_burn.ply");
    let s = on_val_with("infer", "--in", &run.join("model"), &burn_pred, &["--network", "burn"]);
    assert_eq!(serde_json::from_str::<serde_json::Value>(&s).unwrap()["network"], "burn");
    let burn = tjy_cloud::read(&burn_pred).unwrap();
    assert_eq!(burn.label, out.label);
    let (a, b) = (&out.extra("confidence").unwrap().values, &burn.extra("confidence").unwrap().values);
    let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f64, f64::max);
    assert!(worst < 1e-4, "confidences differ by {worst}");

    // Eval JSON.
    let s = ok(tjy().args(["segment", "eval", "--pred"]).arg(&pred).arg("--truth").arg(&val).arg("--json"));
    let e: serde_json::Value = serde_json::from_str(&s).unwrap();
    for k in ["oa", "miou", "iou", "confusion", "absent_from_truth"] {
        assert!(e.get(k).is_some(), "eval JSON lacks {k}: {e}");
    }
    assert_eq!(e["confusion"].as_array().unwrap().len(), 7);
    let absent: Vec<String> = serde_json::from_value(e["absent_from_truth"].clone()).unwrap();
    assert!(absent.contains(&"car".to_string()), "classes without truth are listed: {absent:?}");
    assert_eq!(e["iou"].as_object().unwrap().len(), 3);

    // Calibrate: offsets fitted on the validation cloud, the weights file copied as it is,
    // and the calibrated model's labels score what calibrate reported.
    let cal = dir.join("cal");
    let s = on_val("calibrate", "--val", &run.join("model"), &cal);
    let c: serde_json::Value = serde_json::from_str(&s).unwrap();
    assert_eq!(c["class_bias"].as_array().unwrap().len(), 7, "{c}");
    assert!(c["after"]["miou"].as_f64().unwrap() >= c["before"]["miou"].as_f64().unwrap(), "{c}");
    assert_eq!(std::fs::read(cal.with_extension("bpk")).unwrap(), std::fs::read(run.join("model.bpk")).unwrap());
    let cal_pred = dir.join("cal_pred.ply");
    on_val("infer", "--in", &cal, &cal_pred);
    let s = ok(tjy().args(["segment", "eval", "--pred"]).arg(&cal_pred).arg("--truth").arg(&val).arg("--json"));
    let e: serde_json::Value = serde_json::from_str(&s).unwrap();
    assert_eq!(e["miou"], c["after"]["miou"], "{e}");

    // Fine-tune: new head, decoder layer 4 only.
    let ft = dir.join("ft");
    ok(tjy()
        .args(["segment", "finetune", "--model"])
        .arg(run.join("model"))
        .arg("--data")
        .arg(&train)
        .arg("--out")
        .arg(&ft)
        .args(["--decoder-layers", "4", "--epochs", "1", "--steps", "2", "--batch", "2", "--points", "512"]));
    assert!(ft.join("model.bpk").exists());

    // Named errors: a missing model, a decoder layer the network lacks.
    let fails = |args: &[&std::ffi::OsStr], want: &str| {
        let o = tjy().arg("segment").args(args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "expected '{want}' in: {err}");
    };
    let (nope, model) = (dir.join("nope"), run.join("model"));
    let os = |s: &'static str| std::ffi::OsStr::new(s);
    fails(
        &[os("infer"), os("--model"), nope.as_os_str(), os("--in"), val.as_os_str(), os("--out"), pred.as_os_str()],
        "nope.json",
    );
    fails(
        &[
            os("finetune"),
            os("--model"),
            model.as_os_str(),
            os("--data"),
            train.as_os_str(),
            os("--out"),
            ft.as_os_str(),
            os("--decoder-layers"),
            os("9"),
        ],
        "decoder layers 1..=4",
    );
    let _ = std::fs::remove_dir_all(&dir);
}
