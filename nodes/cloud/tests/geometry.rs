//! Oracle tests for the geometry modules: every spatial query against a brute-force scan on
//! awkward clouds (many duplicates, exact distance ties on grids, ±1e6 spread, fewer points
//! than k, empty, one point, collinear, NaN), analytic surfaces for normals and FPFH, and
//! the determinism contract: the same input gives bit-identical output on 1 thread and on
//! the default pool.

// A failed unwrap here is a failed test.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;

use tjy_cloud::cluster::{euclidean_clusters, region_growing, Clusters, EuclideanOptions, RegionGrowingOptions};
use tjy_cloud::filter::{statistical_outlier_removal, SorOptions};
use tjy_cloud::fpfh::{compute_fpfh, Fpfh, FpfhOptions, FpfhVariant, FPFH_BINS};
use tjy_cloud::kdtree::{indexable, squared_distance, Neighbourhood};
use tjy_cloud::normals::{estimate_normals, NormalOptions, Normals, Orientation, FALLBACK_NORMAL};
use tjy_cloud::voxel::{voxel_centroids, voxel_nearest_indices, Voxels};
use tjy_cloud::{GeomError, KdTree, KnnTable, Neighbour};

/// splitmix64: a seeded generator small enough to read.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[lo, hi)`.
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn point(&mut self, lo: f64, hi: f64) -> [f32; 3] {
        [0, 1, 2].map(|_| self.uniform(lo, hi) as f32)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

fn cloud(seed: u64, n: usize, lo: f64, hi: f64) -> Vec<[f32; 3]> {
    let mut rng = Rng(seed);
    (0..n).map(|_| rng.point(lo, hi)).collect()
}

/// An integer grid: every query on it has many exactly tied neighbours.
fn grid(n: usize) -> Vec<[f32; 3]> {
    let mut v = Vec::new();
    for x in 0..n {
        for y in 0..n {
            for z in 0..n {
                v.push([x as f32, y as f32, z as f32]);
            }
        }
    }
    v
}

fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("thread pool").install(f)
}

// ---- brute-force oracles -------------------------------------------------------------

fn brute_all(pts: &[[f32; 3]], q: [f32; 3]) -> Vec<Neighbour> {
    if !indexable(q) {
        return Vec::new();
    }
    let mut all: Vec<Neighbour> = (0..pts.len())
        .filter(|&i| indexable(pts[i]))
        .map(|i| Neighbour { index: i as u32, dist2: squared_distance(q, pts[i]) })
        .collect();
    all.sort_by(|a, b| a.dist2.total_cmp(&b.dist2).then(a.index.cmp(&b.index)));
    all
}

fn brute_knn(pts: &[[f32; 3]], q: [f32; 3], k: usize) -> Vec<Neighbour> {
    let mut v = brute_all(pts, q);
    v.truncate(k);
    v
}

fn brute_radius(pts: &[[f32; 3]], q: [f32; 3], r: f32) -> Vec<Neighbour> {
    let mut v = brute_all(pts, q);
    v.retain(|n| n.dist2 <= r * r);
    v
}

fn check_knn(pts: &[[f32; 3]], queries: &[[f32; 3]], ks: &[usize]) {
    let tree = KdTree::new(pts);
    for &k in ks {
        for (qi, &q) in queries.iter().enumerate() {
            assert_eq!(tree.knn(q, k), brute_knn(pts, q, k), "query {qi} {q:?} k={k}");
        }
    }
}

fn check_radius(pts: &[[f32; 3]], queries: &[[f32; 3]], radii: &[f32]) {
    let tree = KdTree::new(pts);
    for &r in radii {
        for (qi, &q) in queries.iter().enumerate() {
            let want = brute_radius(pts, q, r);
            assert_eq!(tree.radius(q, r), want, "query {qi} {q:?} r={r}");
            assert_eq!(tree.nearest_within(q, r), want.first().copied(), "nearest_within: query {qi} {q:?} r={r}");
            let nearest = brute_all(pts, q).first().map_or(0, |n| n.index);
            for near in [0, (qi * 7919) as u32 % pts.len().max(1) as u32, nearest, u32::MAX] {
                assert_eq!(
                    tree.nearest_within_from(q, r, near),
                    want.first().copied(),
                    "nearest_within_from: query {qi} {q:?} r={r} near={near}"
                );
            }
            for k in [1, 3, 30] {
                let hybrid: Vec<Neighbour> = brute_knn(pts, q, k).into_iter().filter(|n| n.dist2 <= r * r).collect();
                assert_eq!(tree.knn_within(q, k, r), hybrid, "knn_within: query {qi} {q:?} k={k} r={r}");
            }
        }
    }
}

// ---- KdTree --------------------------------------------------------------------------

#[test]
fn knn_matches_brute_force_on_seeded_random_clouds() {
    for seed in 1..=4 {
        let pts = cloud(seed, 3000, -5.0, 5.0);
        let mut queries: Vec<[f32; 3]> = pts.iter().step_by(37).copied().collect();
        queries.extend(cloud(seed + 100, 50, -7.0, 7.0));
        check_knn(&pts, &queries, &[1, 2, 7, 16, 64]);
        check_radius(&pts, &queries, &[0.0, 0.3, 1.0]);
    }
}

