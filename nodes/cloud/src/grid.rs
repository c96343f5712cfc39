//! [`Grid`]: exact k-nearest-neighbour search over a small point set by a uniform grid, for
//! the case a kd-tree serves worst: many queries with a large `k` among a few thousand
//! points (the segmenter's crop pyramids ask every point of a crop for its 91 nearest).
//!
//! **How.** Points are counting-sorted into cubic cells of side `h`. A query visits the
//! cells in rings of growing Chebyshev radius around its own cell. After ring `r` every
//! point closer than `R` (the distance from the query to the nearest face of the visited
//! block, ∞ on a side where the grid ends) has been seen; the search stops as soon as
//! the `k`-th nearest candidate is closer than `R` by a relative margin. The answer is the
//! first `k` candidates in `(dist2, index)` order.
//!
//! **Same answers as [`KdTree`](crate::KdTree).** Distances are [`squared_distance`]'s,
//! results are sorted by `(dist2, index)` and are exactly the first `k` of a brute-force
//! scan sorted the same way, ties included; points that are not [`indexable`] are never
//! returned; a table row of a query with fewer than `k` points to find is padded by its
//! last neighbour, and a query with none is [`KnnTable::MISSING`] (as
//! [`KdTree::knn_batch`](crate::KdTree::knn_batch)). The oracle tests check this against
//! brute force and against the kd-tree.
//!
//! **Cell size.** `h` is chosen so that an occupied cell holds about `per_cell` points,
//! whatever the cloud's dimension: a first grid from the bounding box, then one correction
//! from the occupancy it found (a road crop fills a plane, not its box). With `per_cell ≈
//! k/11` (measured best for k = 91 on road crops: 3× the kd-tree) the `k`-th neighbour lies
//! one to two cells away, and a query reads 2–4 k candidates
//! where a kd-tree with a `k`-long result list visits many more.

use rayon::prelude::*;

use crate::kdtree::{indexable, squared_distance, KnnTable, Neighbour};

/// Cells at most this many times the point count (a very uneven cloud gets larger cells).
const MAX_CELLS_PER_POINT: usize = 8;

/// Relative margin between the `k`-th candidate and the searched radius, for `f32`
/// rounding in [`squared_distance`] (a few ulps).
const MARGIN: f64 = 1e-6;

/// A uniform grid over a point set (see the module docs).
#[derive(Debug, Clone)]
pub struct Grid {
    origin: [f64; 3],
    h: f64,
    dims: [usize; 3],
    /// `cells + 1` offsets into `members`.
    start: Vec<u32>,
    /// Point indices, cell by cell, ascending within a cell.
    members: Vec<u32>,
    /// `members`' positions, in the same order (read together with them).
    pos: Vec<[f32; 3]>,
}

impl Grid {
    /// Indexes `points` in cells holding about `per_cell` points each (clamped to ≥ 1).
    pub fn new(points: &[[f32; 3]], per_cell: f64) -> Self {
        let per_cell = if per_cell.is_finite() { per_cell.max(1.0) } else { 1.0 };
        let Some((live, lo, ext)) = indexable_box(points) else { return Self::empty() };
        let n = live.len() as f64;
        let mut h = box_cell(ext, n / per_cell);
        // One correction from the occupancy: points per occupied cell grow as h^dim of the
        // cloud, taken as 2 (surfaces) between a curve's 1 and a volume's 3.
        let occupied = occupied_cells(points, &live, lo, h, dims_for(ext, h));
        let fill = n / occupied as f64;
        if fill > 0.0 {
            h *= (per_cell / fill).sqrt();
        }
        Self::build(points, &live, lo, ext, h)
    }

    fn empty() -> Self {
        Self { origin: [0.0; 3], h: 1.0, dims: [1; 3], start: vec![0, 0], members: Vec::new(), pos: Vec::new() }
    }

    fn build(points: &[[f32; 3]], live: &[u32], lo: [f64; 3], ext: [f64; 3], h: f64) -> Self {
        let h = h.max(min_cell(ext, live.len()));
        let dims = dims_for(ext, h);
        let cells = dims.iter().product::<usize>();
        let cell_of = |p: [f32; 3]| -> usize {
            let c: [usize; 3] = std::array::from_fn(|d| axis_cell(f64::from(p[d]), lo[d], h, dims[d]));
            (c[2] * dims[1] + c[1]) * dims[0] + c[0]
        };
        let mut start = vec![0u32; cells + 1];
        let keys: Vec<usize> = live.iter().map(|&i| cell_of(points[i as usize])).collect();
        for &key in &keys {
            start[key + 1] += 1;
        }
        for c in 0..cells {
            start[c + 1] += start[c];
        }
        let mut fill_at: Vec<u32> = start[..cells].to_vec();
        let mut members = vec![0u32; live.len()];
        for (&i, &key) in live.iter().zip(&keys) {
            members[fill_at[key] as usize] = i;
            fill_at[key] += 1;
        }
        let pos = members.iter().map(|&i| points[i as usize]).collect();
        Self { origin: lo, h, dims, start, members, pos }
    }

