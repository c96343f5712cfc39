//! `tjy reconstruct`: a labelled cloud (any format `tjy ingest` reads, with a `label`
//! column: a segmented or fused cloud) into the lightweight road model: `road.obj`,
//! `markings.obj`, `buildings.obj`, `vegetation.obj`, `poles.obj` (+ `.mtl`), `scene.glb`,
//! `assets.json` and `report.json` in `--out`. Prints the report's summary as one JSON line.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use serde_json::json;
use tjy_reconstructor::ReconConfig;

#[derive(Args, Debug)]
pub struct ReconstructArgs {
    /// The labelled cloud (.ply .pcd .las .laz .bin .npy).
    #[arg(long = "in")]
    pub input: PathBuf,
    /// The output folder (created).
    #[arg(long)]
    pub out: PathBuf,
    /// A JSON file of `tjy_reconstructor::ReconConfig` (unknown fields are refused); the
    /// flags below override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Voxel of the road surface's downsampling (m).
    #[arg(long = "voxel-m")]
    pub voxel_m: Option<f64>,
    /// Grid depth of the road surface (cell = extent / 2^depth); default: cell = voxel.
    #[arg(long)]
    pub depth: Option<u32>,
    /// Screening (point) weight of the road surface.
    #[arg(long)]
    pub point_weight: Option<f64>,
    /// Simplification tolerance of the road in scene.glb (m RMS).
    #[arg(long)]
    pub lod_m: Option<f64>,
}

pub fn run(a: ReconstructArgs) -> Result<()> {
    let mut cfg: ReconConfig = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("config {}", p.display()))?;
            serde_json::from_str(&text).with_context(|| format!("config {}", p.display()))?
        }
        None => ReconConfig::default(),
    };
    if let Some(v) = a.voxel_m {
        cfg.surface.voxel_m = v;
    }
    if a.depth.is_some() {
        cfg.surface.depth = a.depth;
    }
    if let Some(v) = a.point_weight {
        cfg.surface.point_weight = v;
    }
    if let Some(v) = a.lod_m {
        cfg.lod_simplify_m.0 = v;
    }
    let cloud = tjy_cloud::read(&a.input).with_context(|| format!("input {}", a.input.display()))?;
    let rec = tjy_reconstructor::reconstruct(&cloud, &cfg)
        .with_context(|| format!("reconstructing {}", a.input.display()))?;
    let report = rec.write(&a.out).with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "{}",
        json!({
            "out": a.out.display().to_string(),
            "input_points": report["input_points"],
            "assets": report["assets"],
            "triangles": report["triangles"],
            "bytes": report["bytes"],
            "total_s": report["total_s"],
        })
    );
    Ok(())
}
