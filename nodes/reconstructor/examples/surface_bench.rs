//! Road-surface sweep and benchmark on the shipped demo drive (paper Figure 18).
//!
//! ```text
//! cargo run --release -p tjy_reconstructor --example surface_bench -- OUTDIR [MESH.ply|obj ...]
//! ```
//!
//! Writes `OUTDIR/fig18_voxel_sweep.csv` (voxel size → triangles, time, error of the model
//! against the full-density reference and against the analytic road) and
//! `OUTDIR/road_points.ply` (the 12 cm voxel centroids of the road points with the normals
//! this crate estimates: the peers' input, so every method reconstructs the same points),
//! and prints one JSON line per method. Each MESH given (a peer's output, e.g. Open3D or
//! pymeshlab Poisson from `scripts/bench_poisson.py`) is scored the same way: vertical error
//! against the analytic road on the carriageway, over mesh samples within 25 cm of an input
//! point (Poisson solvers extrapolate beyond the data; that part is not scored for anyone).

#[path = "../tests/common/mod.rs"]
mod common;

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use tjy_cloud::KdTree;
use tjy_drive_sim::Scene;
use tjy_reconstructor::distance::{samples, ErrorStats, MeshDistance};
use tjy_reconstructor::surface::{reconstruct_surface, SurfaceConfig};
use tjy_reconstructor::Mesh;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Mesh samples on the carriageway within 25 cm of an input point.
fn scored_samples(mesh: &Mesh, scene: &Scene, tree: &KdTree) -> Vec<[f64; 3]> {
    samples(mesh)
        .into_iter()
        .filter(|p| common::carriageway(scene, p))
        .filter(|p| {
            let q = tree.to_local([p[0], p[1], p[2]]);
            tree.nearest(q).is_some_and(|n| n.dist2 <= 0.0625)
        })
        .collect()
}

fn scored(mesh: &Mesh, scene: &Scene, tree: &KdTree) -> ErrorStats {
    let d: Vec<f64> = scored_samples(mesh, scene, tree).iter().map(|p| p[2] - scene.height(p[0], p[1])).collect();
    ErrorStats::from_distances(&d)
}

fn read_mesh(path: &std::path::Path) -> Mesh {
    // OBJ (v / f lines) or ASCII/binary PLY through tjy_cloud (vertices) + faces by hand
    // is more than a bench needs: peers write OBJ.
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut m = Mesh::default();
    for line in text.lines() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("v") => {
                let v: Vec<f64> = it.take(3).map(|x| x.parse().unwrap_or(f64::NAN)).collect();
                m.vertices.push([v[0], v[1], v[2]]);
            }
            Some("f") => {
                let f: Vec<u32> =
                    it.map(|x| x.split('/').next().unwrap_or("0").parse::<u32>().unwrap_or(1) - 1).collect();
                for k in 1..f.len().saturating_sub(1) {
                    m.triangles.push([f[0], f[k], f[k + 1]]);
                }
            }
            _ => {}
        }
    }
    m
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = PathBuf::from(args.first().map(String::as_str).unwrap_or("out/bench_surface"));
    std::fs::create_dir_all(&out).expect("out dir");
    let d = common::demo_drive();
    let scene = Scene::generate(d.world.seed, &d.world.scene).expect("scene");
    let pts = common::of_class(&d.true_track, &[0, 1]);
    let tree = KdTree::from_f64(&pts);
    let base = SurfaceConfig::default();

    let meshes: Vec<&String> = args.iter().skip(1).collect();
    if meshes.is_empty() {
        sweep(&out, &pts, &scene, &tree, &base);
    }
    ours_and_peers(&out, &pts, &scene, &tree, base, &meshes);
}

