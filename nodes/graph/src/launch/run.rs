//! Running a launch: one supervised child process per node (respawn with backoff, output
//! prefixed with the node's name, children die with the launcher), or every node as a
//! thread of this process. Shutdown is ordered: the bag player first, then the nodes in
//! file order (producers before consumers, so consumers drain what was sent), the
//! recorder last; whatever has not stopped by `shutdown_timeout_s` is killed.

use super::nodes::NodeKind;
use super::stop::Stop;
use super::{Composition, Launch, ResolvedNode};
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// What happened to one node (or the bag player / recorder) of a launch.
#[derive(Debug, Clone, Serialize)]
pub struct NodeReport {
    pub name: String,
    pub kind: String,
    pub starts: u32,
    /// Last exit: "ok", "exit code N", "signal N", "error: ...", "killed after timeout".
    pub last_exit: String,
    pub killed_at_shutdown: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct LaunchReport {
    pub file: String,
    pub composition: String,
    pub nodes: Vec<NodeReport>,
    /// From the stop signal to the last node gone, in seconds (0 when nothing was stopped).
    pub shutdown_s: f64,
    /// Every node ended well (exit 0 or stopped in time).
    pub ok: bool,
}

const MAX_BACKOFF_S: f64 = 30.0;
/// A run this long resets the backoff.
const STABLE_S: f64 = 10.0;

struct Proc {
    report: NodeReport,
    cmd: Vec<String>,
    env: Vec<(String, String)>,
    respawn: bool,
    first_delay: f64,
    backoff: f64,
    child: Option<Child>,
    started: Instant,
    restart_at: Option<Instant>,
    done: bool,
    /// `on_exit: shutdown`: once `done`, the graph stops.
    shuts_down: bool,
    /// `cpus`: the affinity the child gets before it runs (made here, not after `fork`).
    cpus: Option<libc::cpu_set_t>,
}

fn describe(s: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (s.code(), s.signal()) {
        (Some(0), _) => "ok".into(),
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(sig)) => format!("signal {sig}"),
        _ => "unknown".into(),
    }
}

/// Copy a child's stream to ours, each line prefixed with `[name]`.
fn forward(name: &str, stream: impl std::io::Read + Send + 'static, to_stderr: bool) {
    let prefix = format!("[{name}] ");
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines() {
            let Ok(line) = line else { break };
            if to_stderr {
                eprintln!("{prefix}{line}");
            } else {
                println!("{prefix}{line}");
            }
        }
    });
}

impl Proc {
    fn spawn(&mut self) {
        let mut c = Command::new(&self.cmd[0]);
        c.args(&self.cmd[1..]).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
        c.envs(self.env.iter().map(|(k, v)| (k, v)));
        // SAFETY: only async-signal-safe calls between fork and exec: the child gets
        // SIGTERM when the launcher dies, so no node outlives its graph.
        // `sched_setaffinity` is one system call as well.
        let cpus = self.cpus;
        unsafe {
            c.pre_exec(move || {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                if let Some(set) = &cpus {
                    crate::affinity::apply_raw(set)?;
                }
                Ok(())
            });
        }
        self.report.starts += 1;
        self.started = Instant::now();
        match c.spawn() {
            Ok(mut ch) => {
                if let Some(o) = ch.stdout.take() {
                    forward(&self.report.name, o, false);
                }
                if let Some(e) = ch.stderr.take() {
                    forward(&self.report.name, e, true);
                }
                tracing::info!(node = %self.report.name, pid = ch.id(), "started");
                self.child = Some(ch);
            }
            Err(e) => {
                self.report.last_exit = format!("error: cannot start {}: {e}", self.cmd[0]);
                tracing::error!(node = %self.report.name, "{}", self.report.last_exit);
                self.after_exit();
            }
        }
    }

    fn after_exit(&mut self) {
        self.child = None;
        // A node that ends the graph when it is done is not restarted after a clean exit.
        if self.respawn && !(self.shuts_down && self.report.last_exit == "ok") {
            let ran = self.started.elapsed().as_secs_f64();
            self.backoff = if ran >= STABLE_S || self.backoff == 0.0 {
                self.first_delay
            } else {
                (self.backoff * 2.0).min(MAX_BACKOFF_S)
            };
            tracing::warn!(node = %self.report.name, exit = %self.report.last_exit, delay_s = self.backoff, "respawning");
            self.restart_at = Some(Instant::now() + Duration::from_secs_f64(self.backoff));
        } else {
            self.done = true;
        }
    }

