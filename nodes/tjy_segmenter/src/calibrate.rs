//! Calibration of the decision rule: one offset per class on the log of each point's mean
//! predicted probability, fitted on validation clouds to maximise their mIoU.
//!
//! Training samples crops around points of each class in turn and weighs the loss by
//! inverse class frequency, so the network learns a prior that over-predicts the rare
//! classes (on the test world: poles taken in trees and façades, grass taken for paint).
//! Adding `b_c` to `ln p_c` before the argmax moves that prior back (logit adjustment);
//! the offsets are fitted, not derived, because the two rebalancings interact. The fit is
//! coordinate ascent: for one class at a time, with the others' offsets fixed, every point
//! has a threshold above which it flips to that class, so one sort gives the exact mIoU
//! along a grid of offsets, and the best is kept; sweeps repeat until none changes.

use crate::metrics::{Confusion, Scores};

/// Offsets tried per class: `-RANGE / 50 ..= RANGE / 50` in steps of 1/50 (exact
/// decimals in the model's JSON).
const RANGE: i32 = 200;
const PER_UNIT: f64 = 50.0;
/// Sweeps over the classes at most (the fit usually settles in two or three).
const SWEEPS: usize = 6;

/// Labels and confidences from per-point class scores (`scores`: rows of `c`, summed
/// votes or mean probabilities) under offsets `bias` (empty: none): the label is the
/// first class maximising `score · e^bias` (with no offsets, the plain argmax), the
/// confidence its share of the row. A row of zeros (no vote) gives
/// [`crate::data::IGNORE`] and confidence 0.
pub fn decide(scores: &[f32], c: usize, bias: &[f64]) -> (Vec<u8>, Vec<f32>) {
    let w: Vec<f32> = if bias.len() == c { bias.iter().map(|b| b.exp() as f32).collect() } else { vec![1.0; c] };
    let mut labels = Vec::with_capacity(scores.len() / c.max(1));
    let mut confidence = Vec::with_capacity(labels.capacity());
    for row in scores.chunks(c.max(1)) {
        let total: f32 = row.iter().sum();
        let mut best = 0;
        for (j, &v) in row.iter().enumerate() {
            if v * w[j] > row[best] * w[best] {
                best = j;
            }
        }
        labels.push(if total > 0.0 { best as u8 } else { crate::data::IGNORE });
        confidence.push(if total > 0.0 { row[best] / total } else { 0.0 });
    }
    (labels, confidence)
}

/// What a fit found: the offsets and the validation figures without and with them.
#[derive(Debug, Clone)]
pub struct Calibration {
    pub bias: Vec<f64>,
    pub before: Scores,
    pub after: Scores,
    /// Sweeps run (the last changed nothing, unless the cap was reached).
    pub sweeps: usize,
}

