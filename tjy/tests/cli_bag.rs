//! `tjy bag record` stopped by SIGTERM writes a complete bag; killed by SIGKILL it
//! leaves a file that `tjy bag info` reads up to its last complete chunk.

use std::process::{Child, Command, Stdio};
use std::time::Duration;

fn tjy() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tjy"))
}

fn record(dir: &std::path::Path, topic: &str, domain: &str) -> Child {
    tjy()
        .args(["bag", "record"])
        .arg(dir)
        .arg(format!("{topic}:sensor_msgs/msg/PointCloud2"))
        .args(["--transport", "iceoryx2"])
        .env("TJY_SHM_DOMAIN", domain)
        .stderr(Stdio::null())
        .spawn()
        .expect("record")
}

fn publish(topic: &str, domain: &str, count: u32) -> Child {
    tjy()
        .args(["topic", "pub-test-cloud", topic, "--points", "2000", "--rate", "10", "--count", &count.to_string()])
        .args(["--transport", "iceoryx2", "--wait", "10"])
        .env("TJY_SHM_DOMAIN", domain)
        .spawn()
        .expect("publish")
}

fn info(dir: &std::path::Path) -> serde_json::Value {
    let out = tjy().args(["bag", "info"]).arg(dir).arg("--json").output().expect("info");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("json")
}

