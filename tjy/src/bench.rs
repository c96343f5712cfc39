//! `tjy bench`: transport latency/throughput between two processes, CDR codec speed.

use crate::parse_backend;
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use serde_json::json;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tjy_graph::affinity::CpuSet;
use tjy_graph::clock::wall_ns;
use tjy_graph::{payload_copies, Backend, GraphContext, Qos};
use tjy_msgs::{CloudLayout, Header, PointCloud2, RosMessage};

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Publisher and subscriber in two processes (threads for inproc): latency
    /// percentiles, delivery, throughput and payload copies for PointCloud2 streams.
    Transport(TransportArgs),
    /// The subscriber half of `tjy bench transport` (started by it).
    #[command(hide = true)]
    TransportSub(SubArgs),
    /// CDR encode + decode speed of a PointCloud2 (x y z intensity float32).
    Cdr(CdrArgs),
    /// Bag write and read throughput: a bag of PointCloud2 written through BagWriter,
    /// then streamed back into PointCloud2 views.
    Bag(BagBenchArgs),
    /// `tjy bag play` timing: a synthetic bag played at rate 1.0 to a subscriber in
    /// another process; send and receive error against the schedule.
    Play(PlayBenchArgs),
    /// lidar_ingest throughput on a drive bag: the whole core (filter, backward pass,
    /// georeferencing, tiles) and georeferencing alone, points per second.
    Ingest(crate::bench_ingest::IngestBenchArgs),
    /// The subscriber half of `tjy bench play` (started by it).
    #[command(hide = true)]
    PlaySub(PlaySubArgs),
}

#[derive(Args, Debug)]
pub struct TransportArgs {
    #[arg(long, value_parser = parse_backend)]
    pub backend: Backend,
    #[arg(long, default_value_t = 100_000)]
    pub points: usize,
    #[arg(long, default_value_t = 10.0)]
    pub rate: f64,
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Print the result as JSON (always on; kept for symmetry with other commands).
    #[arg(long)]
    pub json: bool,
    /// History depth of the reliable QoS used.
    #[arg(long, default_value_t = 8)]
    pub depth: usize,
    /// DDS: discover and send on every interface (the ROS 2 default) instead of
    /// loopback only. Both processes of this benchmark are on this host, so by default
    /// it runs as a single-host graph does with `ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`.
    #[arg(long)]
    pub dds_all_interfaces: bool,
    /// Hold a PM QoS request for this CPU wake-up latency (µs, `/dev/cpu_dma_latency`)
    /// while measuring, as `cyclictest` does by default, so the figure is the
    /// transport's and not the idle CPUs' (see `tjy_graph::latency`). Launch files ask for
    /// the same with `cpu_dma_latency_us`.
    #[arg(long, default_value_t = 0)]
    pub cpu_dma_latency_us: u32,
    /// Measure without the PM QoS request: idle CPUs sleep as the system has them.
    #[arg(long)]
    pub no_cpu_dma_latency: bool,
    /// Publish a cloud the producer holds (`publish_shared`, as nodes publish what they
    /// computed) instead of writing the points into the transport's buffer in place
    /// (`publish_cloud_with`): over iceoryx2 that is one copy into shared memory.
    #[arg(long)]
    pub owned: bool,
    /// Pin the publisher to these CPUs (`taskset -c` syntax: `1`, `0-1`); the subscriber
    /// too unless `--sub-cpus` is given. On the publisher's CPU a subscriber is woken by
    /// a context switch instead of by waking another CPU (`tjy_graph::affinity`).
    #[arg(long)]
    pub cpus: Option<String>,
    /// Pin the subscriber to these CPUs.
    #[arg(long)]
    pub sub_cpus: Option<String>,
}

#[derive(Args, Debug)]
pub struct SubArgs {
    #[arg(long, value_parser = parse_backend)]
    pub backend: Backend,
    #[arg(long)]
    pub topic: String,
    #[arg(long)]
    pub expect: u64,
    #[arg(long)]
    pub timeout: f64,
    #[arg(long, default_value_t = 8)]
    pub depth: usize,
    #[arg(long)]
    pub dds_all_interfaces: bool,
    #[arg(long)]
    pub cpus: Option<String>,
}

#[derive(Args, Debug)]
pub struct CdrArgs {
    #[arg(long, default_value_t = 1_000_000)]
    pub points: usize,
    #[arg(long, default_value_t = 20)]
    pub iterations: usize,
    #[arg(long)]
    pub json: bool,
}

pub fn run(c: BenchCommand) -> Result<()> {
    match c {
        BenchCommand::Transport(a) => transport(a),
        BenchCommand::TransportSub(a) => {
            if let Some(c) = &a.cpus {
                CpuSet::parse(c)?.apply()?;
            }
            let r = subscribe(
                &bench_context(a.backend, None, a.dds_all_interfaces),
                &a.topic,
                a.expect,
                a.timeout,
                a.depth,
                true,
            )?;
            println!("{r}");
            Ok(())
        }
        BenchCommand::Cdr(a) => cdr(a),
        BenchCommand::Bag(a) => bag_bench(a),
        BenchCommand::Ingest(a) => crate::bench_ingest::run(a),
        BenchCommand::Play(a) => play_bench(a),
        BenchCommand::PlaySub(a) => play_sub(a),
    }
}

