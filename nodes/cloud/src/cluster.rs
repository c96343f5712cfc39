//! Segmenting a cloud into clusters: Euclidean clustering (PCL's
//! `EuclideanClusterExtraction`) and normal-based region growing (PCL's `RegionGrowing`).
//!
//! Both return [`Clusters`]: each cluster an ascending list of point indices, clusters in
//! ascending order of their smallest index, and every other point (too small or too large
//! clusters, non-finite points) listed as unlabelled, so each point is in exactly one list.
//!
//! - Euclidean clusters are the connected components of "within `tolerance_m`": a pure
//!   function of the points. Neighbour queries run in parallel blocks; the components are
//!   merged by a serial union-find, so no order of threads can change them.
//! - Region growing is sequential by nature (a region's extent depends on which seed grew
//!   first); its neighbour table is computed in parallel, then regions grow from seeds in
//!   increasing curvature order (ties by index) exactly as PCL does, which makes the result
//!   deterministic too.

use std::collections::VecDeque;

use rayon::prelude::*;

use crate::kdtree::{indexable, spatial_order, KnnTable, Neighbour};
use crate::{GeomError, KdTree};

/// A partition of a cloud's points (see the module docs).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Clusters {
    /// Each cluster's point indices, ascending; clusters by ascending smallest index.
    pub clusters: Vec<Vec<u32>>,
    /// The points in no cluster, ascending.
    pub unlabelled: Vec<u32>,
}

impl Clusters {
    /// Per point: its cluster's position in [`Clusters::clusters`], or `None`.
    pub fn labels(&self, points: usize) -> Vec<Option<u32>> {
        let mut l = vec![None; points];
        for (c, members) in self.clusters.iter().enumerate() {
            for &i in members {
                l[i as usize] = Some(c as u32);
            }
        }
        l
    }

    /// Groups points by component id (`None`: never in a cluster), keeping components whose
    /// size is within `[min, max]`.
    fn from_components(comp: &[Option<u32>], min: usize, max: usize) -> Self {
        let mut slot: Vec<u32> = vec![u32::MAX; comp.len()];
        let mut groups: Vec<Vec<u32>> = Vec::new();
        let mut out = Clusters::default();
        for (i, c) in comp.iter().enumerate() {
            let Some(c) = *c else {
                out.unlabelled.push(i as u32);
                continue;
            };
            let s = &mut slot[c as usize];
            if *s == u32::MAX {
                *s = groups.len() as u32;
                groups.push(Vec::new());
            }
            groups[*s as usize].push(i as u32);
        }
        // Groups are already ordered by smallest index and each is ascending.
        for g in groups {
            if (min..=max).contains(&g.len()) {
                out.clusters.push(g);
            } else {
                out.unlabelled.extend(g);
            }
        }
        out.unlabelled.sort_unstable();
        out
    }
}

/// Parameters of [`euclidean_clusters`] (PCL's names: `ClusterTolerance`,
/// `MinClusterSize`, `MaxClusterSize`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EuclideanOptions {
    /// Points closer than this (inclusive, m) are in the same cluster.
    pub tolerance_m: f32,
    pub min_size: usize,
    pub max_size: usize,
}

fn check_sizes(min: usize, max: usize) -> Result<(), GeomError> {
    if min <= max {
        Ok(())
    } else {
        Err(GeomError::InvalidParameter { name: "min_size", value: min as f64, expected: "<= max_size" })
    }
}

