//! Samples for the network: crops of N points from a labelled cloud, their features, and
//! the point pyramid (random sampling + KNN per level) the network gathers over.
//!
//! **Features** ([`IN_FEATURES`] per point): `x, y, z` centred on the crop, the unit
//! normal, intensity and a flag saying it is present, `r, g, b` and a flag. Inputs from
//! other sensors differ, so:
//! - intensity is normalised **per cloud** to its quantile (a 1024-bin CDF), which maps
//!   LAS counts, KITTI reflectance 0..1 and our simulated values onto the same 0..1 scale;
//! - absent intensity or colour is zero with its flag 0, and training drops each at random
//!   (`feature_dropout`), so a model trained with colour still works on a cloud without
//!   it; positions and normals (estimated here from the positions alone) are always there;
//! - densities differ: crops are a fixed number of *points* (not metres), so the receptive
//!   field follows the density, and training scales crops by 0.8–1.2.
//!
//! **Random sampling** is a prefix of a seeded random permutation: level `l + 1` is the
//! first `n_l / sub_ratio` points of level `l`, so every level is a prefix of the finer
//! one. Per level: the sorted K-nearest (enough for the widest dilated neighbourhood),
//! pooling indices (the K nearest of each kept point, in the finer level) and upsampling
//! indices (each point's nearest in the coarser level).

use crate::config::{Neighbourhood, NetConfig, IN_FEATURES};
use crate::model::{Level, Neighbours, NetInput};
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tjy_cloud::{Cloud, Grid, KdTree};

/// Label of a point without truth (ignored by the loss and the metrics).
pub const IGNORE: u8 = 255;

/// A cloud made ready for sampling: positions relative to its own centre (f32 keeps
/// millimetres there), normals, normalised intensity, colour, labels, and a KD-tree.
pub struct Prepared {
    pub xyz: Vec<[f32; 3]>,
    /// Where `xyz` is relative to (the cloud's bounding-box centre).
    pub origin: [f64; 3],
    pub normals: Vec<[f32; 3]>,
    pub intensity: Option<Vec<f32>>,
    pub rgb: Option<Vec<[u8; 3]>>,
    /// Per point class, [`IGNORE`] where unknown.
    pub labels: Vec<u8>,
    pub tree: KdTree,
}

impl std::fmt::Debug for Prepared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Prepared").field("points", &self.xyz.len()).field("origin", &self.origin).finish()
    }
}

/// Neighbours used for the normals (PCA).
pub const NORMAL_K: usize = 16;

impl Prepared {
    /// Prepares `cloud`: normals from the cloud's own normals if it has them, else
    /// estimated by PCA over [`NORMAL_K`] neighbours and oriented upward (+z).
    /// Labels ≥ `num_classes` become [`IGNORE`].
    pub fn new(cloud: &Cloud, num_classes: usize) -> Self {
        let origin = match cloud.bounds() {
            Some((lo, hi)) => [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, (lo[2] + hi[2]) / 2.0],
            None => [0.0; 3],
        };
        let xyz: Vec<[f32; 3]> = cloud
            .xyz
            .iter()
            .map(|p| [(p[0] - origin[0]) as f32, (p[1] - origin[1]) as f32, (p[2] - origin[2]) as f32])
            .collect();
        let tree = KdTree::new(&xyz);
        let normals = match &cloud.normals {
            Some(n) => n.clone(),
            None => {
                let opts = tjy_cloud::normals::NormalOptions {
                    neighbours: tjy_cloud::kdtree::Neighbourhood::Knn(NORMAL_K),
                    orient: tjy_cloud::normals::Orientation::PositiveZ,
                };
                // Valid options cannot fail; the fallback keeps the types honest.
                tjy_cloud::normals::estimate_normals(&xyz, &tree, opts)
                    .map_or_else(|_| vec![[0.0, 0.0, 1.0]; xyz.len()], |n| n.normals)
            }
        };
        let labels = match &cloud.label {
            Some(l) => l.iter().map(|&c| if usize::from(c) < num_classes { c } else { IGNORE }).collect(),
            None => vec![IGNORE; xyz.len()],
        };
        Self {
            intensity: cloud.intensity.as_deref().map(quantile_normalise),
            rgb: cloud.rgb.clone(),
            xyz,
            origin,
            normals,
            labels,
            tree,
        }
    }