/// Fits per-class offsets on `probs` (rows of `c` mean probabilities, as
/// [`crate::Prediction::probs`]) against `truth`. Points whose truth is not a class below
/// `c`, or that no crop held, are left out.
pub fn fit_class_bias(probs: &[f32], truth: &[u8], c: usize, names: &[&str]) -> Calibration {
    // Log-probabilities and truth of the points that count.
    let mut logp = Vec::new();
    let mut y = Vec::new();
    for (row, &t) in probs.chunks(c.max(1)).zip(truth) {
        if usize::from(t) < c && row.iter().sum::<f32>() > 0.0 {
            logp.extend(row.iter().map(|&p| p.max(1e-12).ln()));
            y.push(t);
        }
    }
    let n = y.len();
    let mut bias = vec![0f64; c];
    let grid: Vec<f64> = (-RANGE..=RANGE).map(|k| f64::from(k) / PER_UNIT).collect();
    let half_step = 0.5 / PER_UNIT;
    let miou = |m: &Confusion| m.scores(names).miou;
    let mut sweeps = 0;
    while sweeps < SWEEPS && n > 0 {
        sweeps += 1;
        let mut changed = false;
        for j in 0..c {
            // Each point's best other class under the current offsets, and the offset of
            // class j above which the point flips to j.
            let mut base = Confusion::new(c);
            let mut flips: Vec<(f64, u8, u8)> = Vec::with_capacity(n);
            for (row, &t) in logp.chunks(c).zip(&y) {
                let score = |k: usize| f64::from(row[k]) + bias[k];
                let mut o = usize::from(j == 0);
                for k in 0..c {
                    if k != j && score(k) > score(o) {
                        o = k;
                    }
                }
                base.m[usize::from(t)][o] += 1;
                flips.push((score(o) - f64::from(row[j]), t, o as u8));
            }
            flips.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
            let mut m = base;
            let mut next = 0;
            let (mut best_b, mut best_v) = (bias[j], f64::NEG_INFINITY);
            let mut current_v = f64::NEG_INFINITY;
            for &g in &grid {
                while next < flips.len() && flips[next].0 < g {
                    let (_, t, o) = flips[next];
                    m.m[usize::from(t)][usize::from(o)] -= 1;
                    m.m[usize::from(t)][j] += 1;
                    next += 1;
                }
                let v = miou(&m);
                if (g - bias[j]).abs() < half_step {
                    current_v = v;
                }
                // Strictly better, or as good and nearer zero: no offset without a gain.
                if v > best_v + 1e-9 || ((v - best_v).abs() <= 1e-9 && g.abs() < best_b.abs()) {
                    (best_b, best_v) = (g, v);
                }
            }
            if best_v > current_v + 1e-6 && (best_b - bias[j]).abs() >= half_step {
                bias[j] = best_b;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    let score = |b: &[f64]| {
        let (pred, _) = decide(probs, c, b);
        let mut m = Confusion::new(c);
        m.add(truth, &pred);
        m.scores(names)
    };
    Calibration { before: score(&[]), after: score(&bias), bias, sweeps }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_offsets_is_the_plain_argmax_and_unvoted_points_stay_unlabelled() {
        let scores = [0.2, 0.5, 0.3, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0];
        let (l, conf) = decide(&scores, 3, &[]);
        assert_eq!(l, vec![1, crate::data::IGNORE, 0]);
        assert_eq!(conf, vec![0.5, 0.0, 0.5]);
        // An offset moves the decision and the confidence follows the chosen class.
        let (l, conf) = decide(&scores, 3, &[0.0, 0.0, 0.6]);
        assert_eq!(l[0], 2);
        assert!((conf[0] - 0.3).abs() < 1e-6);
    }

    #[test]
    fn the_fit_undoes_a_shifted_prior_and_never_lowers_the_validation_miou() {
        // Three classes; the "network" over-predicts class 2: its probability carries an
        // extra factor e^1.5, so many class-0 and class-1 points are called 2.
        let c = 3;
        let mut probs = Vec::new();
        let mut truth = Vec::new();
        let mut state = 12345u64;
        let mut rnd = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 33) as f32) / (1u64 << 31) as f32
        };
        for i in 0..6000 {
            let t = [0u8, 0, 1, 1, 1, 2][i % 6];
            let mut logit = [rnd() * 2.0, rnd() * 2.0, rnd() * 2.0];
            logit[usize::from(t)] += 1.2;
            logit[2] += 1.5;
            let e: Vec<f32> = logit.iter().map(|v| v.exp()).collect();
            let s: f32 = e.iter().sum();
            probs.extend(e.iter().map(|v| v / s));
            truth.push(t);
        }
        let names = ["a", "b", "c"];
        let cal = fit_class_bias(&probs, &truth, c, &names);
        assert!(cal.after.miou > cal.before.miou + 0.05, "{:?} → {:?}", cal.before.miou, cal.after.miou);
        // Relative offsets are what matter: class 2 ends well below the others.
        assert!(cal.bias[2] - cal.bias[0].max(cal.bias[1]) < -0.8, "{:?}", cal.bias);
        // Deterministic.
        let again = fit_class_bias(&probs, &truth, c, &names);
        assert_eq!(again.bias, cal.bias);
    }
}