#[test]
fn ties_on_a_grid_are_broken_by_index() {
    let pts = grid(8);
    // On grid nodes, at cell centres and off-grid: 6 neighbours at 1, 12 at √2, 8 at √3...
    let mut queries: Vec<[f32; 3]> = pts.iter().step_by(7).copied().collect();
    queries.extend([[3.5, 3.5, 3.5], [0.5, 0.5, 0.0], [-1.0, -1.0, -1.0], [3.0, 3.0, 3.5]]);
    check_knn(&pts, &queries, &[1, 3, 6, 7, 19, 27, 100]);
    // Radii exactly on shells: the boundary is included.
    check_radius(&pts, &queries, &[1.0, 2f32.sqrt(), 2.0]);
}

#[test]
fn ten_thousand_identical_points() {
    let pts = vec![[1.5f32, -2.0, 3.25]; 10_000];
    let tree = KdTree::new(&pts);
    let q = [1.5, -2.0, 3.25];
    let want: Vec<Neighbour> = (0..16).map(|i| Neighbour { index: i, dist2: 0.0 }).collect();
    assert_eq!(tree.knn(q, 16), want);
    assert_eq!(tree.knn([2.5, -2.0, 3.25], 3).iter().map(|n| n.index).collect::<Vec<_>>(), vec![0, 1, 2]);
    assert_eq!(tree.radius(q, 0.0).len(), 10_000);
    assert_eq!(tree.nearest([0.0; 3]).map(|n| n.index), Some(0));
    let table = tree.knn_batch(&pts, 4);
    assert!(table.indices.chunks(4).all(|r| r == [0, 1, 2, 3]));
    assert!(table.dist2.iter().all(|d| *d == 0.0));
}

#[test]
fn duplicates_mixed_with_distinct_points() {
    let mut rng = Rng(7);
    let base = cloud(7, 300, 0.0, 1.0);
    let mut pts = Vec::new();
    for _ in 0..1500 {
        pts.push(base[rng.below(base.len())]);
    }
    let queries: Vec<[f32; 3]> = base.iter().step_by(5).copied().chain(cloud(8, 20, -0.5, 1.5)).collect();
    check_knn(&pts, &queries, &[1, 5, 16, 40]);
    check_radius(&pts, &queries, &[0.0, 0.05, 0.2]);
}

#[test]
fn spread_of_plus_minus_1e6() {
    let mut pts = cloud(11, 2000, -1e6, 1e6);
    // Clusters of close points far out: neighbours differ at the f32 quantum there.
    let mut rng = Rng(12);
    for _ in 0..500 {
        let c = pts[rng.below(200)];
        pts.push([c[0] + rng.uniform(-1.0, 1.0) as f32, c[1], c[2] + 0.0625]);
    }
    let queries: Vec<[f32; 3]> = pts.iter().step_by(11).copied().collect();
    check_knn(&pts, &queries, &[1, 4, 16]);
    check_radius(&pts, &queries, &[1.0, 1e5]);
}

#[test]
fn from_f64_at_utm_coordinates() {
    let mut rng = Rng(13);
    let pts64: Vec<[f64; 3]> = (0..2000)
        .map(|_| [500_000.0 + rng.uniform(0.0, 50.0), 4_100_000.0 + rng.uniform(0.0, 50.0), rng.uniform(0.0, 5.0)])
        .collect();
    let tree = KdTree::from_f64(&pts64);
    assert_eq!(tree.offset(), {
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in &pts64 {
            for d in 0..3 {
                lo[d] = lo[d].min(p[d]);
                hi[d] = hi[d].max(p[d]);
            }
        }
        [0, 1, 2].map(|d| 0.5 * (lo[d] + hi[d]))
    });
    for (qi, q) in pts64.iter().enumerate().step_by(17) {
        let got = tree.knn(tree.to_local(*q), 8);
        // The same neighbours as an f64 brute force, and distances to 1e-5 m.
        let mut want: Vec<(f64, usize)> =
            pts64.iter().enumerate().map(|(i, p)| ((0..3).map(|d| (p[d] - q[d]).powi(2)).sum::<f64>(), i)).collect();
        want.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(g.index as usize, w.1, "query {qi}");
            assert!((f64::from(g.dist2).sqrt() - w.0.sqrt()).abs() < 1e-5, "query {qi}: {g:?} {w:?}");
        }
    }
}

#[test]
fn fewer_points_than_k_and_batch_padding() {
    let pts = [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 3.0, 0.0]];
    check_knn(&pts, &[[0.1, 0.0, 0.0], [5.0, 5.0, 5.0]], &[3, 4, 100]);
    let tree = KdTree::new(&pts);
    assert_eq!(tree.knn([0.1, 0.0, 0.0], 10).len(), 3);
    let table = tree.knn_batch(&[[0.1, 0.0, 0.0], [f32::NAN, 0.0, 0.0]], 5);
    assert_eq!((table.k, table.len()), (5, 2));
    let (idx, d2) = table.row(0);
    assert_eq!(idx, [0, 1, 2, 2, 2]);
    assert_eq!(d2[2..], [d2[2]; 3]);
    let (idx, d2) = table.row(1);
    assert_eq!(idx, [KnnTable::MISSING; 5]);
    assert!(d2.iter().all(|d| *d == f32::INFINITY));
}

