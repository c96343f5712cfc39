//! `tjy fuse`: register an image cloud (source) onto a laser cloud (target) with the
//! fuser's coarse + fine pipeline (paper §4) and write the fused cloud and the report.
//!
//! Inputs are any format `tjy ingest` reads; the `label` column, when both clouds have one,
//! enables `--per-class`. The output (format by extension: .ply .pcd .las .laz) holds every
//! finite target point, then every finite source point moved into the target frame, with a
//! `fused_from` column (0 target, 1 source); points dropped for a NaN coordinate are
//! counted in the report. The report (`R.json`) is [`tjy_fuser::FuseReport`] with the
//! command's own `read` and `write` timings added.
//!
//! A degenerate registration (one plane, no overlap, a near-symmetric scene) still writes
//! both files and exits 0, with `"degenerate": true` and the reason in the report and a
//! warning on stderr; `--fail-degenerate` makes it exit 2 instead.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use serde_json::json;
use tjy_cloud::Encoding;
use tjy_fuser::config::PriorConfig;
use tjy_fuser::{FuseConfig, Method, WallClock};

#[derive(Args, Debug)]
pub struct FuseArgs {
    /// The cloud to move (the image cloud).
    #[arg(long)]
    pub source: PathBuf,
    /// The fixed cloud (the laser cloud).
    #[arg(long)]
    pub target: PathBuf,
    /// The fused cloud: .ply, .pcd, .las or .laz.
    #[arg(long)]
    pub out: PathBuf,
    /// The JSON report.
    #[arg(long)]
    pub report: PathBuf,
    /// A JSON file of `tjy_fuser::FuseConfig` (unknown fields are refused); the flags below
    /// override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// ICP variant of the fine steps: gicp, point_to_plane or point_to_point.
    #[arg(long, value_parser = parse_method)]
    pub method: Option<Method>,
    /// Register road and building façades separately (needs labels in both clouds).
    #[arg(long)]
    pub per_class: bool,
    /// Voxel of the coarse step's descriptors (m); the fine correspondence distance is
    /// twice this unless the config sets it.
    #[arg(long)]
    pub voxel: Option<f64>,
    /// Voxel of the fine steps (m).
    #[arg(long)]
    pub fine_voxel: Option<f64>,
    /// Initial target_from_source: 16 comma-separated numbers, row-major.
    #[arg(long, value_parser = parse_init)]
    pub init: Option<[f64; 16]>,
    /// With --init: search the coarse step only within DEG degrees and M metres of it
    /// (a GNSS prior), as `DEG,M`.
    #[arg(long, requires = "init", value_parser = parse_prior)]
    pub prior: Option<PriorConfig>,
    /// Skip the coarse step: the fine steps start from --init (or identity).
    #[arg(long)]
    pub no_coarse: bool,
    /// The clouds are not gravity-aligned (any rotation; 3-point coarse hypotheses).
    #[arg(long)]
    pub any_rotation: bool,
    /// Exit with status 2 when the registration is degenerate.
    #[arg(long)]
    pub fail_degenerate: bool,
    /// Write PLY/PCD output as text instead of binary.
    #[arg(long)]
    pub ascii: bool,
}

fn parse_method(s: &str) -> Result<Method, String> {
    s.parse()
}

fn parse_init(s: &str) -> Result<[f64; 16], String> {
    let v: Vec<f64> =
        s.split(',').map(|x| x.trim().parse::<f64>().map_err(|e| format!("'{x}': {e}"))).collect::<Result<_, _>>()?;
    let m: [f64; 16] =
        v.try_into().map_err(|v: Vec<f64>| format!("{} numbers; 16 expected (4x4 row-major)", v.len()))?;
    tjy_fuser::transform::from_row_major(&m).map_err(|e| e.to_string())?;
    Ok(m)
}

fn parse_prior(s: &str) -> Result<PriorConfig, String> {
    let v: Vec<f64> =
        s.split(',').map(|x| x.trim().parse::<f64>().map_err(|e| format!("'{x}': {e}"))).collect::<Result<_, _>>()?;
    match v[..] {
        [deg, m] if deg >= 0.0 && m >= 0.0 => Ok(PriorConfig { max_rotation_deg: deg, max_translation_m: m }),
        _ => Err(format!("'{s}': expected DEG,M (two non-negative numbers)")),
    }
}

fn config_of(a: &FuseArgs) -> Result<FuseConfig> {
    let mut c = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?;
            serde_json::from_str(&text).with_context(|| format!("{}: not a fuser config", p.display()))?
        }
        None => FuseConfig::default(),
    };
    if let Some(m) = a.method {
        c.method = m;
    }
    c.per_class |= a.per_class;
    if let Some(v) = a.voxel {
        c.coarse.voxel_m = v;
    }
    if let Some(v) = a.fine_voxel {
        c.fine.voxel_m = v;
    }
    if a.init.is_some() {
        c.init_target_from_source = a.init;
    }
    if a.prior.is_some() {
        c.prior = a.prior;
    }
    if a.no_coarse {
        c.coarse.enabled = false;
    }
    if a.any_rotation {
        c.coarse.max_tilt_deg = None;
    }
    Ok(c)
}

pub fn run(a: FuseArgs) -> Result<()> {
    let config = config_of(&a)?;
    let t0 = Instant::now();
    let source = tjy_cloud::read(&a.source).with_context(|| format!("source {}", a.source.display()))?;
    let target = tjy_cloud::read(&a.target).with_context(|| format!("target {}", a.target.display()))?;
    let read_s = t0.elapsed().as_secs_f64();
    let mut fused = tjy_fuser::fuse(&source, &target, &config, &WallClock::start())?;
    let t1 = Instant::now();
    let enc = if a.ascii { Encoding::Ascii } else { Encoding::Binary };
    tjy_cloud::write(&a.out, &fused.cloud, enc).with_context(|| format!("{}", a.out.display()))?;
    let report = &mut fused.report;
    report.timings_s.insert("read".into(), read_s);
    report.timings_s.insert("write".into(), t1.elapsed().as_secs_f64());
    let text = serde_json::to_string_pretty(report)?;
    std::fs::write(&a.report, text + "\n").with_context(|| format!("{}", a.report.display()))?;
    let summary = json!({
        "out": a.out.display().to_string(),
        "points": report.points,
        "dropped": report.dropped,
        "degenerate": report.degenerate,
        "transform_target_from_source": report.transform_target_from_source,
    });
    println!("{summary}");
    if let Some(why) = &report.reason {
        eprintln!("tjy fuse: warning: degenerate registration: {why}");
        if a.fail_degenerate {
            std::process::exit(2);
        }
    }
    Ok(())
}
