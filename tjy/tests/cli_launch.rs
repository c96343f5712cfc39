//! `tjy launch` with the two test nodes: over each transport, with remaps; a node killed
//! with SIGKILL is respawned while the rest of the graph carries on; SIGTERM shuts the
//! graph down cleanly within 2 s; the launcher's death takes its nodes with it; invalid
//! files are refused with file:line: key; the committed schemas are current.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn tjy() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tjy"))
}

struct Graph {
    dir: PathBuf,
    child: Child,
}

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tjy_launch_{tag}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp");
    d
}

/// Talker on `chatter` remapped to `/remapped`; the listener listens on `/remapped`, so
/// every line it logs went through the remap.
fn launch(tag: &str, transport: &str, composition: &str, domain: u32) -> Graph {
    launch_with(tag, transport, composition, domain, "")
}

/// `launch`, with `listener_extra` (YAML lines, 4-space indented) added to the listener.
fn launch_with(tag: &str, transport: &str, composition: &str, domain: u32, listener_extra: &str) -> Graph {
    let dir = tmpdir(tag);
    let out = dir.join("out.jsonl");
    let text = format!(
        "transport: {transport}\ncomposition: {composition}\nshutdown_timeout_s: 1.5\nnodes:\n  - node: test_talker\n    name: talker\n    params: {{ rate_hz: 50.0 }}\n    remap: {{ chatter: /remapped }}\n    respawn: true\n    respawn_delay_s: 0.2\n  - node: test_listener\n    name: listener\n    namespace: /sink\n    params: {{ topic: /remapped, output: {} }}\n{listener_extra}",
        serde_json::to_string(&out.display().to_string()).unwrap()
    );
    let file = dir.join("g.launch.yaml");
    std::fs::write(&file, text).expect("write launch file");
    let child = tjy()
        .arg("launch")
        .arg(&file)
        .arg("--json")
        .env("ROS_DOMAIN_ID", domain.to_string())
        .env("TJY_SHM_DOMAIN", format!("tjy_launch_{tag}_{}", std::process::id()))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("tjy launch");
    Graph { dir, child }
}

#[derive(Default, Debug)]
struct Log {
    /// (talker pid, seq) per message, in arrival order.
    frames: Vec<(u32, u64)>,
    listener_pids: Vec<u32>,
    stopped: bool,
}

fn read_log(dir: &Path) -> Log {
    let mut log = Log::default();
    let text = std::fs::read_to_string(dir.join("out.jsonl")).unwrap_or_default();
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else { continue };
        if let Some(p) = v["listener_pid"].as_u64() {
            if !log.listener_pids.contains(&(p as u32)) {
                log.listener_pids.push(p as u32);
            }
        }
        if v["stopped"].as_bool() == Some(true) {
            log.stopped = true;
        }
        if let Some((pid, seq)) = v["frame"].as_str().and_then(|f| f.split_once('#')) {
            log.frames.push((pid.parse().unwrap_or(0), seq.parse().unwrap_or(0)));
        }
    }
    log
}

