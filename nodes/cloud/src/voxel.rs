//! Voxel-grid downsampling: one output point per occupied cube of side `leaf_m`.
//!
//! The grid is anchored at the origin: a point `p` falls in voxel
//! `floor(p / leaf_m)` per axis (`i64`), as PCL's `VoxelGrid` with no explicit origin.
//! [`voxel_centroids`] gives each occupied voxel's centroid; [`voxel_nearest_indices`]
//! gives, per voxel, the input point nearest that centroid, so that a downsampled cloud can
//! carry the attributes (labels, intensity, time) of real points.
//!
//! Invariants:
//! - output order is ascending voxel key `[ix, iy, iz]` (lexicographic), so it depends on
//!   the points only, not on hashing or threads;
//! - centroids are accumulated in `f64` relative to the first point of each voxel, so a
//!   tile at ±1e6 m keeps sub-micrometre centroids;
//! - points with a NaN or infinite coordinate are skipped and counted
//!   ([`Voxels::skipped`]); a finite point whose voxel index does not fit `i64` (a tiny
//!   leaf far from the origin) is an error, not a silent wrap.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hash, Hasher};

use rayon::prelude::*;

use crate::GeomError;

/// A point type the voxel grid accepts (`[f64; 3]` or `[f32; 3]`).
pub trait Xyz: Copy + Sync {
    /// The coordinates in `f64`.
    fn xyz(self) -> [f64; 3];
}

impl Xyz for [f64; 3] {
    #[inline]
    fn xyz(self) -> [f64; 3] {
        self
    }
}

impl Xyz for [f32; 3] {
    #[inline]
    fn xyz(self) -> [f64; 3] {
        self.map(f64::from)
    }
}

/// The occupied voxels of a cloud, sorted by key; every `Vec` has one entry per voxel.
#[derive(Debug, Clone, PartialEq)]
pub struct Voxels {
    /// The leaf size the grid was built with (m).
    pub leaf_m: f64,
    /// Voxel keys `floor(p / leaf_m)`, ascending.
    pub keys: Vec<[i64; 3]>,
    /// Centroid of the voxel's points (input frame).
    pub points: Vec<[f64; 3]>,
    /// Number of input points in the voxel (at least 1).
    pub counts: Vec<u32>,
    /// Smallest input index in the voxel: a representative for attributes when the nearest
    /// point ([`voxel_nearest_indices`]) is not needed.
    pub first_index: Vec<usize>,
    /// Input points skipped for a non-finite coordinate.
    pub skipped: usize,
}

impl Voxels {
    /// Number of occupied voxels.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }
}

/// The voxel key of `p`: `Ok(None)` when `p` has a non-finite coordinate.
///
/// # Errors
/// [`GeomError::InvalidParameter`] when `leaf_m` is not finite and positive;
/// [`GeomError::VoxelIndexOverflow`] when `p / leaf_m` is outside `i64`.
pub fn voxel_key(p: [f64; 3], leaf_m: f64) -> Result<Option<[i64; 3]>, GeomError> {
    GeomError::check_positive("leaf_m", leaf_m)?;
    key_of(p, leaf_m)
}

fn key_of(p: [f64; 3], leaf_m: f64) -> Result<Option<[i64; 3]>, GeomError> {
    if !p.iter().all(|c| c.is_finite()) {
        return Ok(None);
    }
    let mut key = [0i64; 3];
    for d in 0..3 {
        let f = (p[d] / leaf_m).floor();
        // 2^63 is exact in f64; `as` would saturate silently.
        if !(-9.223_372_036_854_776e18..9.223_372_036_854_776e18).contains(&f) {
            return Err(GeomError::VoxelIndexOverflow { coordinate: p[d], leaf_m });
        }
        key[d] = f as i64;
    }
    Ok(Some(key))
}

/// Centroid of every occupied voxel of side `leaf_m` (see the module docs).
///
/// # Errors
/// [`GeomError::InvalidParameter`] when `leaf_m` is not finite and positive;
/// [`GeomError::VoxelIndexOverflow`] for the first point (by index) whose voxel index does
/// not fit `i64`.
pub fn voxel_centroids<P: Xyz>(points: &[P], leaf_m: f64) -> Result<Voxels, GeomError> {
    grid(points, leaf_m).map(|(v, _)| v)
}

/// For each occupied voxel (in the order of [`voxel_centroids`]), the index of the input
/// point nearest its centroid; among equidistant points the smallest index.
///
/// # Errors
/// As [`voxel_centroids`].
pub fn voxel_nearest_indices<P: Xyz>(points: &[P], leaf_m: f64) -> Result<Vec<usize>, GeomError> {
    let (voxels, voxel_of) = grid(points, leaf_m)?;
    let mut best: Vec<(f64, usize)> = vec![(f64::INFINITY, usize::MAX); voxels.len()];
    for (i, (p, &v)) in points.iter().zip(&voxel_of).enumerate() {
        if v == usize::MAX {
            continue;
        }
        let (p, c) = (p.xyz(), voxels.points[v]);
        let d2 = (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2);
        // Strictly closer only: in index order, the first of equals stays.
        if d2 < best[v].0 || best[v].1 == usize::MAX {
            best[v] = (d2, i);
        }
    }
    Ok(best.into_iter().map(|(_, i)| i).collect())
}

