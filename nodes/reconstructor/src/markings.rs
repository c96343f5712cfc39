//! Road markings as thin meshes draped on the road surface, from the marking points.
//!
//! This is the raster path: marking points are binned on a fine grid (10 cm), the
//! occupied cells closed by one cell (the scan lines leave gaps along the drive) and
//! filtered of specks, then merged into maximal rectangles row by row and lifted 5 mm above
//! the road surface (the solved height grid; the points' own height off the road). The
//! template path of the paper (centerlines fitted per segment, templates swept along them)
//! is not built yet.

use std::collections::HashMap;

use crate::error::{ReconError, Result};
use crate::mesh::Mesh;
use crate::surface::{close_mask, HeightGrid};

/// Parameters of [`markings`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct MarkingConfig {
    /// Raster cell (m).
    pub cell_m: f64,
    /// Closing radius in cells.
    pub close_cells: usize,
    /// Connected pieces smaller than this (m²) are dropped as specks.
    pub min_area_m2: f64,
    /// Height of the paint above the road surface (m).
    pub lift_m: f64,
}

impl Default for MarkingConfig {
    fn default() -> Self {
        Self { cell_m: 0.1, close_cells: 1, min_area_m2: 0.05, lift_m: 0.005 }
    }
}

/// What [`markings`] made.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct MarkingStats {
    pub points: usize,
    pub cells: usize,
    pub pieces: usize,
    pub dropped_specks: usize,
    pub area_m2: f64,
    pub triangles: usize,
}

/// The marking mesh and the occupied raster (for evaluation).
#[derive(Debug, Clone)]
pub struct Markings {
    pub mesh: Mesh,
    /// Occupied cells as `(ix, iy)` of `floor(p / cell_m)`, sorted.
    pub cells: Vec<(i64, i64)>,
    pub stats: MarkingStats,
}