#[test]
fn empty_cloud_single_point_and_k_zero() {
    let empty = KdTree::new(&[]);
    assert!(empty.is_empty() && empty.indexed_len() == 0);
    assert!(empty.knn([0.0; 3], 5).is_empty());
    assert!(empty.radius([0.0; 3], 1.0).is_empty());
    assert_eq!(empty.nearest([0.0; 3]), None);
    let table = empty.knn_batch(&[[0.0; 3]], 2);
    assert_eq!(table.indices, vec![KnnTable::MISSING; 2]);
    assert!(empty.knn_batch(&[], 3).is_empty());
    let rt = empty.radius_batch(&[[0.0; 3], [1.0; 3]], 1.0);
    assert_eq!((rt.len(), rt.row(1).0.len()), (2, 0));
    let nan_only = KdTree::new(&[[f32::NAN; 3]]);
    assert!(nan_only.knn([0.0; 3], 1).is_empty());

    let one = KdTree::new(&[[1.0, 2.0, 3.0]]);
    assert_eq!(one.knn([1.0, 2.0, 4.0], 3), vec![Neighbour { index: 0, dist2: 1.0 }]);
    assert_eq!(one.radius([1.0, 2.0, 4.0], 0.5), vec![]);
    assert!(one.knn([1.0, 2.0, 4.0], 0).is_empty());
    let t0 = one.knn_batch(&[[0.0; 3]], 0);
    assert_eq!((t0.len(), t0.indices.len()), (1, 0));
    assert_eq!(one.knn_within([1.0, 2.0, 4.0], 5, 1.0).len(), 1);
    assert!(one.knn_within([1.0, 2.0, 4.0], 5, 0.9).is_empty());
}

#[test]
fn collinear_points_and_bad_points() {
    let mut pts: Vec<[f32; 3]> = (0..200).map(|i| [i as f32 * 0.25, 0.0, 0.0]).collect();
    pts[17] = [f32::NAN, 0.0, 0.0];
    pts[40] = [f32::INFINITY, 1.0, 1.0];
    pts[41] = [0.0, f32::NEG_INFINITY, 1.0];
    let queries = [[10.0, 0.0, 0.0], [10.125, 0.0, 0.0], [4.25, 0.0, 0.0], [-3.0, 1.0, 0.0], [f32::NAN, 0.0, 0.0]];
    check_knn(&pts, &queries, &[1, 2, 3, 10, 300]);
    check_radius(&pts, &queries, &[0.25, 1.0, 1000.0]);
    let tree = KdTree::new(&pts);
    assert_eq!(tree.indexed_len(), 197);
    assert!(tree.knn([10.0, f32::INFINITY, 0.0], 3).is_empty());
}

#[test]
fn batches_equal_single_queries() {
    // Above the size where batches schedule queries in spatial order.
    let pts = cloud(21, 6000, 0.0, 4.0);
    let tree = KdTree::new(&pts);
    let table = tree.knn_batch(&pts, 9);
    let rt = tree.radius_batch(&pts, 0.3);
    for i in (0..pts.len()).step_by(13) {
        let want = tree.knn(pts[i], 9);
        let (idx, d2) = table.row(i);
        assert_eq!(idx, want.iter().map(|n| n.index).collect::<Vec<_>>());
        assert_eq!(d2, want.iter().map(|n| n.dist2).collect::<Vec<_>>());
        let want = tree.radius(pts[i], 0.3);
        assert_eq!(rt.row(i).0, want.iter().map(|n| n.index).collect::<Vec<_>>());
    }
}

// ---- voxel grid ----------------------------------------------------------------------

fn brute_voxels(pts: &[[f64; 3]], leaf: f64) -> BTreeMap<[i64; 3], Vec<usize>> {
    let mut m: BTreeMap<[i64; 3], Vec<usize>> = BTreeMap::new();
    for (i, p) in pts.iter().enumerate() {
        if p.iter().all(|c| c.is_finite()) {
            m.entry(p.map(|c| (c / leaf).floor() as i64)).or_default().push(i);
        }
    }
    m
}

fn check_voxels(pts: &[[f64; 3]], leaf: f64, tol: f64) {
    let v: Voxels = voxel_centroids(pts, leaf).unwrap();
    let want = brute_voxels(pts, leaf);
    assert_eq!(v.keys, want.keys().copied().collect::<Vec<_>>());
    assert_eq!(v.skipped, pts.len() - want.values().map(Vec::len).sum::<usize>());
    let nearest = voxel_nearest_indices(pts, leaf).unwrap();
    for (j, members) in want.values().enumerate() {
        assert_eq!(v.counts[j] as usize, members.len());
        assert_eq!(v.first_index[j], members[0]);
        let c: [f64; 3] = [0, 1, 2].map(|d| members.iter().map(|&i| pts[i][d]).sum::<f64>() / members.len() as f64);
        for d in 0..3 {
            assert!((v.points[j][d] - c[d]).abs() <= tol, "voxel {j}: {:?} vs {c:?}", v.points[j]);
        }
        // The nearest member to the (library's) centroid, smallest index among ties.
        let cj = v.points[j];
        let d2 = |i: usize| (0..3).map(|d| (pts[i][d] - cj[d]).powi(2)).sum::<f64>();
        let best = members.iter().copied().min_by(|&a, &b| d2(a).total_cmp(&d2(b)).then(a.cmp(&b))).unwrap();
        assert_eq!(nearest[j], best, "voxel {j}");
    }
}

#[test]
fn voxel_grid_matches_brute_force() {
    let mut rng = Rng(31);
    let mut pts: Vec<[f64; 3]> = (0..5000).map(|_| [0, 1, 2].map(|_| rng.uniform(-3.0, 3.0))).collect();
    pts[10] = [f64::NAN, 0.0, 0.0];
    pts[11] = [0.0, f64::INFINITY, 0.0];
    pts.extend_from_slice(&[[0.5, 0.5, 0.5]; 20]); // duplicates and exact voxel edges
    pts.push([-0.0, 0.0, 0.0]);
    check_voxels(&pts, 0.5, 1e-12);
    check_voxels(&pts, 0.07, 1e-12);
    check_voxels(&pts, 100.0, 1e-12);
    let f32pts: Vec<[f32; 3]> = pts.iter().map(|p| p.map(|c| c as f32)).collect();
    assert_eq!(voxel_centroids(&f32pts, 0.5).unwrap().len(), voxel_centroids(&pts, 0.5).unwrap().len());
}