    /// The points `idx` of this cloud (their normals, normalised intensities, colours and
    /// labels as they are here), with a tree of their own.
    pub fn subset(&self, idx: &[usize]) -> Prepared {
        let xyz: Vec<[f32; 3]> = idx.iter().map(|&i| self.xyz[i]).collect();
        Prepared {
            tree: KdTree::new(&xyz),
            xyz,
            origin: self.origin,
            normals: idx.iter().map(|&i| self.normals[i]).collect(),
            intensity: self.intensity.as_ref().map(|v| idx.iter().map(|&i| v[i]).collect()),
            rgb: self.rgb.as_ref().map(|v| idx.iter().map(|&i| v[i]).collect()),
            labels: idx.iter().map(|&i| self.labels[i]).collect(),
        }
    }

    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    /// Points per class (index = class, classes ≥ `num_classes` not counted).
    pub fn class_counts(&self, num_classes: usize) -> Vec<usize> {
        let mut c = vec![0; num_classes];
        for &l in &self.labels {
            if let Some(x) = c.get_mut(usize::from(l)) {
                *x += 1;
            }
        }
        c
    }
}

/// Maps values to their quantile in `[0, 1]` through a 1024-bin histogram of the cloud
/// (robust to the sensor's scale and offset; NaN → 0).
pub fn quantile_normalise(v: &[f32]) -> Vec<f32> {
    const BINS: usize = 1024;
    let finite = v.iter().copied().filter(|x| x.is_finite());
    let (lo, hi) = finite.fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)));
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) {
        return vec![0.0; v.len()];
    }
    let bin = |x: f32| (((x - lo) / (hi - lo)) * (BINS - 1) as f32).round().clamp(0.0, (BINS - 1) as f32) as usize;
    let mut hist = vec![0u64; BINS];
    for &x in v.iter().filter(|x| x.is_finite()) {
        hist[bin(x)] += 1;
    }
    let total = hist.iter().sum::<u64>() as f64;
    let mut cdf = vec![0f32; BINS];
    let mut acc = 0u64;
    for (c, h) in cdf.iter_mut().zip(&hist) {
        // Mid-rank of the bin.
        *c = ((acc as f64 + *h as f64 / 2.0) / total) as f32;
        acc += h;
    }
    v.iter().map(|&x| if x.is_finite() { cdf[bin(x)] } else { 0.0 }).collect()
}

/// How training perturbs a crop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Augment {
    /// Uniform rotation about z.
    pub rotate: bool,
    /// Per-axis scale in `[1 − s, 1 + s]`.
    pub scale: f32,
    /// Gaussian-ish jitter (metres, σ).
    pub jitter: f32,
    /// Probability of dropping intensity, and (separately) colour.
    pub feature_dropout: f32,
}

impl Augment {
    pub const NONE: Augment = Augment { rotate: false, scale: 0.0, jitter: 0.0, feature_dropout: 0.0 };
    pub const TRAIN: Augment = Augment { rotate: true, scale: 0.2, jitter: 0.005, feature_dropout: 0.3 };
}

/// One crop, pyramid included, in sample-local indices.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Index into the prepared cloud of each sample point, in pyramid order.
    pub points: Vec<u32>,
    pub features: Vec<[f32; IN_FEATURES]>,
    pub xyz: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub labels: Vec<u8>,
    /// Per level: points, sorted neighbour table `n × span`, up indices (to the next).
    pub levels: Vec<SampleLevel>,
}

#[derive(Debug, Clone)]
pub struct SampleLevel {
    pub n: usize,
    pub span: usize,
    /// `n × span` sorted neighbours (self first), padded by repeating the farthest.
    pub knn: Vec<u32>,
    /// `n`: nearest point of the next level (empty on the coarsest).
    pub up: Vec<u32>,
}

impl SampleLevel {
    /// Point `i`'s `j`-th neighbour in neighbourhood `nb`: entry `j · dilation` of its
    /// sorted row (the last one where the row is shorter).
    #[inline]
    pub(crate) fn neighbour(&self, i: usize, j: usize, nb: Neighbourhood) -> u32 {
        self.knn[i * self.span + (j * nb.dilation).min(self.span - 1)]
    }
}

/// Point counts per level for a crop of `n` points.
pub fn level_sizes(n: usize, cfg: &NetConfig) -> Vec<usize> {
    let mut v = vec![n];
    for _ in 0..cfg.stages() {
        let last = v[v.len() - 1];
        v.push((last / cfg.sub_ratio).max(1));
    }
    v
}