/// Euclidean clusters of the tree's points (see the module docs). Clusters outside
/// `[min_size, max_size]` are dropped whole (their points unlabelled), as PCL drops them.
///
/// # Errors
/// [`GeomError::InvalidParameter`] when `tolerance_m` is not finite and positive or
/// `min_size > max_size`.
pub fn euclidean_clusters(tree: &KdTree, opts: EuclideanOptions) -> Result<Clusters, GeomError> {
    GeomError::check_positive("tolerance_m", f64::from(opts.tolerance_m))?;
    check_sizes(opts.min_size, opts.max_size)?;
    let points = tree.points();
    let mut uf = UnionFind::new(points.len());
    // Blocks (in spatial order, for cache locality) bound the memory of the neighbour lists
    // in dense clouds; unions commute, so the schedule cannot change the components.
    const BLOCK: usize = 1 << 14;
    let order = spatial_order(points);
    for block in order.chunks(BLOCK) {
        let edges: Vec<Vec<u32>> = block
            .par_iter()
            .map_init(Vec::<Neighbour>::new, |buf, &i| {
                tree.radius_into(points[i as usize], opts.tolerance_m, buf);
                buf.iter().map(|n| n.index).filter(|&j| j > i).collect()
            })
            .collect();
        for (&i, js) in block.iter().zip(edges) {
            for j in js {
                uf.union(i, j);
            }
        }
    }
    let comp: Vec<Option<u32>> = (0..points.len()).map(|i| indexable(points[i]).then(|| uf.find(i as u32))).collect();
    Ok(Clusters::from_components(&comp, opts.min_size, opts.max_size))
}

/// Parameters of [`region_growing`]; [`Default`] gives PCL's defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegionGrowingOptions {
    /// Neighbours per point, the point itself included (PCL: 30).
    pub k: usize,
    /// A neighbour joins when its normal is within this angle of the current seed's (the
    /// sign of normals is ignored) (PCL: 30° = 0.5236 rad).
    pub smoothness_rad: f32,
    /// A joined point becomes a seed (grows further) only when its curvature is at most
    /// this (PCL: 0.05); `f32::INFINITY` disables the test.
    pub curvature_threshold: f32,
    pub min_size: usize,
    pub max_size: usize,
}

impl Default for RegionGrowingOptions {
    fn default() -> Self {
        RegionGrowingOptions {
            k: 30,
            smoothness_rad: 30f32.to_radians(),
            curvature_threshold: 0.05,
            min_size: 1,
            max_size: usize::MAX,
        }
    }
}

/// Region growing over the tree's points with per-point `normals` and `curvature` (as from
/// [`crate::normals::estimate_normals`] on `tree.points()`), as PCL's `RegionGrowing` in its
/// default smooth mode without residual test: regions grow from the unlabelled point of
/// lowest curvature (ties by index); a neighbour joins when `|n_seed · n| >= cos(smoothness)`
/// and becomes a seed when its curvature is at most the threshold. Regions outside
/// `[min_size, max_size]` are unlabelled.
///
/// # Errors
/// [`GeomError::LengthMismatch`] when `normals` or `curvature` do not have one entry per
/// point; [`GeomError::InvalidParameter`] when `k` is 0, the angle is not in `[0, π]`, the
/// curvature threshold is NaN, or `min_size > max_size`.
pub fn region_growing(
    tree: &KdTree,
    normals: &[[f32; 3]],
    curvature: &[f32],
    opts: RegionGrowingOptions,
) -> Result<Clusters, GeomError> {
    let n = tree.len();
    GeomError::check_len("normals", n, normals.len())?;
    GeomError::check_len("curvature", n, curvature.len())?;
    if opts.k == 0 {
        return Err(GeomError::InvalidParameter { name: "k", value: 0.0, expected: ">= 1" });
    }
    if !(0.0..=std::f32::consts::PI).contains(&opts.smoothness_rad) {
        let value = f64::from(opts.smoothness_rad);
        return Err(GeomError::InvalidParameter { name: "smoothness_rad", value, expected: "in [0, pi]" });
    }
    if opts.curvature_threshold.is_nan() {
        return Err(GeomError::InvalidParameter { name: "curvature_threshold", value: f64::NAN, expected: "not NaN" });
    }
    check_sizes(opts.min_size, opts.max_size)?;

    let points = tree.points();
    let table: KnnTable = tree.knn_batch(points, opts.k);
    let cos_threshold = f64::from(opts.smoothness_rad).cos();
    let mut order: Vec<u32> = (0..n as u32).filter(|&i| indexable(points[i as usize])).collect();
    order.sort_by(|&a, &b| curvature[a as usize].total_cmp(&curvature[b as usize]).then(a.cmp(&b)));

    let mut label: Vec<Option<u32>> = vec![None; n];
    let mut queue = VecDeque::new();
    let mut regions = 0u32;
    for &seed in &order {
        if label[seed as usize].is_some() {
            continue;
        }
        label[seed as usize] = Some(regions);
        queue.push_back(seed);
        while let Some(cur) = queue.pop_front() {
            let nc = normals[cur as usize].map(f64::from);
            let (row, _) = table.row(cur as usize);
            for &j in row {
                // Padding repeats an entry and MISSING never occurs for an indexed point.
                if j == KnnTable::MISSING || label[j as usize].is_some() {
                    continue;
                }
                let nj = normals[j as usize].map(f64::from);
                if (nc[0] * nj[0] + nc[1] * nj[1] + nc[2] * nj[2]).abs() < cos_threshold {
                    continue;
                }
                label[j as usize] = Some(regions);
                if curvature[j as usize] <= opts.curvature_threshold {
                    queue.push_back(j);
                }
            }
        }
        regions += 1;
    }
    Ok(Clusters::from_components(&label, opts.min_size, opts.max_size))
}

