//! GICP's covariance neighbour count `k` on the small_gicp pair (`cargo run --release -p
//! tjy_fuser --example k_scan`): ICP on 0.1 m voxels from identity, from the coarse result
//! and from the reference `T_target_source.txt`, and the whole `fuse()` with
//! `fine.neighbours = k`; point-to-plane and point-to-point beside them. Figures in
//! BENCHMARKS.md ("fuser").

#![allow(clippy::unwrap_used)]
use nalgebra::Isometry3;
use tjy_fuser::icp::{register, IcpOptions};
use tjy_fuser::transform::{from_row_major, rotation_difference_rad, translation_difference_m};
use tjy_fuser::{fuse, FuseConfig, Method, NoClock};

fn main() {
    let d = tjy_graph::testing::data_dir().join("registration").join("small_gicp");
    let source = tjy_cloud::read(d.join("source.ply")).unwrap();
    let target = tjy_cloud::read(d.join("target.ply")).unwrap();
    let txt = std::fs::read_to_string(d.join("T_target_source.txt")).unwrap();
    let v: Vec<f64> = txt.split_whitespace().map(|x| x.parse().unwrap()).collect();
    let truth = from_row_major(&v.try_into().unwrap()).unwrap();
    let e = |t: &Isometry3<f64>| {
        format!(
            "{:.4} deg {:.2} mm",
            rotation_difference_rad(t, &truth).to_degrees(),
            translation_difference_m(t, &truth) * 1e3
        )
    };
    let s = tjy_cloud::voxel::voxel_centroids(&source.xyz, 0.1).unwrap().points;
    let q = tjy_cloud::voxel::voxel_centroids(&target.xyz, 0.1).unwrap().points;
    println!(
        "{} + {} points; truth angle {:.3} deg, |t| {:.3} m",
        s.len(),
        q.len(),
        truth.rotation.angle().to_degrees(),
        truth.translation.vector.norm()
    );
    let f20 = fuse(&source, &target, &FuseConfig::default(), &NoClock).unwrap();
    let c = f20.report.coarse.transform_target_from_source.unwrap();
    let coarse = from_row_major(&std::array::from_fn(|i| c[i / 4][i % 4])).unwrap();
    println!("coarse: {}", e(&coarse));
    for k in [5, 8, 10, 12, 15, 20, 30] {
        let o = IcpOptions { method: Method::Gicp, max_correspondence_m: 1.0, neighbours: k, ..IcpOptions::default() };
        let a = register(&s, &q, &Isometry3::identity(), &o).unwrap();
        let b = register(&s, &q, &coarse, &o).unwrap();
        let tr = register(&s, &q, &truth, &o).unwrap();
        let mut cfg = FuseConfig::default();
        cfg.fine.neighbours = k;
        let f = fuse(&source, &target, &cfg, &NoClock).unwrap();
        println!(
            "k {k:2}: from identity {} ({} it, rmse {:.4}); from coarse {} ({} it); from truth {} ; fuse {} (fine rmse {:.4}, {} it)",
            e(&a.target_from_source), a.iterations, a.rmse_m, e(&b.target_from_source), b.iterations, e(&tr.target_from_source),
            e(&f.target_from_source), f.report.fine[0].rmse_m, f.report.fine[0].iterations
        );
    }
    for m in [Method::PointToPlane, Method::PointToPoint] {
        let o = IcpOptions { method: m, max_correspondence_m: 1.0, ..IcpOptions::default() };
        let a = register(&s, &q, &Isometry3::identity(), &o).unwrap();
        println!("{m}: from identity {}", e(&a.target_from_source));
    }
}