    /// Points indexed (the indexable ones).
    pub fn len(&self) -> usize {
        self.members.len()
    }

    /// Whether no point is indexed.
    pub fn is_empty(&self) -> bool {
        self.members.is_empty()
    }

    /// The `min(k, len)` nearest indexed points to `q`, sorted by `(dist2, index)`, into
    /// `out` (cleared first); empty for `k = 0`, an empty grid or a non-finite `q`.
    pub fn knn_into(&self, q: [f32; 3], k: usize, out: &mut Vec<Neighbour>) {
        let mut keys = Vec::new();
        self.knn_keys(q, k, &mut keys);
        out.clear();
        out.extend(keys.iter().map(|&key| unkey(key)));
    }

    /// [`Grid::knn_into`] as sort keys (see [`key`]): one `u64` comparison orders two
    /// candidates as `(dist2, index)` does, and selection and sorting run on plain integers.
    fn knn_keys(&self, q: [f32; 3], k: usize, keys: &mut Vec<u64>) {
        keys.clear();
        let want = k.min(self.len());
        if want == 0 || !indexable(q) {
            return;
        }
        let qd: [f64; 3] = q.map(f64::from);
        let c: [usize; 3] = std::array::from_fn(|d| axis_cell(qd[d], self.origin[d], self.h, self.dims[d]));
        let mut r = 0usize;
        loop {
            self.visit_shell(q, c, r, keys);
            let reach = self.reach(qd, c, r);
            if reach.is_infinite() {
                break;
            }
            if keys.len() >= want {
                // Done once `want` candidates are inside the searched ball: a count, not a
                // selection (a key below `inside` has dist2 < t ≤ reach²·(1 − margin)).
                let inside = below(reach * reach * (1.0 - MARGIN));
                if keys.iter().filter(|&&key| key < inside).count() >= want {
                    break;
                }
            }
            r += 1;
        }
        if keys.len() > want {
            keys.select_nth_unstable(want - 1);
            keys.truncate(want);
        }
        keys.sort_unstable();
    }

    /// The `k` nearest neighbours of every query, as [`KdTree::knn_batch`]
    /// (crate::KdTree::knn_batch) lays them out (padding and missing rows included), in
    /// parallel.
    pub fn knn_table(&self, queries: &[[f32; 3]], k: usize) -> KnnTable {
        let n = queries.len();
        let mut table = KnnTable { k, rows: n, indices: vec![0; n * k], dist2: vec![0.0; n * k] };
        if k == 0 {
            return table;
        }
        table.indices.par_chunks_mut(k).zip(table.dist2.par_chunks_mut(k)).zip(queries.par_iter()).for_each_init(
            || Vec::with_capacity(4 * k),
            |keys, ((idx, d2), &q)| {
                self.knn_keys(q, k, keys);
                let pad =
                    keys.last().map_or(Neighbour { index: KnnTable::MISSING, dist2: f32::INFINITY }, |&key| unkey(key));
                for j in 0..k {
                    let nb = keys.get(j).map_or(pad, |&key| unkey(key));
                    idx[j] = nb.index;
                    d2[j] = nb.dist2;
                }
            },
        );
        table
    }

    /// Adds the points of the cells at Chebyshev distance exactly `r` from cell `c`.
    fn visit_shell(&self, q: [f32; 3], c: [usize; 3], r: usize, out: &mut Vec<u64>) {
        let span = |d: usize| (c[d].saturating_sub(r), (c[d] + r).min(self.dims[d] - 1));
        let ((x0, x1), (y0, y1), (z0, z1)) = (span(0), span(1), span(2));
        for z in z0..=z1 {
            let zr = z.abs_diff(c[2]) == r;
            for y in y0..=y1 {
                let row = (z * self.dims[1] + y) * self.dims[0];
                if zr || y.abs_diff(c[1]) == r {
                    self.visit_cells(q, row + x0, row + x1 + 1, out);
                } else {
                    // Inside the shell's extent in y and z: only its two x faces.
                    if c[0] >= r {
                        self.visit_cells(q, row + c[0] - r, row + c[0] - r + 1, out);
                    }
                    if r > 0 && c[0] + r < self.dims[0] {
                        self.visit_cells(q, row + c[0] + r, row + c[0] + r + 1, out);
                    }
                }
            }
        }
    }