/// The voxels and, per input point, its voxel's position in the output (`usize::MAX` when
/// skipped).
fn grid<P: Xyz>(points: &[P], leaf_m: f64) -> Result<(Voxels, Vec<usize>), GeomError> {
    GeomError::check_positive("leaf_m", leaf_m)?;
    // Keys in parallel; the first failing point by index is reported, whatever the threads.
    if let Some(bad) = points.par_iter().position_first(|p| key_of(p.xyz(), leaf_m).is_err()) {
        key_of(points[bad].xyz(), leaf_m)?;
    }
    let keys: Vec<Option<[i64; 3]>> = points.par_iter().map(|p| key_of(p.xyz(), leaf_m).ok().flatten()).collect();

    struct Acc {
        key: [i64; 3],
        anchor: [f64; 3],
        sum: [f64; 3],
        count: u32,
        first: usize,
    }
    let mut slot: HashMap<KeyHash, usize, BuildHasherDefault<KeyHasher>> = HashMap::default();
    let mut accs: Vec<Acc> = Vec::new();
    let mut voxel_of = vec![usize::MAX; points.len()];
    let mut skipped = 0;
    // Serial, in input order: the sums' rounding then depends on the points only.
    for (i, (p, key)) in points.iter().zip(&keys).enumerate() {
        let Some(key) = *key else {
            skipped += 1;
            continue;
        };
        let p = p.xyz();
        let a = *slot.entry(KeyHash(key)).or_insert_with(|| {
            accs.push(Acc { key, anchor: p, sum: [0.0; 3], count: 0, first: i });
            accs.len() - 1
        });
        let acc = &mut accs[a];
        for ((s, c), a) in acc.sum.iter_mut().zip(p).zip(acc.anchor) {
            *s += c - a;
        }
        acc.count = acc.count.saturating_add(1);
        voxel_of[i] = a;
    }
    let mut order: Vec<usize> = (0..accs.len()).collect();
    order.sort_unstable_by_key(|&a| accs[a].key);
    let mut rank = vec![0usize; accs.len()];
    for (r, &a) in order.iter().enumerate() {
        rank[a] = r;
    }
    for v in voxel_of.iter_mut().filter(|v| **v != usize::MAX) {
        *v = rank[*v];
    }
    let mut voxels = Voxels {
        leaf_m,
        keys: Vec::with_capacity(accs.len()),
        points: Vec::with_capacity(accs.len()),
        counts: Vec::with_capacity(accs.len()),
        first_index: Vec::with_capacity(accs.len()),
        skipped,
    };
    for &a in &order {
        let acc = &accs[a];
        let n = f64::from(acc.count);
        voxels.keys.push(acc.key);
        voxels.points.push(std::array::from_fn(|d| acc.anchor[d] + acc.sum[d] / n));
        voxels.counts.push(acc.count);
        voxels.first_index.push(acc.first);
    }
    Ok((voxels, voxel_of))
}

/// A voxel key hashed in one multiply-xorshift round (std's SipHash costs more than the
/// rest of the grid; the keys are not adversarial).
#[derive(PartialEq, Eq)]
struct KeyHash([i64; 3]);

impl Hash for KeyHash {
    fn hash<H: Hasher>(&self, state: &mut H) {
        let [x, y, z] = self.0.map(|c| c as u64);
        state.write_u64(
            x.wrapping_mul(0x9E37_79B9_7F4A_7C15)
                ^ y.wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
                ^ z.wrapping_mul(0x1656_67B1_9E37_79F9),
        );
    }
}

#[derive(Default)]
struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        // splitmix64's finaliser, so the low bits hashbrown uses are well mixed.
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ u64::from(b)).wrapping_mul(0x0100_0000_01B3);
        }
    }

    fn write_u64(&mut self, v: u64) {
        self.0 = v;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_voxels_by_hand() {
        let pts = [[0.25, 0.25, 0.25], [0.75, 0.25, 0.25], [-0.1, 0.0, 0.0], [0.5, 0.85, 0.25], [f64::NAN, 0.0, 0.0]];
        let v = voxel_centroids(&pts, 1.0).unwrap();
        assert_eq!(v.keys, vec![[-1, 0, 0], [0, 0, 0]]);
        assert_eq!(v.counts, vec![1, 3]);
        assert_eq!(v.first_index, vec![2, 0]);
        assert_eq!(v.skipped, 1);
        let c = v.points[1];
        assert!((c[0] - 0.5).abs() < 1e-12 && (c[1] - 0.45).abs() < 1e-12 && (c[2] - 0.25).abs() < 1e-12);
        // Points 0 and 1 are equally near the centroid (0.5, 0.45, 0.25): the smaller wins.
        assert_eq!(voxel_nearest_indices(&pts, 1.0).unwrap(), vec![2, 0]);
    }

    #[test]
    fn bad_leaf_and_overflow_are_errors() {
        let pts = [[0.0f64, 0.0, 0.0], [1e300, 0.0, 0.0]];
        for leaf in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(matches!(voxel_centroids(&pts, leaf), Err(GeomError::InvalidParameter { .. })));
        }
        assert_eq!(voxel_centroids(&pts, 0.01), Err(GeomError::VoxelIndexOverflow { coordinate: 1e300, leaf_m: 0.01 }));
    }
}
