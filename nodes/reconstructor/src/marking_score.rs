//! Marking meshes scored against true marking polygons (the test world's `markings.json`),
//! for the tests and `tjy report`.
//!
//! Both are rasterised on a 5 cm grid seen from above: a mesh covers the cells whose centre
//! lies in one of its triangles, a true polygon the cells whose centre lies inside it.
//! Only the scanned road counts: cells within 25 cm of a ground point (road surface or
//! marking) of the cloud the meshes came from. IoU, precision and recall are over those
//! cells; recall is also given per marking kind.

use std::collections::{BTreeMap, HashSet};

use crate::mesh::Mesh;

/// Raster cell (m).
pub const RES: f64 = 0.05;
/// How far (cells) from a ground point the scanned road reaches: 25 cm.
const NEAR_CELLS: i64 = 5;

/// A raster cell's index.
pub type Cell = (i64, i64);

fn key(x: f64, y: f64) -> Cell {
    ((x / RES).floor() as i64, (y / RES).floor() as i64)
}

fn centre(c: Cell) -> (f64, f64) {
    ((c.0 as f64 + 0.5) * RES, (c.1 as f64 + 0.5) * RES)
}

fn inside(poly: &[[f64; 2]], x: f64, y: f64) -> bool {
    let mut c = false;
    let n = poly.len();
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + n - 1) % n]);
        if (a[1] > y) != (b[1] > y) && x < (b[0] - a[0]) * (y - a[1]) / (b[1] - a[1]) + a[0] {
            c = !c;
        }
    }
    c
}

/// One true marking: its kind (`edge_line`, `zebra`, ...) and its polygon in the plane.
#[derive(Debug, Clone, PartialEq)]
pub struct TrueMarking {
    pub kind: String,
    pub polygon: Vec<[f64; 2]>,
}

/// The markings of a `markings.json` (`{"markings": [{"kind", "polygon": [[x, y], ...]}]}`).
///
/// # Errors
/// A message naming the entry that is not a marking.
pub fn true_markings(js: &serde_json::Value) -> Result<Vec<TrueMarking>, String> {
    let list = js["markings"].as_array().ok_or("no 'markings' array")?;
    list.iter()
        .enumerate()
        .map(|(i, m)| {
            let kind = m["kind"].as_str().ok_or(format!("marking {i}: no 'kind'"))?.to_string();
            let polygon = m["polygon"]
                .as_array()
                .ok_or(format!("marking {i}: no 'polygon'"))?
                .iter()
                .map(|v| Some([v[0].as_f64()?, v[1].as_f64()?]))
                .collect::<Option<Vec<_>>>()
                .filter(|p| p.len() >= 3)
                .ok_or(format!("marking {i}: 'polygon' is not a list of 3 or more [x, y] points"))?;
            Ok(TrueMarking { kind, polygon })
        })
        .collect()
}

/// The cells whose centre lies in a triangle of `mesh`.
pub fn mesh_cells(mesh: &Mesh) -> HashSet<Cell> {
    let mut out = HashSet::new();
    for t in &mesh.triangles {
        let get = |i: u32| mesh.vertices.get(i as usize).copied();
        let (Some(a), Some(b), Some(c)) = (get(t[0]), get(t[1]), get(t[2])) else {
            continue;
        };
        let cross = |p: [f64; 3], q: [f64; 3], x: f64, y: f64| (q[0] - p[0]) * (y - p[1]) - (q[1] - p[1]) * (x - p[0]);
        let (i0, j0) = key(a[0].min(b[0]).min(c[0]), a[1].min(b[1]).min(c[1]));
        let (i1, j1) = key(a[0].max(b[0]).max(c[0]), a[1].max(b[1]).max(c[1]));
        if (i1 - i0).saturating_mul(j1 - j0) > 4_000_000 {
            continue; // not a marking (over 10,000 m²)
        }
        for j in j0..=j1 {
            for i in i0..=i1 {
                let (x, y) = centre((i, j));
                let (d0, d1, d2) = (cross(a, b, x, y), cross(b, c, x, y), cross(c, a, x, y));
                if (d0 >= 0.0 && d1 >= 0.0 && d2 >= 0.0) || (d0 <= 0.0 && d1 <= 0.0 && d2 <= 0.0) {
                    out.insert((i, j));
                }
            }
        }
    }
    out
}

/// The truth on the raster, within the scanned road.
#[derive(Debug, Clone, Default)]
pub struct TruthRaster {
    /// Cells within 25 cm of a ground point.
    pub near: HashSet<Cell>,
    /// True marking cells in `near`, with their kind.
    pub kind_of: BTreeMap<Cell, String>,
}

