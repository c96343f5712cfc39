//! [`FeatureTree`]: exact nearest-neighbour search in descriptor space (FPFH's 33
//! dimensions, or any `D`), for feature correspondences.
//!
//! A plain KD-tree: each node splits its points at the median of the dimension of widest
//! spread, down to leaves of at most [`LEAF_SIZE`] points. Queries descend to the nearest
//! leaf first and visit a far child only when the exact lower bound of its cell's distance
//! (the per-dimension offsets of the query from the splitting planes on the way down, as
//! in nanoflann) is below the current second-best distance, so the answer equals a
//! brute-force scan.
//!
//! Invariants:
//! - distances are squared Euclidean, summed in `f32` in eight lanes in a fixed order
//!   ([`feature_distance2`]); among equal distances the smaller index wins, so answers are
//!   a pure function of the features and the query;
//! - features with a non-finite component are not indexed and such queries find nothing;
//! - batches run one rayon task per query and are stored by query index: independent of
//!   the thread count.

use rayon::prelude::*;

/// Most points in a leaf.
pub const LEAF_SIZE: usize = 12;

/// Lanes of the distance sums: dimension `d` adds into lane `d % LANES`.
const LANES: usize = 8;

/// Adds the squared differences of dimensions `from..to` into their lanes.
#[inline(always)]
fn add_lanes<const D: usize>(a: &[f32; D], b: &[f32; D], from: usize, to: usize, acc: &mut [f32; LANES]) {
    let mut d = from;
    while d + LANES <= to {
        for l in 0..LANES {
            let x = a[d + l] - b[d + l];
            acc[l] += x * x;
        }
        d += LANES;
    }
    while d < to {
        let x = a[d] - b[d];
        acc[d % LANES] += x * x;
        d += 1;
    }
}

/// The lanes summed in a fixed tree.
#[inline(always)]
fn lane_sum(acc: &[f32; LANES]) -> f32 {
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]))
}

/// The squared Euclidean distance between two descriptors, as every query reports it:
/// summed in `f32` in [`LANES`] independent lanes (dimension `d` into lane `d % 8`, in
/// order), then the lanes in a fixed tree. Eight independent sums instead of one chain
/// of 33 dependent additions: the compiler vectorises them, and the result is the same
/// bits on any machine (the order of every addition is fixed, with no fused multiply-add).
#[inline]
pub fn feature_distance2<const D: usize>(a: &[f32; D], b: &[f32; D]) -> f32 {
    let mut acc = [0.0f32; LANES];
    add_lanes(a, b, 0, D, &mut acc);
    lane_sum(&acc)
}

/// [`feature_distance2`], or `None` as soon as a partial sum exceeds `bound`: after every
/// 16 dimensions the lanes' sum is checked; each lane only grows and the fixed tree of
/// additions is monotone in them (rounding is monotone), so the full distance would exceed
/// the bound too, and a point that cannot be offered costs a fraction of the dimensions.
#[inline]
fn feature_distance2_within<const D: usize>(a: &[f32; D], b: &[f32; D], bound: f32) -> Option<f32> {
    const BLOCK: usize = 2 * LANES;
    let mut acc = [0.0f32; LANES];
    let mut d = 0;
    while d + BLOCK < D {
        add_lanes(a, b, d, d + BLOCK, &mut acc);
        d += BLOCK;
        if lane_sum(&acc) > bound {
            return None;
        }
    }
    add_lanes(a, b, d, D, &mut acc);
    let s = lane_sum(&acc);
    (s <= bound).then_some(s)
}

enum Node {
    /// Points `order[start..end]`.
    Leaf { start: u32, end: u32 },
    /// Points with `x[dim] < value` (and ties assigned by the median split) go left.
    Split { dim: u16, value: f32, left: u32, right: u32 },
}

/// The nearest and second-nearest indexed feature of a query (`(index, dist2)`), `None`
/// where the tree has fewer points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwoNearest {
    pub first: Option<(u32, f32)>,
    pub second: Option<(u32, f32)>,
}

/// An exact KD-tree over `D`-dimensional descriptors (see the module docs).
pub struct FeatureTree<'a, const D: usize> {
    features: &'a [[f32; D]],
    order: Vec<u32>,
    nodes: Vec<Node>,
    root: Option<u32>,
}

impl<const D: usize> std::fmt::Debug for FeatureTree<'_, D> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FeatureTree").field("dims", &D).field("indexed", &self.order.len()).finish_non_exhaustive()
    }
}

