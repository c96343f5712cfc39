//! Wall-clock timings of the coarse and fine steps on the real pairs in
//! `shared/data/registration`, with their errors against each pair's truth:
//!
//! ```text
//! cargo run --release -p tjy_fuser --example fuse_bench [-- THREADS]
//! ```
//!
//! - small_gicp's outdoor LiDAR pair (69,792 → 69,088 points): coarse (FPFH on a 0.5 m
//!   voxel, levelled 2-point RANSAC, polished), fine GICP from identity on a 0.1 m voxel
//!   (covariances from 10 neighbours, 1 m correspondences; voxelisation included), and the
//!   whole `fuse` with its defaults;
//! - the 3DMatch demo pair (15,953 → 18,977 points): coarse (FPFH on a 5 cm voxel, 3-point
//!   RANSAC, any rotation), fine GICP on the 2.5 cm input (10 cm correspondences).
//!
//! Each figure is the median of `REPEATS` runs. THREADS (default: rayon's, one per core)
//! sizes the global pool. Every run gives the same transform (the pipeline is
//! deterministic); the errors are printed once.

use std::error::Error;
use std::path::PathBuf;
use std::time::Instant;

use nalgebra::Isometry3;
use tjy_fuser::coarse::{coarse_register, CoarseOptions};
use tjy_fuser::features::NormalSign;
use tjy_fuser::icp::{register, IcpOptions};
use tjy_fuser::transform::{from_row_major, rotation_difference_rad, translation_difference_m};
use tjy_fuser::{fuse, FuseConfig, Method, NoClock};

const REPEATS: usize = 5;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median seconds of `REPEATS` runs of `f`, and its last result.
fn time<T>(mut f: impl FnMut() -> Result<T, Box<dyn Error>>) -> Result<(f64, T), Box<dyn Error>> {
    let mut times = Vec::new();
    let mut last = None;
    for _ in 0..REPEATS {
        let t0 = Instant::now();
        last = Some(f()?);
        times.push(t0.elapsed().as_secs_f64());
    }
    Ok((median(times), last.ok_or("no run")?))
}

fn errors(t: &Isometry3<f64>, truth: &Isometry3<f64>) -> String {
    format!(
        "{:.4}° / {:.1} mm",
        rotation_difference_rad(t, truth).to_degrees(),
        translation_difference_m(t, truth) * 1e3
    )
}

fn main() -> Result<(), Box<dyn Error>> {
    if let Some(n) = std::env::args().nth(1) {
        rayon::ThreadPoolBuilder::new().num_threads(n.parse()?).build_global()?;
    }
    println!("threads: {}, median of {REPEATS}", rayon::current_num_threads());
    let data: PathBuf = tjy_graph::testing::data_dir().join("registration");

    // small_gicp pair.
    let d = data.join("small_gicp");
    let source = tjy_cloud::read(d.join("source.ply"))?;
    let target = tjy_cloud::read(d.join("target.ply"))?;
    let txt = std::fs::read_to_string(d.join("T_target_source.txt"))?;
    let v: Vec<f64> = txt.split_whitespace().map(str::parse).collect::<Result<_, _>>()?;
    let truth = from_row_major(&v.try_into().map_err(|_| "T_target_source.txt: not 16 numbers")?)?;
    let mut coarse_opts = CoarseOptions::for_voxel(0.5);
    coarse_opts.max_tilt_rad = Some(10f64.to_radians());
    let (t, c) = time(|| Ok(coarse_register(&source.xyz, &target.xyz, &coarse_opts)?))?;
    println!(
        "small_gicp coarse: {t:.3} s ({} + {} descriptors, {} correspondences, {} hypotheses), error {}",
        c.source_points,
        c.target_points,
        c.correspondences,
        c.iterations,
        errors(&c.best.target_from_source, &truth)
    );
    let icp_opts =
        IcpOptions { method: Method::Gicp, max_correspondence_m: 1.0, neighbours: 10, ..IcpOptions::default() };
    let (t, r) = time(|| {
        let s = tjy_cloud::voxel::voxel_centroids(&source.xyz, 0.1)?.points;
        let q = tjy_cloud::voxel::voxel_centroids(&target.xyz, 0.1)?.points;
        Ok(register(&s, &q, &Isometry3::identity(), &icp_opts)?)
    })?;
    println!(
        "small_gicp fine GICP from identity: {t:.3} s ({} + {} points, {} iterations), error {}",
        r.source_points,
        r.target_points,
        r.iterations,
        errors(&r.target_from_source, &truth)
    );
    let (t, f) = time(|| Ok(fuse(&source, &target, &FuseConfig::default(), &NoClock)?))?;
    println!("small_gicp fuse (defaults): {t:.3} s, error {}", errors(&f.target_from_source, &truth));

    // 3DMatch pair.
    let d = data.join("3dmatch");
    let source = tjy_cloud::read(d.join("src.npy"))?;
    let target = tjy_cloud::read(d.join("ref.npy"))?;
    let bytes = std::fs::read(d.join("gt.npy"))?;
    let tail = bytes.get(bytes.len().saturating_sub(128)..).ok_or("gt.npy: too short")?;
    let v: Vec<f64> = tail.chunks(8).map(|c| c.try_into().map(f64::from_le_bytes)).collect::<Result<_, _>>()?;
    let truth = from_row_major(&v.try_into().map_err(|_| "gt.npy: not 16 numbers")?)?;
    let mut coarse_opts = CoarseOptions::for_voxel(0.05);
    coarse_opts.features.normal_sign = NormalSign::TowardsViewpoint;
    let (t, c) = time(|| Ok(coarse_register(&source.xyz, &target.xyz, &coarse_opts)?))?;
    println!(
        "3DMatch coarse: {t:.3} s ({} + {} descriptors, {} correspondences, {} hypotheses), error {}",
        c.source_points,
        c.target_points,
        c.correspondences,
        c.iterations,
        errors(&c.best.target_from_source, &truth)
    );
    let icp_opts = IcpOptions { method: Method::Gicp, max_correspondence_m: 0.1, ..IcpOptions::default() };
    let start = c.best.target_from_source;
    let (t, r) = time(|| Ok(register(&source.xyz, &target.xyz, &start, &icp_opts)?))?;
    println!(
        "3DMatch fine GICP from coarse: {t:.3} s ({} + {} points, {} iterations), error {}",
        r.source_points,
        r.target_points,
        r.iterations,
        errors(&r.target_from_source, &truth)
    );
    Ok(())
}