/// Builds the crop of the `n` points nearest `centre` (all of them, repeated at random
/// when the cloud has fewer), permuted by `seed`, augmented, with its pyramid.
pub fn make_sample(p: &Prepared, centre: [f32; 3], n: usize, cfg: &NetConfig, aug: Augment, seed: u64) -> Sample {
    let idx = p.tree.knn(centre, n).into_iter().map(|nb| nb.index).collect();
    make_sample_from(p, idx, n, cfg, aug, seed)
}

/// As [`make_sample`], for a crop whose members (indices into `p`) are already known.
pub fn make_sample_from(p: &Prepared, mut idx: Vec<u32>, n: usize, cfg: &NetConfig, aug: Augment, seed: u64) -> Sample {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    if idx.is_empty() {
        idx.push(0);
    }
    while idx.len() < n {
        let j = idx[rng.random_range(0..idx.len())];
        idx.push(j);
    }
    idx.shuffle(&mut rng);
    // Centre, then augment positions and normals alike.
    let mut mean = [0f64; 3];
    for &i in &idx {
        for (m, c) in mean.iter_mut().zip(p.xyz[i as usize]) {
            *m += f64::from(c);
        }
    }
    let mean = mean.map(|m| (m / n as f64) as f32);
    let theta = if aug.rotate { rng.random_range(0.0..std::f32::consts::TAU) } else { 0.0 };
    let (s, c) = theta.sin_cos();
    let sc: [f32; 3] =
        std::array::from_fn(|_| if aug.scale > 0.0 { rng.random_range(1.0 - aug.scale..1.0 + aug.scale) } else { 1.0 });
    let drop_i = aug.feature_dropout > 0.0 && rng.random::<f32>() < aug.feature_dropout;
    let drop_c = aug.feature_dropout > 0.0 && rng.random::<f32>() < aug.feature_dropout;
    let mut xyz = Vec::with_capacity(n);
    let mut normals = Vec::with_capacity(n);
    let mut features = Vec::with_capacity(n);
    let mut labels = Vec::with_capacity(n);
    for &i in &idx {
        let i = i as usize;
        let q = p.xyz[i];
        let (x, y, z) = (q[0] - mean[0], q[1] - mean[1], q[2] - mean[2]);
        let mut j = || {
            if aug.jitter > 0.0 {
                (rng.random::<f32>() + rng.random::<f32>() - 1.0) * aug.jitter * 1.7
            } else {
                0.0
            }
        };
        let pt = [(c * x - s * y) * sc[0] + j(), (s * x + c * y) * sc[1] + j(), z * sc[2] + j()];
        let nm = p.normals[i];
        // Normals of a scaled surface: scale by the inverse, renormalise.
        let nr = [(c * nm[0] - s * nm[1]) / sc[0], (s * nm[0] + c * nm[1]) / sc[1], nm[2] / sc[2]];
        let len = (nr[0] * nr[0] + nr[1] * nr[1] + nr[2] * nr[2]).sqrt();
        let nr = if len > 0.0 { nr.map(|v| v / len) } else { [0.0; 3] };
        let (inten, has_i) = match (&p.intensity, drop_i) {
            (Some(v), false) => (v[i], 1.0),
            _ => (0.0, 0.0),
        };
        let (rgb, has_c) = match (&p.rgb, drop_c) {
            (Some(v), false) => (v[i].map(|b| f32::from(b) / 255.0), 1.0),
            _ => ([0.0; 3], 0.0),
        };
        features.push([pt[0], pt[1], pt[2], nr[0], nr[1], nr[2], inten, has_i, rgb[0], rgb[1], rgb[2], has_c]);
        xyz.push(pt);
        normals.push(nr);
        labels.push(p.labels[i]);
    }
    let levels = pyramid(&xyz, cfg);
    Sample { points: idx, features, xyz, normals, labels, levels }
}