impl<'a, const D: usize> FeatureTree<'a, D> {
    /// Indexes `features` (answers are indices into this slice).
    ///
    /// # Panics
    /// If there are more than `u32::MAX` features.
    pub fn new(features: &'a [[f32; D]]) -> Self {
        assert!(u32::try_from(features.len()).is_ok(), "FeatureTree: too many features");
        let mut order: Vec<u32> =
            (0..features.len() as u32).filter(|&i| features[i as usize].iter().all(|v| v.is_finite())).collect();
        let mut nodes = Vec::new();
        let root = (!order.is_empty()).then(|| {
            let n = order.len();
            build(features, &mut order, 0, n, &mut nodes)
        });
        FeatureTree { features, order, nodes, root }
    }

    /// Number of indexed features.
    pub fn indexed_len(&self) -> usize {
        self.order.len()
    }

    /// The two nearest indexed features of `q` (see the module docs for ties).
    pub fn two_nearest(&self, q: &[f32; D]) -> TwoNearest {
        let mut best = Best2 { a: (u32::MAX, f32::INFINITY), b: (u32::MAX, f32::INFINITY) };
        if let Some(root) = self.root {
            if q.iter().all(|v| v.is_finite()) {
                let mut offsets = [0.0f32; D];
                self.search(root, q, 0.0, &mut offsets, &mut best);
            }
        }
        let some = |(i, d): (u32, f32)| (i != u32::MAX).then_some((i, d));
        TwoNearest { first: some(best.a), second: some(best.b) }
    }

    /// Whether `(index, dist2)` is the nearest indexed feature of `q` (see the module docs
    /// for ties), given that `dist2` is `q`'s distance to feature `index` as
    /// [`feature_distance2`] computes it. The same answer as comparing
    /// [`FeatureTree::two_nearest`]'s first with it, but the search is bounded by `dist2`
    /// from the start, so it visits only the cells that could hold a closer feature: the
    /// cheap half of a mutual (cross-checked) match.
    pub fn is_nearest(&self, q: &[f32; D], index: u32, dist2: f32) -> bool {
        let Some(root) = self.root else { return false };
        if !q.iter().all(|v| v.is_finite()) {
            return false;
        }
        let mut best = Best2 { a: (index, dist2), b: (index, dist2) };
        let mut offsets = [0.0f32; D];
        self.search(root, q, 0.0, &mut offsets, &mut best);
        best.a == (index, dist2)
    }

    /// [`FeatureTree::two_nearest`] for every query, in parallel, in query order.
    pub fn two_nearest_batch(&self, queries: &[[f32; D]]) -> Vec<TwoNearest> {
        queries.par_iter().map(|q| self.two_nearest(q)).collect()
    }

    fn search(&self, node: u32, q: &[f32; D], min_dist2: f32, offsets: &mut [f32; D], best: &mut Best2) {
        match self.nodes[node as usize] {
            Node::Leaf { start, end } => {
                for &i in &self.order[start as usize..end as usize] {
                    if let Some(d) = feature_distance2_within(q, &self.features[i as usize], best.b.1) {
                        best.offer(i, d);
                    }
                }
            }
            Node::Split { dim, value, left, right } => {
                let dim = dim as usize;
                let diff = q[dim] - value;
                let (near, far) = if diff < 0.0 { (left, right) } else { (right, left) };
                self.search(near, q, min_dist2, offsets, best);
                let old = offsets[dim];
                // The far cell's lower bound: this dimension's offset becomes the distance
                // to the splitting plane. `<=` keeps equal-distance points (index ties), and
                // the bound is lowered by a relative 1e-5 so that its rounding (it is
                // updated incrementally) can never prune a point that would win.
                let far_min = min_dist2 - old * old + diff * diff;
                if far_min * (1.0 - 1e-5) <= best.b.1 {
                    offsets[dim] = diff;
                    self.search(far, q, far_min, offsets, best);
                    offsets[dim] = old;
                }
            }
        }
    }
}

/// The two best `(index, dist2)` so far, ordered by `(dist2, index)`.
struct Best2 {
    a: (u32, f32),
    b: (u32, f32),
}

impl Best2 {
    #[inline]
    fn offer(&mut self, i: u32, d: f32) {
        let better = |x: (u32, f32), y: (u32, f32)| x.1 < y.1 || (x.1 == y.1 && x.0 < y.0);
        let c = (i, d);
        if better(c, self.a) {
            self.b = self.a;
            self.a = c;
        } else if better(c, self.b) {
            self.b = c;
        }
    }
}

