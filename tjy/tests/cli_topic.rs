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

/// A publisher at 20 Hz on each of DDS and iceoryx2: `topic list` finds both (DDS with
/// its type), `topic hz` measures about 20 Hz on each.
#[test]
fn topic_list_and_hz_over_dds_and_iceoryx2() {
    let domain = format!("tjy_cli_hz_{}", std::process::id());
    let publish = |topic: &str, transport: &str| {
        tjy()
            .args([
                "topic",
                "pub-test-cloud",
                topic,
                "--rate",
                "20",
                "--count",
                "200",
                "--points",
                "100",
                "--wait",
                "0",
            ])
            .args(["--transport", transport])
            .env("ROS_DOMAIN_ID", "72")
            .env("TJY_SHM_DOMAIN", &domain)
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("publisher")
    };
    let mut pubs = [publish("/hz/dds", "dds"), publish("/hz/iox", "iceoryx2")];
    let out = tjy()
        .args(["topic", "list", "--json", "--wait", "2"])
        .env("ROS_DOMAIN_ID", "72")
        .env("TJY_SHM_DOMAIN", &domain)
        .output()
        .expect("topic list");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let list: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let find = |name: &str| list.as_array().and_then(|a| a.iter().find(|t| t["name"] == name).cloned());
    let dds = find("/hz/dds").unwrap_or_else(|| panic!("/hz/dds not listed: {list}"));
    assert_eq!((dds["type"].as_str(), dds["transport"].as_str()), (Some("sensor_msgs/msg/PointCloud2"), Some("dds")));
    assert_eq!(find("/hz/iox").map(|t| t["transport"].clone()), Some(serde_json::json!("iceoryx2")), "{list}");
    for (topic, transport) in [("/hz/dds", "dds"), ("/hz/iox", "iceoryx2")] {
        let mut cmd = tjy();
        cmd.args(["topic", "hz", topic, "--duration", "2.5", "--json", "--transport", transport]);
        if transport == "iceoryx2" {
            cmd.args(["--type", "sensor_msgs/msg/PointCloud2"]);
        }
        let out = cmd.env("ROS_DOMAIN_ID", "72").env("TJY_SHM_DOMAIN", &domain).output().expect("hz");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
        let rate = v["rate_hz"].as_f64().unwrap_or(0.0);
        assert!((15.0..25.0).contains(&rate), "{topic}: {v}");
        assert!(v["messages"].as_u64().unwrap_or(0) >= 20, "{v}");
    }
    for p in pubs.iter_mut() {
        let _ = p.kill();
        let _ = p.wait();
    }
    tjy_graph::transport::shm::remove_domain_files(&domain);
}

/// `tjy bench transport` over iceoryx2, the points written in place and then an owned
/// cloud: every message delivered, no payload copy in place and exactly one (into shared
/// memory) for the owned cloud, and the subscriber woken through its eventfd once it has
/// handed it over (the first sends go through iceoryx2's event).
#[test]
fn bench_transport_over_iceoryx2_counts_copies_and_wakeups() {
    for owned in [false, true] {
        let mut c = tjy();
        c.args(["bench", "transport", "--backend", "iceoryx2", "--points", "1000", "--rate", "50", "--seconds", "0.6"]);
        if owned {
            c.arg("--owned");
        }
        let out = c.output().expect("bench transport");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let j: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
        assert_eq!(j["sent"], 30, "{j}");
        assert_eq!(j["delivered"], j["sent"], "{j}");
        assert_eq!(j["owned"], owned);
        assert_eq!(j["payload_copies_per_message"].as_f64(), Some(if owned { 1.0 } else { 0.0 }), "{j}");
        let (e, i) = (j["wakeups"]["eventfd"].as_u64().unwrap(), j["wakeups"]["iceoryx2"].as_u64().unwrap());
        assert_eq!(e + i, 30, "{j}");
        // The first sends wake through iceoryx2 and the rest through the eventfd (~28 of
        // 30 here; fewer if the subscriber is slow to take its first sample and block).
        assert!(e >= 1 && i >= 1, "{j}");
        assert!(j["cpus"].is_null() && j["sub_cpus"].is_null(), "{j}");
    }
}

/// `--cpus` pins both processes (the JSON says where), and a CPU this process may not use
/// is refused by name before anything runs.
#[test]
fn bench_transport_pins_to_the_cpus_asked_for() {
    // The first CPU this test may use.
    let me = std::fs::read_to_string("/proc/self/status").unwrap();
    let allowed = me.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:")).unwrap().trim();
    let first = allowed.split([',', '-']).next().unwrap().to_string();
    let mut c = tjy();
    c.args(["bench", "transport", "--backend", "iceoryx2", "--points", "1000", "--rate", "50", "--seconds", "0.3"]);
    let out = c.args(["--cpus", &first]).output().expect("bench transport");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(j["delivered"], j["sent"], "{j}");
    assert_eq!((j["cpus"].as_str(), j["sub_cpus"].as_str()), (Some(first.as_str()), Some(first.as_str())), "{j}");
    let out = tjy()
        .args(["bench", "transport", "--backend", "inproc", "--cpus", &first, "--sub-cpus", "4095"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("CPU 4095 is not one this process may run on"), "{err}");
}
