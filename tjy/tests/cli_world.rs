//! `tjy world generate`: options out of range are refused by name before any work; the
//! live `drive_sim` node publishes the drive's topics in real time.

use std::process::{Command, Stdio};

fn tjy() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tjy"))
}

#[test]
fn out_of_range_options_are_refused_before_work() {
    let out_dir = std::env::temp_dir().join(format!("tjy_world_bad_{}", std::process::id()));
    for (args, want) in [
        (vec!["--set", "drive.speed_kmh=400"], "drive.speed_kmh = 400"),
        (vec!["--set", "scene.crown=0.5"], "scene.crown = 0.5"),
        (vec!["--set", "drive.scanners.2.rate_hz=10"], "scanners[2].rate_hz = 10"),
        (vec!["--set", "drive.no_such_knob=1"], "no knob 'no_such_knob'"),
        (vec!["--set", "scene.t_junction=yes"], "wrong type"),
        (vec!["--preset", "huge"], "unknown preset 'huge'"),
        (vec!["--duration=-3"], "drive.max_duration_s = -3"),
    ] {
        let out = tjy().args(["world", "generate", "--out"]).arg(&out_dir).args(&args).output().expect("tjy");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(want), "{args:?}: {err}");
        assert!(!out_dir.exists(), "{args:?}: nothing may be written");
    }
    let out = tjy().args(["world", "generate", "--preset", "small", "--print-config"]).output().expect("tjy");
    let cfg: serde_json::Value = serde_json::from_slice(&out.stdout).expect("config json");
    assert_eq!(cfg["drive"]["scanners"].as_array().map(|a| a.len()), Some(3));
}

#[test]
fn live_drive_sim_publishes_in_real_time() {
    let domain = format!("tjy_world_live_{}", std::process::id());
    let mut sim = tjy()
        .args(["node", "run", "drive_sim", "-p", "duration_s:=6.0", "--transport", "iceoryx2"])
        .env("TJY_SHM_DOMAIN", &domain)
        .stderr(Stdio::null())
        .spawn()
        .expect("drive_sim");
    let hz = |topic: &str, ty: &str| -> serde_json::Value {
        let out = tjy()
            .args(["topic", "hz", topic, "--type", ty, "--transport", "iceoryx2", "--duration", "2", "--json"])
            .env("TJY_SHM_DOMAIN", &domain)
            .output()
            .expect("hz");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).expect("json")
    };
    std::thread::sleep(std::time::Duration::from_millis(1500));
    let imu = hz("/ips2/imu", "sensor_msgs/msg/Imu");
    let rate = imu["rate_hz"].as_f64().unwrap_or(0.0);
    assert!((150.0..250.0).contains(&rate), "IMU at 200 Hz: {imu}");
    let _ = sim.wait();
    tjy_graph::transport::shm::remove_domain_files(&domain);
}