#[test]
fn voxel_grid_at_plus_minus_1e6() {
    let mut rng = Rng(32);
    let pts: Vec<[f64; 3]> = (0..3000)
        .map(|i| {
            let s = if i % 2 == 0 { 1e6 } else { -1e6 };
            [s + rng.uniform(0.0, 2.0), s + rng.uniform(0.0, 2.0), rng.uniform(0.0, 1.0)]
        })
        .collect();
    // Naive sums of 1e6-sized values would be off by ~1e-10 m; centroids stay within 1e-9.
    check_voxels(&pts, 0.25, 1e-9);
}

#[test]
fn voxel_errors_and_empty_input() {
    let pts = [[0.0f64, 0.0, 0.0]];
    for leaf in [0.0, -0.1, f64::NAN, f64::INFINITY] {
        assert!(matches!(voxel_centroids(&pts, leaf), Err(GeomError::InvalidParameter { name: "leaf_m", .. })));
    }
    let far = [[0.0f64, 0.0, 0.0], [1e17, 0.0, 0.0], [0.0, -1e18, 0.0]];
    assert_eq!(voxel_centroids(&far, 1e-3), Err(GeomError::VoxelIndexOverflow { coordinate: 1e17, leaf_m: 1e-3 }));
    let none: [[f64; 3]; 0] = [];
    assert!(voxel_centroids(&none, 1.0).unwrap().is_empty());
    assert!(voxel_nearest_indices(&none, 1.0).unwrap().is_empty());
}

// ---- normals -------------------------------------------------------------------------

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn fibonacci_sphere(n: usize, centre: [f32; 3], r: f32) -> Vec<[f32; 3]> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let rad = (1.0 - y * y).sqrt();
            let t = golden * i as f64;
            let u = [rad * t.cos(), y, rad * t.sin()];
            [0, 1, 2].map(|d| centre[d] + r * u[d] as f32)
        })
        .collect()
}

#[test]
fn normals_of_a_tilted_plane() {
    // z = 0.3x − 0.2y + 1, jittered in-plane.
    let mut rng = Rng(41);
    let pts: Vec<[f32; 3]> = (0..3000)
        .map(|_| {
            let (x, y) = (rng.uniform(-5.0, 5.0), rng.uniform(-5.0, 5.0));
            [x as f32, y as f32, (0.3 * x - 0.2 * y + 1.0) as f32]
        })
        .collect();
    let len = (0.3f32 * 0.3 + 0.2 * 0.2 + 1.0).sqrt();
    let up = [-0.3 / len, 0.2 / len, 1.0 / len];
    let tree = KdTree::new(&pts);
    for neighbours in
        [Neighbourhood::Knn(16), Neighbourhood::Radius(0.6), Neighbourhood::Hybrid { radius: 0.6, max_nn: 10 }]
    {
        let n = estimate_normals(&pts, &tree, NormalOptions { neighbours, orient: Orientation::PositiveZ }).unwrap();
        assert_eq!(n.degenerate, 0, "{neighbours:?}");
        for (i, (v, c)) in n.normals.iter().zip(&n.curvature).enumerate() {
            assert!(dot(*v, up) > 1.0 - 1e-5, "{neighbours:?} point {i}: {v:?}");
            assert!(c.abs() < 1e-5, "{neighbours:?} point {i}: curvature {c}");
            assert!((dot(*v, *v) - 1.0).abs() < 1e-6);
        }
        // A viewpoint below the plane flips every normal.
        let below = NormalOptions { neighbours, orient: Orientation::TowardsViewpoint([0.0, 0.0, -100.0]) };
        let n = estimate_normals(&pts, &tree, below).unwrap();
        assert!(n.normals.iter().all(|v| dot(*v, up) < -1.0 + 1e-5));
    }
}

#[test]
fn normals_of_a_sphere_are_radial() {
    let centre = [1.0, -2.0, 3.0];
    let r = 2.0;
    let pts = fibonacci_sphere(4000, centre, r);
    let tree = KdTree::new(&pts);
    let opts = NormalOptions { neighbours: Neighbourhood::Knn(16), orient: Orientation::TowardsViewpoint(centre) };
    let n = estimate_normals(&pts, &tree, opts).unwrap();
    assert_eq!(n.degenerate, 0);
    for (i, (p, v)) in pts.iter().zip(&n.normals).enumerate() {
        let radial = [0, 1, 2].map(|d| (p[d] - centre[d]) / r);
        // Towards the centre means inward: the outward normal is its negation.
        assert!(dot(*v, radial) < -0.999, "point {i}: {v:?} vs {radial:?}");
        // Curvature of a sphere patch: small but positive.
        assert!(n.curvature[i] > 0.0 && n.curvature[i] < 0.02, "point {i}: {}", n.curvature[i]);
    }
    // A viewpoint far outside orients the near side outwards.
    let outside =
        NormalOptions { neighbours: Neighbourhood::Knn(16), orient: Orientation::TowardsViewpoint([1.0, -2.0, 100.0]) };
    let n = estimate_normals(&pts, &tree, outside).unwrap();
    for (p, v) in pts.iter().zip(&n.normals).filter(|(p, _)| p[2] > centre[2] + 1.0) {
        assert!(dot(*v, [0, 1, 2].map(|d| (p[d] - centre[d]) / r)) > 0.999);
    }
}