/// The per-level neighbour tables of a permuted crop.
pub fn pyramid(xyz: &[[f32; 3]], cfg: &NetConfig) -> Vec<SampleLevel> {
    let sizes = level_sizes(xyz.len(), cfg);
    let span = cfg.max_span();
    // Every point's `span` nearest (91 with dilation 6) by a grid, which answers such
    // large-k queries ~3× faster than the kd-tree (same answers).
    let per_cell = (span as f64 / 11.0).max(1.0);
    (0..sizes.len())
        .map(|l| {
            let n = sizes[l];
            let pts = &xyz[..n];
            if l >= cfg.stages() {
                return SampleLevel { n, span, knn: Vec::new(), up: Vec::new() };
            }
            let table = Grid::new(pts, per_cell).knn_table(pts, span);
            // A row without any neighbour (a non-finite point) points at itself.
            let knn: Vec<u32> = table
                .indices
                .iter()
                .enumerate()
                .map(|(j, &i)| if i == tjy_cloud::KnnTable::MISSING { (j / span) as u32 } else { i })
                .collect();
            let up = upsampling(pts, &knn, span, &xyz[..sizes[l + 1]]);
            SampleLevel { n, span, knn, up }
        })
        .collect()
}

/// Each point's nearest point of the next level (`next`, the first points of the same
/// permutation); 0 for a non-finite point. A point's sorted neighbour row already lists
/// every point closer than its last entry, so the first entry below `next.len()` is that
/// nearest point, exactly as the kd-tree would answer, ties included. Only a row holding
/// no such point (odds 0.75^91 for random sampling by 4) asks a kd-tree.
fn upsampling(pts: &[[f32; 3]], knn: &[u32], span: usize, next: &[[f32; 3]]) -> Vec<u32> {
    let m = next.len() as u32;
    let mut tree: Option<KdTree> = None;
    (0..pts.len())
        .map(|i| {
            if !tjy_cloud::kdtree::indexable(pts[i]) {
                return 0;
            }
            match knn[i * span..(i + 1) * span].iter().find(|&&j| j < m) {
                Some(&j) => j,
                None => tree.get_or_insert_with(|| KdTree::new(next)).nearest(pts[i]).map_or(0, |nb| nb.index),
            }
        })
        .collect()
}

fn int_tensor(v: Vec<i64>, device: &Device) -> Tensor<1, Int> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), device)
}

/// Stacks samples (same size, same config) into the network's input on `device`.
///
/// # Panics
/// If `samples` is empty or their sizes differ.
pub fn collate(samples: &[Sample], cfg: &NetConfig, device: &Device) -> NetInput {
    let b = samples.len();
    assert!(b > 0, "collate needs at least one sample");
    let n = samples[0].xyz.len();
    assert!(samples.iter().all(|s| s.xyz.len() == n), "samples of different sizes");
    let feats: Vec<f32> = samples.iter().flat_map(|s| s.features.iter().flatten().copied()).collect();
    let features = Tensor::from_data(TensorData::new(feats, [b, n, IN_FEATURES]), device);
    let nbs = cfg.neighbourhoods();
    let encoded = cfg.rce_neighbourhoods();
    let depth = samples[0].levels.len();
    let levels = (0..depth)
        .map(|l| {
            let nl = samples[0].levels[l].n;
            let width = if cfg.normals { 6 } else { 3 };
            let mut point_in = Vec::with_capacity(b * nl * width);
            for s in samples {
                for i in 0..nl {
                    point_in.extend_from_slice(&s.xyz[i]);
                    if cfg.normals {
                        point_in.extend_from_slice(&s.normals[i]);
                    }
                }
            }
            let last = l + 1 == depth;
            let neighbours = if last {
                Vec::new()
            } else {
                nbs.iter().map(|&nb| neighbours(samples, l, nl, nb, encoded.contains(&nb), cfg, device)).collect()
            };
            let pool = (!last).then(|| {
                let next = samples[0].levels[l + 1].n;
                int_tensor(neighbour_rows(samples, l, next, Neighbourhood { k: cfg.k, dilation: 1 }), device)
            });
            let up = (!last).then(|| {
                let next = samples[0].levels[l + 1].n;
                let v = samples
                    .iter()
                    .enumerate()
                    .flat_map(|(si, s)| s.levels[l].up.iter().map(move |&u| (si * next) as i64 + i64::from(u)))
                    .collect();
                int_tensor(v, device)
            });
            Level {
                n: nl,
                point_in: Tensor::from_data(TensorData::new(point_in, [b, nl, width]), device),
                neighbours,
                pool,
                up,
            }
        })
        .collect();
    NetInput { batch: b, features, levels, dropout_keep: None }
}

