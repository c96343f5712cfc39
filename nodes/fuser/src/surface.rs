//! Per-point local planes from the `k` nearest neighbours: the normals of point-to-plane
//! ICP, the plane-like covariances of GICP and the constraint analysis of every variant.
//!
//! A neighbourhood that does not define a plane (fewer than 3 points, all on one line;
//! `tjy_cloud::normals::pca_normal`'s test) gives `None`, never a made-up normal.

use rayon::prelude::*;
use tjy_cloud::normals::pca_normal;
use tjy_cloud::{KdTree, Neighbour};

/// The unit normal (sign arbitrary) of each of `tree`'s points from its `k` nearest
/// neighbours (itself included), `None` where the neighbourhood is degenerate. One rayon
/// task per point, stored by index.
pub fn local_normals(tree: &KdTree, k: usize) -> Vec<Option<[f64; 3]>> {
    let k = k.min(tree.indexed_len());
    if k == 0 {
        return vec![None; tree.len()];
    }
    let points = tree.points();
    points
        .par_iter()
        .map_init(Vec::<Neighbour>::new, |buf, &p| {
            tree.knn_into(p, k, buf);
            pca_normal(points, buf).map(|(n, _)| n.map(f64::from))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_normals_and_degenerate_points() {
        let mut pts: Vec<[f32; 3]> = (0..10).flat_map(|i| (0..10).map(move |j| [i as f32, j as f32, 0.0])).collect();
        // A far point with only itself and plane points at a distance: still a neighbourhood
        // (of plane points), so a normal; a lone line elsewhere is degenerate.
        let line: Vec<[f32; 3]> = (0..5).map(|i| [1000.0 + i as f32, 0.0, 0.0]).collect();
        pts.extend(&line);
        pts.push([f32::NAN, 0.0, 0.0]);
        let tree = KdTree::new(&pts);
        let n = local_normals(&tree, 5);
        assert_eq!(n.len(), pts.len());
        let n0 = n[0].unwrap();
        assert!((n0[2].abs() - 1.0).abs() < 1e-9);
        assert!(n[100].is_none(), "five collinear points have no plane");
        assert!(n[pts.len() - 1].is_none(), "a NaN point has no neighbours");
    }
}
