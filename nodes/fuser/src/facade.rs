//! Façade extraction for the façade ICP step (paper §4): the laser sees only the façades of
//! the buildings while the image cloud has whole buildings (roofs too), so both are reduced
//! to what they share — vertical planes.
//!
//! The building points are voxel-downsampled (region growing needs an even density), given
//! PCA normals and curvature from `neighbours` nearest neighbours, and segmented by PCL-style
//! region growing on normals and curvature (`tjy_cloud::cluster::region_growing`). A region
//! of at least `min_region_points` is a façade when the normal of its own best-fit plane is
//! within `asin(max_normal_z)` of horizontal; façade points are the union of those regions,
//! in voxel order. Deterministic (the core's region growing is).

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use tjy_cloud::cluster::{region_growing, RegionGrowingOptions};
use tjy_cloud::kdtree::Neighbourhood;
use tjy_cloud::normals::{estimate_normals, NormalOptions, Orientation};
use tjy_cloud::voxel::voxel_centroids;
use tjy_cloud::KdTree;

use crate::config::FacadeConfig;
use crate::FuseError;

/// What [`extract_facades`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct Facades {
    /// Façade points (voxel centroids), in the input frame.
    pub points: Vec<[f64; 3]>,
    /// Façade regions kept, and regions rejected as not vertical.
    pub regions: usize,
    pub rejected_regions: usize,
}

/// The façade points of `building` (see the module docs), with voxel `voxel_m`.
///
/// # Errors
/// [`FuseError::InvalidParameter`] / [`FuseError::Geom`] for bad parameters.
pub fn extract_facades(building: &[[f64; 3]], voxel_m: f64, cfg: &FacadeConfig) -> Result<Facades, FuseError> {
    let voxels = voxel_centroids(building, voxel_m)?;
    let mut out = Facades { points: Vec::new(), regions: 0, rejected_regions: 0 };
    if voxels.len() < cfg.neighbours.max(3) {
        return Ok(out);
    }
    let tree = KdTree::from_f64(&voxels.points);
    let opts = NormalOptions { neighbours: Neighbourhood::Knn(cfg.neighbours), orient: Orientation::None };
    let normals = estimate_normals(tree.points(), &tree, opts)?;
    let rg = RegionGrowingOptions {
        k: cfg.neighbours,
        smoothness_rad: cfg.smoothness_deg.to_radians(),
        curvature_threshold: cfg.curvature_threshold,
        min_size: cfg.min_region_points.max(3),
        max_size: usize::MAX,
    };
    let clusters = region_growing(&tree, &normals.normals, &normals.curvature, rg)?;
    let mut keep = vec![false; voxels.len()];
    for region in &clusters.clusters {
        match plane_normal(region.iter().map(|&i| voxels.points[i as usize])) {
            Some(n) if n.z.abs() <= cfg.max_normal_z => {
                out.regions += 1;
                for &i in region {
                    keep[i as usize] = true;
                }
            }
            _ => out.rejected_regions += 1,
        }
    }
    out.points = voxels.points.iter().zip(&keep).filter(|(_, k)| **k).map(|(p, _)| *p).collect();
    Ok(out)
}

/// Unit normal of the least-squares plane of `points` (`None` for fewer than 3 points).
fn plane_normal(points: impl Iterator<Item = [f64; 3]> + Clone) -> Option<Vector3<f64>> {
    let n = points.clone().count();
    if n < 3 {
        return None;
    }
    let mean = points.clone().map(Vector3::from).sum::<Vector3<f64>>() / n as f64;
    let mut c = Matrix3::zeros();
    for p in points {
        let d = Vector3::from(p) - mean;
        c += d * d.transpose();
    }
    let eig = SymmetricEigen::new(c);
    let i = eig.eigenvalues.imin();
    Some(eig.eigenvectors.column(i).into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn walls_are_kept_and_a_roof_is_not() {
        let mut pts = Vec::new();
        for i in 0..100 {
            for j in 0..50 {
                let (a, b) = (i as f64 * 0.1, j as f64 * 0.1);
                pts.push([a, 0.0, b]); // wall facing y
                pts.push([0.0, a + 0.3, b]); // wall facing x
                pts.push([a + 0.3, b + 0.3, 5.0]); // flat roof
            }
        }
        let f = extract_facades(&pts, 0.1, &FacadeConfig::default()).unwrap();
        assert_eq!(f.regions, 2, "{f:?}");
        assert!(f.rejected_regions >= 1);
        assert!(f.points.iter().all(|p| p[2] < 4.95), "no roof point");
        assert!(f.points.len() > 8000, "{}", f.points.len());
    }

    #[test]
    fn too_few_points_give_no_facades() {
        let f = extract_facades(&[[0.0; 3]; 5], 0.1, &FacadeConfig::default()).unwrap();
        assert!(f.points.is_empty());
    }
}