impl TruthRaster {
    /// The true markings on the raster over the road `ground` (road and marking points)
    /// covers.
    pub fn new(truth: &[TrueMarking], ground: &[[f64; 3]]) -> Self {
        let mut near = HashSet::new();
        for p in ground.iter().filter(|p| p[0].is_finite() && p[1].is_finite()) {
            let (i, j) = key(p[0], p[1]);
            for dj in -NEAR_CELLS..=NEAR_CELLS {
                for di in -NEAR_CELLS..=NEAR_CELLS {
                    near.insert((i + di, j + dj));
                }
            }
        }
        let mut kind_of = BTreeMap::new();
        for m in truth {
            let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
            for v in &m.polygon {
                for k in 0..2 {
                    lo[k] = lo[k].min(v[k]);
                    hi[k] = hi[k].max(v[k]);
                }
            }
            let ((i0, j0), (i1, j1)) = (key(lo[0], lo[1]), key(hi[0], hi[1]));
            for j in j0..=j1 {
                for i in i0..=i1 {
                    let (x, y) = centre((i, j));
                    if near.contains(&(i, j)) && inside(&m.polygon, x, y) {
                        kind_of.insert((i, j), m.kind.clone());
                    }
                }
            }
        }
        Self { near, kind_of }
    }
}

/// The figures of [`score`].
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MarkingScore {
    pub iou: f64,
    pub precision: f64,
    pub recall: f64,
    /// True marking area in the scanned road, and the meshes' area there (m²).
    pub true_m2: f64,
    pub predicted_m2: f64,
    /// Per kind: the share of its true area covered, and that area (m²).
    pub recall_by_kind: BTreeMap<String, (f64, f64)>,
}

/// `cells` (a mesh's, [`mesh_cells`]) against the truth, within its scanned road.
pub fn score(cells: &HashSet<Cell>, truth: &TruthRaster) -> MarkingScore {
    let pred: HashSet<Cell> = cells.iter().filter(|c| truth.near.contains(c)).copied().collect();
    let inter = truth.kind_of.keys().filter(|c| pred.contains(c)).count() as f64;
    let union = pred.len() as f64 + truth.kind_of.len() as f64 - inter;
    let ratio = |a: f64, b: f64| if b > 0.0 { a / b } else { f64::NAN };
    let mut by_kind: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for (c, kind) in &truth.kind_of {
        let e = by_kind.entry(kind.clone()).or_default();
        e.1 += 1;
        e.0 += usize::from(pred.contains(c));
    }
    let area = |n: usize| n as f64 * RES * RES;
    MarkingScore {
        iou: ratio(inter, union),
        precision: ratio(inter, pred.len() as f64),
        recall: ratio(inter, truth.kind_of.len() as f64),
        true_m2: area(truth.kind_of.len()),
        predicted_m2: area(pred.len()),
        recall_by_kind: by_kind.into_iter().map(|(k, (hit, all))| (k, (hit as f64 / all as f64, area(all)))).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_square_mesh_half_over_a_true_square_scores_a_third() {
        // Truth: [0, 1] × [0, 1]; mesh: [0.5, 1.5] × [0, 1]; all of it scanned.
        let truth = vec![TrueMarking {
            kind: "stop_line".into(),
            polygon: vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],
        }];
        let ground: Vec<[f64; 3]> =
            (0..40).flat_map(|i| (0..20).map(move |j| [i as f64 * 0.05, j as f64 * 0.05, 0.0])).collect();
        let raster = TruthRaster::new(&truth, &ground);
        let mesh = Mesh {
            vertices: vec![[0.5, 0.0, 0.0], [1.5, 0.0, 0.0], [1.5, 1.0, 0.0], [0.5, 1.0, 0.0]],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        };
        let s = score(&mesh_cells(&mesh), &raster);
        assert!((s.iou - 1.0 / 3.0).abs() < 0.01, "{s:?}");
        assert!((s.precision - 0.5).abs() < 0.01 && (s.recall - 0.5).abs() < 0.01, "{s:?}");
        assert!((s.true_m2 - 1.0).abs() < 0.01, "{s:?}");
        assert!((s.recall_by_kind["stop_line"].0 - 0.5).abs() < 0.01);
        // Unscanned truth does not count.
        let far = TruthRaster::new(&truth, &[[10.0, 10.0, 0.0]]);
        assert!(far.kind_of.is_empty());
        assert!(true_markings(&serde_json::json!({"markings": [{"kind": "x", "polygon": [[0, 0]]}]})).is_err());
    }
}