/// Figure 18: voxel size against the error from the full-density reference.
fn sweep(out: &std::path::Path, pts: &[[f64; 3]], scene: &Scene, tree: &KdTree, base: &SurfaceConfig) {
    let reference = reconstruct_surface(pts, &SurfaceConfig { voxel_m: 0.0, cell_m: Some(0.12), ..base.clone() })
        .expect("reference");
    let mut csv =
        String::from("voxel_m,cell_m,points,triangles,seconds,mean_mm,p95_mm,rmse_mm,truth_rmse_mm,truth_p95_mm\n");
    for v in [0.04, 0.06, 0.08, 0.10, 0.12, 0.15, 0.20, 0.25, 0.30] {
        let cfg = SurfaceConfig { voxel_m: v, cell_m: Some(0.12f64.max(v)), ..base.clone() };
        let mut times = Vec::new();
        let mut last = None;
        for _ in 0..3 {
            let t = Instant::now();
            last = Some(reconstruct_surface(pts, &cfg).expect("surface"));
            times.push(t.elapsed().as_secs_f64());
        }
        let s = last.expect("ran");
        // Distance from the reference over the same scored region (a coarser grid's
        // footprint reaches past the reference's trimmed edges and closes holes the
        // reference leaves open: only samples over the reference's footprint count).
        let md = MeshDistance::new(&reference.mesh).expect("reference");
        let inside: Vec<[f64; 3]> = scored_samples(&s.mesh, scene, tree)
            .into_iter()
            .filter(|p| reference.grid.height(p[0], p[1]).is_some())
            .collect();
        let e = ErrorStats::from_distances(&md.distances(&inside));
        let t = scored(&s.mesh, scene, tree);
        csv += &format!(
            "{v},{},{},{},{:.4},{:.3},{:.3},{:.3},{:.3},{:.3}\n",
            s.stats.cell_m,
            s.stats.voxel_points,
            s.stats.triangles,
            median(times),
            e.mean_m * 1e3,
            e.p95_m * 1e3,
            e.rmse_m * 1e3,
            t.rmse_m * 1e3,
            t.p95_m * 1e3
        );
    }
    std::fs::write(out.join("fig18_voxel_sweep.csv"), &csv).expect("csv");
    eprint!("{csv}");
}

/// Ours on the peers' input, then every peer mesh, scored alike.
fn ours_and_peers(
    out: &std::path::Path,
    pts: &[[f64; 3]],
    scene: &Scene,
    tree: &KdTree,
    base: SurfaceConfig,
    meshes: &[&String],
) {
    // The peers' input: 12 cm voxel centroids with this crate's normals (binary PLY).
    let vox = tjy_cloud::voxel::voxel_centroids(pts, 0.12).expect("voxels").points;
    let vt = KdTree::from_f64(&vox);
    let normals = tjy_cloud::normals::estimate_normals(
        vt.points(),
        &vt,
        tjy_cloud::normals::NormalOptions {
            neighbours: tjy_cloud::kdtree::Neighbourhood::Knn(16),
            orient: tjy_cloud::normals::Orientation::PositiveZ,
        },
    )
    .expect("normals");
    let mut c = tjy_cloud::Cloud::from_xyz(vox.clone());
    c.normals = Some(normals.normals);
    tjy_cloud::write(out.join("road_points.ply"), &c, tjy_cloud::Encoding::Binary).expect("ply");

    // Ours on exactly those points (voxel 0: they are already centroids).
    let cfg = SurfaceConfig { voxel_m: 0.0, cell_m: Some(0.12), ..base };
    let mut times = Vec::new();
    let mut last = None;
    for _ in 0..5 {
        let t = Instant::now();
        last = Some(reconstruct_surface(&vox, &cfg).expect("surface"));
        times.push(t.elapsed().as_secs_f64());
    }
    let ours = last.expect("ran");
    let t = scored(&ours.mesh, scene, tree);
    let mut lines = vec![format!(
        "{{\"method\": \"tjy height-field screened Poisson (12 cm grid)\", \"points\": {}, \"seconds_median\": {:.4}, \"triangles\": {}, \"truth_rmse_mm\": {:.3}, \"truth_p95_mm\": {:.3}, \"scored_samples\": {}}}",
        vox.len(),
        median(times),
        ours.mesh.triangles.len(),
        t.rmse_m * 1e3,
        t.p95_m * 1e3,
        t.samples
    )];
    for m in meshes {
        let mesh = read_mesh(std::path::Path::new(m));
        let t = scored(&mesh, scene, tree);
        lines.push(format!(
            "{{\"method\": \"{m}\", \"triangles\": {}, \"truth_rmse_mm\": {:.3}, \"truth_p95_mm\": {:.3}, \"scored_samples\": {}}}",
            mesh.triangles.len(),
            t.rmse_m * 1e3,
            t.p95_m * 1e3,
            t.samples
        ));
    }
    let mut so = std::io::stdout();
    for l in lines {
        let _ = writeln!(so, "{l}");
    }
}
