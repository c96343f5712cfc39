//! CDR fidelity against an independent encoder: Python `rosbags` (typestore
//! `serialize_cdr`, ROS 2 Jazzy). Both directions, on seeded random messages of every
//! type (odd-length strings, empty sequences, extreme values): rosbags re-encodes our
//! bytes identically, and we decode and re-encode its bytes identically. The `.msg`
//! texts are checked field for field against the Jazzy definitions rosbags carries.
//!
//! Needs the peer venv: run the README's test command (`scripts/test.sh`), or set
//! `TJY_PYTHON` to a python with `rosbags` installed.

use std::io::Write;
use std::path::PathBuf;
use std::process::Command;
use tjy_msgs::registry;
use tjy_msgs::RosMessage;

fn root() -> PathBuf {
    // At run time: a target dir shared between clones may hold this binary from another.
    PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("run under cargo test")).join("..")
}

fn python() -> PathBuf {
    if let Ok(p) = std::env::var("TJY_PYTHON") {
        return PathBuf::from(p);
    }
    let p = root().join(".venv/bin/python");
    assert!(p.exists(), "no peer venv at {}: run scripts/test.sh (or scripts/setup_peers.sh)", p.display());
    p
}

fn script() -> PathBuf {
    root().join("scripts/peers/cdr_fidelity.py")
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex")).collect()
}

/// The project's own types, given to rosbags as `.msg` text (which tests the text too).
fn msg_defs(dir: &std::path::Path) -> PathBuf {
    let defs: serde_json::Map<String, serde_json::Value> = registry::all()
        .iter()
        .filter(|e| e.descriptor.package == "tjy_msgs")
        .map(|e| (e.descriptor.ros_name(), serde_json::Value::String(e.descriptor.schema_text())))
        .collect();
    let p = dir.join("defs.json");
    std::fs::write(&p, serde_json::to_string(&defs).expect("json")).expect("write defs");
    p
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tjy_fidelity_{name}_{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("tmp dir");
    d
}

#[test]
fn rosbags_reencodes_our_bytes_identically() {
    let dir = tmpdir("ours");
    let defs = msg_defs(&dir);
    let cases = dir.join("ours.jsonl");
    let mut f = std::fs::File::create(&cases).expect("create");
    let mut rng = tjy_msgs::random::rng(20261212);
    let mut n = 0;
    for e in registry::all() {
        for _ in 0..25 {
            let bytes = (e.random_cdr)(&mut rng);
            writeln!(f, "{}", serde_json::json!({"type": e.descriptor.ros_name(), "cdr_hex": hex(&bytes)}))
                .expect("write");
            n += 1;
        }
    }
    drop(f);
    let out = Command::new(python())
        .arg(script())
        .args(["check"])
        .arg(&cases)
        .arg("--msg-defs")
        .arg(&defs)
        .output()
        .expect("run rosbags peer");
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!("peer output ({e}): {} {}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
    });
    assert_eq!(report["checked"], n, "{report}");
    assert_eq!(report["mismatches"].as_array().map(Vec::len), Some(0), "{report:#}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn we_reencode_rosbags_bytes_identically() {
    let dir = tmpdir("theirs");
    let defs = msg_defs(&dir);
    let out_file = dir.join("theirs.jsonl");
    let types: Vec<String> = registry::all().iter().map(|e| e.descriptor.ros_name()).collect();
    let st = Command::new(python())
        .arg(script())
        .args(["generate", "--seed", "7", "--per-type", "25", "--types", &types.join(","), "--out"])
        .arg(&out_file)
        .arg("--msg-defs")
        .arg(&defs)
        .status()
        .expect("run rosbags peer");
    assert!(st.success(), "generator failed");
    let text = std::fs::read_to_string(&out_file).expect("read");
    let mut checked = 0;
    let mut failures = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line).expect("json line");
        let ty = v["type"].as_str().expect("type");
        let bytes = unhex(v["cdr_hex"].as_str().expect("hex"));
        let e = registry::by_name(ty).unwrap_or_else(|| panic!("unknown type {ty}"));
        match (e.reencode)(&bytes) {
            Ok(again) if again == bytes => {}
            Ok(again) => failures.push(format!(
                "line {i} {ty}: re-encoded {} bytes differ from {} bytes",
                again.len(),
                bytes.len()
            )),
            Err(err) => failures.push(format!("line {i} {ty}: {err}")),
        }
        checked += 1;
    }
    assert_eq!(checked, types.len() * 25);
    assert!(failures.is_empty(), "{failures:#?}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `name -> type` of the fields in our `.msg` text (constants skipped), with package
/// paths normalised to `pkg/Name`.
fn our_fields(text: &str) -> Vec<(String, String)> {
    text.lines()
        .map(|l| l.split('#').next().unwrap_or("").trim())
        .filter(|l| !l.is_empty() && !l.contains('='))
        .map(|l| {
            let mut it = l.split_whitespace();
            let ty = it.next().unwrap_or("").replace("/msg/", "/");
            let name = it.next().unwrap_or("").to_string();
            (name, ty)
        })
        .collect()
}

#[test]
fn msg_texts_match_jazzy_field_for_field() {
    let mut failures = Vec::new();
    for e in registry::all().iter().filter(|e| e.descriptor.package != "tjy_msgs") {
        let d = e.descriptor;
        let out = Command::new(python()).arg(script()).args(["fields", &d.ros_name()]).output().expect("peer");
        let theirs: serde_json::Value = serde_json::from_slice(&out.stdout).expect("fields json");
        let theirs: Vec<(String, String)> = theirs
            .as_array()
            .expect("array")
            .iter()
            .map(|f| {
                (f["name"].as_str().unwrap_or("").to_string(), f["type"].as_str().unwrap_or("").replace("/msg/", "/"))
            })
            .collect();
        let ours = our_fields(d.text);
        if ours != theirs {
            failures.push(format!("{}: ours {ours:?}\n theirs {theirs:?}", d.ros_name()));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn decode_errors_name_field_and_offset() {
    // A PointCloud2 cut inside its field table.
    let c = tjy_msgs::PointCloud2::from_xyzi(tjy_msgs::Header::new(1, "map"), &[[1.0, 2.0, 3.0, 4.0]]);
    let b = c.to_cdr();
    let e = tjy_msgs::PointCloud2::from_cdr(&b[..40]).unwrap_err();
    let s = e.to_string();
    assert!(s.contains("PointCloud2.fields"), "{s}");
    assert!(s.contains("at byte"), "{s}");
}
