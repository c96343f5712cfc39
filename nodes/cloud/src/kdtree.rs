//! [`KdTree`]: exact k-nearest-neighbour and radius search over a 3-D point set, the one
//! spatial index the segmenter (neighbourhoods), the fuser (FPFH, ICP correspondences) and
//! the reconstructor share.
//!
//! A thin layer over kiddo's `ImmutableKdTree<f32, 3>` that adds what kiddo leaves open:
//!
//! - **Canonical answers.** Every result is sorted by `(dist2, index)` and is exactly the
//!   first `k` (or all within `r`) of a brute-force scan sorted the same way, ties included:
//!   among points at the same distance the smaller indices win. Distances are those of
//!   [`squared_distance`], recomputed here from the stored points, so a query's answer is a
//!   pure function of the points and the query: independent of kiddo's internal layout, of
//!   its distance rounding, and of the number of threads. (How: kiddo is asked for `k + 1`
//!   neighbours; only when the `k`-th and `k+1`-th are tied to within a relative 1e-5 is the
//!   tie resolved with a radius query around the `k`-th distance, so clouds of many
//!   duplicate points stay correct and ordinary clouds pay one extra neighbour.)
//! - **Bad points.** Points with a coordinate that is NaN, infinite or ±`f32::MAX` (kiddo's
//!   internal sentinel) are kept in [`KdTree::points`] but not indexed: no query returns
//!   them. Queries with such a coordinate, `k = 0`, a negative or NaN radius and an empty
//!   tree all give empty answers; nothing here panics on data.
//! - **Precision.** Coordinates are `f32`. [`KdTree::from_f64`] first subtracts the centre
//!   of the cloud's bounding box (kept as [`KdTree::offset`]), so a tile at UTM-sized
//!   coordinates keeps millimetres; distances are the same in either frame.
//! - **Batches.** [`KdTree::knn_batch`] and [`KdTree::radius_batch`] (and the per-point
//!   loops of the other geometry modules) run queries as rayon tasks scheduled in Morton
//!   order of the query positions, for cache locality, and store row `i` for query `i`: the
//!   schedule, like the thread count, cannot change the output.

use std::fmt;
use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::GeomError;

type Tree = ImmutableKdTree<f32, 3>;

/// Relative slack between kiddo's distance rounding and [`squared_distance`]'s (which differ
/// at most in summation order, a few ulps): decisions closer than this go to a re-check.
const REL_SLACK: f32 = 1e-5;

/// `d` widened by [`REL_SLACK`] (and by the smallest normal `f32`, for subnormal distances).
fn widen(d: f32) -> f32 {
    d * (1.0 + REL_SLACK) + f32::MIN_POSITIVE
}

/// The squared Euclidean distance every query reports, `(dx² + dy²) + dz²` in `f32`.
#[inline]
pub fn squared_distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

/// Whether the tree indexes a point with these coordinates (see the module docs).
#[inline]
pub fn indexable(p: [f32; 3]) -> bool {
    p.iter().all(|c| c.is_finite() && c.abs() < f32::MAX)
}

/// Below this many queries a batch runs in input order (ordering would cost more than it
/// saves).
const SPATIAL_ORDER_MIN: usize = 4096;

/// Query indices in Morton (Z-curve) order of their position, ties by index; non-finite
/// queries last. Running queries in this order keeps the tree's nodes in cache: on clouds
/// stored in random order, KNN runs about 1.4–1.6× faster. Every batch uses it to *schedule*
/// work only; results are stored by query index.
pub fn spatial_order(queries: &[[f32; 3]]) -> Vec<u32> {
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for p in queries.iter().filter(|p| indexable(**p)) {
        for d in 0..3 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    let scale: [f64; 3] = std::array::from_fn(|d| {
        let ext = f64::from(hi[d]) - f64::from(lo[d]);
        if ext > 0.0 {
            2_097_151.0 / ext
        } else {
            0.0
        }
    });
    // 21 bits per axis, interleaved.
    let spread = |v: u64| {
        let mut x = v & 0x1f_ffff;
        x = (x | x << 32) & 0x001f_0000_0000_ffff;
        x = (x | x << 16) & 0x001f_0000_ff00_00ff;
        x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
        x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
        x = (x | x << 2) & 0x1249_2492_4924_9249;
        x
    };
    let mut keyed: Vec<(u64, u32)> = queries
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let code = if indexable(*p) {
                let c: [u64; 3] = std::array::from_fn(|d| ((f64::from(p[d]) - f64::from(lo[d])) * scale[d]) as u64);
                spread(c[0]) | spread(c[1]) << 1 | spread(c[2]) << 2
            } else {
                u64::MAX
            };
            (code, i as u32)
        })
        .collect();
    keyed.par_sort_unstable();
    keyed.into_iter().map(|(_, i)| i).collect()
}