#[test]
fn sigterm_finishes_the_bag() {
    let dir = std::env::temp_dir().join(format!("tjy_rec_term_{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let (topic, domain) = ("/rec/term", format!("recterm{}", std::process::id()));
    let mut rec = record(&dir, topic, &domain);
    std::thread::sleep(Duration::from_millis(700));
    assert!(publish(topic, &domain, 15).wait().expect("pub").success());
    std::thread::sleep(Duration::from_millis(500));
    unsafe { libc::kill(rec.id() as i32, libc::SIGTERM) };
    assert!(rec.wait().expect("wait").success());
    assert!(dir.join("metadata.yaml").exists());
    let i = info(&dir);
    assert_eq!(i["message_count"], 15, "{i}");
    assert_eq!(i["source"], "summary");
    assert_eq!(i["topics"][0]["type"], "sensor_msgs/msg/PointCloud2");
    tjy_graph::transport::shm::remove_domain_files(&domain);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn sigkill_leaves_a_readable_bag() {
    let dir = std::env::temp_dir().join(format!("tjy_rec_kill_{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let (topic, domain) = ("/rec/kill", format!("reckill{}", std::process::id()));
    let mut rec = record(&dir, topic, &domain);
    std::thread::sleep(Duration::from_millis(700));
    let mut p = publish(topic, &domain, 40);
    std::thread::sleep(Duration::from_millis(3000));
    rec.kill().expect("SIGKILL");
    rec.wait().ok();
    p.wait().ok();
    assert!(!dir.join("metadata.yaml").exists(), "a killed recorder cannot have finished");
    let i = info(&dir);
    let n = i["message_count"].as_u64().expect("count");
    // About 30 clouds were published before the kill; chunks close every second.
    assert!(n >= 10 && n <= 40, "{i}");
    assert_eq!(i["source"], "scan");
    assert_eq!(i["damaged"]["truncated"], true, "{i}");
    tjy_graph::transport::shm::remove_domain_files(&domain);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn play_replays_in_order_with_remap() {
    use tjy_msgs::RosMessage;
    let dir = std::env::temp_dir().join(format!("tjy_play_{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let mut w = tjy_graph::bag::BagWriter::create(&dir, tjy_graph::bag::BagOptions::default()).expect("bag");
    for i in 0..10u32 {
        let t = 1_000_000_000u64 + u64::from(i) * 50_000_000;
        let f = tjy_msgs::NavSatFix {
            latitude: f64::from(i),
            header: tjy_msgs::Header::new(t as i64, "gnss"),
            ..Default::default()
        };
        w.write("/gnss", tjy_msgs::NavSatFix::DESCRIPTOR, t, &f.to_cdr()).expect("write");
    }
    w.finish().expect("finish");
    let domain = format!("play{}", std::process::id());
    let echo = tjy()
        .args(["topic", "echo", "/gnss_remapped", "--type", "sensor_msgs/msg/NavSatFix", "--transport", "iceoryx2"])
        .args(["--count", "10", "--timeout", "30"])
        .env("TJY_SHM_DOMAIN", &domain)
        .stdout(Stdio::piped())
        .spawn()
        .expect("echo");
    std::thread::sleep(Duration::from_millis(500));
    let st = tjy()
        .args(["bag", "play"])
        .arg(&dir)
        .args(["--remap", "/gnss:=/gnss_remapped", "--transport", "iceoryx2", "--rate", "2", "--wait", "1"])
        .env("TJY_SHM_DOMAIN", &domain)
        .status()
        .expect("play");
    assert!(st.success());
    let out = echo.wait_with_output().expect("echo");
    assert!(out.status.success());
    let lats: Vec<f64> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("json")["latitude"].as_f64().expect("lat"))
        .collect();
    assert_eq!(lats, (0..10).map(f64::from).collect::<Vec<_>>());
    tjy_graph::transport::shm::remove_domain_files(&domain);
    std::fs::remove_dir_all(&dir).ok();
}

/// The messages of a bag in file order: (topic, CDR bytes).
fn bag_messages(dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let bag = tjy_graph::bag::BagReader::open(dir).expect("open bag");
    let mut s = bag.messages();
    let out: Vec<(String, Vec<u8>)> = s.by_ref().map(|m| (m.topic.to_string(), m.data.to_vec())).collect();
    assert!(s.damage().is_empty(), "{}: {:?}", dir.display(), s.damage());
    out
}

fn record_topics(dir: &std::path::Path, topics: &[&str], domain: &str) -> Child {
    tjy()
        .args(["bag", "record"])
        .arg(dir)
        .args(topics.iter().map(|t| format!("{t}:sensor_msgs/msg/PointCloud2")))
        .args(["--transport", "iceoryx2"])
        .env("TJY_SHM_DOMAIN", domain)
        .stderr(Stdio::null())
        .spawn()
        .expect("record")
}

fn stop(mut c: Child) {
    unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
    assert!(c.wait().expect("wait").success());
}

#[test]
fn record_play_record_keeps_every_message_byte_for_byte_in_order() {
    let pid = std::process::id();
    let first = std::env::temp_dir().join(format!("tjy_rpr_first_{pid}"));
    let second = std::env::temp_dir().join(format!("tjy_rpr_second_{pid}"));
    for d in [&first, &second] {
        std::fs::remove_dir_all(d).ok();
    }
    let domain = format!("rpr{pid}");
    let topics = ["/rpr/a", "/rpr/b"];
    // 1. Record two streams, one after the other, so the bag's order spans topics.
    let rec = record_topics(&first, &topics, &domain);
    std::thread::sleep(Duration::from_millis(700));
    assert!(publish(topics[0], &domain, 12).wait().expect("pub").success());
    assert!(publish(topics[1], &domain, 12).wait().expect("pub").success());
    std::thread::sleep(Duration::from_millis(500));
    stop(rec);
    let a = bag_messages(&first);
    assert_eq!(a.len(), 24, "the first recording lost messages");
    // 2. Play it while a second recorder records.
    let rec = record_topics(&second, &topics, &domain);
    std::thread::sleep(Duration::from_millis(700));
    let out = tjy()
        .args(["bag", "play"])
        .arg(&first)
        .args(["--transport", "iceoryx2", "--wait", "10", "--json"])
        .env("TJY_SHM_DOMAIN", &domain)
        .output()
        .expect("play");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).expect("play --json");
    assert_eq!(summary["messages"], 24, "{summary}");
    assert!(summary["send_error_us"]["p99"].as_f64().is_some(), "{summary}");
    std::thread::sleep(Duration::from_millis(500));
    stop(rec);
    // 3. Same messages, same bytes, same order.
    let b = bag_messages(&second);
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!(x.0, y.0, "message {i}: topic");
        assert!(x.1 == y.1, "message {i} on {}: bytes differ ({} vs {} bytes)", x.0, x.1.len(), y.1.len());
    }
    tjy_graph::transport::shm::remove_domain_files(&domain);
    for d in [&first, &second] {
        std::fs::remove_dir_all(d).ok();
    }
}