fn wait_for(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let end = Instant::now() + timeout;
    while !ok() {
        assert!(Instant::now() < end, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// SIGTERM the launcher; return (seconds until it exited, its JSON report, stderr).
fn terminate(mut g: Graph) -> (f64, serde_json::Value, String, PathBuf) {
    let t0 = Instant::now();
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(g.child.id() as i32, libc::SIGTERM) };
    let end = t0 + Duration::from_secs(10);
    let status = loop {
        if let Some(s) = g.child.try_wait().expect("wait") {
            break s;
        }
        if Instant::now() > end {
            let _ = g.child.kill();
            panic!("launcher still running 10 s after SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    let took = t0.elapsed().as_secs_f64();
    let out = g.child.wait_with_output().expect("output");
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(status.success(), "launcher failed: {status}\n{stderr}");
    let report: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("report: {e}\n{}", String::from_utf8_lossy(&out.stdout)));
    (took, report, stderr, g.dir)
}

fn runs_remaps_and_stops(tag: &str, transport: &str, composition: &str, domain: u32) {
    let g = launch(tag, transport, composition, domain);
    let dir = g.dir.clone();
    wait_for("messages through the remap", Duration::from_secs(20), || read_log(&dir).frames.len() >= 40);
    let (took, report, stderr, dir) = terminate(g);
    assert!(took < 2.0, "shutdown took {took:.2}s\n{stderr}");
    assert_eq!(report["ok"], true, "{report}");
    assert!(report["nodes"].as_array().is_some_and(|n| n.iter().all(|n| n["killed_at_shutdown"] == false)), "{report}");
    let log = read_log(&dir);
    assert!(log.stopped, "the listener drained and logged its stop");
    // Reliable: in order, no gaps, from one talker.
    let seqs: Vec<u64> = log.frames.iter().map(|f| f.1).collect();
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "gaps or reordering: {seqs:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn dds_processes_run_remap_and_stop() {
    runs_remaps_and_stops("dds", "dds", "processes", 61);
}

#[test]
fn iceoryx2_processes_run_remap_and_stop() {
    runs_remaps_and_stops("iox", "iceoryx2", "processes", 62);
}

#[test]
fn inproc_single_process_runs_remap_and_stop() {
    runs_remaps_and_stops("inproc", "inproc", "single_process", 63);
}

#[test]
fn dds_single_process_runs_remap_and_stop() {
    runs_remaps_and_stops("dds1", "dds", "single_process", 64);
}

fn respawn_after_sigkill(tag: &str, transport: &str, domain: u32) {
    let g = launch(tag, transport, "processes", domain);
    let dir = g.dir.clone();
    wait_for("first messages", Duration::from_secs(20), || read_log(&dir).frames.len() >= 20);
    let first = read_log(&dir).frames[0].0;
    // SAFETY: kill(2) on the talker process (its pid is in every frame it sent).
    assert_eq!(unsafe { libc::kill(first as i32, libc::SIGKILL) }, 0, "kill talker {first}");
    wait_for("messages from the respawned talker", Duration::from_secs(20), || {
        let l = read_log(&dir);
        l.frames.iter().filter(|f| f.0 != first).count() >= 20
    });
    let (took, report, stderr, dir) = terminate(g);
    assert!(took < 2.0, "shutdown took {took:.2}s\n{stderr}");
    let log = read_log(&dir);
    assert_eq!(log.listener_pids.len(), 1, "the listener carried on in one process: {:?}", log.listener_pids);
    let talkers: Vec<u32> = log.frames.iter().map(|f| f.0).fold(Vec::new(), |mut v, p| {
        if !v.contains(&p) {
            v.push(p);
        }
        v
    });
    assert_eq!(talkers.len(), 2, "one respawn: {talkers:?}");
    let nodes = report["nodes"].as_array().expect("nodes");
    let talker = nodes.iter().find(|n| n["name"] == "/talker").expect("talker report");
    assert_eq!(talker["starts"], 2, "{report}");
    let listener = nodes.iter().find(|n| n["name"] == "/sink/listener").expect("listener report");
    assert_eq!(listener["starts"], 1, "{report}");
    assert!(stderr.contains("respawning"), "{stderr}");
    // The new talker's stream is complete from its first message.
    let second: Vec<u64> = log.frames.iter().filter(|f| f.0 == talkers[1]).map(|f| f.1).collect();
    assert!(second.windows(2).all(|w| w[1] == w[0] + 1), "{second:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn iceoryx2_node_killed_is_respawned_while_the_graph_carries_on() {
    respawn_after_sigkill("iox_respawn", "iceoryx2", 65);
}

#[test]
fn dds_node_killed_is_respawned_while_the_graph_carries_on() {
    respawn_after_sigkill("dds_respawn", "dds", 66);
}

fn alive(pid: u32) -> bool {
    // A zombie still answers kill(0); read its state instead.
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| !s.rsplit(')').next().unwrap_or("").trim_start().starts_with('Z'))
        .unwrap_or(false)
}

#[test]
fn killing_the_launcher_takes_its_nodes_with_it() {
    let mut g = launch("orphans", "iceoryx2", "processes", 67);
    let dir = g.dir.clone();
    wait_for("messages", Duration::from_secs(20), || read_log(&dir).frames.len() >= 10);
    let log = read_log(&dir);
    let (talker, listener) = (log.frames[0].0, log.listener_pids[0]);
    g.child.kill().expect("SIGKILL launcher");
    let _ = g.child.wait();
    wait_for("nodes to exit after the launcher died", Duration::from_secs(5), || !alive(talker) && !alive(listener));
    std::fs::remove_dir_all(&dir).ok();
}

/// `Cpus_allowed_list` of every thread of `pid`.
fn thread_cpus(pid: u32) -> Vec<String> {
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).expect("tasks");
    tasks
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("status")).ok())
        .filter_map(|s| s.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:")).map(|v| v.trim().to_string()))
        .collect()
}

#[test]
fn a_process_node_runs_on_the_cpus_its_entry_names() {
    // The last CPU this test may use: pinned there, every thread of the listener's
    // process (any it starts inherits the affinity the launcher set) stays there.
    let mine = std::fs::read_to_string("/proc/self/status").unwrap();
    let allowed = mine.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:")).unwrap().trim().to_string();
    let last: usize = allowed.rsplit([',', '-']).next().unwrap().parse().unwrap();
    let g = launch_with("pinned", "iceoryx2", "processes", 68, &format!("    cpus: [{last}]\n"));
    let dir = g.dir.clone();
    wait_for("messages", Duration::from_secs(20), || read_log(&dir).frames.len() >= 10);
    let log = read_log(&dir);
    let (talker, listener) = (log.frames[0].0, log.listener_pids[0]);
    let pinned = thread_cpus(listener);
    assert!(!pinned.is_empty() && pinned.iter().all(|c| *c == last.to_string()), "listener threads: {pinned:?}");
    assert!(thread_cpus(talker).iter().all(|c| *c == allowed), "the talker is not pinned");
    let (_, report, stderr, dir) = terminate(g);
    assert_eq!(report["ok"], true, "{report}\n{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn invalid_launch_files_name_file_line_and_key() {
    let dir = tmpdir("invalid");
    let f = dir.join("bad.launch.yaml");
    std::fs::write(&f, "transport: dds\nnodes:\n  - node: test_talker\n    name: t\n    params:\n      rate: 3\n")
        .unwrap();
    let out = tjy().arg("launch").arg(&f).output().expect("tjy launch");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("{}:6: nodes[0].params.rate: unknown field `rate`", f.display())), "{err}");
    std::fs::write(&f, "transport: dds\nbag_play: { path: /no/such/bag }\nnodes: []\n").unwrap();
    let out = tjy().arg("launch").arg(&f).arg("--check").output().expect("tjy launch");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains(":2: bag_play.path: /no/such/bag does not exist"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn shipped_launch_files_are_valid_and_schemas_current() {
    let root = tjy_graph::testing::workspace_root();
    let out = tjy()
        .current_dir(&root)
        .args(["schema", "--check", "--out", "launch_configs/schema"])
        .output()
        .expect("schema");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mut n = 0;
    for e in std::fs::read_dir(root.join("launch_configs")).expect("launch_configs").flatten() {
        let p = e.path();
        if p.to_string_lossy().ends_with(".launch.yaml") {
            let out = tjy().current_dir(&root).arg("launch").arg(&p).arg("--check").output().expect("check");
            assert!(out.status.success(), "{}: {}", p.display(), String::from_utf8_lossy(&out.stderr));
            n += 1;
        }
    }
    assert!(n >= 1, "no launch files shipped");
}

/// `bag_play` in a launch file: the bag's messages reach the graph's listener, in order,
/// all of them, and the launch ends when playing is done and the graph is stopped.
#[test]
fn launch_plays_a_bag_into_the_graph() {
    use tjy_graph::bag::write::{BagOptions, BagWriter};
    use tjy_msgs::{CloudLayout, Header, PointCloud2, RosMessage};
    let dir = tmpdir("bag_play");
    let bag = dir.join("bag");
    let mut w = BagWriter::create(&bag, BagOptions::default()).expect("bag");
    let layout = CloudLayout::xyzi();
    let n = 30u64;
    for k in 0..n {
        let mut c: PointCloud2 =
            layout.zeroed_cloud(Header::new(1_000_000_000 + k as i64 * 20_000_000, format!("7#{k}")), 10);
        c.data.iter_mut().enumerate().for_each(|(i, b)| *b = (i as u64 + k) as u8);
        w.write("/recorded", &PointCloud2::DESCRIPTOR, 1_000_000_000 + k * 20_000_000, &c.to_cdr()).expect("write");
    }
    w.finish().expect("finish");
    let out = dir.join("out.jsonl");
    let text = format!(
        "transport: iceoryx2\nbag_play: {{ path: {}, rate: 1.0, remap: {{ /recorded: /played }} }}\nnodes:\n  - node: test_listener\n    name: listener\n    params: {{ topic: /played, output: {} }}\n",
        serde_json::to_string(&bag.display().to_string()).unwrap(),
        serde_json::to_string(&out.display().to_string()).unwrap()
    );
    let file = dir.join("play.launch.yaml");
    std::fs::write(&file, text).expect("launch file");
    let child = tjy()
        .arg("launch")
        .arg(&file)
        .arg("--json")
        .env("TJY_SHM_DOMAIN", format!("tjy_launch_play_{}", std::process::id()))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("launch");
    let g = Graph { dir: dir.clone(), child };
    wait_for("every played message", Duration::from_secs(30), || read_log(&dir).frames.len() as u64 >= n);
    let (_, report, stderr, dir) = terminate(g);
    let log = read_log(&dir);
    let seqs: Vec<u64> = log.frames.iter().map(|f| f.1).collect();
    assert_eq!(seqs, (0..n).collect::<Vec<_>>(), "{stderr}");
    let player = report["nodes"].as_array().and_then(|a| a.iter().find(|n| n["name"] == "bag_play").cloned());
    assert_eq!(player.map(|p| p["last_exit"].clone()), Some(serde_json::json!("ok")), "{report}");
    std::fs::remove_dir_all(&dir).ok();
}