/// [`spatial_order`] of `f64` points (taken relative to the first finite one, so that
/// UTM-sized coordinates keep their resolution in `f32`). Reordering a cloud this way
/// before many queries from it (ICP's iterations) keeps the tree's nodes in cache.
pub fn spatial_order_f64(points: &[[f64; 3]]) -> Vec<u32> {
    let origin = points.iter().find(|p| p.iter().all(|c| c.is_finite())).copied().unwrap_or_default();
    let local: Vec<[f32; 3]> = points.iter().map(|p| std::array::from_fn(|d| (p[d] - origin[d]) as f32)).collect();
    spatial_order(&local)
}

/// `f(scratch, i)` for every query `i`, in parallel, scheduled in [`spatial_order`];
/// returned in index order, so the result does not depend on the schedule.
pub(crate) fn par_map_spatial<T, S, I, F>(queries: &[[f32; 3]], init: I, f: F) -> Vec<T>
where
    T: Copy + Send + Sync,
    I: Fn() -> S + Sync + Send,
    F: Fn(&mut S, usize) -> T + Sync + Send,
{
    if queries.len() < SPATIAL_ORDER_MIN {
        return (0..queries.len()).into_par_iter().map_init(init, |s, i| f(s, i)).collect();
    }
    let order = spatial_order(queries);
    let scheduled: Vec<T> = order.par_iter().map_init(&init, |s, &i| f(s, i as usize)).collect();
    let mut rank = vec![0u32; queries.len()];
    for (r, &i) in order.iter().enumerate() {
        rank[i as usize] = r as u32;
    }
    rank.par_iter().map(|&r| scheduled[r as usize]).collect()
}

/// [`par_map_spatial`] for results that are not `Copy` (moved, not copied, into place).
pub(crate) fn par_collect_spatial<T, F>(queries: &[[f32; 3]], f: F) -> Vec<T>
where
    T: Send,
    F: Fn(usize) -> T + Sync + Send,
{
    if queries.len() < SPATIAL_ORDER_MIN {
        return (0..queries.len()).into_par_iter().map(f).collect();
    }
    let order = spatial_order(queries);
    let scheduled: Vec<(u32, T)> = order.par_iter().map(|&i| (i, f(i as usize))).collect();
    let mut slots: Vec<Option<T>> = std::iter::repeat_with(|| None).take(queries.len()).collect();
    for (i, v) in scheduled {
        slots[i as usize] = Some(v);
    }
    // Every index appears once in `order`, so every slot is filled.
    slots.into_iter().flatten().collect()
}

/// One neighbour of a query: the point's index in the slice the tree was built from and its
/// squared distance (m²) to the query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    pub index: u32,
    pub dist2: f32,
}

/// Which neighbours of a point a per-point computation (normals, FPFH) uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Neighbourhood {
    /// The `k` nearest ([`KdTree::knn`]), the point itself included when it is in the tree.
    Knn(usize),
    /// All within this radius in metres ([`KdTree::radius`]).
    Radius(f32),
    /// At most `max_nn` nearest, none farther than `radius` ([`KdTree::knn_within`]; Open3D's
    /// `KDTreeSearchParamHybrid`).
    Hybrid { radius: f32, max_nn: usize },
}