/// Neighbourhood `nb` of every point of level `l` (`n` points per sample): its flat
/// batch-row indices and, where RCE encodes it (`geometry`), each pair's offset, distance
/// and (with DWM) the angle to the centre's normal.
fn neighbours(
    samples: &[Sample],
    l: usize,
    n: usize,
    nb: Neighbourhood,
    geometry: bool,
    cfg: &NetConfig,
    device: &Device,
) -> Neighbours {
    let idx = int_tensor(neighbour_rows(samples, l, n, nb), device);
    if !geometry {
        return Neighbours { nb, idx, offsets: None, dwm_in: None };
    }
    let rows = samples.len() * n * nb.k;
    let g = if cfg.normals { 2 } else { 1 };
    let mut offsets = Vec::with_capacity(rows * 4);
    let mut dwm = Vec::with_capacity(if cfg.dwm { rows * g } else { 0 });
    for s in samples {
        let lv = &s.levels[l];
        for i in 0..n {
            let (pi, ni) = (s.xyz[i], s.normals[i]);
            for j in 0..nb.k {
                let pj = s.xyz[lv.neighbour(i, j, nb) as usize];
                let d = [pi[0] - pj[0], pi[1] - pj[1], pi[2] - pj[2]];
                let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + 1e-12).sqrt();
                offsets.extend_from_slice(&[d[0], d[1], d[2], dist]);
                if cfg.dwm {
                    dwm.push(dist);
                    if cfg.normals {
                        // cos of the angle between the centre normal and P_j − P_i.
                        dwm.push(-(d[0] * ni[0] + d[1] * ni[1] + d[2] * ni[2]) / (dist + 1e-6));
                    }
                }
            }
        }
    }
    let offsets = Some(Tensor::from_data(TensorData::new(offsets, [rows, 4]), device));
    let dwm_in = cfg.dwm.then(|| Tensor::from_data(TensorData::new(dwm, [rows, g]), device));
    Neighbours { nb, idx, offsets, dwm_in }
}

/// Flat batch-row indices of neighbourhood `nb` for the first `rows` points of level `l`.
fn neighbour_rows(samples: &[Sample], l: usize, rows: usize, nb: Neighbourhood) -> Vec<i64> {
    let mut v = Vec::with_capacity(samples.len() * rows * nb.k);
    for (si, s) in samples.iter().enumerate() {
        let lv = &s.levels[l];
        let off = (si * lv.n) as i64;
        for i in 0..rows {
            for j in 0..nb.k {
                v.push(off + i64::from(lv.neighbour(i, j, nb)));
            }
        }
    }
    v
}

/// Picks training crop centres: a class uniformly among those present, then a point of
/// that class uniformly (class-balanced sampling), then a crop around it.
#[derive(Debug)]
pub struct BalancedSampler {
    /// Per class, the points of that class.
    by_class: Vec<Vec<u32>>,
}

impl BalancedSampler {
    pub fn new(p: &Prepared, num_classes: usize) -> Self {
        let mut by_class = vec![Vec::new(); num_classes];
        for (i, &l) in p.labels.iter().enumerate() {
            if let Some(v) = by_class.get_mut(usize::from(l)) {
                v.push(i as u32);
            }
        }
        Self { by_class }
    }

    /// A crop centre, or `None` when the cloud has no labelled point.
    pub fn centre(&self, p: &Prepared, rng: &mut impl Rng) -> Option<[f32; 3]> {
        let present: Vec<&Vec<u32>> = self.by_class.iter().filter(|v| !v.is_empty()).collect();
        if present.is_empty() {
            return None;
        }
        let pts = present[rng.random_range(0..present.len())];
        Some(p.xyz[pts[rng.random_range(0..pts.len())] as usize])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upsampling_rows_equal_the_kd_trees_nearest() {
        let cfg = NetConfig::laser(7);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut xyz: Vec<[f32; 3]> = (0..2048)
            .map(|_| [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), rng.random_range(0.0..0.3)])
            .collect();
        // Duplicates (ties at distance 0) and non-finite points.
        for i in 0..40 {
            xyz[1000 + i] = xyz[i];
        }
        xyz[5] = [f32::NAN, 0.0, 0.0];
        xyz[700] = [0.0, f32::INFINITY, 0.0];
        let levels = pyramid(&xyz, &cfg);
        let sizes = level_sizes(xyz.len(), &cfg);
        for l in 0..cfg.stages() {
            let tree = KdTree::new(&xyz[..sizes[l + 1]]);
            for (i, &u) in levels[l].up.iter().enumerate() {
                let want = tree.nearest(xyz[i]).map_or(0, |nb| nb.index);
                assert_eq!(u, want, "level {l}, point {i}");
            }
        }
    }
}
