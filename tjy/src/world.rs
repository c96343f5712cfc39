//! `tjy world generate`: the test world (scene, IP-S2 drive, ground truth) from a seed.

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use std::path::PathBuf;
use tjy_drive_sim::WorldConfig;

#[derive(Subcommand, Debug)]
pub enum WorldCommand {
    /// Generate a scene and its recordings: DIR/drive/, DIR/flight/, DIR/uav_cloud/ (bags), DIR/truth/.
    Generate(GenerateArgs),
    /// Draw a world's drive truth cloud from above, coloured by class, as a PNG.
    Preview {
        /// The folder `generate --out` wrote (or its `truth/`).
        dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Metres per pixel.
        #[arg(long, default_value_t = 0.2)]
        resolution: f64,
    },
    /// Write image N of a world's flight bag as a PNG (scaled to --width).
    Image {
        /// The folder `generate --out` wrote (or its flight bag).
        dir: PathBuf,
        #[arg(long, default_value_t = 0)]
        index: usize,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 640)]
        width: u32,
    },
}

#[derive(Args, Debug)]
pub struct GenerateArgs {
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// small (one intersection, shipped demo) or default (≥ 200 m × 200 m).
    #[arg(long, default_value = "default")]
    pub preset: String,
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Override any knob of the preset: `--set drive.speed_kmh=30`,
    /// `--set scene.t_junction=false`, `--set drive.scanners.0.step_deg=0.5` (values are
    /// JSON; `--print-config` shows every knob).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Drive duration limit (s); shorthand for `--set drive.max_duration_s=S`.
    #[arg(long, allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// Print the resolved configuration as JSON and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

fn set_path(v: &mut serde_json::Value, key: &str, value: serde_json::Value) -> Result<()> {
    let mut cur = v;
    let parts: Vec<&str> = key.split('.').collect();
    for (i, p) in parts.iter().enumerate() {
        let last = i + 1 == parts.len();
        cur = match cur {
            serde_json::Value::Object(m) => {
                if !m.contains_key(*p) {
                    let known: Vec<&String> = m.keys().collect();
                    bail!("--set {key}: no knob '{p}' here (known: {known:?})");
                }
                if last {
                    m.insert(p.to_string(), value);
                    return Ok(());
                }
                m.get_mut(*p).context("knob")?
            }
            serde_json::Value::Array(a) => {
                let idx: usize = p.parse().with_context(|| format!("--set {key}: '{p}' is not an index"))?;
                let n = a.len();
                let Some(slot) = a.get_mut(idx) else { bail!("--set {key}: index {idx} out of range (0..{n})") };
                if last {
                    *slot = value;
                    return Ok(());
                }
                slot
            }
            _ => bail!("--set {key}: '{p}' is below a plain value"),
        };
    }
    Ok(())
}

/// The preset with every override applied and validated (before any work starts).
pub fn resolve(a: &GenerateArgs) -> Result<WorldConfig> {
    let base = WorldConfig::preset(&a.preset, a.seed).map_err(anyhow::Error::msg)?;
    let mut v = serde_json::to_value(&base)?;
    for s in &a.set {
        let (k, val) = s.split_once('=').with_context(|| format!("--set {s}: expected KEY=VALUE"))?;
        let parsed: serde_json::Value =
            serde_json::from_str(val).unwrap_or_else(|_| serde_json::Value::String(val.to_string()));
        set_path(&mut v, k, parsed)?;
    }
    if let Some(d) = a.duration {
        set_path(&mut v, "drive.max_duration_s", serde_json::json!(d))?;
    }
    let cfg: WorldConfig = serde_json::from_value(v).context("--set: a value has the wrong type")?;
    cfg.validate().map_err(|e| anyhow::anyhow!("invalid world option: {e}"))?;
    Ok(cfg)
}

pub fn run(c: WorldCommand) -> Result<()> {
    match c {
        WorldCommand::Generate(a) => {
            let cfg = resolve(&a)?;
            if a.print_config {
                println!("{}", serde_json::to_string_pretty(&cfg)?);
                return Ok(());
            }
            let out = a.out.clone().context("--out DIR is required")?;
            let bar = crate::progress_bar(1000, "world");
            let s = tjy_drive_sim::generate_with_progress(&cfg, &out, &mut |stage, f| {
                bar.set_message(stage.to_string());
                bar.set_position((f * 1000.0) as u64);
            })?;
            bar.finish_and_clear();
            if a.json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                eprintln!(
                    "world seed {}: drive {:.1} s, {:.0} m, {} scans, {} points ({:.0} rays/s); flight {} images of {}x{} ({:.2} images/s, {:.0} rays/s); UAV cloud {} points in {} tiles; {:.1} s in all → {}",
                    s.seed,
                    s.drive.duration_s,
                    s.drive.length_m,
                    s.drive.scans,
                    s.drive.points,
                    s.drive.rays_per_s,
                    s.flight.images,
                    s.flight.width,
                    s.flight.height,
                    s.flight.images_per_s,
                    s.flight.rays_per_s,
                    s.uav_cloud.points,
                    s.uav_cloud.tiles,
                    s.seconds,
                    out.display()
                );
            }
            Ok(())
        }
        WorldCommand::Preview { dir, out, resolution } => {
            // A world folder, or its truth folder.
            let truth = if dir.join("truth").is_dir() { dir.join("truth") } else { dir.clone() };
            let ply = tjy_drive_sim::common::read_ply(&truth.join("drive_rays.ply"))?;
            let col = |n: &str| ply.get(n).with_context(|| format!("drive_rays.ply has no '{n}'"));
            tjy_drive_sim::common::top_view_png(col("x")?, col("y")?, col("z")?, col("label")?, resolution, &out)?;
            eprintln!("wrote {} ({} points)", out.display(), ply.len());
            Ok(())
        }
        WorldCommand::Image { dir, index, out, width } => {
            use tjy_msgs::RosMessage;
            // A world folder, or the flight bag itself.
            let bag = if dir.join("flight").is_dir() { dir.join("flight") } else { dir.clone() };
            let files = tjy_graph::bag::read::bag_files(&bag)?;
            let mut k = 0;
            for f in files {
                let scan = tjy_graph::bag::read::scan_file(&f)?;
                for (_, m) in scan.messages.iter().filter(|(_, m)| m.topic == "/uav/image") {
                    if k == index {
                        let img = tjy_msgs::CompressedImage::from_cdr(&m.data).context("image message")?;
                        let dec = image::load_from_memory(&img.data).context("decoding the image")?;
                        let h = (dec.height() as u64 * width as u64 / dec.width().max(1) as u64) as u32;
                        let small = dec.resize_exact(width, h.max(1), image::imageops::FilterType::Triangle);
                        small.save(&out).with_context(|| format!("writing {}", out.display()))?;
                        eprintln!("wrote {} (image {index}, {}x{})", out.display(), dec.width(), dec.height());
                        return Ok(());
                    }
                    k += 1;
                }
            }
            bail!("{}: the flight has {k} images, no image {index}", dir.display())
        }
    }
}