impl Neighbourhood {
    /// `Ok(())` when `k`/`max_nn` are at least 1 and the radius is finite and positive.
    ///
    /// # Errors
    /// [`GeomError::InvalidParameter`] naming the offending field.
    pub fn check(&self) -> Result<(), GeomError> {
        let k_ok = |name, k: usize| {
            if k >= 1 {
                Ok(())
            } else {
                Err(GeomError::InvalidParameter { name, value: k as f64, expected: ">= 1" })
            }
        };
        match *self {
            Neighbourhood::Knn(k) => k_ok("k", k),
            Neighbourhood::Radius(r) => GeomError::check_positive("radius", f64::from(r)),
            Neighbourhood::Hybrid { radius, max_nn } => {
                GeomError::check_positive("radius", f64::from(radius))?;
                k_ok("max_nn", max_nn)
            }
        }
    }
}

/// The order of every answer: by `dist2`, then by index.
fn canonical(a: &Neighbour, b: &Neighbour) -> std::cmp::Ordering {
    a.dist2.total_cmp(&b.dist2).then(a.index.cmp(&b.index))
}

/// Sorts by `(dist2, index)`. kiddo's sorted answers are nearly always in this order
/// already (they differ only in exact ties and in rounding): one pass checks, and the
/// sort runs only when needed.
fn sort_canonical(v: &mut [Neighbour]) {
    if !v.is_sorted_by(|a, b| canonical(a, b).is_le()) {
        v.sort_unstable_by(canonical);
    }
}

/// Keeps the first `k` (≥ 1) of `v` in `(dist2, index)` order, sorted: a selection, then
/// a sort of only those `k`.
fn first_k_canonical(v: &mut Vec<Neighbour>, k: usize) {
    if v.len() > k && k > 0 {
        v.select_nth_unstable_by(k - 1, canonical);
        v.truncate(k);
    }
    sort_canonical(v);
}

/// The `k` nearest neighbours of each of `rows` queries, flat and row-major: row `i` is
/// `indices[i*k..(i+1)*k]` (and the same slice of `dist2`), sorted as [`KdTree::knn`] sorts.
///
/// Rows always have exactly `k` entries, because the segmenter batches fixed-size
/// neighbourhoods:
/// - when the tree indexes fewer than `k` points, the row holds all of them and is padded by
///   repeating its last (farthest) neighbour;
/// - when the query has no neighbour at all (empty tree, non-finite query), the row is
///   [`KnnTable::MISSING`] with `dist2 = +inf`.
#[derive(Debug, Clone, PartialEq)]
pub struct KnnTable {
    /// Entries per row.
    pub k: usize,
    /// Number of rows (queries); `indices.len() == dist2.len() == rows * k`.
    pub rows: usize,
    pub indices: Vec<u32>,
    pub dist2: Vec<f32>,
}

impl KnnTable {
    /// The index of a row entry that has no neighbour (see the type docs).
    pub const MISSING: u32 = u32::MAX;

    /// Number of rows (queries).
    pub fn len(&self) -> usize {
        self.rows
    }

    pub fn is_empty(&self) -> bool {
        self.rows == 0
    }

    /// Row `i`: neighbour indices and their squared distances.
    ///
    /// # Panics
    /// If `i >= self.len()`.
    pub fn row(&self, i: usize) -> (&[u32], &[f32]) {
        assert!(i < self.rows, "KnnTable row {i} of {}", self.rows);
        let r = i * self.k..(i + 1) * self.k;
        (&self.indices[r.clone()], &self.dist2[r])
    }
}

/// Variable-length neighbourhoods (radius queries) in compressed-row form: row `i` is
/// `indices[offsets[i]..offsets[i+1]]` (and the same slice of `dist2`), sorted as
/// [`KdTree::radius`] sorts.
#[derive(Debug, Clone, PartialEq)]
pub struct RadiusTable {
    /// `rows + 1` offsets, starting at 0.
    pub offsets: Vec<usize>,
    pub indices: Vec<u32>,
    pub dist2: Vec<f32>,
}

