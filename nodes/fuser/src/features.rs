//! Descriptors and their correspondences for the coarse step: a cloud is voxel-downsampled,
//! given PCA normals and FPFH-33 descriptors (Open3D's conventions, from `tjy_cloud`), and
//! source descriptors are matched to target descriptors by exact nearest neighbour in the
//! 33-D descriptor space ([`crate::feature_tree`]).
//!
//! Matching keeps a pair `(s, t)` when `t` is the nearest target descriptor of `s` and
//! - with `mutual`, `s` is also the nearest source descriptor of `t` (cross check);
//! - with a `ratio` below 1, Lowe's test passes: `d1 <= ratio · d2`, `d1`, `d2` being the
//!   distances to the nearest and second-nearest target descriptors (an ambiguous match,
//!   as on repeated structure, is dropped).
//!
//! Points whose descriptor is all zeros (no neighbour within the FPFH radius) never match:
//! every such point would match every other.
//!
//! Invariant: everything is a pure function of the points and the options (exact searches,
//! index order, no thread-count dependence).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tjy_cloud::fpfh::{compute_fpfh, Fpfh, FpfhOptions, FpfhVariant};
use tjy_cloud::kdtree::Neighbourhood;
use tjy_cloud::normals::{estimate_normals, NormalOptions, Orientation};
use tjy_cloud::voxel::voxel_centroids;
use tjy_cloud::KdTree;

use crate::feature_tree::FeatureTree;
use crate::FuseError;

/// How the normals under the descriptors are signed (FPFH depends on the sign).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum NormalSign {
    /// `n_z >= 0`: consistent between two outdoor clouds that are both roughly level
    /// (laser and image clouds in a map frame).
    #[default]
    PositiveZ,
    /// Towards [`FeatureOptions::viewpoint`] (each cloud's sensor origin), as for
    /// single-view depth scans such as 3DMatch fragments.
    TowardsViewpoint,
    /// The eigen solver's sign (deterministic, not meaningful).
    Unsigned,
}

/// Parameters of [`compute_features`]; [`FeatureOptions::for_voxel`] gives the usual
/// multiples of the voxel (Open3D's registration tutorial: normals within 2 voxels, at most
/// 30 neighbours; FPFH within 5 voxels, at most 100).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeatureOptions {
    /// Voxel leaf of the downsampling (m).
    pub voxel_m: f64,
    pub normal_radius_m: f64,
    pub normal_max_nn: usize,
    pub fpfh_radius_m: f64,
    pub fpfh_max_nn: usize,
    pub normal_sign: NormalSign,
    /// The viewpoint of [`NormalSign::TowardsViewpoint`], in the frame of the points.
    pub viewpoint: [f64; 3],
}

impl FeatureOptions {
    /// The usual multiples of `voxel_m` (see the type's docs).
    pub fn for_voxel(voxel_m: f64) -> Self {
        FeatureOptions {
            voxel_m,
            normal_radius_m: 2.0 * voxel_m,
            normal_max_nn: 30,
            fpfh_radius_m: 5.0 * voxel_m,
            fpfh_max_nn: 100,
            normal_sign: NormalSign::PositiveZ,
            viewpoint: [0.0; 3],
        }
    }

    fn check(&self) -> Result<(), FuseError> {
        FuseError::check_positive("voxel_m", self.voxel_m)?;
        FuseError::check_positive("normal_radius_m", self.normal_radius_m)?;
        FuseError::check_positive("fpfh_radius_m", self.fpfh_radius_m)?;
        FuseError::check_positive("normal_max_nn", self.normal_max_nn as f64)?;
        FuseError::check_positive("fpfh_max_nn", self.fpfh_max_nn as f64)
    }
}

/// A downsampled cloud with one descriptor per point.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureCloud {
    /// Voxel centroids, in the input's frame.
    pub points: Vec<[f64; 3]>,
    pub fpfh: Vec<Fpfh>,
}

/// Voxel centroids of `points` (in their frame; non-finite points skipped) with normals and
/// FPFH descriptors (see the module docs).
///
/// # Errors
/// [`FuseError::InvalidParameter`] for a non-positive size or count; [`FuseError::Geom`]
/// when the voxel leaf is too small for the coordinates.
pub fn compute_features(points: &[[f64; 3]], opts: &FeatureOptions) -> Result<FeatureCloud, FuseError> {
    opts.check()?;
    let voxels = voxel_centroids(points, opts.voxel_m)?;
    let tree = KdTree::from_f64(&voxels.points);
    let orient = match opts.normal_sign {
        NormalSign::PositiveZ => Orientation::PositiveZ,
        NormalSign::TowardsViewpoint => Orientation::TowardsViewpoint(tree.to_local(opts.viewpoint)),
        NormalSign::Unsigned => Orientation::None,
    };
    let neighbours = Neighbourhood::Hybrid { radius: opts.normal_radius_m as f32, max_nn: opts.normal_max_nn };
    let normals = estimate_normals(tree.points(), &tree, NormalOptions { neighbours, orient })?;
    let neighbours = Neighbourhood::Hybrid { radius: opts.fpfh_radius_m as f32, max_nn: opts.fpfh_max_nn };
    let fpfh = compute_fpfh(&tree, &normals.normals, FpfhOptions { neighbours, variant: FpfhVariant::Open3d })?;
    Ok(FeatureCloud { points: voxels.points, fpfh })
}

