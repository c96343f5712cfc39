//! Road surface accuracy on the shipped test-world drive (`bags/demo_drive`, 1 cm range
//! noise): the drive georeferenced by lidar_ingest, its road points (road surface and
//! marking, by the per-ray truth labels) reconstructed at a 12 cm voxel, and compared with
//! (a) the true analytic road surface of the scene and (b) the reconstruction from every
//! point (the paper's measure, Figure 18: downsampled model vs full-density reference).

mod common;

use tjy_drive_sim::Scene;
use tjy_reconstructor::distance::{mesh_error, samples, ErrorStats};
use tjy_reconstructor::surface::{reconstruct_surface, SurfaceConfig};

struct Drive {
    estimated: Vec<[f64; 3]>,
    true_track: Vec<[f64; 3]>,
    scene: Scene,
}

/// Road points (class 0 or 1) of the demo drive, both georeferencings.
fn drive() -> Drive {
    let d = common::demo_drive();
    let scene = Scene::generate(d.world.seed, &d.world.scene).expect("scene");
    Drive {
        estimated: common::of_class(&d.estimated, &[0, 1]),
        true_track: common::of_class(&d.true_track, &[0, 1]),
        scene,
    }
}

/// Vertical distance of the mesh samples from the true height function (the road is
/// within 2° of level, so this is the normal distance to 0.1%).
fn vs_truth(mesh: &tjy_reconstructor::Mesh, scene: &Scene) -> ErrorStats {
    let d: Vec<f64> = samples(mesh)
        .iter()
        .filter(|p| common::carriageway(scene, p))
        .map(|p| p[2] - scene.height(p[0], p[1]))
        .collect();
    ErrorStats::from_distances(&d)
}

#[test]
fn road_surface_accuracy_on_the_demo_drive() {
    let d = drive();
    assert!(d.estimated.len() > 50_000, "{} road points", d.estimated.len());
    let cfg = SurfaceConfig::default();
    let mut figures = Vec::new();
    for (name, pts) in [("true trajectory", &d.true_track), ("estimated trajectory", &d.estimated)] {
        let model = reconstruct_surface(pts, &cfg).expect("surface");
        // The full-density reference: every point, the same grid.
        let reference =
            reconstruct_surface(pts, &SurfaceConfig { voxel_m: 0.0, cell_m: Some(cfg.voxel_m), ..cfg.clone() })
                .expect("reference");
        // The lightweight level of detail scene.glb carries.
        let lod = reconstruct_surface(pts, &SurfaceConfig { simplify_m: 0.01, ..cfg.clone() }).expect("lod");
        let truth = vs_truth(&model.mesh, &d.scene);
        let paper = mesh_error(&model.mesh, &reference.mesh).expect("error");
        let ref_truth = vs_truth(&reference.mesh, &d.scene);
        let lod_truth = vs_truth(&lod.mesh, &d.scene);
        eprintln!(
            "{name}: {} road points -> {} voxels, {} triangles, {:.2} s, CG {} its\n  \
             vs analytic: rmse {:.2} mm mean {:.2} p95 {:.2} max {:.2}\n  \
             vs full-density reference: mean {:.2} mm p95 {:.2} rmse {:.2}; reference vs analytic rmse {:.2} mm\n  \
             LOD (1 cm simplification): {} triangles, vs analytic rmse {:.2} mm p95 {:.2}",
            pts.len(),
            model.stats.voxel_points,
            model.stats.triangles,
            model.stats.seconds,
            model.stats.cg_iterations,
            truth.rmse_m * 1e3,
            truth.mean_m * 1e3,
            truth.p95_m * 1e3,
            truth.max_m * 1e3,
            paper.mean_m * 1e3,
            paper.p95_m * 1e3,
            paper.rmse_m * 1e3,
            ref_truth.rmse_m * 1e3,
            lod.stats.triangles,
            lod_truth.rmse_m * 1e3,
            lod_truth.p95_m * 1e3,
        );
        figures.push((truth, paper, lod.stats.triangles as f64 / model.stats.triangles as f64, lod_truth));
    }
    // Scanner noise only (1 cm range noise, true trajectory): the figures.
    let (truth, paper, lod_ratio, lod_truth) = figures[0];
    assert!(truth.rmse_m <= 0.005, "RMSE vs the analytic surface {:.2} mm > 5 mm", truth.rmse_m * 1e3);
    assert!(paper.mean_m <= 0.00183, "mean vs full-density reference {:.2} mm > 1.83 mm", paper.mean_m * 1e3);
    assert!(paper.p95_m <= 0.0063, "p95 vs full-density reference {:.2} mm > 6.3 mm", paper.p95_m * 1e3);
    assert!(lod_ratio <= 0.15, "LOD keeps {:.0}% of the triangles", lod_ratio * 100.0);
    assert!(lod_truth.rmse_m <= 0.008, "LOD RMSE {:.2} mm", lod_truth.rmse_m * 1e3);
    // Through lidar_ingest's estimated trajectory the georeferencing error (~1.4x the
    // scanner noise, issue 5) adds to it: the surface cannot be better than its points.
    let (truth, paper, _, _) = figures[1];
    assert!(truth.rmse_m <= 0.010, "estimated trajectory: RMSE {:.2} mm > 10 mm", truth.rmse_m * 1e3);
    assert!(paper.mean_m <= 0.00183, "estimated trajectory: mean vs reference {:.2} mm", paper.mean_m * 1e3);
}