impl RadiusTable {
    /// Number of rows (queries).
    pub fn len(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Row `i`: neighbour indices and their squared distances.
    ///
    /// # Panics
    /// If `i >= self.len()`.
    pub fn row(&self, i: usize) -> (&[u32], &[f32]) {
        let r = self.offsets[i]..self.offsets[i + 1];
        (&self.indices[r.clone()], &self.dist2[r])
    }

    fn from_rows(rows: Vec<Vec<Neighbour>>) -> Self {
        let total = rows.iter().map(Vec::len).sum();
        let mut t = RadiusTable {
            offsets: Vec::with_capacity(rows.len() + 1),
            indices: Vec::with_capacity(total),
            dist2: Vec::with_capacity(total),
        };
        t.offsets.push(0);
        for row in rows {
            t.indices.extend(row.iter().map(|n| n.index));
            t.dist2.extend(row.iter().map(|n| n.dist2));
            t.offsets.push(t.indices.len());
        }
        t
    }
}

/// An exact KD-tree over a fixed point set (see the module docs for its guarantees).
pub struct KdTree {
    /// `None` when no point is indexable (kiddo is never asked to build an empty tree).
    tree: Option<Tree>,
    /// Every input point, in the tree's local frame, indexable or not.
    points: Vec<[f32; 3]>,
    /// Number of indexable points.
    indexed: usize,
    /// `p_input = p_local + offset` (zero for [`KdTree::new`]).
    offset: [f64; 3],
}

impl fmt::Debug for KdTree {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("KdTree")
            .field("len", &self.points.len())
            .field("indexed", &self.indexed)
            .field("offset", &self.offset)
            .finish_non_exhaustive()
    }
}

impl KdTree {
    /// Indexes `points` (indices in answers are positions in this slice).
    ///
    /// # Panics
    /// If `points` has more than `u32::MAX` entries (answers carry `u32` indices).
    pub fn new(points: &[[f32; 3]]) -> Self {
        Self::build(points.to_vec(), [0.0; 3])
    }

    /// Indexes `f64` points after subtracting the centre of their bounding box (of the
    /// indexable points), which [`KdTree::offset`] returns; [`KdTree::points`] and every
    /// query are then in that local frame (use [`KdTree::to_local`] for queries). At ±1e6 m
    /// a raw `f32` would have a 6 cm quantum; the local frame keeps the cloud's own extent's
    /// precision (about 1e-7 of the extent).
    ///
    /// # Panics
    /// If `points` has more than `u32::MAX` entries.
    pub fn from_f64(points: &[[f64; 3]]) -> Self {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points.iter().filter(|p| p.iter().all(|c| c.is_finite())) {
            for d in 0..3 {
                lo[d] = lo[d].min(p[d]);
                hi[d] = hi[d].max(p[d]);
            }
        }
        let offset = if lo[0] <= hi[0] { std::array::from_fn(|d| 0.5 * (lo[d] + hi[d])) } else { [0.0; 3] };
        let local = points.iter().map(|p| std::array::from_fn(|d| (p[d] - offset[d]) as f32)).collect();
        Self::build(local, offset)
    }

    fn build(points: Vec<[f32; 3]>, offset: [f64; 3]) -> Self {
        assert!(u32::try_from(points.len()).is_ok(), "KdTree: {} points exceed u32 indices", points.len());
        // The only construction error of an immutable tree is an index overflow, ruled out
        // by the assert above.
        let (tree, indexed) = if points.iter().all(|p| indexable(*p)) {
            let tree =
                (!points.is_empty()).then(|| Tree::new_from_slice(&points).expect("kiddo build: indices fit u32"));
            (tree, points.len())
        } else {
            let finite: Vec<u32> = (0..points.len() as u32).filter(|&i| indexable(points[i as usize])).collect();
            let tree = (!finite.is_empty()).then(|| {
                Tree::new_from_source(&finite, |&i, d| points[i as usize][d], |_, &i| i)
                    .expect("kiddo build: indices fit u32")
            });
            (tree, finite.len())
        };
        KdTree { tree, points, indexed, offset }
    }

    /// Number of points given (indexable or not): answers' indices are below this.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Number of points that queries can return (see the module docs on bad points).
    pub fn indexed_len(&self) -> usize {
        self.indexed
    }

    /// The points, in the local frame (`p_input = p_local + offset`).
    pub fn points(&self) -> &[[f32; 3]] {
        &self.points
    }

    /// The frame offset subtracted by [`KdTree::from_f64`] (zero for [`KdTree::new`]).
    pub fn offset(&self) -> [f64; 3] {
        self.offset
    }

    /// An input-frame point in the tree's local frame.
    pub fn to_local(&self, p: [f64; 3]) -> [f32; 3] {
        std::array::from_fn(|d| (p[d] - self.offset[d]) as f32)
    }