fn bench_context(backend: Backend, shm_domain: Option<&str>, dds_all_interfaces: bool) -> GraphContext {
    let mut b = GraphContext::builder().backend(backend);
    if let Some(d) = shm_domain {
        b = b.shm_domain(d);
    }
    let mut dds = b.dds_config().clone();
    dds.localhost_only |= !dds_all_interfaces;
    b.dds(dds).build()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

/// Receive up to `expect` clouds; report latencies (send to receive) and copies.
fn subscribe(
    ctx: &GraphContext,
    topic: &str,
    expect: u64,
    timeout: f64,
    depth: usize,
    announce: bool,
) -> Result<serde_json::Value> {
    let node = ctx.node("tjy_bench_sub").build()?;
    let mut sub = node.subscriber::<PointCloud2>(topic, Qos::reliable(depth))?;
    if announce {
        println!("READY");
    }
    let deadline = Instant::now() + Duration::from_secs_f64(timeout);
    let mut lat_us = Vec::new();
    let (mut first_ns, mut last_ns, mut checksum) = (0i64, 0i64, 0u64);
    let copies_before = payload_copies().1;
    while (lat_us.len() as u64) < expect {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break;
        }
        // After the first message, give up when the stream has stopped for 5 s.
        let wait = if lat_us.is_empty() { left } else { left.min(Duration::from_secs(5)) };
        let Some(s) = sub.recv_timeout(wait)? else {
            if lat_us.is_empty() {
                continue;
            }
            break;
        };
        let now = s.info.received_ns;
        let v = s.view();
        // Touch the payload where it lies, so a lazy mapping cannot hide a cost.
        checksum = checksum.wrapping_add(
            u64::from(v.data.first().copied().unwrap_or(0)) + u64::from(v.data.last().copied().unwrap_or(0)),
        );
        let sent = if s.info.sent_ns > 0 { s.info.sent_ns } else { v.header().stamp.as_nanos() };
        lat_us.push((now - sent) as f64 / 1e3);
        if first_ns == 0 {
            first_ns = now;
        }
        last_ns = now;
    }
    let stats = sub.stats();
    Ok(json!({"delivered": lat_us.len(), "lat_us": lat_us, "first_ns": first_ns, "last_ns": last_ns,
        "copied_bytes": payload_copies().1 - copies_before, "malformed": stats.malformed, "checksum": checksum}))
}