#[test]
fn degenerate_neighbourhoods_get_the_fallback() {
    let mut pts: Vec<[f32; 3]> = (0..30).map(|i| [i as f32, 2.0 * i as f32, 0.0]).collect(); // a line
    pts.extend([[100.0, 100.0, 100.0]; 5]); // coincident
    pts.push([f32::NAN, 0.0, 0.0]);
    let tree = KdTree::new(&pts);
    let opts =
        NormalOptions { neighbours: Neighbourhood::Knn(4), orient: Orientation::TowardsViewpoint([0.0, 0.0, -1.0]) };
    let n = estimate_normals(&pts, &tree, opts).unwrap();
    assert_eq!(n.degenerate, pts.len());
    assert!(n.curvature.iter().all(|c| *c == 0.0));
    // The fallback is oriented like any normal (here towards z = -1, where possible).
    assert_eq!(n.normals[0], FALLBACK_NORMAL.map(|c| -c));
    assert_eq!(n.normals[35], FALLBACK_NORMAL);
    // Fewer than 3 neighbours.
    let two = KdTree::new(&pts[..2]);
    let n = estimate_normals(
        &pts[..2],
        &two,
        NormalOptions { neighbours: Neighbourhood::Knn(10), orient: Orientation::None },
    )
    .unwrap();
    assert_eq!((n.degenerate, n.normals[0]), (2, FALLBACK_NORMAL));
    // Bad parameters are errors.
    for neighbours in
        [Neighbourhood::Knn(0), Neighbourhood::Radius(-1.0), Neighbourhood::Hybrid { radius: f32::NAN, max_nn: 3 }]
    {
        let e = estimate_normals(&pts, &tree, NormalOptions { neighbours, orient: Orientation::None });
        assert!(matches!(e, Err(GeomError::InvalidParameter { .. })), "{neighbours:?}");
    }
    let e = estimate_normals(
        &pts,
        &tree,
        NormalOptions { neighbours: Neighbourhood::Knn(3), orient: Orientation::TowardsViewpoint([f32::NAN; 3]) },
    );
    assert!(e.is_err());
    // Empty input.
    let empty = KdTree::new(&[]);
    let n =
        estimate_normals(&[], &empty, NormalOptions { neighbours: Neighbourhood::Knn(3), orient: Orientation::None })
            .unwrap();
    assert!(n.normals.is_empty());
}

// ---- FPFH ----------------------------------------------------------------------------

/// A bumpy surface patch with points on a 2^-10 m lattice, so that the exact transforms
/// below (quarter turns, lattice translations) move every coordinate without rounding.
fn bumpy_patch(seed: u64, n: usize) -> Vec<[f32; 3]> {
    let mut rng = Rng(seed);
    let q = |v: f64| ((v * 1024.0).round() / 1024.0) as f32;
    (0..n)
        .map(|_| {
            let (x, y) = (rng.uniform(0.0, 2.0), rng.uniform(0.0, 2.0));
            [q(x), q(y), q(0.3 * (2.0 * x).sin() * (3.0 * y).cos())]
        })
        .collect()
}

fn fpfh_of(pts: &[[f32; 3]], viewpoint: [f32; 3], variant: FpfhVariant) -> (Normals, Vec<Fpfh>) {
    let tree = KdTree::new(pts);
    let n = estimate_normals(
        pts,
        &tree,
        NormalOptions { neighbours: Neighbourhood::Knn(16), orient: Orientation::TowardsViewpoint(viewpoint) },
    )
    .unwrap();
    let f = compute_fpfh(&tree, &n.normals, FpfhOptions { neighbours: Neighbourhood::Knn(30), variant }).unwrap();
    (n, f)
}

fn max_abs_diff(a: &Fpfh, b: &Fpfh) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn fpfh_is_invariant_to_an_exact_rigid_transform() {
    let pts = bumpy_patch(51, 1500);
    let view = [1.0, 1.0, 5.0];
    // A quarter turn about x, then about z, then a lattice translation: exact in f32.
    let t = |p: [f32; 3]| {
        let (x, y, z) = (p[0], -p[2], p[1]);
        [-y + 10.0, x - 5.0, z + 3.0]
    };
    let moved: Vec<[f32; 3]> = pts.iter().map(|p| t(*p)).collect();
    for variant in [FpfhVariant::Open3d, FpfhVariant::Pcl] {
        let (_, a) = fpfh_of(&pts, view, variant);
        let (_, b) = fpfh_of(&moved, t(view), variant);
        for (i, (fa, fb)) in a.iter().zip(&b).enumerate() {
            assert!(max_abs_diff(fa, fb) < 1e-3, "{variant:?} point {i}: {fa:?} vs {fb:?}");
        }
    }
}