    fn neighbour(&self, q: [f32; 3], index: u32) -> Neighbour {
        Neighbour { index, dist2: squared_distance(q, self.points[index as usize]) }
    }

    /// The `min(k, indexed_len)` nearest indexed points to `q`, sorted by `(dist2, index)`;
    /// empty for `k = 0`, an empty tree or a non-finite `q`.
    pub fn knn(&self, q: [f32; 3], k: usize) -> Vec<Neighbour> {
        let mut out = Vec::with_capacity(k.min(self.indexed));
        self.knn_into(q, k, &mut out);
        out
    }

    /// [`KdTree::knn`] into a caller-owned buffer (cleared first).
    pub fn knn_into(&self, q: [f32; 3], k: usize, out: &mut Vec<Neighbour>) {
        out.clear();
        let Some(tree) = &self.tree else { return };
        if k == 0 || !indexable(q) {
            return;
        }
        let want = k.min(self.indexed);
        let ask = (want + 1).min(self.indexed);
        let Some(ask_nz) = NonZeroUsize::new(ask) else { return };
        let found = tree.query(&q).nearest_n::<SquaredEuclidean<f32>>(ask_nz).execute();
        if found.len() > want && found[want].distance <= widen(found[want - 1].distance) {
            // The k-th and (k+1)-th are (nearly) tied: take every point that could be among
            // the first k by our own distance, then decide by (dist2, index).
            let limit = widen(found[want - 1].distance);
            let tied = tree.query(&q).within::<SquaredEuclidean<f32>>(limit).unsorted().execute();
            out.extend(tied.iter().map(|r| self.neighbour(q, r.item)));
        } else {
            out.extend(found.iter().take(want).map(|r| self.neighbour(q, r.item)));
        }
        sort_canonical(out);
        out.truncate(want);
    }

    /// The nearest indexed point to `q` (smallest index among equidistant ones); `None` for
    /// an empty tree or a non-finite `q`.
    pub fn nearest(&self, q: [f32; 3]) -> Option<Neighbour> {
        self.knn(q, 1).first().copied()
    }

    /// [`KdTree::nearest`] among the points within `r` of `q` (`dist2 <= r²`); `None` when
    /// there is none, and for `r` negative or NaN.
    ///
    /// The bound prunes the search: a query far from the cloud (an image cloud's points
    /// beyond the laser's reach, every ICP iteration) visits a few nodes instead of
    /// descending to the far nearest point — ~0.2 µs instead of ~8 µs per query here.
    pub fn nearest_within(&self, q: [f32; 3], r: f32) -> Option<Neighbour> {
        let tree = self.tree.as_ref()?;
        if r.is_nan() || r < 0.0 || !indexable(q) {
            return None;
        }
        let r2 = r * r;
        let two = NonZeroUsize::new(2.min(self.indexed))?;
        let found = tree.query(&q).nearest_n::<SquaredEuclidean<f32>>(two).within(widen(r2)).execute();
        let best = found.first()?;
        let pick = if found.len() > 1 && found[1].distance <= widen(best.distance) {
            // Nearly tied: decide by (dist2, index) as `knn` does.
            let limit = widen(best.distance);
            let tied = tree.query(&q).within::<SquaredEuclidean<f32>>(limit).unsorted().execute();
            tied.iter()
                .map(|t| self.neighbour(q, t.item))
                .min_by(|a, b| a.dist2.total_cmp(&b.dist2).then(a.index.cmp(&b.index)))?
        } else {
            self.neighbour(q, best.item)
        };
        (pick.dist2 <= r2).then_some(pick)
    }

    /// [`KdTree::nearest_within`], given a point `near` (an index) that is probably close
    /// to the answer, such as a query's partner in the previous iteration of an ICP: the
    /// nearest point is no farther than `near`, so the search is bounded by the distance
    /// to it (a little widened for rounding) where that is below `r`. The same answer as
    /// `nearest_within(q, r)` for any `near`; a point far inside `r` costs the few cells
    /// around it instead of a search of the whole ball.
    pub fn nearest_within_from(&self, q: [f32; 3], r: f32, near: u32) -> Option<Neighbour> {
        if r.is_nan() || r < 0.0 {
            return None;
        }
        let bound = match self.points.get(near as usize) {
            Some(&p) if indexable(p) => {
                let d = squared_distance(q, p).sqrt();
                // NaN (a non-finite query) keeps `r`; nearest_within then finds nothing.
                (d * (1.0 + 1e-4) + 1e-6).min(r)
            }
            _ => r,
        };
        self.nearest_within(q, bound)
    }