/// Union-find with path halving and union by smaller root index, so each component's root
/// is its smallest member (handy, and independent of the order of unions).
#[derive(Debug, Clone)]
pub struct UnionFind {
    parent: Vec<u32>,
}

impl UnionFind {
    /// `n` singletons.
    ///
    /// # Panics
    /// If `n` exceeds `u32::MAX`.
    pub fn new(n: usize) -> Self {
        assert!(u32::try_from(n).is_ok(), "UnionFind: {n} elements exceed u32 indices");
        UnionFind { parent: (0..n as u32).collect() }
    }

    /// The root (smallest member) of `x`'s component.
    pub fn find(&mut self, mut x: u32) -> u32 {
        while self.parent[x as usize] != x {
            let p = self.parent[x as usize];
            self.parent[x as usize] = self.parent[p as usize];
            x = self.parent[x as usize];
        }
        x
    }

    /// Joins the components of `a` and `b`.
    pub fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            self.parent[hi as usize] = lo;
        }
    }

    /// Every component, its members ascending, in order of their smallest member.
    pub fn components(&mut self) -> Vec<Vec<usize>> {
        let n = self.parent.len();
        let mut slot = vec![usize::MAX; n];
        let mut out: Vec<Vec<usize>> = Vec::new();
        for i in 0..n {
            let r = self.find(i as u32) as usize;
            if slot[r] == usize::MAX {
                slot[r] = out.len();
                out.push(Vec::new());
            }
            out[slot[r]].push(i);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn union_find_root_is_smallest() {
        let mut uf = UnionFind::new(6);
        uf.union(5, 3);
        uf.union(3, 4);
        uf.union(4, 1);
        assert_eq!((0..6).map(|i| uf.find(i)).collect::<Vec<_>>(), vec![0, 1, 2, 1, 1, 1]);
        assert_eq!(uf.components(), vec![vec![0], vec![1, 3, 4, 5], vec![2]]);
    }

    #[test]
    fn chain_and_singletons() {
        let pts = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0], [f32::NAN, 0.0, 0.0]];
        let tree = KdTree::new(&pts);
        let c = euclidean_clusters(&tree, EuclideanOptions { tolerance_m: 0.5, min_size: 1, max_size: 10 }).unwrap();
        assert_eq!(c.clusters, vec![vec![0, 2, 3], vec![1]]);
        assert_eq!(c.unlabelled, vec![4]);
        let c = euclidean_clusters(&tree, EuclideanOptions { tolerance_m: 0.5, min_size: 2, max_size: 10 }).unwrap();
        assert_eq!((c.clusters, c.unlabelled), (vec![vec![0, 2, 3]], vec![1, 4]));
    }
}