    fn poll(&mut self) {
        if let Some(ch) = self.child.as_mut() {
            match ch.try_wait() {
                Ok(Some(status)) => {
                    self.report.last_exit = describe(status);
                    if status.success() {
                        tracing::info!(node = %self.report.name, "exited");
                    } else {
                        tracing::warn!(node = %self.report.name, exit = %self.report.last_exit, "exited");
                    }
                    self.after_exit();
                }
                Ok(None) => {}
                Err(e) => tracing::warn!(node = %self.report.name, "wait: {e}"),
            }
        }
        if self.restart_at.is_some_and(|t| Instant::now() >= t) {
            self.restart_at = None;
            self.spawn();
        }
    }

    fn signal(&self, sig: libc::c_int) {
        if let Some(ch) = &self.child {
            // SAFETY: plain kill(2) on our own child's pid.
            unsafe {
                libc::kill(ch.id() as libc::pid_t, sig);
            }
        }
    }
}

fn proc(name: &str, kind: &str, cmd: Vec<String>, respawn: bool, delay: f64) -> Proc {
    Proc {
        report: NodeReport {
            name: name.into(),
            kind: kind.into(),
            starts: 0,
            last_exit: String::new(),
            killed_at_shutdown: false,
        },
        cmd,
        env: Vec::new(),
        respawn,
        first_delay: delay,
        backoff: 0.0,
        child: None,
        started: Instant::now(),
        restart_at: None,
        done: false,
        shuts_down: false,
        cpus: None,
    }
}

fn s(x: impl ToString) -> String {
    x.to_string()
}

/// The bag player and recorder as `tjy bag` child processes.
fn bag_procs(launch: &Launch, exe: &Path) -> (Option<Proc>, Vec<Proc>) {
    let transport = s(launch.spec.transport_name());
    let exe = s(exe.display());
    let record = launch.spec.bag_record.as_ref().zip(launch.bag_record_dir.as_ref()).map(|(r, dir)| {
        let mut cmd = vec![exe.clone(), s("bag"), s("record"), s(dir.display())];
        cmd.extend(r.topics.iter().cloned());
        cmd.extend([s("--transport"), transport.clone(), s("--compression"), r.compression.clone()]);
        proc("bag_record", "bag_record", cmd, false, 0.0)
    });
    let play = launch
        .bag_plays()
        .iter()
        .zip(&launch.bag_play_paths)
        .enumerate()
        .map(|(i, (p, path))| {
            let mut cmd = vec![exe.clone(), s("bag"), s("play"), s(path.display()), s("--rate"), s(p.rate)];
            cmd.extend([s("--transport"), transport.clone()]);
            if p.looped {
                cmd.push(s("--loop"));
            }
            if p.start_offset_s > 0.0 {
                cmd.extend([s("--start-offset"), s(p.start_offset_s)]);
            }
            if p.clock {
                cmd.push(s("--clock"));
            }
            if lingers(launch, p) {
                cmd.push(s("--linger"));
            }
            if !p.topics.is_empty() {
                cmd.push(s("--topics"));
                cmd.extend(p.topics.iter().cloned());
            }
            for (from, to) in &p.remap {
                cmd.extend([s("--remap"), format!("{from}:={to}")]);
            }
            proc(&play_name(i), "bag_play", cmd, false, 0.0)
        })
        .collect();
    (record, play)
}

impl super::LaunchFile {
    fn transport_name(&self) -> &'static str {
        match self.transport {
            super::Transport::Dds => "dds",
            super::Transport::Iceoryx2 => "iceoryx2",
            super::Transport::Inproc => "inproc",
        }
    }
}

