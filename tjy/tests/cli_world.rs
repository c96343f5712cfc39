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

fn files(dir: &std::path::Path, base: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).expect("dir").flatten() {
        let p = e.path();
        if p.is_dir() {
            files(&p, base, out);
        } else {
            out.push(p.strip_prefix(base).expect("prefix").to_path_buf());
        }
    }
}

/// The shipped demo recordings are what `scripts/make_demo_bags.sh` makes, bit for bit.
#[test]
fn shipped_demo_bags_regenerate_bit_for_bit() {
    let root = tjy_graph::testing::workspace_root();
    let out = std::env::temp_dir().join(format!("tjy_world_demo_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let st =
        tjy().args(["world", "generate", "--preset", "small", "--seed", "1", "--out"]).arg(&out).status().expect("tjy");
    assert!(st.success());
    let mut compared = 0;
    for (made, shipped) in
        [("drive", "demo_drive"), ("flight", "demo_flight"), ("uav_cloud", "demo_uav_cloud"), ("truth", "demo_truth")]
    {
        let (m, s) = (out.join(made), root.join("bags").join(shipped));
        if !m.exists() {
            continue;
        }
        let (mut a, mut b) = (Vec::new(), Vec::new());
        files(&m, &m, &mut a);
        files(&s, &s, &mut b);
        a.sort();
        b.sort();
        assert_eq!(a, b, "{shipped}: the file lists differ (run scripts/make_demo_bags.sh)");
        for f in &a {
            let same = std::fs::read(m.join(f)).ok() == std::fs::read(s.join(f)).ok();
            assert!(
                same,
                "bags/{shipped}/{} differs from a fresh generation (run scripts/make_demo_bags.sh)",
                f.display()
            );
            compared += 1;
        }
    }
    assert!(compared > 10);
    std::fs::remove_dir_all(&out).ok();
}
