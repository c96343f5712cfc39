//! Statistical outlier removal, as PCL's `StatisticalOutlierRemoval`: a point is an outlier
//! when its mean distance to its `k` nearest neighbours is above `μ + std_mul·σ` of those
//! mean distances over the cloud.
//!
//! As in PCL the test is one-sided (unusually *dense* points are kept) and `σ` is the sample
//! standard deviation. Points with a non-finite coordinate are removed and take no part in
//! the statistics. Mean distances are computed in parallel and stored by index; `μ` and `σ`
//! are then summed serially in index order (two passes, `f64`), so the kept set does not
//! depend on the thread count.

use crate::kdtree::{indexable, par_map_spatial};
use crate::{GeomError, KdTree};

/// Parameters of [`statistical_outlier_removal`] (PCL: `MeanK`, `StddevMulThresh`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SorOptions {
    /// Neighbours per point, the point itself not counted.
    pub k: usize,
    pub std_mul: f64,
}

/// The outcome of [`statistical_outlier_removal`].
#[derive(Debug, Clone, PartialEq)]
pub struct SorResult {
    /// Indices of the kept points, ascending.
    pub kept: Vec<u32>,
    /// Number of removed points (`len − kept.len()`).
    pub removed: usize,
    /// The distance threshold `μ + std_mul·σ` (m); NaN when no point is finite.
    pub threshold_m: f64,
}

/// Statistical outlier removal over the tree's points (see the module docs). A point with
/// fewer than `k` neighbours uses the ones it has; a point with none has mean distance 0.
///
/// # Errors
/// [`GeomError::InvalidParameter`] when `k` is 0 or `std_mul` is not finite.
pub fn statistical_outlier_removal(tree: &KdTree, opts: SorOptions) -> Result<SorResult, GeomError> {
    if opts.k == 0 {
        return Err(GeomError::InvalidParameter { name: "k", value: 0.0, expected: ">= 1" });
    }
    if !opts.std_mul.is_finite() {
        return Err(GeomError::InvalidParameter { name: "std_mul", value: opts.std_mul, expected: "finite" });
    }
    let points = tree.points();
    let mean_dist: Vec<f64> = par_map_spatial(points, Vec::new, |buf, i| {
        if !indexable(points[i]) {
            return f64::NAN;
        }
        tree.knn_into(points[i], opts.k + 1, buf);
        // Drop the point itself (or, when k duplicates precede it, the farthest).
        match buf.iter().position(|n| n.index as usize == i) {
            Some(at) => {
                buf.remove(at);
            }
            None => {
                buf.truncate(opts.k);
            }
        }
        if buf.is_empty() {
            return 0.0;
        }
        buf.iter().map(|n| f64::from(n.dist2).sqrt()).sum::<f64>() / buf.len() as f64
    });
    let valid = || mean_dist.iter().copied().filter(|d| !d.is_nan());
    let count = valid().count();
    let mean = valid().sum::<f64>() / count as f64;
    let std =
        if count > 1 { (valid().map(|d| (d - mean).powi(2)).sum::<f64>() / (count - 1) as f64).sqrt() } else { 0.0 };
    let threshold_m = mean + opts.std_mul * std;
    // NaN distances (non-finite points) fail the comparison and are removed.
    let kept: Vec<u32> = (0..points.len() as u32).filter(|&i| mean_dist[i as usize] <= threshold_m).collect();
    Ok(SorResult { removed: points.len() - kept.len(), kept, threshold_m })
}