/// Meshes the marking points (non-finite points are skipped).
///
/// # Errors
/// [`ReconError::Param`] for a cell that is not positive and finite.
pub fn markings(points: &[[f64; 3]], surface: Option<&HeightGrid>, cfg: &MarkingConfig) -> Result<Markings> {
    if !(cfg.cell_m.is_finite() && cfg.cell_m > 0.0) {
        return Err(ReconError::param("markings.cell_m", cfg.cell_m, "must be finite and > 0"));
    }
    let c = cfg.cell_m;
    let mut occ: HashMap<(i64, i64), (f64, u32)> = HashMap::new();
    let mut n = 0;
    for p in points.iter().filter(|p| p.iter().all(|v| v.is_finite())) {
        n += 1;
        let e = occ.entry(((p[0] / c).floor() as i64, (p[1] / c).floor() as i64)).or_insert((0.0, 0));
        e.0 += p[2];
        e.1 += 1;
    }
    let mut stats = MarkingStats { points: n, ..MarkingStats::default() };
    if occ.is_empty() {
        return Ok(Markings { mesh: Mesh::default(), cells: Vec::new(), stats });
    }
    // Dense window over the occupied cells.
    let (mut x0, mut y0, mut x1, mut y1) = (i64::MAX, i64::MAX, i64::MIN, i64::MIN);
    for &(x, y) in occ.keys() {
        x0 = x0.min(x);
        y0 = y0.min(y);
        x1 = x1.max(x);
        y1 = y1.max(y);
    }
    let r = cfg.close_cells as i64;
    let (x0, y0) = (x0 - r - 1, y0 - r - 1);
    let w = (x1 + r + 2 - x0) as usize;
    let h = (y1 + r + 2 - y0) as usize;
    if w.saturating_mul(h) > 400_000_000 {
        return Err(ReconError::input("markings", format!("a {w} x {h} raster is too large; raise markings.cell_m")));
    }
    let mut mask = vec![false; w * h];
    for &(x, y) in occ.keys() {
        mask[(y - y0) as usize * w + (x - x0) as usize] = true;
    }
    // The window keeps r + 1 empty cells around the points, so the closing never meets
    // its border.
    let mask = close_mask(&mask, w, h, cfg.close_cells);
    // Connected pieces (4-neighbour), specks dropped.
    let min_cells = (cfg.min_area_m2 / (c * c)).ceil() as usize;
    let mut keep = vec![false; w * h];
    let mut seen = vec![false; w * h];
    let mut stack = Vec::new();
    for start in 0..w * h {
        if !mask[start] || seen[start] {
            continue;
        }
        let mut piece = Vec::new();
        seen[start] = true;
        stack.push(start);
        while let Some(k) = stack.pop() {
            piece.push(k);
            let (i, j) = (k % w, k / w);
            let mut visit = |kk: usize| {
                if mask[kk] && !seen[kk] {
                    seen[kk] = true;
                    stack.push(kk);
                }
            };
            if i > 0 {
                visit(k - 1);
            }
            if i + 1 < w {
                visit(k + 1);
            }
            if j > 0 {
                visit(k - w);
            }
            if j + 1 < h {
                visit(k + w);
            }
        }
        if piece.len() >= min_cells {
            stats.pieces += 1;
            for k in piece {
                keep[k] = true;
            }
        } else {
            stats.dropped_specks += 1;
        }
    }
    let cells: Vec<(i64, i64)> =
        (0..w * h).filter(|&k| keep[k]).map(|k| ((k % w) as i64 + x0, (k / w) as i64 + y0)).collect();
    stats.cells = cells.len();
    stats.area_m2 = cells.len() as f64 * c * c;
    // Height of a point: the road surface when it covers it, else the nearest marking
    // cell's mean point height (fallback: the overall mean).
    let zmean = occ.values().map(|v| v.0).sum::<f64>() / occ.values().map(|v| f64::from(v.1)).sum::<f64>();
    let z_at = |x: f64, y: f64| -> f64 {
        if let Some(z) = surface.and_then(|s| s.height(x, y)) {
            return z + cfg.lift_m;
        }
        let key = ((x / c).floor() as i64, (y / c).floor() as i64);
        occ.get(&key).map(|v| v.0 / f64::from(v.1)).unwrap_or(zmean) + cfg.lift_m
    };
    // Maximal rectangles: runs per row, merged with identical runs in the next rows.
    let mut mesh = Mesh::default();
    let mut used = vec![false; w * h];
    for j in 0..h {
        let mut i = 0;
        while i < w {
            if !keep[j * w + i] || used[j * w + i] {
                i += 1;
                continue;
            }
            let mut i2 = i;
            while i2 < w && keep[j * w + i2] && !used[j * w + i2] {
                i2 += 1;
            }
            let mut j2 = j + 1;
            while j2 < h && (i..i2).all(|a| keep[j2 * w + a] && !used[j2 * w + a]) {
                j2 += 1;
            }
            for b in j..j2 {
                for a in i..i2 {
                    used[b * w + a] = true;
                }
            }
            let xa = (i as i64 + x0) as f64 * c;
            let xb = (i2 as i64 + x0) as f64 * c;
            let ya = (j as i64 + y0) as f64 * c;
            let yb = (j2 as i64 + y0) as f64 * c;
            let v0 = mesh.push_vertex([xa, ya, z_at(xa, ya)]);
            let v1 = mesh.push_vertex([xb, ya, z_at(xb, ya)]);
            let v2 = mesh.push_vertex([xb, yb, z_at(xb, yb)]);
            let v3 = mesh.push_vertex([xa, yb, z_at(xa, yb)]);
            mesh.push_quad(v0, v1, v2, v3);
            i = i2;
        }
    }
    stats.triangles = mesh.triangles.len();
    Ok(Markings { mesh, cells, stats })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dashed_line_becomes_one_rectangle_per_dash() {
        let mut pts = Vec::new();
        for dash in 0..3 {
            let x0 = dash as f64 * 15.0;
            let mut x = x0;
            while x < x0 + 6.0 {
                for k in 0..4 {
                    pts.push([x, 2.0 + 0.03 + k as f64 * 0.03, 1.0]);
                }
                x += 0.04;
            }
        }
        pts.push([100.0, 100.0, 1.0]); // a speck
        pts.push([f64::NAN, 0.0, 0.0]);
        let m = markings(&pts, None, &MarkingConfig::default()).unwrap();
        assert_eq!(m.stats.pieces, 3, "{:?}", m.stats);
        assert_eq!(m.stats.dropped_specks, 1);
        assert_eq!(m.stats.points, pts.len() - 1);
        assert!((m.stats.area_m2 - 3.0 * 6.0 * 0.2).abs() < 0.4, "{:?}", m.stats);
        assert!(m.mesh.triangles.len() <= 3 * 2 * 3, "{}", m.mesh.triangles.len());
        assert!(m.mesh.vertices.iter().all(|v| (v[2] - 1.005).abs() < 1e-9));
    }
}
