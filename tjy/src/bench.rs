//! `tjy bench`: transport latency/throughput between two processes, CDR codec speed.

use crate::parse_backend;
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use serde_json::json;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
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

    // The subscriber: another process, except in-process (which is the point of inproc).
    let mut child = None;
    let mut inproc_sub = None;
    if a.backend == Backend::Inproc {
        let (c, t, d) = (ctx.clone(), topic.clone(), a.depth);
        let (tx, rx) = std::sync::mpsc::channel();
        inproc_sub =
            Some(std::thread::spawn(move || subscribe_ready(&c, &t, count, timeout, d, tx).map_err(|e| e.to_string())));
        rx.recv().context("in-process subscriber did not start")?;
    } else {
        let mut c = Command::new(std::env::current_exe()?)
            .args(["bench", "transport-sub", "--backend", &a.backend.to_string(), "--topic", &topic])
            .args(["--expect", &count.to_string(), "--timeout", &timeout.to_string(), "--depth", &a.depth.to_string()])
            .args(if a.dds_all_interfaces { &["--dds-all-interfaces"][..] } else { &[][..] })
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
    let start = Instant::now();
    let start_ns = wall_ns();
    let mut sent = 0u64;
    let mut publish_us = Vec::with_capacity(count as usize);
    for i in 0..count {
        let due = start + period.mul_f64(i as f64);
        if let Some(w) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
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
        "dds_interfaces": if a.backend != Backend::Dds { "n/a" } else if a.dds_all_interfaces { "all" } else { "loopback" }, "points": a.points, "bytes": bytes, "rate_hz": a.rate,
        "sent": sent, "delivered": delivered,
        "p50_us": percentile(&lat, 0.5), "p99_us": percentile(&lat, 0.99), "max_us": lat.last().copied().unwrap_or(f64::NAN),
        "throughput_mb_s": delivered as f64 * bytes as f64 / span_s / 1e6,
        "payload_copies": copies, "payload_copies_per_message": copies / sent.max(1) as f64,
        "malformed": sub["malformed"],
        "publish_call_p50_us": publish_p50,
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
