//! Whole-scene inference without voxelising or splitting the scene into blocks: crops of
//! N nearest points are placed around points not yet covered, in a seeded random order,
//! until every point has at least `min_votes` predictions; overlapping crops each vote
//! (softmax scores summed), and a point's label is the argmax of its summed scores, its
//! confidence the mean winning probability.

use crate::config::NetConfig;
use crate::data::{collate, make_sample_from, Augment, Prepared};
use crate::model::TjyRoadNet;
use burn::tensor::activation::softmax;
use burn::tensor::Device;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// How to cover the scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InferOptions {
    /// Points per crop (the model's training crop size is a good choice).
    pub points: usize,
    /// Crops per forward pass.
    pub batch: usize,
    /// Predictions every point gets at least.
    pub min_votes: u32,
    pub seed: u64,
}

impl Default for InferOptions {
    fn default() -> Self {
        Self { points: 8192, batch: 4, min_votes: 1, seed: 0 }
    }
}

/// Labels and confidences for every point of the scene.
#[derive(Debug, Clone)]
pub struct Prediction {
    pub labels: Vec<u8>,
    pub confidence: Vec<f32>,
    /// Crops inferred.
    pub crops: usize,
    /// Seconds spent building crops (KNN pyramid) and in the network.
    pub crop_s: f64,
    pub network_s: f64,
}

/// Segments every point of `p`.
pub fn infer(model: &TjyRoadNet, cfg: &NetConfig, p: &Prepared, opts: &InferOptions, device: &Device) -> Prediction {
    let n = p.len();
    let c = cfg.num_classes;
    if n == 0 {
        return Prediction { labels: Vec::new(), confidence: Vec::new(), crops: 0, crop_s: 0.0, network_s: 0.0 };
    }
    let mut order: Vec<u32> = (0..n as u32).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(opts.seed));
    let mut votes = vec![0u32; n];
    let mut scores = vec![0f32; n * c];
    let mut cursor = 0;
    let mut crops = 0usize;
    let min_votes = opts.min_votes.max(1);
    let (mut crop_s, mut network_s) = (0.0, 0.0);
    loop {
        // Choose a batch of centres, marking coverage as each crop is placed.
        let t0 = std::time::Instant::now();
        let mut batch = Vec::new();
        while batch.len() < opts.batch.max(1) {
            while cursor < n && votes[order[cursor] as usize] >= min_votes {
                cursor += 1;
            }
            if cursor >= n {
                break;
            }
            let centre = p.xyz[order[cursor] as usize];
            let members: Vec<u32> = p.tree.knn(centre, opts.points).into_iter().map(|nb| nb.index).collect();
            if members.is_empty() {
                // A non-finite point: the tree never returns it, so no crop can hold it.
                votes[order[cursor] as usize] = min_votes;
                continue;
            }
            for &m in &members {
                votes[m as usize] += 1;
            }
            batch.push((members, crops + batch.len()));
        }
        if batch.is_empty() {
            break;
        }
        let samples: Vec<_> = batch
            .into_par_iter()
            .map(|(members, k)| {
                let seed = opts.seed ^ (k as u64).wrapping_mul(0x2545_F491_4F6C_DD1D);
                make_sample_from(p, members, opts.points, cfg, Augment::NONE, seed)
            })
            .collect();
        crops += samples.len();
        let input = collate(&samples, cfg, device);
        let t1 = std::time::Instant::now();
        crop_s += (t1 - t0).as_secs_f64();
        let logits = model.forward(&input);
        let [b, m, _] = logits.dims();
        let prob = softmax(logits.reshape([b * m, c]), 1).into_data().try_to_vec::<f32>().unwrap_or_default();
        network_s += t1.elapsed().as_secs_f64();
        for (s, sample) in samples.iter().enumerate() {
            for (j, &pt) in sample.points.iter().enumerate() {
                let row = &prob[(s * m + j) * c..(s * m + j + 1) * c];
                for (acc, v) in scores[pt as usize * c..(pt as usize + 1) * c].iter_mut().zip(row) {
                    *acc += v;
                }
            }
        }
    }
    let mut labels = Vec::with_capacity(n);
    let mut confidence = Vec::with_capacity(n);
    for row in scores.chunks(c) {
        let total: f32 = row.iter().sum();
        let mut best = 0;
        for (j, &v) in row.iter().enumerate() {
            if v > row[best] {
                best = j;
            }
        }
        // No vote (a non-finite point): unlabelled.
        labels.push(if total > 0.0 { best as u8 } else { crate::data::IGNORE });
        confidence.push(if total > 0.0 { row[best] / total } else { 0.0 });
    }
    Prediction { labels, confidence, crops, crop_s, network_s }
}
