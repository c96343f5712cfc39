//! Lane centre lines scored against true lanes (the test world's `roads.json`), for the
//! tests and `tjy report`.
//!
//! Every true lane is sampled every 0.5 m; a sample counts when it lies in the scanned
//! road (a ground point within its 0.5 m cell or a neighbour). Each reconstructed lane is
//! matched to the true lane of the same driving direction nearest to it (median distance
//! of its points, at most 1 m). A sample is covered when it projects inside one of the
//! lanes matched to its true lane; the RMS is the distance to the nearest of them over the
//! covered samples, the coverage the covered share of the counted samples.

use std::collections::HashSet;

/// A polyline in the plane, in driving order.
pub type Polyline = Vec<[f64; 2]>;

/// The figures of [`score`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LaneScore {
    /// Centre-line RMS over the covered samples (m); NaN when none is covered.
    pub rms_m: f64,
    /// Covered share of the true-lane samples in the scanned road.
    pub coverage: f64,
    /// Reconstructed lanes matched to a true lane, and not.
    pub matched: usize,
    pub unmatched: usize,
    /// True lanes with at least one reconstructed lane, of all.
    pub true_lanes_found: usize,
    pub true_lanes: usize,
    /// True-lane samples in the scanned road.
    pub samples: usize,
}

/// Distance from `q` to the polyline, and whether the foot lies strictly inside it (not
/// clamped to an end).
fn to_polyline(line: &[[f64; 2]], q: [f64; 2]) -> (f64, bool) {
    let mut best = (f64::INFINITY, false);
    for (i, w) in line.windows(2).enumerate() {
        let (a, b) = (w[0], w[1]);
        let t = [b[0] - a[0], b[1] - a[1]];
        let l2 = t[0] * t[0] + t[1] * t[1];
        if l2 <= 0.0 {
            continue;
        }
        let u = ((q[0] - a[0]) * t[0] + (q[1] - a[1]) * t[1]) / l2;
        let inside = !(i == 0 && u < 0.0) && !(i + 2 == line.len() && u > 1.0);
        let u = u.clamp(0.0, 1.0);
        let d = ((q[0] - a[0] - u * t[0]).powi(2) + (q[1] - a[1] - u * t[1]).powi(2)).sqrt();
        if d < best.0 {
            best = (d, inside);
        }
    }
    best
}

/// The tangent of the polyline nearest `q`.
fn tangent_at(line: &[[f64; 2]], q: [f64; 2]) -> [f64; 2] {
    let mut best = (f64::INFINITY, [1.0, 0.0]);
    for w in line.windows(2) {
        let m = [(w[0][0] + w[1][0]) * 0.5, (w[0][1] + w[1][1]) * 0.5];
        let d = (m[0] - q[0]).powi(2) + (m[1] - q[1]).powi(2);
        if d < best.0 {
            best = (d, [w[1][0] - w[0][0], w[1][1] - w[0][1]]);
        }
    }
    best.1
}

/// Samples every `step` metres along a polyline.
fn sample(line: &[[f64; 2]], step: f64) -> Vec<[f64; 2]> {
    let mut out = Vec::new();
    let mut carry = 0.0;
    for w in line.windows(2) {
        let (a, b) = (w[0], w[1]);
        let l = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        let mut s = carry;
        while s < l {
            out.push([a[0] + (b[0] - a[0]) * s / l, a[1] + (b[1] - a[1]) * s / l]);
            s += step;
        }
        carry = s - l;
    }
    out
}

/// Scores the reconstructed centre lines `rec` against the true ones `truth` over the
/// road the `ground` points (road surface and markings; non-finite ones skipped) cover.
pub fn score(rec: &[Polyline], truth: &[Polyline], ground: &[[f64; 3]]) -> LaneScore {
    let cell = |q: [f64; 2]| ((q[0] / 0.5).floor() as i64, (q[1] / 0.5).floor() as i64);
    let scanned: HashSet<(i64, i64)> =
        ground.iter().filter(|p| p.iter().all(|v| v.is_finite())).map(|p| cell([p[0], p[1]])).collect();
    let inside = |q: [f64; 2]| {
        let (i, j) = cell(q);
        (-1..=1).any(|a| (-1..=1).any(|b| scanned.contains(&(i + a, j + b))))
    };
    // Match each reconstructed lane to the nearest true lane of its direction.
    let mut matched_to: Vec<Option<usize>> = Vec::new();
    for r in rec {
        let mut best: Option<(f64, usize)> = None;
        for (ti, t) in truth.iter().enumerate() {
            let mut ds: Vec<f64> = Vec::new();
            let mut agree = 0.0;
            for w in r.windows(2) {
                ds.push(to_polyline(t, w[0]).0);
                let tt = tangent_at(t, w[0]);
                agree += (w[1][0] - w[0][0]) * tt[0] + (w[1][1] - w[0][1]) * tt[1];
            }
            if ds.is_empty() || agree <= 0.0 {
                continue;
            }
            ds.sort_by(f64::total_cmp);
            let med = ds[ds.len() / 2];
            if med < 1.0 && best.is_none_or(|b| med < b.0) {
                best = Some((med, ti));
            }
        }
        matched_to.push(best.map(|b| b.1));
    }
    let (mut sum2, mut covered, mut total) = (0.0, 0usize, 0usize);
    let mut hit = 0;
    for (ti, t) in truth.iter().enumerate() {
        let mine: Vec<&Polyline> =
            rec.iter().zip(&matched_to).filter(|(_, m)| **m == Some(ti)).map(|(r, _)| r).collect();
        hit += usize::from(!mine.is_empty());
        for q in sample(t, 0.5) {
            if !inside(q) {
                continue;
            }
            total += 1;
            let best =
                mine.iter().map(|r| to_polyline(r, q)).filter(|d| d.1).map(|d| d.0).fold(f64::INFINITY, f64::min);
            if best.is_finite() {
                covered += 1;
                sum2 += best * best;
            }
        }
    }
    LaneScore {
        rms_m: if covered > 0 { (sum2 / covered as f64).sqrt() } else { f64::NAN },
        coverage: covered as f64 / total.max(1) as f64,
        matched: matched_to.iter().filter(|m| m.is_some()).count(),
        unmatched: matched_to.iter().filter(|m| m.is_none()).count(),
        true_lanes_found: hit,
        true_lanes: truth.len(),
        samples: total,
    }
}

/// A polyline from a JSON array of points (`[x, y]` or `[x, y, z]`; z dropped); `None`
/// when it is not one.
pub fn polyline(points: &serde_json::Value) -> Option<Polyline> {
    points.as_array()?.iter().map(|p| Some([p[0].as_f64()?, p[1].as_f64()?])).collect()
}

/// The true lanes' centre lines of a test world's `roads.json` (`{"lanes": [{"centerline":
/// [[x, y], ...]}]}`).
///
/// # Errors
/// A message naming what is missing.
pub fn true_lanes(roads: &serde_json::Value) -> Result<Vec<Polyline>, String> {
    let lanes = roads["lanes"].as_array().ok_or("roads.json: no 'lanes' array")?;
    lanes
        .iter()
        .enumerate()
        .map(|(i, l)| {
            polyline(&l["centerline"])
                .ok_or(format!("roads.json: lanes[{i}].centerline is not an array of [x, y] points"))
        })
        .collect()
}