    /// [`KdTree::knn`] for every query, in parallel; see [`KnnTable`] for the row layout and
    /// padding.
    pub fn knn_batch(&self, queries: &[[f32; 3]], k: usize) -> KnnTable {
        let n = queries.len();
        let mut table = KnnTable { k, rows: n, indices: vec![0; n * k], dist2: vec![0.0; n * k] };
        if k == 0 {
            return table;
        }
        let fill = |buf: &mut Vec<Neighbour>, q: [f32; 3], idx: &mut [u32], d2: &mut [f32]| {
            self.knn_into(q, k, buf);
            let pad = buf.last().copied().unwrap_or(Neighbour { index: KnnTable::MISSING, dist2: f32::INFINITY });
            for j in 0..k {
                let nb = buf.get(j).copied().unwrap_or(pad);
                idx[j] = nb.index;
                d2[j] = nb.dist2;
            }
        };
        if n < SPATIAL_ORDER_MIN {
            table
                .indices
                .par_chunks_mut(k)
                .zip(table.dist2.par_chunks_mut(k))
                .zip(queries.par_iter())
                .for_each_init(|| Vec::with_capacity(k + 1), |buf, ((idx, d2), q)| fill(buf, *q, idx, d2));
            return table;
        }
        // Rows computed in spatial order, then moved to their query's row.
        let order = spatial_order(queries);
        let (mut idx_s, mut d2_s) = (vec![0u32; n * k], vec![0f32; n * k]);
        idx_s.par_chunks_mut(k).zip(d2_s.par_chunks_mut(k)).zip(order.par_iter()).for_each_init(
            || Vec::with_capacity(k + 1),
            |buf, ((idx, d2), &i)| fill(buf, queries[i as usize], idx, d2),
        );
        let mut rank = vec![0u32; n];
        for (r, &i) in order.iter().enumerate() {
            rank[i as usize] = r as u32;
        }
        table.indices.par_chunks_mut(k).zip(table.dist2.par_chunks_mut(k)).zip(rank.par_iter()).for_each(
            |((idx, d2), &r)| {
                let src = r as usize * k..(r as usize + 1) * k;
                idx.copy_from_slice(&idx_s[src.clone()]);
                d2.copy_from_slice(&d2_s[src]);
            },
        );
        table
    }

    /// Every indexed point within `r` of `q` (`dist2 <= r²`, boundary included), sorted by
    /// `(dist2, index)`; empty for an empty tree, a non-finite `q`, or `r` negative or NaN.
    pub fn radius(&self, q: [f32; 3], r: f32) -> Vec<Neighbour> {
        let mut out = Vec::new();
        self.radius_into(q, r, &mut out);
        out
    }

    /// [`KdTree::radius`] into a caller-owned buffer (cleared first).
    pub fn radius_into(&self, q: [f32; 3], r: f32, out: &mut Vec<Neighbour>) {
        self.radius_unsorted_into(q, r, out);
        sort_canonical(out);
    }

    /// Every indexed point within `r` of `q` into `out` (cleared first), in traversal
    /// order: streamed, with no result vector of kiddo's in between.
    fn radius_unsorted_into(&self, q: [f32; 3], r: f32, out: &mut Vec<Neighbour>) {
        out.clear();
        let Some(tree) = &self.tree else { return };
        if r.is_nan() || r < 0.0 || !indexable(q) {
            return;
        }
        let r2 = r * r;
        tree.query(&q).within::<SquaredEuclidean<f32>>(widen(r2)).unsorted().visit(|f| {
            let n = self.neighbour(q, f.item);
            if n.dist2 <= r2 {
                out.push(n);
            }
        });
    }