fn build<const D: usize>(
    features: &[[f32; D]],
    order: &mut [u32],
    start: usize,
    end: usize,
    nodes: &mut Vec<Node>,
) -> u32 {
    let id = nodes.len() as u32;
    if end - start <= LEAF_SIZE {
        nodes.push(Node::Leaf { start: start as u32, end: end as u32 });
        return id;
    }
    let (mut lo, mut hi) = ([f32::INFINITY; D], [f32::NEG_INFINITY; D]);
    for &i in &order[start..end] {
        let f = &features[i as usize];
        for d in 0..D {
            lo[d] = lo[d].min(f[d]);
            hi[d] = hi[d].max(f[d]);
        }
    }
    let dim = (0..D).max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])).then(b.cmp(&a))).unwrap_or(0);
    if hi[dim] <= lo[dim] {
        // All points identical: one leaf, however large.
        nodes.push(Node::Leaf { start: start as u32, end: end as u32 });
        return id;
    }
    let mid = start + (end - start) / 2;
    order[start..end].select_nth_unstable_by(mid - start, |&a, &b| {
        features[a as usize][dim].total_cmp(&features[b as usize][dim]).then(a.cmp(&b))
    });
    let value = features[order[mid] as usize][dim];
    nodes.push(Node::Leaf { start: 0, end: 0 }); // placeholder, replaced below
    let left = build(features, order, start, mid, nodes);
    let right = build(features, order, mid, end, nodes);
    // Points left of `mid` have x[dim] <= value and those right >= value; the search bound
    // treats the plane at `value` as the boundary, which holds for both sides.
    nodes[id as usize] = Node::Split { dim: dim as u16, value, left, right };
    id
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute<const D: usize>(f: &[[f32; D]], q: &[f32; D]) -> TwoNearest {
        let mut all: Vec<(u32, f32)> = f
            .iter()
            .enumerate()
            .filter(|(_, x)| x.iter().all(|v| v.is_finite()))
            .map(|(i, x)| (i as u32, feature_distance2(q, x)))
            .collect();
        all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        TwoNearest { first: all.first().copied(), second: all.get(1).copied() }
    }

    fn lcg(state: &mut u64) -> f32 {
        *state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        ((*state >> 40) as f32) / (1u64 << 24) as f32
    }

    #[test]
    fn matches_brute_force_on_random_and_awkward_sets() {
        let mut s = 7u64;
        // Clustered 33-D histograms with many duplicates and a quantised spread.
        let mut f: Vec<[f32; 33]> = (0..3000)
            .map(|i| {
                let c = (i % 17) as f32;
                std::array::from_fn(|d| if d % 3 == 0 { (c * 3.0 + lcg(&mut s) * 4.0).round() } else { c })
            })
            .collect();
        f[5] = [f32::NAN; 33];
        f.extend(std::iter::repeat_n([1.0; 33], 40));
        let tree = FeatureTree::new(&f);
        assert_eq!(tree.indexed_len(), f.len() - 1);
        let queries: Vec<[f32; 33]> = (0..400)
            .map(|i| if i % 4 == 0 { f[(i * 7) % f.len()] } else { std::array::from_fn(|_| lcg(&mut s) * 50.0) })
            .collect();
        let got = tree.two_nearest_batch(&queries);
        for (q, g) in queries.iter().zip(&got) {
            assert_eq!(*g, brute(&f, q));
        }
    }

    #[test]
    fn the_bounded_check_agrees_with_the_nearest() {
        let mut s = 11u64;
        // Quantised values: many exact ties in distance, decided by index.
        let f: Vec<[f32; 8]> = (0..2000).map(|_| std::array::from_fn(|_| (lcg(&mut s) * 4.0).round())).collect();
        let tree = FeatureTree::new(&f);
        for qi in 0..300 {
            let q: [f32; 8] = std::array::from_fn(|_| (lcg(&mut s) * 4.0).round());
            let nn = tree.two_nearest(&q).first.map(|(i, _)| i);
            for i in [(qi * 13) % f.len(), nn.unwrap_or(0) as usize] {
                let d = feature_distance2(&q, &f[i]);
                assert_eq!(tree.is_nearest(&q, i as u32, d), nn == Some(i as u32), "query {qi}, feature {i}");
            }
        }
        assert!(!tree.is_nearest(&[f32::NAN; 8], 0, 0.0));
    }

    #[test]
    fn small_and_empty_trees() {
        let empty: Vec<[f32; 4]> = Vec::new();
        let t = FeatureTree::new(&empty);
        assert_eq!(t.two_nearest(&[0.0; 4]), TwoNearest { first: None, second: None });
        let one = vec![[1.0f32; 4]];
        let t = FeatureTree::new(&one);
        assert_eq!(t.two_nearest(&[0.0; 4]), TwoNearest { first: Some((0, 4.0)), second: None });
        assert_eq!(t.two_nearest(&[f32::NAN; 4]).first, None);
    }
}