    /// Adds the points of cells `a..b` (consecutive in x).
    fn visit_cells(&self, q: [f32; 3], a: usize, b: usize, out: &mut Vec<u64>) {
        let (s, e) = (self.start[a] as usize, self.start[b] as usize);
        out.extend(
            self.members[s..e].iter().zip(&self.pos[s..e]).map(|(&index, &p)| key(squared_distance(q, p), index)),
        );
    }

    /// The radius within which every point has been visited after ring `r` around cell
    /// `c`: the distance from `q` to the block's nearest face, ∞ for a side at the grid's
    /// end (nothing lies beyond it).
    fn reach(&self, q: [f64; 3], c: [usize; 3], r: usize) -> f64 {
        let mut reach = f64::INFINITY;
        for d in 0..3 {
            if c[d] >= r + 1 {
                reach = reach.min(q[d] - (self.origin[d] + (c[d] - r) as f64 * self.h));
            }
            if c[d] + r + 1 < self.dims[d] {
                reach = reach.min(self.origin[d] + (c[d] + r + 1) as f64 * self.h - q[d]);
            }
        }
        reach.max(0.0)
    }
}

/// A candidate as one integer that sorts as `(dist2, index)`: the bits of a non-negative
/// `f32` (a squared distance, never NaN or negative) order as its value.
fn key(dist2: f32, index: u32) -> u64 {
    (u64::from(dist2.to_bits()) << 32) | u64::from(index)
}

/// The smallest key of a candidate at a squared distance `t` or more, for the largest
/// `f32` `t` not above `r2`: every key below it is a candidate with `dist2 < r2`.
fn below(r2: f64) -> u64 {
    let mut t = r2 as f32;
    if f64::from(t) > r2 {
        t = t.next_down();
    }
    if t <= 0.0 {
        return 0;
    }
    key(t, 0)
}

fn unkey(key: u64) -> Neighbour {
    Neighbour { index: key as u32, dist2: f32::from_bits((key >> 32) as u32) }
}

/// The indexable points' indices, their box's low corner and extents; `None` if there is
/// no such point.
fn indexable_box(points: &[[f32; 3]]) -> Option<(Vec<u32>, [f64; 3], [f64; 3])> {
    let live: Vec<u32> = (0..points.len() as u32).filter(|&i| indexable(points[i as usize])).collect();
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for &i in &live {
        for d in 0..3 {
            let c = f64::from(points[i as usize][d]);
            lo[d] = lo[d].min(c);
            hi[d] = hi[d].max(c);
        }
    }
    (!live.is_empty()).then(|| (live, lo, std::array::from_fn(|d| hi[d] - lo[d])))
}

/// The cell of coordinate `x` on an axis of `dims` cells from `lo`, clamped to the grid.
fn axis_cell(x: f64, lo: f64, h: f64, dims: usize) -> usize {
    let c = ((x - lo) / h).floor();
    if c <= 0.0 {
        0
    } else {
        (c as usize).min(dims - 1)
    }
}

/// Cells per axis for extents `ext` and side `h`.
fn dims_for(ext: [f64; 3], h: f64) -> [usize; 3] {
    ext.map(|e| ((e / h).floor() as usize).saturating_add(1))
}

/// The side that cuts the bounding box into about `cells` cells, counting only the axes
/// the box really extends along (a flat box is cut in two dimensions).
fn box_cell(ext: [f64; 3], cells: f64) -> f64 {
    let mut e = ext;
    e.sort_by(|a, b| b.total_cmp(a));
    let cells = cells.max(1.0);
    let h3 = (e[0] * e[1] * e[2] / cells).cbrt();
    if e[2] >= h3 && h3 > 0.0 {
        return h3;
    }
    let h2 = (e[0] * e[1] / cells).sqrt();
    if e[1] >= h2 && h2 > 0.0 {
        return h2;
    }
    let h1 = e[0] / cells;
    if h1 > 0.0 {
        h1
    } else {
        1.0
    }
}

/// The smallest side that keeps the grid within [`MAX_CELLS_PER_POINT`] cells per point.
fn min_cell(ext: [f64; 3], n: usize) -> f64 {
    let budget = (MAX_CELLS_PER_POINT * n.max(1)) as f64;
    let mut h = box_cell(ext, budget);
    while dims_for(ext, h).iter().map(|&d| d as f64).product::<f64>() > budget {
        h *= 1.25;
    }
    h
}