    /// [`KdTree::radius`] for every query, in parallel.
    pub fn radius_batch(&self, queries: &[[f32; 3]], r: f32) -> RadiusTable {
        if queries.len() < SPATIAL_ORDER_MIN {
            return RadiusTable::from_rows(queries.par_iter().map(|q| self.radius(*q, r)).collect());
        }
        let order = spatial_order(queries);
        let mut rows: Vec<Vec<Neighbour>> = order.par_iter().map(|&i| self.radius(queries[i as usize], r)).collect();
        let mut by_query: Vec<Vec<Neighbour>> = vec![Vec::new(); queries.len()];
        for (row, &i) in rows.iter_mut().zip(&order) {
            by_query[i as usize] = std::mem::take(row);
        }
        RadiusTable::from_rows(by_query)
    }

    /// The first `min(k, ...)` of [`KdTree::knn`] that are also within `r` (Open3D's
    /// "hybrid" search: at most `k` neighbours, none farther than `r`).
    pub fn knn_within(&self, q: [f32; 3], k: usize, r: f32) -> Vec<Neighbour> {
        let mut out = Vec::new();
        self.knn_within_into(q, k, r, &mut out);
        out
    }

    /// [`KdTree::knn_within`] into a caller-owned buffer (cleared first).
    ///
    /// Searched as a radius query, then the first `k` of it: the same answer as the first
    /// `k` of [`KdTree::knn`] within `r`, and for the neighbourhoods this is made for
    /// (normals and FPFH on a voxel grid, where the radius holds fewer than `k` points)
    /// about half the cost of a `k + 1` nearest search, which keeps a sorted heap.
    pub fn knn_within_into(&self, q: [f32; 3], k: usize, r: f32, out: &mut Vec<Neighbour>) {
        if k == 0 {
            out.clear();
            return;
        }
        self.radius_unsorted_into(q, r, out);
        first_k_canonical(out, k);
    }

    /// The neighbourhood `n` of `q` into a caller-owned buffer (cleared first), sorted by
    /// `(dist2, index)`.
    pub fn neighbourhood_into(&self, q: [f32; 3], n: Neighbourhood, out: &mut Vec<Neighbour>) {
        match n {
            Neighbourhood::Knn(k) => self.knn_into(q, k, out),
            Neighbourhood::Radius(r) => self.radius_into(q, r, out),
            Neighbourhood::Hybrid { radius, max_nn } => self.knn_within_into(q, max_nn, radius, out),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiny_cloud_by_hand() {
        let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [1.0, 0.0, 0.0]];
        let t = KdTree::new(&pts);
        let n = t.knn([0.9, 0.0, 0.0], 3);
        assert_eq!(n.iter().map(|n| n.index).collect::<Vec<_>>(), vec![1, 3, 0]);
        // r is a radius, not a squared radius; the boundary is included.
        let r = t.radius([0.0, 0.0, 0.0], 1.0);
        assert_eq!(r.iter().map(|n| n.index).collect::<Vec<_>>(), vec![0, 1, 3]);
        assert_eq!(t.nearest([0.0, 1.9, 0.0]).map(|n| n.index), Some(2));
    }

    #[test]
    fn bad_points_are_not_indexed() {
        let pts = [[f32::NAN, 0.0, 0.0], [1.0, 1.0, 1.0], [f32::INFINITY, 0.0, 0.0], [f32::MAX, 0.0, 0.0]];
        let t = KdTree::new(&pts);
        assert_eq!((t.len(), t.indexed_len()), (4, 1));
        assert_eq!(t.knn([0.0; 3], 10), vec![Neighbour { index: 1, dist2: 3.0 }]);
        assert!(t.knn([f32::NAN, 0.0, 0.0], 3).is_empty());
        assert!(t.radius([0.0; 3], f32::NAN).is_empty());
        assert!(t.radius([0.0; 3], -1.0).is_empty());
    }

    #[test]
    fn from_f64_keeps_precision() {
        let pts = [[500_000.001, 4_000_000.002, 10.0], [500_000.002, 4_000_000.002, 10.0]];
        let t = KdTree::from_f64(&pts);
        let n = t.knn(t.to_local([500_000.001, 4_000_000.002, 10.0]), 2);
        assert_eq!(n[0].index, 0);
        assert!((n[1].dist2.sqrt() - 0.001).abs() < 1e-6, "{n:?}");
    }
}
