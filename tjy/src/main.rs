//! `tjy`: the tjyroad command line.

#[macro_use]
mod bag;
mod bench;
mod bench_ingest;
mod fuse;
mod ingest;
mod launch;
mod reconstruct;
mod render;
mod report;
mod segment;
mod topic;
mod world;

use anyhow::Result;
use clap::{Parser, Subcommand};
use tjy_graph::Backend;

#[derive(Parser, Debug)]
#[command(name = "tjy", version, about = "tjyroad: road digitisation as a ROS 2 node graph")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Publish, echo and inspect topics.
    #[command(subcommand)]
    Topic(topic::TopicCommand),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// MCAP bags.
    #[command(subcommand)]
    Bag(bag::BagCommand),
    /// Run a launch file (a graph of nodes) until Ctrl-C / SIGTERM.
    Launch(launch::LaunchArgs),
    /// Node kinds: list them, run one.
    #[command(subcommand)]
    Node(launch::NodeCommand),
    /// Write (or --check) the JSON schemas of launch files and node params.
    Schema(launch::SchemaArgs),
    /// The test world: procedural scene, drive and flight simulators, ground truth.
    #[command(subcommand)]
    World(world::WorldCommand),
    /// Point-cloud files (LAS/LAZ, PCD, PLY, KITTI .bin, .npy) into one cloud: a file, a bag, a topic.
    Ingest(ingest::IngestArgs),
    /// TJYRoad-Net segmentation: train, fine-tune, evaluate, infer.
    #[command(subcommand)]
    Segment(segment::SegmentCommand),
    /// Register an image cloud onto a laser cloud (coarse RANSAC, per-class ICP) and fuse them.
    Fuse(fuse::FuseArgs),
    /// A labelled cloud into the lightweight road model (OBJ meshes, scene.glb, assets.json).
    Reconstruct(reconstruct::ReconstructArgs),
    /// The demo's output folder as one self-contained HTML page (segmentation, accuracy,
    /// registration, reconstruction, node timings from the bag, pictures).
    Report(report::ReportArgs),
}

/// A progress bar on stderr, hidden when stderr is not a terminal (CI, pipes).
pub fn progress_bar(len: u64, prefix: &str) -> indicatif::ProgressBar {
    if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    if let Ok(style) =
        indicatif::ProgressStyle::with_template("{prefix} {bar:40} {percent:>3}% {msg} [{elapsed}<{eta}]")
    {
        bar.set_style(style);
    }
    bar.set_prefix(prefix.to_string());
    bar
}

/// Parse a transport name for clap.
pub fn parse_backend(s: &str) -> Result<Backend, String> {
    s.parse()
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
            tracing_subscriber::EnvFilter::new("warn,ros2_client::distributions=error,rustdds::network=error")
        }))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    // Every subcommand moves multi-megabyte buffers (clouds, tensors): keep them in the heap.
    tjy_graph::alloc::tune_for_large_messages();
    let cli = Cli::parse();
    if !matches!(cli.command, Command::Launch(_) | Command::Node(_) | Command::Topic(_) | Command::Bag(_)) {
        // A report printed into a closed pipe (`tjy segment eval … | head -1`) ends the
        // process quietly, as Unix tools do, instead of a panic in `println!`. The graph
        // commands keep Rust's default (EPIPE as an error) for their sockets and pipes.
        // SAFETY: setting a signal disposition before any thread is started.
        unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    }
    let result = match cli.command {
        Command::Topic(c) => topic::run(c),
        Command::Bench(c) => bench::run(c),
        Command::Bag(c) => bag::run(c),
        Command::Launch(a) => launch::run_launch(a),
        Command::Node(c) => launch::run_node(c),
        Command::Schema(a) => launch::run_schema(a),
        Command::World(c) => world::run(c),
        Command::Ingest(a) => ingest::run(a),
        Command::Segment(c) => segment::run(c),
        Command::Fuse(a) => fuse::run(a),
        Command::Reconstruct(a) => reconstruct::run(a),
        Command::Report(a) => report::run(a),
    };
    if let Err(e) = result {
        eprintln!("tjy: error: {e:#}");
        std::process::exit(1);
    }
}