/// Distinct cells the points fall in, for side `h` (a sort of their keys: no grid array).
fn occupied_cells(points: &[[f32; 3]], live: &[u32], lo: [f64; 3], h: f64, dims: [usize; 3]) -> usize {
    let mut keys: Vec<u64> = live
        .iter()
        .map(|&i| {
            let p = points[i as usize];
            let c: [u64; 3] = std::array::from_fn(|d| axis_cell(f64::from(p[d]), lo[d], h, dims[d]) as u64);
            (c[2] * dims[1] as u64 + c[1]) * dims[0] as u64 + c[0]
        })
        .collect();
    keys.sort_unstable();
    keys.dedup();
    keys.len().max(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::KdTree;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn canonical(a: &Neighbour, b: &Neighbour) -> std::cmp::Ordering {
        a.dist2.total_cmp(&b.dist2).then(a.index.cmp(&b.index))
    }

    fn brute(points: &[[f32; 3]], q: [f32; 3], k: usize) -> Vec<Neighbour> {
        let mut all: Vec<Neighbour> = (0..points.len() as u32)
            .filter(|&i| indexable(points[i as usize]))
            .map(|i| Neighbour { index: i, dist2: squared_distance(q, points[i as usize]) })
            .collect();
        all.sort_unstable_by(canonical);
        all.truncate(k);
        all
    }

    /// Awkward clouds: a plane with a pole, duplicates, a ±1e6 spread, a line, non-finite
    /// points, fewer points than k.
    fn clouds() -> Vec<Vec<[f32; 3]>> {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut plane_pole: Vec<[f32; 3]> = (0..3000)
            .map(|_| [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), rng.random_range(0.0..0.02)])
            .collect();
        plane_pole.extend((0..300).map(|_| [1.0 + rng.random_range(0.0..0.1), 1.0, rng.random_range(0.0..8.0)]));
        let dup: Vec<[f32; 3]> = (0..500).map(|i| [(i % 7) as f32 * 0.5, 0.0, 0.0]).collect();
        let spread: Vec<[f32; 3]> = (0..400)
            .map(|i| {
                if i % 50 == 0 {
                    [1e6, -1e6, 3.0]
                } else {
                    [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), 0.0]
                }
            })
            .collect();
        let line: Vec<[f32; 3]> = (0..600).map(|i| [i as f32 * 0.01, 0.0, 0.0]).collect();
        let mut bad = line.clone();
        bad[3] = [f32::NAN, 0.0, 0.0];
        bad[9] = [f32::INFINITY, 1.0, 0.0];
        bad[11] = [f32::MAX, 0.0, 0.0];
        let few: Vec<[f32; 3]> = (0..20).map(|i| [i as f32, (i * i) as f32 * 0.1, 0.0]).collect();
        vec![plane_pole, dup, spread, line, bad, few]
    }

    #[test]
    fn knn_matches_brute_force_on_awkward_clouds() {
        for (c, pts) in clouds().iter().enumerate() {
            for per_cell in [1.0, 4.0, 15.0, 200.0] {
                let grid = Grid::new(pts, per_cell);
                let mut out = Vec::new();
                for k in [1, 8, 91] {
                    for (i, &q) in pts.iter().enumerate().step_by(7) {
                        grid.knn_into(q, k, &mut out);
                        let want = if indexable(q) { brute(pts, q, k) } else { Vec::new() };
                        assert_eq!(out, want, "cloud {c}, per_cell {per_cell}, k {k}, query {i}");
                    }
                    // Queries off the points, outside the cloud's box too.
                    for q in [[0.3, -0.2, 0.5], [50.0, 50.0, -9.0], [-1e7, 0.0, 0.0]] {
                        grid.knn_into(q, k, &mut out);
                        assert_eq!(out, brute(pts, q, k), "cloud {c}, per_cell {per_cell}, k {k}, off-cloud {q:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn tables_equal_the_kd_trees() {
        for (c, pts) in clouds().iter().enumerate() {
            let grid = Grid::new(pts, 15.0);
            let tree = KdTree::new(pts);
            for k in [1, 16, 91] {
                assert_eq!(grid.knn_table(pts, k), tree.knn_batch(pts, k), "cloud {c}, k {k}");
            }
        }
    }

    #[test]
    fn empty_and_degenerate_inputs_give_empty_answers() {
        let mut out = vec![Neighbour { index: 1, dist2: 0.0 }];
        Grid::new(&[], 4.0).knn_into([0.0; 3], 5, &mut out);
        assert!(out.is_empty());
        let only_bad = [[f32::NAN; 3], [f32::INFINITY, 0.0, 0.0]];
        let grid = Grid::new(&only_bad, 4.0);
        assert!(grid.is_empty());
        let t = grid.knn_table(&only_bad, 3);
        assert!(t.indices.iter().all(|&i| i == KnnTable::MISSING));
        // One point repeated: every query finds it, padded.
        let same = [[1.0, 2.0, 3.0]; 5];
        let t = Grid::new(&same, f64::NAN).knn_table(&same[..1], 8);
        assert_eq!(t.indices, vec![0, 1, 2, 3, 4, 4, 4, 4]);
        Grid::new(&same, 4.0).knn_into([f32::NAN, 0.0, 0.0], 3, &mut out);
        assert!(out.is_empty());
    }
}
