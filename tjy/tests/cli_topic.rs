//! `tjy topic pub-test-cloud` and `tjy topic echo --json` between two processes, on
//! each inter-process transport.

use std::process::{Command, Stdio};

fn tjy() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tjy"))
}

fn round_trip(transport: &str) {
    let topic = format!("/cli_test/{transport}_{}", std::process::id());
    let domain = format!("cli{}{transport}", std::process::id());
    let echo = tjy()
        .args(["topic", "echo", &topic, "--transport", transport, "--count", "3", "--json", "--timeout", "60"])
        .env("TJY_SHM_DOMAIN", &domain)
        .stdout(Stdio::piped())
        .spawn()
        .expect("echo");
    std::thread::sleep(std::time::Duration::from_millis(500));
    let st = tjy()
        .args(["topic", "pub-test-cloud", &topic, "--points", "1000", "--rate", "20", "--count", "3"])
        .args(["--transport", transport, "--wait", "20"])
        .env("TJY_SHM_DOMAIN", &domain)
        .status()
        .expect("pub-test-cloud");
    assert!(st.success());
    let out = echo.wait_with_output().expect("echo output");
    assert!(out.status.success(), "echo exit {:?}", out.status);
    let lines: Vec<serde_json::Value> =
        String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).expect("json line")).collect();
    assert_eq!(lines.len(), 3);
    let mut stamps = Vec::new();
    for l in &lines {
        assert_eq!(l["type"], "sensor_msgs/msg/PointCloud2");
        assert_eq!(
            (l["width"].as_u64(), l["height"].as_u64(), l["point_step"].as_u64()),
            (Some(1000), Some(1), Some(16))
        );
        let names: Vec<&str> =
            l["fields"].as_array().expect("fields").iter().filter_map(|f| f["name"].as_str()).collect();
        assert_eq!(names, ["x", "y", "z", "intensity"]);
        assert_eq!(l["data_sha256"].as_str().map(str::len), Some(64));
        stamps.push(l["stamp_ns"].as_i64().expect("stamp"));
    }
    assert!(stamps.windows(2).all(|w| w[0] < w[1]), "stamps are send times, increasing: {stamps:?}");
    tjy_graph::transport::shm::remove_domain_files(&domain);
}

#[test]
fn echo_prints_test_clouds_over_dds() {
    round_trip("dds");
}

#[test]
fn echo_prints_test_clouds_over_iceoryx2() {
    round_trip("iceoryx2");
}

#[test]
fn bad_transport_is_a_clear_error() {
    let out = tjy().args(["topic", "echo", "/x", "--transport", "zmq"]).output().expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("unknown transport 'zmq'"), "{err}");
}