fn transport(a: TransportArgs) -> Result<()> {
    let pid = std::process::id();
    let domain = format!("bench{pid}");
    let topic = format!("/tjy_bench/cloud_{pid}");
    let count = (a.rate * a.seconds).round().max(1.0) as u64;
    let ctx = bench_context(a.backend, Some(&domain), a.dds_all_interfaces);
    let timeout = a.seconds + 60.0;
    let latency =
        tjy_graph::latency::request_or_warn((!a.no_cpu_dma_latency).then_some(a.cpu_dma_latency_us), "tjy bench");
    let pub_cpus = a.cpus.as_deref().map(CpuSet::parse).transpose()?;
    let sub_cpus = a.sub_cpus.as_deref().map(CpuSet::parse).transpose()?.or_else(|| pub_cpus.clone());
    for set in pub_cpus.iter().chain(&sub_cpus) {
        set.check_available()?;
    }

    // The subscriber: another process, except in-process (which is the point of inproc).
    let mut child = None;
    let mut inproc_sub = None;
    if a.backend == Backend::Inproc {
        let (c, t, d, cpus) = (ctx.clone(), topic.clone(), a.depth, sub_cpus.clone());
        let (tx, rx) = std::sync::mpsc::channel();
        inproc_sub = Some(std::thread::spawn(move || {
            cpus.map(|s| s.apply()).transpose().map_err(|e| e.to_string())?;
            subscribe_ready(&c, &t, count, timeout, d, tx).map_err(|e| e.to_string())
        }));
        rx.recv().context("in-process subscriber did not start")?;
    } else {
        let mut c = Command::new(std::env::current_exe()?)
            .args(["bench", "transport-sub", "--backend", &a.backend.to_string(), "--topic", &topic])
            .args(["--expect", &count.to_string(), "--timeout", &timeout.to_string(), "--depth", &a.depth.to_string()])
            .args(if a.dds_all_interfaces { &["--dds-all-interfaces"][..] } else { &[][..] })
            .args(sub_cpus.iter().flat_map(|s| ["--cpus".to_string(), s.to_string()]))
            .env("TJY_SHM_DOMAIN", &domain)
            .stdout(Stdio::piped())
            .spawn()
            .context("starting the subscriber process")?;
        let out = c.stdout.take().context("subscriber stdout")?;
        let mut lines = BufReader::new(out).lines();
        match lines.next() {
            Some(Ok(l)) if l == "READY" => {}
            other => bail!("subscriber did not start: {other:?}"),
        }
        child = Some((c, lines));
    }

    if let Some(set) = &pub_cpus {
        set.apply()?;
    }
    let node = ctx.node("tjy_bench_pub").build()?;
    let publisher = node.publisher::<PointCloud2>(&topic, Qos::reliable(a.depth))?;
    if !publisher.wait_for_subscribers(1, Duration::from_secs(20)) {
        bail!("the subscriber never matched");
    }
    std::thread::sleep(Duration::from_millis(200));
    let layout = CloudLayout::xyzi();
    let bytes = layout.point_step as usize * a.points;
    let copies_before = payload_copies().1;
    let period = Duration::from_secs_f64(1.0 / a.rate);
    let mut owned = a.owned.then(|| {
        let mut c = layout.zeroed_cloud(Header::new(0, "map"), a.points);
        crate::topic::fill_test_points(&mut c.data, 1);
        std::sync::Arc::new(c)
    });
    let start = Instant::now();
    let start_ns = wall_ns();
    let mut sent = 0u64;
    let mut publish_us = Vec::with_capacity(count as usize);
    for i in 0..count {
        let due = start + period.mul_f64(i as f64);
        if let Some(w) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
        }
        if let Some(cloud) = owned.as_mut() {
            // Unshared again once the last message is out (in-process: a copy while a
            // subscriber still holds it, the producer's, outside the timed call).
            let c = std::sync::Arc::make_mut(cloud);
            c.header.stamp = Header::new(wall_ns(), "map").stamp;
            c.data[..8].copy_from_slice(&i.to_le_bytes());
            let t = Instant::now();
            publisher.publish_shared(cloud.clone())?;
            publish_us.push(t.elapsed().as_secs_f64() * 1e6);
            sent += 1;
            continue;
        }
        let mut meta = layout.zeroed_cloud(Header::new(wall_ns(), "map"), 0);
        meta.width = a.points as u32;
        meta.row_step = bytes as u32;
        // Only the first point is written: the benchmark measures the transport, not a
        // producer (the rest of the loan is zeroed memory).
        let t = Instant::now();
        publisher.publish_cloud_with(&meta, |buf| {
            if buf.len() >= 16 {
                buf[..8].copy_from_slice(&i.to_le_bytes());
            }
        })?;
        publish_us.push(t.elapsed().as_secs_f64() * 1e6);
        sent += 1;
    }
    let pub_copied = payload_copies().1 - copies_before;

    let sub: serde_json::Value = if let Some(h) = inproc_sub {
        h.join().map_err(|_| anyhow::anyhow!("subscriber thread panicked"))?.map_err(anyhow::Error::msg)?
    } else if let Some((mut c, mut lines)) = child {
        let line = lines.next().context("subscriber printed no result")??;
        c.wait()?;
        serde_json::from_str(&line).context("subscriber result")?
    } else {
        bail!("no subscriber");
    };
    tjy_graph::transport::shm::remove_domain_files(&domain);

    let mut lat: Vec<f64> =
        sub["lat_us"].as_array().map(|v| v.iter().filter_map(|x| x.as_f64()).collect()).unwrap_or_default();
    lat.sort_by(f64::total_cmp);
    let delivered = lat.len() as u64;
    let last_ns = sub["last_ns"].as_i64().unwrap_or(start_ns);
    let span_s = ((last_ns - start_ns) as f64 / 1e9).max(1e-9);
    let sub_copied = sub["copied_bytes"].as_u64().unwrap_or(0);
    // In-process the counter is shared by both halves, so it already holds the total.
    let copied = if a.backend == Backend::Inproc { pub_copied.max(sub_copied) } else { pub_copied + sub_copied };
    // Whole-payload copies over the run: bytes of message payload that some transport
    // code copied (serialisation, chunking, reassembly, deserialisation, copies into or
    // out of shared memory), in units of one message.
    let copies = copied as f64 / bytes.max(1) as f64;
    publish_us.sort_by(f64::total_cmp);
    let publish_p50 = percentile(&publish_us, 0.5);
    let out = json!({
        "backend": a.backend.to_string(),
        "owned": a.owned,
        "dds_interfaces": if a.backend != Backend::Dds { "n/a" } else if a.dds_all_interfaces { "all" } else { "loopback" }, "points": a.points, "bytes": bytes, "rate_hz": a.rate,
        "sent": sent, "delivered": delivered,
        "p50_us": percentile(&lat, 0.5), "p99_us": percentile(&lat, 0.99), "max_us": lat.last().copied().unwrap_or(f64::NAN),
        "throughput_mb_s": delivered as f64 * bytes as f64 / span_s / 1e6,
        "payload_copies": copies, "payload_copies_per_message": copies / sent.max(1) as f64,
        "malformed": sub["malformed"],
        "publish_call_p50_us": publish_p50,
        "cpu_dma_latency_us": latency.as_ref().map(|r| r.max_us()),
        "cpuidle_driver": tjy_graph::latency::cpuidle_driver(),
        "cpus": pub_cpus.map(|c| c.to_string()), "sub_cpus": sub_cpus.map(|c| c.to_string()),
        // iceoryx2: how the subscriber was woken for each send (eventfd, or iceoryx2's event).
        "wakeups": publisher.shm_wake_counts().map(|(e, i)| json!({"eventfd": e, "iceoryx2": i})),
    });
    println!("{out}");
    Ok(())
}

fn subscribe_ready(
    ctx: &GraphContext,
    topic: &str,
    expect: u64,
    timeout: f64,
    depth: usize,
    ready: std::sync::mpsc::Sender<()>,
) -> Result<serde_json::Value> {
    // Same loop as the subscriber process, minus stdout: announce through the channel.
    ready.send(()).ok();
    subscribe(ctx, topic, expect, timeout, depth, false)
}

fn cdr(a: CdrArgs) -> Result<()> {
    tjy_graph::alloc::tune_for_large_messages();
    let mut cloud = CloudLayout::xyzi().zeroed_cloud(Header::new(1, "map"), a.points);
    crate::topic::fill_test_points(&mut cloud.data, 1);
    let bytes = cloud.data.len();
    let mut enc = Vec::new();
    let mut dec = Vec::new();
    for _ in 0..a.iterations {
        let t = Instant::now();
        let buf = cloud.to_cdr();
        enc.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let back = PointCloud2::from_cdr(&buf)?;
        dec.push(t.elapsed().as_secs_f64());
        if back.data.len() != bytes {
            bail!("round trip lost data");
        }
    }
    enc.sort_by(f64::total_cmp);
    dec.sort_by(f64::total_cmp);
    let (e, d) = (percentile(&enc, 0.5), percentile(&dec, 0.5));
    println!(
        "{}",
        json!({"points": a.points, "bytes": bytes, "iterations": a.iterations,
        "encode_ms": e * 1e3, "decode_ms": d * 1e3,
        "encode_gb_s": bytes as f64 / e / 1e9, "decode_gb_s": bytes as f64 / d / 1e9,
        "encode_plus_decode_gb_s": bytes as f64 / (e + d) / 1e9})
    );
    Ok(())
}

