//! `tjy bench ingest`: lidar_ingest throughput on a recorded drive: the whole core
//! (filter, backward pass, georeferencing, tiling) and georeferencing alone.

use anyhow::{anyhow, Result};
use clap::Args;
use std::path::PathBuf;
use std::time::Instant;
use tjy_lidar_ingest::offline::{self, Topics};
use tjy_lidar_ingest::IngestConfig;

#[derive(Args, Debug)]
pub struct IngestBenchArgs {
    /// A drive bag (IP-S2 topics).
    #[arg(long, default_value = "bags/demo_drive")]
    pub bag: PathBuf,
    /// Timed runs of each part (the median is reported).
    #[arg(long, default_value_t = 7)]
    pub repeat: usize,
    #[arg(long)]
    pub json: bool,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

pub fn run(a: IngestBenchArgs) -> Result<()> {
    let repeat = a.repeat.max(1);
    let (inputs, bad) = offline::read_drive(&a.bag, &Topics::default()).map_err(|e| anyhow!(e))?;
    if !bad.is_empty() {
        return Err(anyhow!("{}: {} messages do not decode, first: {}", a.bag.display(), bad.len(), bad[0]));
    }
    // The whole core, as the node runs it.
    let mut e2e = Vec::new();
    let mut points = 0u64;
    for _ in 0..repeat {
        let t = Instant::now();
        let mut n = 0u64;
        offline::run(&inputs, IngestConfig::default(), |tile| n += tile.points.len() as u64).map_err(|e| anyhow!(e))?;
        e2e.push(t.elapsed().as_secs_f64());
        points = n;
    }
    // Georeferencing alone (with scan preparation): every scan with the recorded true
    // trajectory as the track.
    let track = offline::read_pose_track(&a.bag, "/ips2/truth/odom").map_err(|e| anyhow!(e))?;
    let cfg = IngestConfig::default();
    let mut geo = Vec::new();
    let mut geo_points = 0;
    for _ in 0..repeat {
        let t = Instant::now();
        let p = offline::georeference_with_track(&inputs, &cfg, &track).map_err(|e| anyhow!(e))?;
        geo.push(t.elapsed().as_secs_f64());
        geo_points = p.len();
    }
    let (te, tg) = (median(e2e), median(geo));
    let threads = rayon::current_num_threads();
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "bag": a.bag.display().to_string(), "threads": threads, "repeat": repeat,
                "core": {"points": points, "median_s": te, "points_per_s": points as f64 / te},
                "georeference": {"points": geo_points, "median_s": tg, "points_per_s": geo_points as f64 / tg},
            })
        );
    } else {
        println!(
            "lidar_ingest on {} ({threads} threads, median of {repeat}): whole core {points} points in {:.3} s = {:.2} M points/s; georeferencing alone {geo_points} points in {:.4} s = {:.2} M points/s",
            a.bag.display(),
            te,
            points as f64 / te / 1e6,
            tg,
            geo_points as f64 / tg / 1e6
        );
    }
    Ok(())
}
