//! Wall-clock timings of the geometry core on seeded synthetic clouds:
//!
//! ```text
//! cargo run --release -p tjy_cloud --example geom_bench [-- THREADS]
//! ```
//!
//! - 1 M points uniform in a 100 m cube and 1 M points on a 200 m × 200 m terrain (25 per m²,
//!   the density of a thinned mobile-mapping tile): `KdTree::new`, `knn_batch` k = 16,
//!   normals k = 16 (its own KNN included), voxel grid 0.2 m;
//! - 100 k terrain points at the same density: FPFH with a radius giving about 30
//!   neighbours, after normals.
//!
//! Each figure is the best of `REPEATS` runs. THREADS (default: rayon's, one per core)
//! sizes the global pool.

use std::error::Error;
use std::time::Instant;

use tjy_cloud::fpfh::{compute_fpfh, FpfhOptions, FpfhVariant};
use tjy_cloud::kdtree::Neighbourhood;
use tjy_cloud::normals::{estimate_normals, NormalOptions, Orientation};
use tjy_cloud::voxel::voxel_centroids;
use tjy_cloud::KdTree;

const REPEATS: usize = 3;

struct Rng(u64);

impl Rng {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        lo + (hi - lo) * ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn cube(n: usize, side: f64) -> Vec<[f32; 3]> {
    let mut rng = Rng(1);
    (0..n).map(|_| [0, 1, 2].map(|_| rng.uniform(0.0, side) as f32)).collect()
}

/// Uniform in x, y over `side`², z a gentle undulation plus 1 cm noise.
fn terrain(n: usize, side: f64) -> Vec<[f32; 3]> {
    let mut rng = Rng(2);
    (0..n)
        .map(|_| {
            let (x, y) = (rng.uniform(0.0, side), rng.uniform(0.0, side));
            let z = 0.5 * (x / 7.0).sin() * (y / 5.0).cos() + rng.uniform(-0.01, 0.01);
            [x as f32, y as f32, z as f32]
        })
        .collect()
}

/// Best wall time of `REPEATS` runs of `f`, in seconds, and the last result.
fn best<T>(mut f: impl FnMut() -> T) -> (f64, T) {
    let t = Instant::now();
    let mut out = f();
    let mut best = t.elapsed().as_secs_f64();
    for _ in 1..REPEATS {
        let t = Instant::now();
        out = f();
        best = best.min(t.elapsed().as_secs_f64());
    }
    (best, out)
}

fn main() -> Result<(), Box<dyn Error>> {
    if let Some(threads) = std::env::args().nth(1) {
        rayon::ThreadPoolBuilder::new().num_threads(threads.parse()?).build_global()?;
    }
    println!("geom_bench: {} rayon threads, best of {REPEATS}", rayon::current_num_threads());
    let knn16 = NormalOptions { neighbours: Neighbourhood::Knn(16), orient: Orientation::PositiveZ };

    for (name, pts) in
        [("1M uniform cube 100 m", cube(1_000_000, 100.0)), ("1M terrain 200 m", terrain(1_000_000, 200.0))]
    {
        let (t_build, tree) = best(|| KdTree::new(&pts));
        let (t_knn, table) = best(|| tree.knn_batch(&pts, 16));
        let (t_normals, normals) = best(|| estimate_normals(&pts, &tree, knn16));
        let normals = normals?;
        let (t_voxel, voxels) = best(|| voxel_centroids(&pts, 0.2));
        let voxels = voxels?;
        let n = pts.len() as f64;
        println!(
            "{name}: KdTree::new {:.3} s, knn_batch k=16 {:.3} s ({:.2} M queries/s), build+knn {:.3} s; \
             normals k=16 {:.3} s ({} degenerate); voxel 0.2 m {:.3} s -> {} voxels; checksum {}",
            t_build,
            t_knn,
            n / t_knn / 1e6,
            t_build + t_knn,
            t_normals,
            normals.degenerate,
            t_voxel,
            voxels.len(),
            table.indices.iter().map(|&i| u64::from(i)).sum::<u64>()
        );
    }

    // 100 k points at 25 per m²: a radius of sqrt(30 / (25 π)) m holds about 30 others.
    let pts = terrain(100_000, (100_000.0f64 / 25.0).sqrt());
    let radius = (30.0f64 / (25.0 * std::f64::consts::PI)).sqrt() as f32;
    let tree = KdTree::new(&pts);
    let normals = estimate_normals(&pts, &tree, knn16)?;
    let mean_nb = pts.iter().step_by(100).map(|p| tree.radius(*p, radius).len() - 1).sum::<usize>() as f64
        / pts.len().div_ceil(100) as f64;
    let opts = FpfhOptions { neighbours: Neighbourhood::Radius(radius), variant: FpfhVariant::Open3d };
    let (t_fpfh, f) = best(|| compute_fpfh(&tree, &normals.normals, opts));
    let f = f?;
    println!(
        "100k terrain: FPFH radius {radius:.3} m (mean {mean_nb:.1} neighbours) {t_fpfh:.3} s ({:.0} k points/s), \
         {} descriptors",
        pts.len() as f64 / t_fpfh / 1e3,
        f.len()
    );
    Ok(())
}