// ---- bags -------------------------------------------------------------------------------

#[derive(Args, Debug)]
pub struct BagBenchArgs {
    /// Message bytes to write (10^9 bytes per GB).
    #[arg(long, default_value_t = 1.0)]
    pub gb: f64,
    /// Points per cloud (x y z intensity float32: 16 bytes each).
    #[arg(long, default_value_t = 1_000_000)]
    pub points: usize,
    #[arg(long, default_value = "none")]
    pub compression: tjy_graph::bag::BagCompression,
    /// Where the bag folder goes (default: the system temp dir, /tmp).
    #[arg(long)]
    pub dir: Option<std::path::PathBuf>,
    /// Print the result as JSON (always on; kept for symmetry with other commands).
    #[arg(long)]
    pub json: bool,
    /// Keep the bag (its path is in the result) instead of deleting it.
    #[arg(long)]
    pub keep: bool,
    /// Also read it once more after evicting its pages from the page cache
    /// (posix_fadvise DONTNEED after fsync): a cold-cache read from the disk.
    #[arg(long)]
    pub cold: bool,
}

/// One read pass: stream every message, view it as a PointCloud2 (layout validated) and
/// sum the x of every point. Returns (messages, message bytes, bytes read in place from
/// the map, sum of x).
fn read_clouds(dir: &std::path::Path) -> Result<(u64, u64, u64, f64)> {
    let bag = tjy_graph::bag::BagReader::open(dir)?;
    let mut stream = bag.messages();
    let (mut n, mut bytes, mut in_place, mut sum) = (0u64, 0u64, 0u64, 0.0f64);
    for m in stream.by_ref() {
        let (meta, points) = tjy_graph::bag::cloud_parts(&m.data)?;
        let view = tjy_msgs::PointCloud2View::new(&meta, points)?;
        sum += sum_x(&view)?;
        n += 1;
        bytes += m.data.len() as u64;
        if m.data.is_in_file() {
            in_place += m.data.len() as u64;
        }
    }
    let d = stream.damage();
    if !d.is_empty() {
        bail!("bag damaged: {}", d.regions.join("; "));
    }
    Ok((n, bytes, in_place, sum))
}

/// Sum of `x` over every point of a validated view, row by row. (The view's
/// `iter::<f32>("x")` gives the same sum, at about a third of the speed on this VM: it
/// computes each point's offset with a 64-bit division.)
fn sum_x(v: &tjy_msgs::PointCloud2View<'_>) -> Result<f64> {
    let f = v.field("x").context("cloud has no x")?;
    if f.datatype != tjy_msgs::PointField::FLOAT32 {
        bail!("x is not float32");
    }
    let (off, step) = (f.offset as usize, v.meta.point_step as usize);
    let (width, row_step) = (v.meta.width as usize, v.meta.row_step as usize);
    let mut sum = 0.0f64;
    for row in v.data.chunks(row_step.max(1)).take(v.meta.height as usize) {
        let row = row.get(..width * step).context("row shorter than width * point_step")?;
        // Four partial sums in f64: exact enough to compare with other readers, and
        // not one long dependency chain.
        let mut acc = [0.0f64; 4];
        let mut quads = row.chunks_exact(step * 4);
        for q in quads.by_ref() {
            for (k, a) in acc.iter_mut().enumerate() {
                let b = q.get(k * step + off..k * step + off + 4).context("x outside the point")?;
                *a += f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
            }
        }
        for p in quads.remainder().chunks_exact(step) {
            let b = p.get(off..off + 4).context("x outside the point")?;
            acc[0] += f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
        }
        sum += acc.iter().sum::<f64>();
    }
    Ok(sum)
}

/// CPU seconds of this process so far (user, system), all threads.
fn cpu_times() -> (f64, f64) {
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: getrusage fills the one struct it is given.
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 / 1e6;
    (t(u.ru_utime), t(u.ru_stime))
}

/// Removes a benchmark's bag folder when dropped (on success and on every error path).
struct RemoveOnDrop(Option<std::path::PathBuf>);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        if let Some(d) = &self.0 {
            std::fs::remove_dir_all(d).ok();
        }
    }
}

fn bag_files_of(dir: &std::path::Path) -> Result<Vec<std::path::PathBuf>> {
    Ok(tjy_graph::bag::read::bag_files(dir)?)
}