#[test]
fn fpfh_under_a_general_rotation() {
    // A generic rotation rounds every coordinate (~1e-7 m) and so can move a pair feature
    // that sits on a bin edge into the next bin: nearly all descriptors agree to 1e-3, the
    // rest by at most a few bin increments. Normals rotate with the cloud.
    let pts = bumpy_patch(52, 1500);
    let view = [1.0f32, 1.0, 5.0];
    let (ax, ang) = ([1.0f64, 2.0, 2.0].map(|c| c / 3.0), 0.7f64);
    let (s, c) = ang.sin_cos();
    let rot = |p: [f32; 3]| -> [f64; 3] {
        let v = p.map(f64::from);
        let d = ax[0] * v[0] + ax[1] * v[1] + ax[2] * v[2];
        let x = [ax[1] * v[2] - ax[2] * v[1], ax[2] * v[0] - ax[0] * v[2], ax[0] * v[1] - ax[1] * v[0]];
        [0, 1, 2].map(|k| v[k] * c + x[k] * s + ax[k] * d * (1.0 - c))
    };
    let shift = [500_000.0, 4_000_000.0, 50.0];
    let moved64: Vec<[f64; 3]> = pts
        .iter()
        .map(|p| {
            let r = rot(*p);
            [0, 1, 2].map(|k| r[k] + shift[k])
        })
        .collect();
    let tree_a = KdTree::new(&pts);
    let tree_b = KdTree::from_f64(&moved64);
    let view_b = tree_b.to_local({
        let r = rot(view);
        [0, 1, 2].map(|k| r[k] + shift[k])
    });
    let opts = |v| NormalOptions { neighbours: Neighbourhood::Knn(16), orient: Orientation::TowardsViewpoint(v) };
    let na = estimate_normals(tree_a.points(), &tree_a, opts(view)).unwrap();
    let nb = estimate_normals(tree_b.points(), &tree_b, opts(view_b)).unwrap();
    for (a, b) in na.normals.iter().zip(&nb.normals) {
        let ra = rot(*a).map(|c| c as f32);
        assert!(dot(ra, *b) > 1.0 - 1e-5, "{ra:?} vs {b:?}");
    }
    let fo = FpfhOptions { neighbours: Neighbourhood::Knn(30), variant: FpfhVariant::Open3d };
    let fa = compute_fpfh(&tree_a, &na.normals, fo).unwrap();
    let fb = compute_fpfh(&tree_b, &nb.normals, fo).unwrap();
    let close = fa.iter().zip(&fb).filter(|(a, b)| max_abs_diff(a, b) < 1e-3).count();
    assert!(close * 100 >= fa.len() * 99, "{close} of {} within 1e-3", fa.len());
    for (a, b) in fa.iter().zip(&fb) {
        assert!(a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f32>() < 30.0);
    }
}