/// Parameters of [`match_features`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MatchOptions {
    /// Keep only mutual nearest neighbours.
    pub mutual: bool,
    /// Lowe's ratio on descriptor distances; 1 or more disables the test.
    pub ratio: f32,
}

impl Default for MatchOptions {
    fn default() -> Self {
        MatchOptions { mutual: true, ratio: 0.95 }
    }
}

/// Candidate correspondences `(source index, target index)`, ascending by source index
/// (see the module docs).
pub fn match_features(source: &[Fpfh], target: &[Fpfh], opts: MatchOptions) -> Vec<(u32, u32)> {
    let nonzero = |f: &Fpfh| f.iter().any(|&v| v != 0.0);
    // Zero descriptors are replaced by NaN, which the tree does not index and which finds
    // nothing as a query.
    let mask = |fs: &[Fpfh]| -> Vec<Fpfh> { fs.iter().map(|f| if nonzero(f) { *f } else { [f32::NAN; 33] }).collect() };
    let (source, target) = (mask(source), mask(target));
    let target_tree = FeatureTree::new(&target);
    let forward = target_tree.two_nearest_batch(&source);
    let ratio2 = opts.ratio * opts.ratio;
    let candidates: Vec<(u32, u32, f32)> = forward
        .iter()
        .enumerate()
        .filter_map(|(s, nn)| {
            let (t, d1) = nn.first?;
            let ambiguous = opts.ratio < 1.0 && nn.second.is_some_and(|(_, d2)| d1 > ratio2 * d2);
            (!ambiguous).then_some((s as u32, t, d1))
        })
        .collect();
    if !opts.mutual {
        return candidates.into_iter().map(|(s, t, _)| (s, t)).collect();
    }
    // The cross check: `s` must be the nearest source descriptor of `t`. Distances are
    // symmetric to the bit (`feature_distance2`), so `d1` bounds that search from the start.
    let source_tree = FeatureTree::new(&source);
    let keep: Vec<bool> =
        candidates.par_iter().map(|&(s, t, d1)| source_tree.is_nearest(&target[t as usize], s, d1)).collect();
    candidates.into_iter().zip(keep).filter(|(_, k)| *k).map(|((s, t, _), _)| (s, t)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn feat(v: f32) -> Fpfh {
        let mut f = [0.0; 33];
        f[0] = v;
        f[1] = 1.0;
        f
    }

    #[test]
    fn mutual_and_ratio_filters() {
        let source = vec![feat(0.0), feat(10.0), feat(20.0), [0.0; 33]];
        // Target 0 and 1 are near-duplicates: source 0 is ambiguous under the ratio test.
        let target = vec![feat(0.1), feat(0.11), feat(10.1), feat(30.0), [0.0; 33]];
        let all = match_features(&source, &target, MatchOptions { mutual: false, ratio: 1.0 });
        assert_eq!(all, vec![(0, 0), (1, 2), (2, 2)]);
        let mutual = match_features(&source, &target, MatchOptions { mutual: true, ratio: 1.0 });
        assert_eq!(mutual, vec![(0, 0), (1, 2)]);
        let ratio = match_features(&source, &target, MatchOptions { mutual: true, ratio: 0.8 });
        assert_eq!(ratio, vec![(1, 2)]);
    }

    #[test]
    fn features_of_a_grid_are_finite() {
        let pts: Vec<[f64; 3]> = (0..40)
            .flat_map(|i| (0..40).map(move |j| [i as f64 * 0.1, j as f64 * 0.1, ((i * j) % 7) as f64 * 0.02]))
            .collect();
        let f = compute_features(&pts, &FeatureOptions::for_voxel(0.1)).unwrap();
        assert_eq!(f.points.len(), f.fpfh.len());
        assert!(f.fpfh.iter().flatten().all(|v| v.is_finite()));
        assert!(matches!(
            compute_features(&pts, &FeatureOptions::for_voxel(0.0)),
            Err(FuseError::InvalidParameter { name: "voxel_m", .. })
        ));
    }
}