fn bag_bench(a: BagBenchArgs) -> Result<()> {
    use std::os::fd::AsRawFd;
    use tjy_graph::bag::{BagOptions, BagWriter};
    tjy_graph::alloc::tune_for_large_messages();
    if !(a.gb > 0.0) || a.points == 0 {
        bail!("--gb and --points must be positive");
    }
    let base = a.dir.clone().unwrap_or_else(std::env::temp_dir);
    let dir = base.join(format!("tjy_bench_bag_{}_{:?}", std::process::id(), a.compression).to_lowercase());
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    // A few distinct clouds, encoded once: the benchmark measures the bag, not the
    // producer (CDR encoding is `tjy bench cdr`). Each message gets its own stamp.
    let layout = CloudLayout::xyzi();
    let mut clouds: Vec<Vec<u8>> = (0..4u64)
        .map(|v| {
            let mut c = layout.zeroed_cloud(Header::new(0, "lidar"), a.points);
            crate::topic::fill_test_points(&mut c.data, v);
            c.to_cdr()
        })
        .collect();
    let msg_bytes = clouds[0].len();
    let count = ((a.gb * 1e9) / msg_bytes as f64).ceil().max(1.0) as u64;
    let opts = BagOptions { compression: a.compression, ..BagOptions::default() };
    // What a plain writer gets: the same bytes written to a new file with write()
    // calls through the page cache, just before the bag (which bypasses it, O_DIRECT).
    std::fs::create_dir_all(&base)?;
    let raw_path = base.join(format!("tjy_bench_raw_{}.bin", std::process::id()));
    let t = Instant::now();
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&raw_path)?;
        for i in 0..count {
            f.write_all(&clouds[(i % 4) as usize])?;
        }
    }
    let raw_write_s = t.elapsed().as_secs_f64();
    let cpu0 = cpu_times();
    let t0 = Instant::now();
    let mut w = BagWriter::create(&dir, opts)?;
    // Gigabytes under /tmp must not outlive a failed run.
    let _cleanup = RemoveOnDrop((!a.keep).then(|| dir.clone()));
    let start_ns = 1_700_000_000_000_000_000u64;
    for i in 0..count {
        let t = start_ns + i * 100_000_000; // 10 Hz
        let buf = &mut clouds[(i % 4) as usize];
        buf[4..8].copy_from_slice(&((t / 1_000_000_000) as i32).to_le_bytes());
        buf[8..12].copy_from_slice(&((t % 1_000_000_000) as u32).to_le_bytes());
        w.write("/bench/cloud", PointCloud2::DESCRIPTOR, t, buf)?;
    }
    w.finish()?;
    let write_s = t0.elapsed().as_secs_f64();
    let cpu1 = cpu_times();
    std::fs::remove_file(&raw_path).ok();
    let files = bag_files_of(&dir)?;
    let mut file_bytes = 0u64;
    for f in &files {
        let h = std::fs::File::open(f)?;
        h.sync_all()?;
        file_bytes += h.metadata()?.len();
    }
    let write_fsync_s = t0.elapsed().as_secs_f64();
    let total = count * msg_bytes as u64;

    let cpu2 = cpu_times();
    let t1 = Instant::now();
    let (n, bytes, in_place, sum_x) = read_clouds(&dir)?;
    let read_s = t1.elapsed().as_secs_f64();
    let cpu3 = cpu_times();
    if n != count || bytes != total {
        bail!("read back {n} messages ({bytes} bytes), wrote {count} ({total} bytes)");
    }
    let mut cold = serde_json::Value::Null;
    if a.cold {
        for f in &files {
            let h = std::fs::File::open(f)?;
            // SAFETY: plain advice on an open descriptor; no memory is involved.
            let rc = unsafe { libc::posix_fadvise(h.as_raw_fd(), 0, 0, libc::POSIX_FADV_DONTNEED) };
            if rc != 0 {
                bail!("posix_fadvise on {}: error {rc}", f.display());
            }
        }
        let t = Instant::now();
        let (n2, _, _, _) = read_clouds(&dir)?;
        let s = t.elapsed().as_secs_f64();
        cold = json!({"read_s": s, "read_gb_s": total as f64 / s / 1e9, "messages": n2});
    }

    let out = json!({
        "compression": format!("{:?}", a.compression).to_lowercase(), "points": a.points,
        "messages": count, "message_bytes": msg_bytes, "bytes": total, "file_bytes": file_bytes,
        "write_s": write_s, "write_gb_s": total as f64 / write_s / 1e9,
        "write_fsync_s": write_fsync_s, "write_fsync_gb_s": total as f64 / write_fsync_s / 1e9,
        "read_s": read_s, "read_gb_s": total as f64 / read_s / 1e9, "read_cache": "as written (the writer bypasses the page cache: from the disk)",
        "read_in_place_fraction": in_place as f64 / total.max(1) as f64,
        "sum_x": sum_x, "cold": cold,
        "write_cpu_user_s": cpu1.0 - cpu0.0, "write_cpu_sys_s": cpu1.1 - cpu0.1,
        "read_cpu_user_s": cpu3.0 - cpu2.0, "read_cpu_sys_s": cpu3.1 - cpu2.1,
        "raw_write_s": raw_write_s, "raw_write_gb_s": total as f64 / raw_write_s / 1e9,
        "bag": if a.keep { json!(dir.display().to_string()) } else { serde_json::Value::Null },
    });
    println!("{out}");
    Ok(())
}

// ---- bag play timing --------------------------------------------------------------------