#[test]
fn fpfh_sums_and_a_flat_plane() {
    let pts = bumpy_patch(53, 800);
    for (variant, total) in [(FpfhVariant::Open3d, 600.0), (FpfhVariant::Pcl, 300.0)] {
        let (_, f) = fpfh_of(&pts, [1.0, 1.0, 5.0], variant);
        for (i, h) in f.iter().enumerate() {
            let sub = [0, 1, 2].map(|s| h[s * 11..(s + 1) * 11].iter().map(|v| f64::from(*v)).sum::<f64>());
            assert!(sub.iter().all(|s| (s - total / 3.0).abs() < 1e-3), "{variant:?} point {i}: {sub:?}");
            assert!(h.iter().all(|v| *v >= 0.0));
        }
    }
    // On a plane every pair has θ = α = φ = 0: all mass in the middle bins 5, 16 and 27.
    let plane: Vec<[f32; 3]> = (0..400).map(|i| [(i % 20) as f32 * 0.1, (i / 20) as f32 * 0.1, 0.0]).collect();
    let tree = KdTree::new(&plane);
    let normals = vec![[0.0, 0.0, 1.0]; plane.len()];
    let opts = FpfhOptions { neighbours: Neighbourhood::Radius(0.25), variant: FpfhVariant::Open3d };
    let f = compute_fpfh(&tree, &normals, opts).unwrap();
    let mut want = [0.0f32; FPFH_BINS];
    (want[5], want[16], want[27]) = (200.0, 200.0, 200.0);
    assert!(f.iter().all(|h| max_abs_diff(h, &want) < 1e-3));
    // Errors and edge cases.
    assert!(matches!(compute_fpfh(&tree, &normals[1..], opts), Err(GeomError::LengthMismatch { .. })));
    let lone = KdTree::new(&[[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]);
    let f = compute_fpfh(&lone, &[[0.0, 0.0, 1.0]; 2], opts).unwrap();
    assert_eq!(f, vec![[0.0; FPFH_BINS]; 2]);
}

// ---- clustering ----------------------------------------------------------------------

fn blob(seed: u64, n: usize, centre: [f32; 3], r: f64) -> Vec<[f32; 3]> {
    let mut rng = Rng(seed);
    (0..n).map(|_| [0, 1, 2].map(|d| centre[d] + rng.uniform(-r, r) as f32)).collect()
}

fn brute_components(pts: &[[f32; 3]], tol: f32) -> Vec<Vec<u32>> {
    let mut seen = vec![false; pts.len()];
    let mut out = Vec::new();
    for s in 0..pts.len() {
        if seen[s] || !indexable(pts[s]) {
            continue;
        }
        seen[s] = true;
        let (mut comp, mut stack) = (vec![s as u32], vec![s]);
        while let Some(i) = stack.pop() {
            for j in 0..pts.len() {
                if !seen[j] && indexable(pts[j]) && squared_distance(pts[i], pts[j]) <= tol * tol {
                    seen[j] = true;
                    comp.push(j as u32);
                    stack.push(j);
                }
            }
        }
        comp.sort_unstable();
        out.push(comp);
    }
    out
}

#[test]
fn euclidean_clusters_of_two_blobs_and_size_limits() {
    let mut pts = blob(61, 400, [0.0; 3], 0.5);
    pts.extend(blob(62, 250, [5.0, 0.0, 0.0], 0.5));
    // Interleave so that cluster order by smallest index is not insertion order.
    pts.swap(0, 450);
    pts.push([20.0, 20.0, 20.0]);
    let tree = KdTree::new(&pts);
    let opts = |min_size, max_size| EuclideanOptions { tolerance_m: 0.3, min_size, max_size };
    let c = euclidean_clusters(&tree, opts(1, usize::MAX)).unwrap();
    assert_eq!(c.clusters.len(), 3);
    assert_eq!((c.clusters[0].len(), c.clusters[1].len(), c.clusters[2].len()), (250, 400, 1));
    assert!(c.clusters[0].contains(&0) && c.unlabelled.is_empty());
    let c = euclidean_clusters(&tree, opts(2, 300)).unwrap();
    assert_eq!(c.clusters.len(), 1);
    assert_eq!(c.clusters[0].len(), 250);
    assert_eq!(c.unlabelled.len(), 401);
    assert!(euclidean_clusters(&tree, opts(5, 4)).is_err());
    assert!(euclidean_clusters(&tree, EuclideanOptions { tolerance_m: 0.0, min_size: 1, max_size: 9 }).is_err());
    assert_eq!(euclidean_clusters(&KdTree::new(&[]), opts(1, 9)).unwrap(), Clusters::default());
}

#[test]
fn euclidean_clusters_match_brute_force_components() {
    for seed in 63..66 {
        let mut pts = cloud(seed, 1200, 0.0, 3.0);
        pts.extend_from_slice(&[[1.0, 1.0, 1.0]; 10]);
        pts[5] = [f32::NAN; 3];
        let tree = KdTree::new(&pts);
        let c = euclidean_clusters(&tree, EuclideanOptions { tolerance_m: 0.2, min_size: 1, max_size: usize::MAX })
            .unwrap();
        assert_eq!(c.clusters, brute_components(&pts, 0.2), "seed {seed}");
        assert_eq!(c.unlabelled, vec![5]);
    }
}

/// The surface of the unit cube: a 20×20 grid on each face, no point on an edge.
fn cube_surface() -> Vec<[f32; 3]> {
    let mut pts = Vec::new();
    let g = 20;
    for face in 0..6 {
        let (axis, side) = (face / 2, (face % 2) as f32);
        for a in 0..g {
            for b in 0..g {
                let (u, v) = ((a as f32 + 0.5) / g as f32, (b as f32 + 0.5) / g as f32);
                let mut p = [0.0; 3];
                p[axis] = side;
                p[(axis + 1) % 3] = u;
                p[(axis + 2) % 3] = v;
                pts.push(p);
            }
        }
    }
    pts
}

#[test]
fn region_growing_splits_a_cube_into_its_faces() {
    let pts = cube_surface();
    let tree = KdTree::new(&pts);
    let n =
        estimate_normals(&pts, &tree, NormalOptions { neighbours: Neighbourhood::Knn(16), orient: Orientation::None })
            .unwrap();
    let opts = RegionGrowingOptions { k: 16, min_size: 50, ..RegionGrowingOptions::default() };
    let c = region_growing(&tree, &n.normals, &n.curvature, opts).unwrap();
    assert_eq!(c.clusters.len(), 6, "{:?}", c.clusters.iter().map(Vec::len).collect::<Vec<_>>());
    for (r, region) in c.clusters.iter().enumerate() {
        // Each region lies on one face (points on a face share one constant coordinate).
        let face = region[0] as usize / 400;
        let on_face = region.iter().filter(|&&i| i as usize / 400 == face).count();
        assert!(on_face * 100 >= region.len() * 95, "region {r}: {on_face} of {}", region.len());
        assert!(on_face >= 300, "region {r} covers {on_face} of its face's 400 points");
    }
    let labelled: usize = c.clusters.iter().map(Vec::len).sum();
    assert_eq!(labelled + c.unlabelled.len(), pts.len());
    // Input checks.
    assert!(region_growing(&tree, &n.normals[1..], &n.curvature, opts).is_err());
    assert!(region_growing(&tree, &n.normals, &n.curvature, RegionGrowingOptions { k: 0, ..opts }).is_err());
    assert!(
        region_growing(&tree, &n.normals, &n.curvature, RegionGrowingOptions { smoothness_rad: 4.0, ..opts }).is_err()
    );
}

#[test]
fn region_growing_reports_unlabelled_points() {
    let mut pts = cube_surface();
    pts.push([5.0, 5.0, 5.0]);
    pts.push([f32::NAN; 3]);
    let tree = KdTree::new(&pts);
    let n =
        estimate_normals(&pts, &tree, NormalOptions { neighbours: Neighbourhood::Knn(16), orient: Orientation::None })
            .unwrap();
    let opts = RegionGrowingOptions { k: 16, min_size: 10, max_size: 10_000, ..RegionGrowingOptions::default() };
    let c = region_growing(&tree, &n.normals, &n.curvature, opts).unwrap();
    assert!(c.unlabelled.contains(&2401));
    let labels = c.labels(pts.len());
    for (i, l) in labels.iter().enumerate() {
        assert_eq!(l.is_none(), c.unlabelled.binary_search(&(i as u32)).is_ok());
    }
}

// ---- statistical outlier removal ------------------------------------------------------

#[test]
fn sor_removes_injected_outliers_like_brute_force() {
    let mut pts = cloud(71, 3000, 0.0, 2.0);
    let outliers: Vec<u32> = (0..15).map(|i| (i * 97 + 13) as u32).collect();
    let mut rng = Rng(72);
    for &o in &outliers {
        pts[o as usize] = rng.point(10.0, 30.0);
    }
    let tree = KdTree::new(&pts);
    let opts = SorOptions { k: 8, std_mul: 1.0 };
    let res = statistical_outlier_removal(&tree, opts).unwrap();
    for o in &outliers {
        assert!(res.kept.binary_search(o).is_err(), "outlier {o} kept");
    }
    assert_eq!(res.removed, pts.len() - res.kept.len());
    assert!(res.kept.len() > 2500);
    // The oracle: mean distance to the 8 nearest others, threshold mean + 1·σ (sample).
    let md: Vec<f64> = (0..pts.len())
        .map(|i| {
            let nb = brute_knn(&pts, pts[i], 9);
            nb.iter().filter(|n| n.index as usize != i).take(8).map(|n| f64::from(n.dist2).sqrt()).sum::<f64>() / 8.0
        })
        .collect();
    let mean = md.iter().sum::<f64>() / md.len() as f64;
    let std = (md.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / (md.len() - 1) as f64).sqrt();
    assert!((res.threshold_m - (mean + std)).abs() < 1e-9);
    let want: Vec<u32> = (0..pts.len() as u32).filter(|&i| md[i as usize] <= mean + std).collect();
    assert_eq!(res.kept, want);
}

#[test]
fn sor_edge_cases() {
    let one = KdTree::new(&[[1.0, 1.0, 1.0]]);
    let r = statistical_outlier_removal(&one, SorOptions { k: 4, std_mul: 1.0 }).unwrap();
    assert_eq!((r.kept, r.removed), (vec![0], 0));
    let with_nan = KdTree::new(&[[0.0; 3], [1.0, 0.0, 0.0], [f32::NAN; 3]]);
    let r = statistical_outlier_removal(&with_nan, SorOptions { k: 1, std_mul: 0.0 }).unwrap();
    assert_eq!((r.kept, r.removed), (vec![0, 1], 1));
    let empty = KdTree::new(&[]);
    let r = statistical_outlier_removal(&empty, SorOptions { k: 1, std_mul: 1.0 }).unwrap();
    assert!(r.kept.is_empty() && r.threshold_m.is_nan());
    assert!(statistical_outlier_removal(&one, SorOptions { k: 0, std_mul: 1.0 }).is_err());
    assert!(statistical_outlier_removal(&one, SorOptions { k: 3, std_mul: f64::NAN }).is_err());
}

// ---- determinism -----------------------------------------------------------------------

/// Everything the geometry modules return, as bits.
fn everything(pts: &[[f32; 3]]) -> Vec<u64> {
    let mut out: Vec<u64> = Vec::new();
    let bits = |v: &[f32]| v.iter().map(|x| u64::from(x.to_bits())).collect::<Vec<_>>();
    let tree = KdTree::new(pts);
    let t = tree.knn_batch(pts, 16);
    out.extend(t.indices.iter().map(|&i| u64::from(i)));
    out.extend(bits(&t.dist2));
    let r = tree.radius_batch(pts, 0.15);
    out.extend(r.offsets.iter().map(|&o| o as u64));
    out.extend(r.indices.iter().map(|&i| u64::from(i)));
    let n = estimate_normals(
        pts,
        &tree,
        NormalOptions { neighbours: Neighbourhood::Knn(16), orient: Orientation::PositiveZ },
    )
    .unwrap();
    out.extend(n.normals.iter().flat_map(|v| bits(v)));
    out.extend(bits(&n.curvature));
    let f = compute_fpfh(
        &tree,
        &n.normals,
        FpfhOptions { neighbours: Neighbourhood::Radius(0.2), variant: FpfhVariant::Open3d },
    )
    .unwrap();
    out.extend(f.iter().flat_map(|h| bits(h)));
    let c = euclidean_clusters(&tree, EuclideanOptions { tolerance_m: 0.08, min_size: 3, max_size: 500 }).unwrap();
    for cl in c.clusters.iter().chain([&c.unlabelled]) {
        out.push(u64::MAX);
        out.extend(cl.iter().map(|&i| u64::from(i)));
    }
    let rg = region_growing(&tree, &n.normals, &n.curvature, RegionGrowingOptions::default()).unwrap();
    for cl in rg.clusters.iter().chain([&rg.unlabelled]) {
        out.push(u64::MAX);
        out.extend(cl.iter().map(|&i| u64::from(i)));
    }
    let s = statistical_outlier_removal(&tree, SorOptions { k: 8, std_mul: 1.0 }).unwrap();
    out.extend(s.kept.iter().map(|&i| u64::from(i)));
    out.push(s.threshold_m.to_bits());
    let p64: Vec<[f64; 3]> = pts.iter().map(|p| p.map(f64::from)).collect();
    let v = voxel_centroids(&p64, 0.1).unwrap();
    out.extend(v.points.iter().flat_map(|p| p.map(f64::to_bits)));
    out.extend(voxel_nearest_indices(&p64, 0.1).unwrap().iter().map(|&i| i as u64));
    out
}

#[test]
fn one_thread_and_the_pool_give_identical_bits() {
    // A surface with duplicates and a few bad points, large enough that rayon splits it.
    let mut pts = bumpy_patch(81, 20_000);
    pts.extend_from_within(..500);
    pts[7] = [f32::NAN, 0.0, 0.0];
    let serial = in_pool(1, || everything(&pts));
    let pooled = everything(&pts);
    let three = in_pool(3, || everything(&pts));
    assert!(serial == pooled, "1 thread and the default pool differ");
    assert!(serial == three, "1 and 3 threads differ");
}