/// Stop the processes in order, each with a share of the remaining budget; kill the rest.
fn shutdown(procs: &mut [Proc], budget: Duration) -> f64 {
    let t0 = Instant::now();
    let deadline = t0 + budget;
    let n = procs.iter().filter(|p| p.child.is_some()).count().max(1);
    let share = budget / n as u32;
    for p in procs.iter_mut() {
        p.respawn = false;
        p.restart_at = None;
        if p.child.is_none() {
            continue;
        }
        p.signal(libc::SIGTERM);
        let until = (Instant::now() + share.max(Duration::from_millis(200))).min(deadline);
        while p.child.is_some() && Instant::now() < until {
            p.poll();
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    // Whoever is left had its SIGTERM: give it the rest of the budget, then kill.
    while procs.iter().any(|p| p.child.is_some()) && Instant::now() < deadline {
        procs.iter_mut().for_each(Proc::poll);
        std::thread::sleep(Duration::from_millis(5));
    }
    for p in procs.iter_mut().filter(|p| p.child.is_some()) {
        p.signal(libc::SIGKILL);
        if let Some(mut ch) = p.child.take() {
            let _ = ch.wait();
        }
        p.report.last_exit = "killed after timeout".into();
        p.report.killed_at_shutdown = true;
        tracing::error!(node = %p.report.name, "did not stop within {:.1}s: killed", budget.as_secs_f64());
    }
    t0.elapsed().as_secs_f64()
}

/// A fresh folder for this launch's ready files (see [`crate::ready`]).
fn ready_folder() -> Option<PathBuf> {
    static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("tjy_launch_ready_{}_{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    match std::fs::create_dir_all(&dir) {
        Ok(()) => Some(dir),
        Err(e) => {
            tracing::warn!(dir = %dir.display(), "cannot make the ready folder ({e}): players start without waiting");
            None
        }
    }
}

/// Wait until every node in `names` is ready or `gone` (ended), up to `timeout`; then
/// how many subscribers each topic has in the graph: the ready nodes' subscriptions
/// and the recorder's topics.
fn wait_for_graph(
    launch: &Launch,
    dir: &Path,
    names: &[String],
    mut gone: impl FnMut(&str) -> bool,
    timeout: Duration,
    stop: &Stop,
) -> BTreeMap<String, usize> {
    let t0 = Instant::now();
    let mut ready: BTreeMap<String, Vec<String>> = BTreeMap::new();
    loop {
        for n in names {
            if !ready.contains_key(n) {
                if let Some(topics) = crate::ready::read_ready(dir, n) {
                    ready.insert(n.clone(), topics);
                }
            }
        }
        let waiting: Vec<&String> = names.iter().filter(|n| !ready.contains_key(*n) && !gone(n)).collect();
        if stop.is_stopped() {
            break;
        }
        if waiting.is_empty() {
            tracing::info!(nodes = ready.len(), s = format!("{:.2}", t0.elapsed().as_secs_f64()), "graph ready");
            break;
        }
        if t0.elapsed() >= timeout {
            tracing::warn!(
                ?waiting,
                "not ready after {:.0} s (ready_timeout_s): starting the players anyway",
                timeout.as_secs_f64()
            );
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut expect: BTreeMap<String, usize> = BTreeMap::new();
    for t in ready.values().flatten() {
        *expect.entry(t.clone()).or_default() += 1;
    }
    if let (Some(r), Some(_)) = (&launch.spec.bag_record, &launch.bag_record_dir) {
        for t in &r.topics {
            let name = t.split_once(':').map_or(t.as_str(), |(n, _)| n);
            *expect.entry(name.to_string()).or_default() += 1;
        }
    }
    expect
}

/// What player `p` waits for: the graph's subscribers of each topic and those `p` names
/// on other machines; and for how long (not at all when there are none).
fn player_wait(launch: &Launch, p: &super::BagPlay, graph: &BTreeMap<String, usize>) -> (BTreeMap<String, usize>, f64) {
    let mut expect = graph.clone();
    for (t, n) in &p.expect {
        *expect.entry(t.clone()).or_default() += n;
    }
    let wait = if expect.is_empty() { 0.0 } else { p.wait_s.unwrap_or(launch.spec.ready_timeout_s) };
    (expect, wait)
}

/// `tjy bag play` arguments: wait for the subscribers of each topic.
fn expect_args(launch: &Launch, p: &super::BagPlay, graph: &BTreeMap<String, usize>) -> Vec<String> {
    let (expect, wait) = player_wait(launch, p, graph);
    let mut a = vec![s("--wait"), s(wait)];
    for (t, n) in expect {
        a.extend([s("--expect"), format!("{t}={n}")]);
    }
    a
}

fn run_processes(launch: &Launch, exe: &Path, stop: &Stop) -> LaunchReport {
    let file = std::fs::canonicalize(&launch.file).unwrap_or_else(|_| launch.file.clone());
    let (record, play) = bag_procs(launch, exe);
    // Start order: recorder, nodes, player. Stop order: player, nodes, recorder.
    let mut nodes: Vec<Proc> = launch
        .nodes
        .iter()
        .map(|n| {
            let cmd = vec![
                s(exe.display()),
                s("node"),
                s("run"),
                s("--from-launch"),
                s(file.display()),
                s("--entry"),
                n.fully_qualified_name(),
            ];
            let mut p = proc(&n.fully_qualified_name(), n.kind, cmd, n.entry.respawn, n.entry.respawn_delay_s);
            p.shuts_down = n.entry.on_exit == super::OnExit::Shutdown;
            // Checked when the launch file was loaded; no `cpus`: not pinned.
            p.cpus = (!n.entry.cpus.is_empty())
                .then(|| crate::affinity::CpuSet::new(n.entry.cpus.iter().copied()).and_then(|c| c.to_raw()).ok())
                .flatten();
            p
        })
        .collect();
    let ready_dir = if play.is_empty() { None } else { ready_folder() };
    let mut order: Vec<Proc> = Vec::new();
    if let Some(mut r) = record {
        r.spawn();
        order.push(r);
    }
    for n in nodes.iter_mut() {
        if let Some(d) = &ready_dir {
            n.env.push((s(crate::ready::READY_DIR_ENV), s(d.display())));
        }
        n.spawn();
    }
    if !play.is_empty() {
        // The players start once the graph is ready and wait for its subscribers.
        let timeout = Duration::from_secs_f64(launch.spec.ready_timeout_s);
        let expect = match &ready_dir {
            Some(d) => {
                let names: Vec<String> = nodes.iter().map(|n| n.report.name.clone()).collect();
                let gone = |name: &str| {
                    nodes.iter_mut().find(|n| n.report.name == name).is_some_and(|n| {
                        n.poll();
                        n.done || n.child.is_none()
                    })
                };
                wait_for_graph(launch, d, &names, gone, timeout, stop)
            }
            None => BTreeMap::new(),
        };
        for (i, (mut p, bp)) in play.into_iter().zip(launch.bag_plays()).enumerate() {
            p.cmd.extend(expect_args(launch, bp, &expect));
            p.spawn();
            order.insert(i, p);
        }
    }
    let recorder = if launch.spec.bag_record.is_some() { Some(order.pop()) } else { None }.flatten();
    let mut procs: Vec<Proc> = order.into_iter().chain(nodes).chain(recorder).collect();
    let mut shutdown_s = 0.0;
    loop {
        if let Some(p) = procs.iter().find(|p| p.shuts_down && p.done) {
            tracing::info!(node = %p.report.name, exit = %p.report.last_exit, "exited with on_exit: shutdown");
            stop.stop();
        }
        if stop.is_stopped() {
            tracing::info!("stopping the graph");
            shutdown_s = shutdown(&mut procs, Duration::from_secs_f64(launch.spec.shutdown_timeout_s));
            break;
        }
        procs.iter_mut().for_each(Proc::poll);
        if procs.iter().all(|p| p.done) {
            break;
        }
        let is_player = |p: &Proc| p.report.kind == "bag_play";
        if procs.iter().any(|p| !is_player(p)) && procs.iter().filter(|p| !is_player(p)).all(|p| p.done) {
            // Only (lingering) players are left: their subscribers are gone.
            shutdown_s = shutdown(&mut procs, Duration::from_secs_f64(launch.spec.shutdown_timeout_s));
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    if let Some(d) = ready_dir {
        let _ = std::fs::remove_dir_all(d);
    }
    report(launch, "processes", procs.into_iter().map(|p| p.report).collect(), shutdown_s)
}

fn report(launch: &Launch, composition: &str, nodes: Vec<NodeReport>, shutdown_s: f64) -> LaunchReport {
    let ok = nodes.iter().all(|n| n.last_exit == "ok" || (n.last_exit.starts_with("signal") && shutdown_s > 0.0));
    LaunchReport { file: launch.file.display().to_string(), composition: composition.into(), nodes, shutdown_s, ok }
}

/// Run one node in this thread until `stop` (respawning on error when asked).
pub fn run_single_node(kind: &NodeKind, r: &ResolvedNode, ctx: &crate::GraphContext, stop: &Stop) -> NodeReport {
    let name = r.fully_qualified_name();
    let mut rep = NodeReport {
        name: name.clone(),
        kind: kind.name.into(),
        starts: 0,
        last_exit: String::new(),
        killed_at_shutdown: false,
    };
    if !r.entry.cpus.is_empty() {
        // A thread of a composed graph (a process node was pinned before it ran).
        let set = crate::affinity::CpuSet::new(r.entry.cpus.iter().copied());
        match set.and_then(|c| c.apply().map(|()| c)) {
            Ok(c) => tracing::info!(node = %name, cpus = %c, "pinned"),
            Err(e) => tracing::warn!(node = %name, "{e}; running unpinned"),
        }
    }
    let mut backoff = 0.0f64;
    loop {
        rep.starts += 1;
        let started = Instant::now();
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| -> Result<(), super::RunError> {
            let node = r.build(ctx)?;
            let _g = node.span().clone().entered();
            (kind.run)(&node, stop)
        }));
        rep.last_exit = match result {
            Ok(Ok(())) => "ok".into(),
            Ok(Err(e)) => format!("error: {e}"),
            Err(_) => "error: panicked".into(),
        };
        if rep.last_exit != "ok" {
            tracing::error!(node = %name, "{}", rep.last_exit);
        }
        let finished = r.entry.on_exit == super::OnExit::Shutdown && rep.last_exit == "ok";
        if stop.is_stopped() || !r.entry.respawn || finished {
            return rep;
        }
        let ran = started.elapsed().as_secs_f64();
        backoff = if ran >= STABLE_S || backoff == 0.0 {
            r.entry.respawn_delay_s
        } else {
            (backoff * 2.0).min(MAX_BACKOFF_S)
        };
        tracing::warn!(node = %name, delay_s = backoff, "respawning");
        if stop.sleep(Duration::from_secs_f64(backoff)) {
            return rep;
        }
    }
}

/// A node running as a thread of this process.
struct Thread {
    name: String,
    own: Stop,
    handle: std::thread::JoinHandle<NodeReport>,
    shuts_down: bool,
}

fn spawn_thread(kind: NodeKind, r: &ResolvedNode, ctx: &crate::GraphContext) -> Option<Thread> {
    let own = Stop::new();
    let (r2, ctx, own2) = (r.clone(), ctx.clone(), own.clone());
    match std::thread::Builder::new().name(r.entry.name.clone()).spawn(move || run_single_node(&kind, &r2, &ctx, &own2))
    {
        Ok(handle) => Some(Thread {
            name: r.fully_qualified_name(),
            own,
            handle,
            shuts_down: r.entry.on_exit == super::OnExit::Shutdown,
        }),
        Err(e) => {
            tracing::error!(node = %r.fully_qualified_name(), "cannot start a thread for a node: {e}");
            None
        }
    }
}

/// Stop `threads` in order, waiting for each until `deadline`.
fn stop_threads(threads: &[Thread], deadline: Instant) {
    for t in threads {
        t.own.stop();
        while !t.handle.is_finished() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

fn join_threads(threads: Vec<Thread>, kind: &str) -> Vec<NodeReport> {
    threads
        .into_iter()
        .map(|t| {
            if t.handle.is_finished() {
                t.handle.join().unwrap_or_else(|_| NodeReport {
                    name: t.name.clone(),
                    kind: kind.into(),
                    starts: 1,
                    last_exit: "error: panicked".into(),
                    killed_at_shutdown: false,
                })
            } else {
                NodeReport {
                    name: t.name,
                    kind: kind.into(),
                    starts: 1,
                    last_exit: "killed after timeout".into(),
                    killed_at_shutdown: true,
                }
            }
        })
        .collect()
}

/// A synthetic node entry of kind `kind` (the bag player / recorder as a thread).
fn bag_node(kind: &'static str, name: &str, params: serde_json::Value) -> ResolvedNode {
    let mapping = serde_yaml::to_value(&params).ok().and_then(|v| v.as_mapping().cloned()).unwrap_or_default();
    ResolvedNode {
        entry: super::NodeEntry {
            node: kind.into(),
            name: name.into(),
            namespace: "/".into(),
            params: Default::default(),
            params_file: None,
            remap: Default::default(),
            respawn: false,
            respawn_delay_s: 0.5,
            on_exit: super::OnExit::Continue,
            cpus: Vec::new(),
        },
        kind,
        params: crate::params::Params::from_mapping(mapping),
    }
}

/// The bag recorder as a thread, when `kinds` has the `bag_recorder` node kind (the
/// `tjy` binary registers it and `bag_player`).
fn record_thread(launch: &Launch, kinds: &[NodeKind]) -> Option<(NodeKind, ResolvedNode)> {
    let recorder = kinds.iter().find(|k| k.name == "bag_recorder").copied()?;
    launch.spec.bag_record.as_ref().zip(launch.bag_record_dir.as_ref()).map(|(r, dir)| {
        let params = serde_json::json!({"dir": dir, "topics": r.topics, "compression": r.compression});
        (recorder, bag_node("bag_recorder", "bag_record", params))
    })
}

/// The bag players as threads (`bag_player` kind), waiting for `expect` subscribers.
fn play_threads(launch: &Launch, player: NodeKind, expect: &BTreeMap<String, usize>) -> Vec<(NodeKind, ResolvedNode)> {
    launch
        .bag_plays()
        .iter()
        .zip(&launch.bag_play_paths)
        .enumerate()
        .map(|(i, (p, path))| {
            let (expect, wait) = player_wait(launch, p, expect);
            let play = super::BagPlay {
                path: path.display().to_string(),
                expect,
                wait_s: Some(wait),
                linger: lingers(launch, p),
                ..p.clone()
            };
            let params = serde_json::to_value(&play).unwrap_or_default();
            (player, bag_node("bag_player", &play_name(i), params))
        })
        .collect()
}

/// Whether player `p` stays after its last message: lingering needs someone to end it,
/// the other nodes or the recorder's stop.
fn lingers(launch: &Launch, p: &super::BagPlay) -> bool {
    p.linger && (!launch.nodes.is_empty() || launch.spec.bag_record.is_some())
}

/// The node name of the `i`-th bag player.
fn play_name(i: usize) -> String {
    if i == 0 {
        s("bag_play")
    } else {
        format!("bag_play_{}", i + 1)
    }
}

fn run_threads(launch: &Launch, kinds: &[NodeKind], exe: &Path, stop: &Stop) -> LaunchReport {
    let has_play = !launch.bag_plays().is_empty();
    let ready_dir = if has_play { ready_folder() } else { None };
    let mut b = launch.context_builder();
    if ready_dir.is_some() {
        b = b.ready_dir(ready_dir.clone());
    }
    let ctx = b.build();
    // The bag player and recorder: threads when the binary provides them as node kinds
    // (so they reach inproc topics), else processes.
    let player_kind = kinds.iter().find(|k| k.name == "bag_player").copied();
    let (mut record, mut play) = (None, Vec::new());
    let mut record_t = Vec::new();
    match (player_kind, record_thread(launch, kinds)) {
        (Some(_), r) if r.is_some() || launch.spec.bag_record.is_none() => {
            if let Some((k, r)) = r {
                record_t.extend(spawn_thread(k, &r, &ctx));
            }
        }
        _ => {
            (record, play) = bag_procs(launch, exe);
            if let Some(r) = record.as_mut() {
                r.spawn();
            }
        }
    }
    let mut threads = Vec::new();
    for r in &launch.nodes {
        let Some(kind) = kinds.iter().find(|k| k.name == r.kind).copied() else { continue };
        threads.extend(spawn_thread(kind, r, &ctx));
    }
    let players: Vec<Thread> = if has_play {
        let timeout = Duration::from_secs_f64(launch.spec.ready_timeout_s);
        let expect = match &ready_dir {
            Some(d) => {
                let names: Vec<String> = threads.iter().map(|t| t.name.clone()).collect();
                let gone = |name: &str| threads.iter().find(|t| t.name == name).is_none_or(|t| t.handle.is_finished());
                wait_for_graph(launch, d, &names, gone, timeout, stop)
            }
            None => BTreeMap::new(),
        };
        if play.is_empty() {
            match player_kind {
                Some(k) => {
                    play_threads(launch, k, &expect).iter().filter_map(|(k, r)| spawn_thread(*k, r, &ctx)).collect()
                }
                None => Vec::new(),
            }
        } else {
            for (p, bp) in play.iter_mut().zip(launch.bag_plays()) {
                p.cmd.extend(expect_args(launch, bp, &expect));
                p.spawn();
            }
            Vec::new()
        }
    } else {
        Vec::new()
    };
    let mut shutdown_s = 0.0;
    loop {
        for p in record.iter_mut().chain(play.iter_mut()) {
            p.poll();
        }
        if let Some(t) = threads.iter().find(|t| t.shuts_down && t.handle.is_finished()) {
            tracing::info!(node = %t.name, "exited with on_exit: shutdown");
            stop.stop();
        }
        if stop.is_stopped() {
            let t0 = Instant::now();
            let budget = Duration::from_secs_f64(launch.spec.shutdown_timeout_s);
            let deadline = t0 + budget;
            if !play.is_empty() {
                shutdown(&mut play, budget / 4);
            }
            stop_threads(&players, t0 + budget / 4);
            stop_threads(&threads, deadline);
            let rest = deadline.saturating_duration_since(Instant::now()).max(budget / 4);
            if let Some(r) = record.as_mut() {
                shutdown(std::slice::from_mut(r), rest);
            }
            stop_threads(&record_t, Instant::now() + rest);
            shutdown_s = t0.elapsed().as_secs_f64();
            break;
        }
        if threads.iter().chain(&players).all(|t| t.handle.is_finished()) && play.iter().all(|p| p.done) {
            break;
        }
        if !threads.is_empty() && threads.iter().all(|t| t.handle.is_finished()) {
            // Only (lingering) players are left: their subscribers are gone.
            let budget = Duration::from_secs_f64(launch.spec.shutdown_timeout_s);
            shutdown(&mut play, budget / 2);
            stop_threads(&players, Instant::now() + budget / 2);
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    if !stop.is_stopped() {
        // Every node ended by itself: the recorder goes last.
        let budget = Duration::from_secs_f64(launch.spec.shutdown_timeout_s);
        if let Some(r) = record.as_mut() {
            shutdown(std::slice::from_mut(r), budget);
        }
        stop_threads(&record_t, Instant::now() + budget);
    }
    let mut reports: Vec<NodeReport> = play.into_iter().map(|p| p.report).collect();
    reports.extend(join_threads(players, "bag_player"));
    reports.extend(join_threads(threads, "?"));
    reports.extend(record.map(|r| r.report));
    reports.extend(join_threads(record_t, "bag_recorder"));
    if let Some(d) = ready_dir {
        let _ = std::fs::remove_dir_all(d);
    }
    report(launch, "single_process", reports, shutdown_s)
}

/// Run a validated launch until every node has ended, or `stop` (then shut down in
/// order). `exe` is the `tjy` binary, used for node processes and the bag player.
pub fn run(launch: &Launch, kinds: &[NodeKind], exe: &Path, stop: &Stop) -> LaunchReport {
    // System-wide, so the launcher's request covers every node process.
    let _latency = crate::latency::request_or_warn(launch.spec.cpu_dma_latency_us, "tjy launch");
    match launch.spec.composition {
        Composition::Processes => run_processes(launch, exe, stop),
        Composition::SingleProcess => run_threads(launch, kinds, exe, stop),
    }
}