#[derive(Args, Debug)]
pub struct PlayBenchArgs {
    /// Length of the synthetic bag in seconds.
    #[arg(long, default_value_t = 60.0)]
    pub seconds: f64,
    /// Points of the big clouds (x y z intensity float32).
    #[arg(long, default_value_t = 1_000_000)]
    pub cloud_points: usize,
    /// Rate of the big clouds.
    #[arg(long, default_value_t = 10.0)]
    pub cloud_hz: f64,
    #[arg(long, default_value = "iceoryx2", value_parser = parse_backend)]
    pub transport: Backend,
    #[arg(long, default_value = "none")]
    pub compression: tjy_graph::bag::BagCompression,
    #[arg(long, default_value_t = 1.0)]
    pub rate: f64,
    /// Passed on to `tjy bag play --spin-us`.
    #[arg(long, default_value_t = 300)]
    pub spin_us: u64,
    /// `tjy bag play --realtime`, and the subscriber's receive threads under SCHED_FIFO too.
    #[arg(long)]
    pub realtime: bool,
    /// Where the bag folder goes (default: the system temp dir).
    #[arg(long)]
    pub dir: Option<std::path::PathBuf>,
    /// Play this existing bag instead of writing a synthetic one (its messages must carry
    /// header stamps equal to their log times, as the synthetic bag's do).
    #[arg(long)]
    pub bag: Option<std::path::PathBuf>,
    /// Keep the synthetic bag.
    #[arg(long)]
    pub keep: bool,
    /// Print the result as JSON (always on; kept for symmetry with other commands).
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct PlaySubArgs {
    #[arg(long, value_parser = parse_backend)]
    pub transport: Backend,
    /// TOPIC:pkg/msg/Type:COUNT, one per topic.
    #[arg(long, num_args = 1..)]
    pub topics: Vec<String>,
    /// Give up after this many seconds.
    #[arg(long)]
    pub timeout: f64,
    /// Receive threads under SCHED_FIFO.
    #[arg(long)]
    pub realtime: bool,
}

/// The synthetic bag's topics: (topic, type, rate in Hz, cloud points or 0).
fn play_bench_topics(a: &PlayBenchArgs) -> Vec<(&'static str, &'static str, f64, usize)> {
    vec![
        ("/bench/lidar/points", "sensor_msgs/msg/PointCloud2", a.cloud_hz, a.cloud_points),
        ("/bench/lidar/near", "sensor_msgs/msg/PointCloud2", 20.0, 10_000),
        ("/bench/imu", "sensor_msgs/msg/Imu", 200.0, 0),
        ("/bench/odom", "nav_msgs/msg/Odometry", 50.0, 0),
        ("/bench/gnss", "sensor_msgs/msg/NavSatFix", 10.0, 0),
    ]
}

/// Write the synthetic bag: every message's header stamp is its log time.
fn write_play_bench_bag(a: &PlayBenchArgs, dir: &std::path::Path) -> Result<u64> {
    use tjy_graph::bag::{BagOptions, BagWriter};
    let topics = play_bench_topics(a);
    let start = 1_700_000_000_000_000_000u64;
    let span = (a.seconds * 1e9) as u64;
    // (log time, topic index): each topic starts a little after the previous one, so
    // that not everything is due at the same instant.
    let mut events: Vec<(u64, usize)> = Vec::new();
    for (k, (_, _, hz, _)) in topics.iter().enumerate() {
        let period = (1e9 / hz) as u64;
        let mut t = start + k as u64 * 1_300_000;
        while t < start + span {
            events.push((t, k));
            t += period;
        }
    }
    events.sort();
    let mut clouds: Vec<Vec<u8>> = topics
        .iter()
        .map(|(_, _, _, n)| {
            if *n == 0 {
                return Vec::new();
            }
            let mut c = CloudLayout::xyzi().zeroed_cloud(Header::new(0, "lidar"), *n);
            crate::topic::fill_test_points(&mut c.data, *n as u64);
            c.to_cdr()
        })
        .collect();
    let mut w = BagWriter::create(dir, BagOptions { compression: a.compression, ..BagOptions::default() })?;
    for (i, (t, k)) in events.iter().enumerate() {
        let (topic, ty, _, n) = topics[*k];
        let header = Header::new(*t as i64, "bench");
        match ty {
            "sensor_msgs/msg/PointCloud2" if n > 0 => {
                let buf = &mut clouds[*k];
                buf[4..8].copy_from_slice(&((t / 1_000_000_000) as i32).to_le_bytes());
                buf[8..12].copy_from_slice(&((t % 1_000_000_000) as u32).to_le_bytes());
                w.write(topic, PointCloud2::DESCRIPTOR, *t, buf)?;
            }
            "sensor_msgs/msg/Imu" => {
                let m = tjy_msgs::Imu { header, ..Default::default() };
                w.write(topic, tjy_msgs::Imu::DESCRIPTOR, *t, &m.to_cdr())?;
            }
            "nav_msgs/msg/Odometry" => {
                let m = tjy_msgs::Odometry { header, child_frame_id: "base_link".into(), ..Default::default() };
                w.write(topic, tjy_msgs::Odometry::DESCRIPTOR, *t, &m.to_cdr())?;
            }
            _ => {
                let m = tjy_msgs::NavSatFix { header, latitude: i as f64, ..Default::default() };
                w.write(topic, tjy_msgs::NavSatFix::DESCRIPTOR, *t, &m.to_cdr())?;
            }
        }
    }
    w.finish()?;
    Ok(events.len() as u64)
}

fn play_bench(a: PlayBenchArgs) -> Result<()> {
    tjy_graph::alloc::tune_for_large_messages();
    let pid = std::process::id();
    let (dir, synthetic) = match &a.bag {
        Some(b) => (b.clone(), false),
        None => (a.dir.clone().unwrap_or_else(std::env::temp_dir).join(format!("tjy_bench_play_{pid}")), true),
    };
    let t = Instant::now();
    let mut cleanup = RemoveOnDrop(None);
    if synthetic {
        if dir.exists() {
            std::fs::remove_dir_all(&dir)?;
        }
        cleanup.0 = (!a.keep).then(|| dir.clone());
        write_play_bench_bag(&a, &dir)?;
    }
    let write_s = t.elapsed().as_secs_f64();
    let floor = wakeup_floor(3.0);
    let bag = tjy_graph::bag::BagReader::open(&dir)?;
    let bag_bytes: u64 = bag.files.iter().map(|f| f.bytes).sum();
    let topics = bag.topics();
    let domain = format!("benchplay{pid}");
    let dds_domain = (100 + pid % 100).to_string();
    let child = |c: &mut Command| {
        c.env("TJY_SHM_DOMAIN", &domain)
            .env("ROS_DOMAIN_ID", &dds_domain)
            .env("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST");
    };
    let specs: Vec<String> = topics.iter().map(|t| format!("{}:{}:{}", t.name, t.type_name, t.message_count)).collect();
    let mut sub = Command::new(std::env::current_exe()?);
    sub.args(["bench", "play-sub", "--transport", &a.transport.to_string()])
        .args(if a.realtime { &["--realtime"][..] } else { &[][..] })
        .arg("--timeout")
        .arg((a.seconds / a.rate + 120.0).to_string())
        .arg("--topics")
        .args(&specs)
        .stdout(Stdio::piped());
    child(&mut sub);
    let mut sub = sub.spawn().context("starting the subscriber process")?;
    let out = sub.stdout.take().context("subscriber stdout")?;
    let mut lines = BufReader::new(out).lines();
    match lines.next() {
        Some(Ok(l)) if l == "READY" => {}
        other => bail!("subscriber did not start: {other:?}"),
    }
    let mut play = Command::new(std::env::current_exe()?);
    play.args(["bag", "play"])
        .arg(&dir)
        .args(["--transport", &a.transport.to_string(), "--rate", &a.rate.to_string(), "--json", "--wait", "20"])
        .args(["--spin-us", &a.spin_us.to_string()])
        .args(if a.realtime { &["--realtime"][..] } else { &[][..] })
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    child(&mut play);
    let played = play.output().context("running tjy bag play")?;
    if !played.status.success() {
        bail!("tjy bag play failed: {}", played.status);
    }
    let player: serde_json::Value = serde_json::from_slice(
        played.stdout.split(|b| *b == b'\n').find(|l| l.starts_with(b"{")).context("no JSON from tjy bag play")?,
    )
    .context("tjy bag play JSON")?;
    let line = lines.next().context("subscriber printed no result")??;
    sub.wait()?;
    tjy_graph::transport::shm::remove_domain_files(&domain);
    drop(cleanup);
    let got: serde_json::Value = serde_json::from_str(&line).context("subscriber result")?;
    let start = player["start_mono_ns"].as_i64().context("player start")?;
    let from = player["from_ns"].as_u64().context("player from")? as i64;
    // Receive error: when the subscriber had the message, against when the schedule said
    // it was due (the player's start + log time offset / rate). Both are CLOCK_MONOTONIC.
    let mut all = Vec::new();
    let mut late: Vec<(f64, String, f64)> = Vec::new();
    let mut timed: Vec<(f64, f64)> = Vec::new();
    let mut per_topic = serde_json::Map::new();
    for t in &topics {
        let g = &got["topics"][&t.name];
        let stamps: Vec<i64> =
            g["stamp_ns"].as_array().map(|v| v.iter().filter_map(|x| x.as_i64()).collect()).unwrap_or_default();
        let recv: Vec<i64> =
            g["recv_mono_ns"].as_array().map(|v| v.iter().filter_map(|x| x.as_i64()).collect()).unwrap_or_default();
        let mut errs: Vec<f64> = stamps
            .iter()
            .zip(&recv)
            .map(|(s, r)| (*r - (start + ((*s - from) as f64 / a.rate) as i64)) as f64 / 1e3)
            .collect();
        for (s, e) in stamps.iter().zip(&errs) {
            timed.push(((*s - from) as f64 / 1e9, *e));
            if *e > 2000.0 {
                late.push(((*s - from) as f64 / 1e9, t.name.clone(), *e / 1e3));
            }
        }
        all.extend_from_slice(&errs);
        errs.sort_by(f64::total_cmp);
        per_topic.insert(
            t.name.clone(),
            json!({"type": t.type_name, "in_bag": t.message_count, "received": errs.len(),
                "p50_us": percentile(&errs, 0.5), "p99_us": percentile(&errs, 0.99), "max_us": errs.last()}),
        );
    }
    // Drift: median receive error of the last tenth of the bag minus the first tenth.
    let tenth = |errs: &mut Vec<(f64, f64)>, last: bool| {
        let span = a.seconds / 10.0;
        let mut v: Vec<f64> = errs
            .iter()
            .filter(|(t, _)| if last { *t >= a.seconds - span } else { *t < span })
            .map(|(_, e)| *e)
            .collect();
        v.sort_by(f64::total_cmp);
        percentile(&v, 0.5)
    };
    let drift_us = tenth(&mut timed, true) - tenth(&mut timed, false);
    all.sort_by(f64::total_cmp);
    // The first late receptions (bag seconds, topic, ms late): where to look first.
    late.sort_by(|x, y| x.0.total_cmp(&y.0));
    let late_first: Vec<serde_json::Value> = late.iter().take(200).map(|(t, n, e)| json!([t, n, e])).collect();
    let out = json!({
        "transport": a.transport.to_string(), "rate": a.rate, "seconds": a.seconds,
        "realtime": player["realtime"], "spin_us": a.spin_us,
        "compression": format!("{:?}", a.compression).to_lowercase(),
        "bag_bytes": bag_bytes, "bag_messages": bag.message_count(), "write_s": write_s,
        "played": player["messages"], "received": all.len(),
        "send_error_us": player["send_error_us"], "send_late_over_2ms": player["late_over_2ms"],
        "read_ahead_late": player["read_ahead_late"], "read_ahead_min_slack_ms": player["read_ahead_min_slack_ms"],
        "receive_error_us": {"p50": percentile(&all, 0.5), "p99": percentile(&all, 0.99), "max": all.last()},
        "receive_late_over_2ms": all.iter().filter(|e| **e > 2000.0).count(),
        "drift_us": drift_us,
        "late_first": late_first,
        "sleep_overshoot_us": floor,
        "topics": per_topic,
    });
    println!("{out}");
    Ok(())
}

/// The host's floor for any player: how late a thread that sleeps 4 ms wakes up (timer
/// slack 1 ns, normal scheduling), measured for `seconds` just before the run.
fn wakeup_floor(seconds: f64) -> serde_json::Value {
    // SAFETY: prctl(PR_SET_TIMERSLACK) only changes this thread's timer slack.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) };
    let mut over = Vec::new();
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    while Instant::now() < end {
        let t = Instant::now();
        std::thread::sleep(Duration::from_millis(4));
        over.push((t.elapsed().as_secs_f64() - 0.004) * 1e6);
    }
    over.sort_by(f64::total_cmp);
    json!({"p50": percentile(&over, 0.5), "p99": percentile(&over, 0.99), "max": over.last(), "samples": over.len()})
}

/// Receive on one topic; (header stamp, CLOCK_MONOTONIC receive time) per message.
fn play_sub_topic<T: RosMessage>(
    ctx: GraphContext,
    topic: String,
    expect: u64,
    deadline: Instant,
    stamp: fn(&tjy_graph::Sample<T>) -> i64,
    realtime: bool,
    ready: std::sync::mpsc::Sender<Result<(), String>>,
) -> Vec<(i64, i64)> {
    let node = match ctx.node(&format!("tjy_bench_play_sub{}", topic.replace('/', "_"))).build() {
        Ok(n) => n,
        Err(e) => {
            let _ = ready.send(Err(e.to_string()));
            return Vec::new();
        }
    };
    let mut sub = match node.subscriber::<T>(&topic, Qos::reliable(100)) {
        Ok(s) => s,
        Err(e) => {
            let _ = ready.send(Err(e.to_string()));
            return Vec::new();
        }
    };
    if realtime {
        if let Err(e) = crate::bag::set_realtime(true) {
            eprintln!("tjy bench play-sub: --realtime: {e}");
        }
    }
    let _ = ready.send(Ok(()));
    let mut got = Vec::with_capacity(expect as usize);
    while (got.len() as u64) < expect {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break;
        }
        // After the first message, give up when the stream has stopped for 10 s.
        let wait = if got.is_empty() { left } else { left.min(Duration::from_secs(10)) };
        match sub.recv_timeout(wait) {
            Ok(Some(s)) => {
                let now = crate::bag::mono_ns();
                got.push((stamp(&s), now));
            }
            Ok(None) if got.is_empty() => {}
            Ok(None) => break,
            Err(e) => {
                eprintln!("tjy bench play-sub: {topic}: {e}");
                break;
            }
        }
    }
    got
}

fn play_sub(a: PlaySubArgs) -> Result<()> {
    tjy_graph::alloc::tune_for_large_messages();
    let ctx = bench_context(a.transport, None, false);
    let deadline = Instant::now() + Duration::from_secs_f64(a.timeout);
    let mut handles = Vec::new();
    for spec in &a.topics {
        let mut parts = spec.rsplitn(3, ':');
        let (Some(n), Some(ty), Some(topic)) = (parts.next(), parts.next(), parts.next()) else {
            bail!("--topics {spec}: expected TOPIC:TYPE:COUNT");
        };
        let expect: u64 = n.parse().with_context(|| format!("--topics {spec}: count"))?;
        let (c, t, rt) = (ctx.clone(), topic.to_string(), a.realtime);
        let (tx, rx) = std::sync::mpsc::channel();
        let h = match ty {
            "sensor_msgs/msg/PointCloud2" => std::thread::spawn(move || {
                play_sub_topic::<PointCloud2>(
                    c,
                    t,
                    expect,
                    deadline,
                    |s| {
                        let v = s.view();
                        // Touch the payload where it lies.
                        std::hint::black_box((v.data.first().copied(), v.data.last().copied()));
                        v.header().stamp.as_nanos()
                    },
                    rt,
                    tx,
                )
            }),
            "sensor_msgs/msg/Imu" => std::thread::spawn(move || {
                play_sub_topic::<tjy_msgs::Imu>(
                    c,
                    t,
                    expect,
                    deadline,
                    |s| s.get().map(|m| m.header.stamp.as_nanos()).unwrap_or(0),
                    rt,
                    tx,
                )
            }),
            "nav_msgs/msg/Odometry" => std::thread::spawn(move || {
                play_sub_topic::<tjy_msgs::Odometry>(
                    c,
                    t,
                    expect,
                    deadline,
                    |s| s.get().map(|m| m.header.stamp.as_nanos()).unwrap_or(0),
                    rt,
                    tx,
                )
            }),
            "sensor_msgs/msg/NavSatFix" => std::thread::spawn(move || {
                play_sub_topic::<tjy_msgs::NavSatFix>(
                    c,
                    t,
                    expect,
                    deadline,
                    |s| s.get().map(|m| m.header.stamp.as_nanos()).unwrap_or(0),
                    rt,
                    tx,
                )
            }),
            other => bail!("{topic}: the play benchmark does not subscribe to {other}"),
        };
        rx.recv().context("subscriber thread ended")?.map_err(anyhow::Error::msg)?;
        handles.push((topic.to_string(), h));
    }
    println!("READY");
    let mut topics = serde_json::Map::new();
    for (t, h) in handles {
        let got = h.join().map_err(|_| anyhow::anyhow!("subscriber thread panicked"))?;
        let (s, r): (Vec<i64>, Vec<i64>) = got.into_iter().unzip();
        topics.insert(t, json!({"stamp_ns": s, "recv_mono_ns": r}));
    }
    println!("{}", json!({ "topics": topics }));
    Ok(())
}
