//! Road markings as thin meshes draped on the road surface, from the marking points.
//!
//! **Template path** (the default, after the paper's fitted lines and templates): the
//! marking points are linked into pieces (points within `link_m` of each other), and each
//! piece is cut into straight strips. While a piece is wider than any marking
//! (`max_width_m`: a line and a stop line across it, lines joined by a zebra), the
//! straight band (two line widths) holding most of its points is taken out, and the rest
//! is linked again. A piece one marking wide is cut where its points are more than
//! `link_m` apart along it, then into equal lengths of at most `segment_m`, each on the
//! chord through its neighbours' centres (curved lines become polylines). Each strip is
//! the rectangle of its points along that axis, `pad_m` longer at both ends, as wide as
//! its points spread across (2nd–98th percentile) plus half the spacing of its ray tracks
//! on each side (the outermost rays lie inside the paint; at most `pad_m`), but never
//! less than a painted line (`min_width_m`, 15 cm) nor more than `max_width_m`. So a line crossed by one scan ray
//! per profile (a few points 15–20 cm apart) still becomes the full painted strip.
//!
//! **Swept lines** (template path, `sweep_lines`): a line scanner driving along the road
//! hits a 15 cm line with one ray per profile or none, so for metres at a time a line
//! gets no points at all. The lane fit ([`crate::lanes`]) follows every solid, edge and
//! double line as a spline through its points and bridges those gaps; the painted line
//! template (`min_width_m` wide, two for a double line) is swept along each, over the span
//! of its points, as strips of `drape_m`, and the point strips lying on a swept line
//! (centre within 10 cm of its edge, axis within 20° of it, no wider than two lines) are
//! dropped for it, and so are those alongside it within `beside_line_m` (points taken
//! for paint beside the line: the verge or kerb outside an edge line). Dashed lines and
//! stop lines keep their point strips: their pieces are
//! where the paint is. A dash's strip lying on a dashed line of the lane fit (the same
//! test) is centred on it at the painted width: a dash hit by one ray track has its
//! points anywhere across the paint, the line placed with its neighbours
//! (`lanes.layout_fit`) knows where the paint is.
//!
//! **Zebra crossings** (template path, `zebra_template`): rows of at least three wide
//! parallel strips side by side are fitted with the crossing template as a whole (bars
//! on a lattice, one width and one pair of ends for all, fitted to all their points;
//! see [`zebra`]), which replaces their strips.
//!
//! **Raster path** (`method: raster`): marking points are binned on a fine grid (10 cm),
//! the occupied cells closed by one cell (the scan lines leave gaps along the drive) and
//! filtered of specks, then merged into maximal rectangles row by row.
//!
//! Either mesh is lifted 5 mm above the road surface (the solved height grid; the points'
//! own height off the road).

mod zebra;

use std::collections::HashMap;

use crate::error::{ReconError, Result};
use crate::mesh::Mesh;
use crate::surface::{close_mask, HeightGrid};

/// How marking points become meshes (see the module docs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum MarkingMethod {
    /// Straight strips fitted to linked pieces of points.
    #[default]
    Template,
    /// Occupied raster cells, closed and merged into rectangles.
    Raster,
}

/// Parameters of [`markings`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct MarkingConfig {
    pub method: MarkingMethod,
    /// Raster cell (m): the raster path's grid and the grid of [`Markings::cells`].
    pub cell_m: f64,
    /// Raster path: closing radius in cells.
    pub close_cells: usize,
    /// Raster path: connected pieces smaller than this (m²) are dropped as specks.
    pub min_area_m2: f64,
    /// Height of the paint above the road surface (m).
    pub lift_m: f64,
    /// Template path: points closer than this (m) belong to one piece (more than the
    /// spacing of the scan profiles along the drive).
    pub link_m: f64,
    /// Template path: pieces of fewer points are dropped as specks.
    pub min_points: usize,
    /// Template path: longest strip (m) along a piece.
    pub segment_m: f64,
    /// Template path: narrowest strip (m), a painted line's width.
    pub min_width_m: f64,
    /// Template path: a piece wider than this (m) across its axis is split.
    pub max_width_m: f64,
    /// Template path: length added at each end of a strip (m), half the profile spacing.
    pub pad_m: f64,
    /// Template path: the strips' mesh follows the road every this many metres.
    pub drape_m: f64,
    /// Template path: sweep a painted line (`min_width_m` wide) along every solid, edge
    /// and double line the lane fit found, over the span of its points, replacing the
    /// point strips that lie on it (see the module docs).
    pub sweep_lines: bool,
    /// Template path with `sweep_lines`: a point strip along a swept line (axis within
    /// 20°, no wider than two lines, not on a dashed line) whose centre lies within this
    /// (m) of the line's centre is points taken for paint beside the line (the road strip
    /// and verge outside an edge line, a kerb) and is dropped: no marking runs alongside
    /// a solid line closer than a double line's other half, which the lane fit follows
    /// itself. 0: off.
    pub beside_line_m: f64,
    /// Template path: fit the zebra crossing template (equal bars on a lattice, aligned
    /// ends) to every row of at least three wide parallel strips (see [`zebra`]).
    pub zebra_template: bool,
    /// Template path: the zebra template's standard bar widths (m): a crossing's bars
    /// are drawn at the one nearest their measured width (a few centimetres off: 3–4 ray
    /// tracks sample each bar). The default is GB 5768.3's (the paper's roads): 40 and
    /// 45 cm. Empty: the measured width.
    pub zebra_bar_widths_m: Vec<f64>,
    /// Template path: the stop line template's painted width (m; 0: none). A point strip
    /// (not a zebra bar) whose measured width lies within 10 cm below to 15 cm above it is
    /// a stop line and is drawn at it, centred where its points are: its measured width
    /// is its points' spread plus up to a ray spacing of padding, a few centimetres too
    /// wide or narrow depending on where the scan profiles fell on the paint.
    pub stop_line_width_m: f64,
}

impl Default for MarkingConfig {
    fn default() -> Self {
        Self {
            method: MarkingMethod::Template,
            cell_m: 0.1,
            close_cells: 1,
            min_area_m2: 0.05,
            lift_m: 0.005,
            link_m: 0.35,
            min_points: 3,
            segment_m: 2.0,
            min_width_m: 0.15,
            max_width_m: 0.6,
            pad_m: 0.075,
            drape_m: 0.5,
            sweep_lines: true,
            beside_line_m: 0.45,
            zebra_template: true,
            zebra_bar_widths_m: vec![0.40, 0.45],
            stop_line_width_m: 0.4,
        }
    }
}

impl MarkingConfig {
    fn check(&self) -> Result<()> {
        let positive = [
            ("markings.cell_m", self.cell_m),
            ("markings.link_m", self.link_m),
            ("markings.segment_m", self.segment_m),
            ("markings.min_width_m", self.min_width_m),
            ("markings.max_width_m", self.max_width_m),
            ("markings.drape_m", self.drape_m),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(ReconError::param(name, v, "must be finite and > 0"));
            }
        }
        if let Some(&w) = self.zebra_bar_widths_m.iter().find(|w| !(w.is_finite() && **w > 0.0)) {
            return Err(ReconError::param("markings.zebra_bar_widths_m", w, "every width must be finite and > 0"));
        }
        if !(self.stop_line_width_m.is_finite() && self.stop_line_width_m >= 0.0) {
            return Err(ReconError::param(
                "markings.stop_line_width_m",
                self.stop_line_width_m,
                "must be finite and ≥ 0",
            ));
        }
        if !(self.beside_line_m.is_finite() && self.beside_line_m >= 0.0) {
            return Err(ReconError::param("markings.beside_line_m", self.beside_line_m, "must be finite and ≥ 0"));
        }
        if !(self.pad_m.is_finite() && self.pad_m >= 0.0) {
            return Err(ReconError::param("markings.pad_m", self.pad_m, "must be finite and ≥ 0"));
        }
        if self.max_width_m < self.min_width_m {
            return Err(ReconError::param("markings.max_width_m", self.max_width_m, "must be ≥ min_width_m"));
        }
        Ok(())
    }
}

/// What [`markings`] made.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct MarkingStats {
    pub points: usize,
    pub cells: usize,
    pub pieces: usize,
    /// Template path: strips fitted (each one rectangle draped on the road), swept ones
    /// included.
    pub strips: usize,
    /// Template path: strips swept along the lane fit's lines.
    pub swept_strips: usize,
    /// Point strips centred on a dashed line of the lane fit.
    pub snapped_dashes: usize,
    /// Template path: zebra crossings fitted with the template.
    pub zebras: usize,
    /// Template path: point strips drawn at the stop line template's width.
    pub stop_lines: usize,
    pub dropped_specks: usize,
    pub area_m2: f64,
    pub triangles: usize,
}

/// The marking mesh and the occupied raster (for evaluation).
#[derive(Debug, Clone)]
pub struct Markings {
    pub mesh: Mesh,
    /// Occupied cells as `(ix, iy)` of `floor(p / cell_m)`, sorted (template path: the
    /// cells whose centre a strip covers).
    pub cells: Vec<(i64, i64)>,
    pub stats: MarkingStats,
}

/// Meshes the marking points (non-finite points are skipped).
///
/// # Errors
/// [`ReconError::Param`] for a cell that is not positive and finite.
pub fn markings(points: &[[f64; 3]], surface: Option<&HeightGrid>, cfg: &MarkingConfig) -> Result<Markings> {
    markings_with_lines(points, surface, &LineGuides::default(), cfg)
}

/// The painted lines the lane fit followed ([`crate::lanes::Lanes::guides`]), each as
/// the centre polyline of one painted line.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LineGuides {
    /// Solid, edge and double lines (two polylines for a double line): swept as painted
    /// lines where the rays missed them.
    pub solid: Vec<Vec<[f64; 3]>>,
    /// Dashed lines: their dashes stay where their points are, centred on the line.
    pub dashed: Vec<Vec<[f64; 3]>>,
}

/// [`markings`], with the lines found by the lane fit (template path with
/// `sweep_lines`; see the module docs): painted lines swept along the solid ones, and
/// the dashes of the dashed ones centred on them.
///
/// # Errors
/// As [`markings`].
pub fn markings_with_lines(
    points: &[[f64; 3]],
    surface: Option<&HeightGrid>,
    guides: &LineGuides,
    cfg: &MarkingConfig,
) -> Result<Markings> {
    cfg.check()?;
    let finite: Vec<[f64; 3]> = points.iter().filter(|p| p.iter().all(|v| v.is_finite())).copied().collect();
    let heights = Heights::new(&finite, surface, cfg.cell_m, cfg.lift_m);
    let none = LineGuides::default();
    let guides = if cfg.sweep_lines { guides } else { &none };
    match cfg.method {
        MarkingMethod::Template => Ok(template(&finite, guides, &heights, cfg)),
        MarkingMethod::Raster => raster(&finite, &heights, cfg),
    }
}

/// Strips of one painted line (`half_w` each side) along the polyline `line`, one per
/// pair of its points (non-finite points and zero-length steps skipped).
fn swept_strips(line: &[[f64; 3]], half_w: f64) -> Vec<Strip> {
    let pts: Vec<[f64; 2]> =
        line.iter().filter(|p| p[0].is_finite() && p[1].is_finite()).map(|p| [p[0], p[1]]).collect();
    pts.windows(2)
        .filter_map(|w| {
            let d = [w[1][0] - w[0][0], w[1][1] - w[0][1]];
            let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
            (len > 1e-6).then(|| Strip {
                c: [0.5 * (w[0][0] + w[1][0]), 0.5 * (w[0][1] + w[1][1])],
                u: [d[0] / len, d[1] / len],
                a0: -0.5 * len,
                a1: 0.5 * len,
                half_w,
            })
        })
        .collect()
}

/// The swept strip the point strip `p` lies on, with `p`'s centre's offset across it.
/// A strip one line wide lies on it when its centre is within 10 cm of the swept strip's
/// edge and its axis within 20° of it. A wider one (up to two lines: the two halves of a
/// double line and the gap between, hit by several ray tracks) when its two long edges
/// each lie within 5 cm of a swept strip so aligned.
fn on_swept(p: &Strip, swept: &[Strip], min_width: f64) -> Option<(usize, f64)> {
    let near = |q: [f64; 2], margin: f64| near_parallel(p, q, swept, margin);
    if p.half_w <= min_width + 1e-9 {
        return near(p.c, 0.1);
    }
    if p.half_w > 2.0 * min_width + 1e-9 {
        return None;
    }
    let (i, _) = near(p.point(0.5 * (p.a0 + p.a1), p.half_w), 0.05)?;
    near(p.point(0.5 * (p.a0 + p.a1), -p.half_w), 0.05)?;
    Some((i, swept[i].local(p.c[0], p.c[1]).1))
}

/// The first swept strip whose rectangle, grown by `margin`, holds the point `q`, and whose
/// axis lies within 20° of `p`'s; with `q`'s offset across it.
fn near_parallel(p: &Strip, q: [f64; 2], swept: &[Strip], margin: f64) -> Option<(usize, f64)> {
    let cos_max = 20f64.to_radians().cos();
    swept.iter().enumerate().find_map(|(i, s)| {
        let (a, b) = s.local(q[0], q[1]);
        (a >= s.a0 - margin
            && a <= s.a1 + margin
            && b.abs() <= s.half_w + margin
            && (p.u[0] * s.u[0] + p.u[1] * s.u[1]).abs() >= cos_max)
            .then_some((i, b))
    })
}

/// The paint's height at `(x, y)`: the road surface when it covers it, else the mean
/// height of the marking points in its `cell_m` cell (fallback: all of them), lifted.
/// Its cells are also the raster path's occupied cells.
struct Heights<'a> {
    surface: Option<&'a HeightGrid>,
    cell: f64,
    mean: HashMap<(i64, i64), (f64, u32)>,
    all: f64,
    lift: f64,
}

impl<'a> Heights<'a> {
    fn new(points: &[[f64; 3]], surface: Option<&'a HeightGrid>, cell: f64, lift: f64) -> Self {
        let mut mean: HashMap<(i64, i64), (f64, u32)> = HashMap::new();
        let (mut sum, mut n) = (0.0, 0u32);
        for p in points {
            let e = mean.entry(((p[0] / cell).floor() as i64, (p[1] / cell).floor() as i64)).or_insert((0.0, 0));
            e.0 += p[2];
            e.1 += 1;
            sum += p[2];
            n += 1;
        }
        Self { surface, cell, mean, all: if n > 0 { sum / f64::from(n) } else { 0.0 }, lift }
    }

    fn at(&self, x: f64, y: f64) -> f64 {
        if let Some(z) = self.surface.and_then(|s| s.height(x, y)) {
            return z + self.lift;
        }
        let key = ((x / self.cell).floor() as i64, (y / self.cell).floor() as i64);
        self.mean.get(&key).map(|v| v.0 / f64::from(v.1)).unwrap_or(self.all) + self.lift
    }
}

/// One fitted strip: the rectangle `c + a·u + b·v`, `a ∈ [a0, a1]`, `|b| ≤ half_w`, with
/// `v` the left normal of the unit axis `u`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Strip {
    pub c: [f64; 2],
    pub u: [f64; 2],
    pub a0: f64,
    pub a1: f64,
    pub half_w: f64,
}

impl Strip {
    fn v(&self) -> [f64; 2] {
        [-self.u[1], self.u[0]]
    }

    fn point(&self, a: f64, b: f64) -> [f64; 2] {
        let v = self.v();
        [self.c[0] + a * self.u[0] + b * v[0], self.c[1] + a * self.u[1] + b * v[1]]
    }

    /// `(x, y)` in the strip's frame: `(a, b)` along `u` and `v` from `c`.
    fn local(&self, x: f64, y: f64) -> (f64, f64) {
        let d = [x - self.c[0], y - self.c[1]];
        let v = self.v();
        (d[0] * self.u[0] + d[1] * self.u[1], d[0] * v[0] + d[1] * v[1])
    }

    /// Whether `(x, y)` lies on the strip.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        let (a, b) = self.local(x, y);
        a >= self.a0 && a <= self.a1 && b.abs() <= self.half_w
    }
}

/// Mean and unit principal axis of `pts` (`hint` when they do not define one).
fn principal(pts: &[[f64; 2]], hint: [f64; 2]) -> ([f64; 2], [f64; 2]) {
    let n = pts.len().max(1) as f64;
    let c = pts.iter().fold([0.0, 0.0], |a, p| [a[0] + p[0] / n, a[1] + p[1] / n]);
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in pts {
        let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    if pts.len() < 2 || sxx + syy < 1e-12 {
        return (c, hint);
    }
    let t = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    (c, [t.cos(), t.sin()])
}

/// `q`-quantile (0..1) of sorted values, by nearest rank.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Across-axis bounds of a piece's points: the 2nd–98th percentile from 5 points on
/// (a stray point does not widen a line), else the extremes.
fn across_bounds(sorted: &[f64]) -> (f64, f64) {
    if sorted.len() >= 5 {
        (quantile(sorted, 0.02), quantile(sorted, 0.98))
    } else {
        (sorted[0], sorted[sorted.len() - 1])
    }
}

/// The spacing of the ray tracks across a strip: a line scanner's rays each trace a line
/// along the road, so the sorted across-offsets of a strip's points fall into tracks
/// (values within 3 cm of the previous); the median gap between neighbouring tracks'
/// means, 0 with fewer than two tracks.
fn track_spacing(sorted_across: &[f64]) -> f64 {
    let mut tracks: Vec<(f64, usize)> = Vec::new();
    let mut prev = f64::NEG_INFINITY;
    for &a in sorted_across {
        match tracks.last_mut() {
            Some(t) if a - prev <= 0.03 => {
                t.0 += a;
                t.1 += 1;
            }
            _ => tracks.push((a, 1)),
        }
        prev = a;
    }
    if tracks.len() < 2 {
        return 0.0;
    }
    let means: Vec<f64> = tracks.iter().map(|t| t.0 / t.1 as f64).collect();
    let gaps = sorted(means.windows(2).map(|w| w[1] - w[0]).collect());
    gaps[gaps.len() / 2]
}

fn project(pts: &[[f64; 2]], c: [f64; 2], axis: [f64; 2]) -> Vec<f64> {
    pts.iter().map(|p| (p[0] - c[0]) * axis[0] + (p[1] - c[1]) * axis[1]).collect()
}

fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(f64::total_cmp);
    v
}

/// The strip of `pts` along `u`.
fn strip_on_axis(pts: &[[f64; 2]], u: [f64; 2], cfg: &MarkingConfig) -> Strip {
    let c = principal(pts, u).0;
    let v = [-u[1], u[0]];
    let along = sorted(project(pts, c, u));
    let across = sorted(project(pts, c, v));
    let (lo, hi) = across_bounds(&across);
    // The outermost rays lie inside the paint: half a ray spacing more on each side.
    let (lo, hi) = {
        let pad = 0.5 * track_spacing(&across).min(2.0 * cfg.pad_m);
        (lo - pad, hi + pad)
    };
    let mid = 0.5 * (lo + hi);
    Strip {
        c: [c[0] + mid * v[0], c[1] + mid * v[1]],
        u,
        a0: along[0] - cfg.pad_m,
        a1: along[along.len() - 1] + cfg.pad_m,
        // A piece that could not be parted across stays one marking wide at most.
        half_w: 0.5 * (hi - lo).clamp(cfg.min_width_m, cfg.max_width_m),
    }
}

/// Wide pieces up to this many points are taken apart band by band; larger ones are
/// first halved across (a misclassified patch of road, not paint).
const BAND_MAX_POINTS: usize = 4096;

/// The densest straight band `band` wide through `pts`: over directions every 2°, the
/// offset across with the most points within `band` (a window sliding over the sorted
/// projections). Its direction and its points' indices.
fn densest_band(pts: &[[f64; 2]], band: f64) -> ([f64; 2], Vec<usize>) {
    let mut best = (0usize, [1.0, 0.0], 0.0);
    for k in 0..90 {
        let t = f64::from(k) * std::f64::consts::PI / 90.0;
        let u = [t.cos(), t.sin()];
        let pv = sorted(project(pts, [0.0, 0.0], [-u[1], u[0]]));
        let mut j = 0;
        for i in 0..pv.len() {
            while pv[i] - pv[j] > band {
                j += 1;
            }
            if i + 1 - j > best.0 {
                best = (i + 1 - j, u, pv[j]);
            }
        }
    }
    let (_, u, lo) = best;
    let pv = project(pts, [0.0, 0.0], [-u[1], u[0]]);
    (u, (0..pts.len()).filter(|&i| pv[i] >= lo && pv[i] <= lo + band).collect())
}

/// Cuts one piece into strips (see the module docs).
fn split_piece(pts: Vec<[f64; 2]>, hint: [f64; 2], depth: u32, cfg: &MarkingConfig, out: &mut Vec<Strip>) {
    if pts.len() < 3 || depth > 200 {
        along_axis(&pts, principal(&pts, hint).0, hint, cfg, out);
        return;
    }
    let (c, u) = principal(&pts, hint);
    let v = [-u[1], u[0]];
    let pv = project(&pts, c, v);
    let spv = sorted(pv.clone());
    let (lo, hi) = across_bounds(&spv);
    if pts.len() >= 5 && hi - lo > cfg.max_width_m {
        if pts.len() <= BAND_MAX_POINTS {
            // Several markings (a line and a stop line across it, two lines joined by a
            // zebra): take out the straight band with the most points, as strips along it,
            // then link what is left into pieces again.
            let (bu, idx) = densest_band(&pts, 2.0 * cfg.min_width_m);
            let mut taken = vec![false; pts.len()];
            let band: Vec<[f64; 2]> = idx
                .iter()
                .map(|&i| {
                    taken[i] = true;
                    pts[i]
                })
                .collect();
            along_axis(&band, principal(&band, bu).0, bu, cfg, out);
            let rest: Vec<[f64; 2]> = (0..pts.len()).filter(|&i| !taken[i]).map(|i| pts[i]).collect();
            for piece in link_pieces(&rest, cfg.link_m) {
                split_piece(piece.iter().map(|&i| rest[i]).collect(), u, depth + 1, cfg, out);
            }
            return;
        }
        // Too large to search: part it at the widest gap across (or the median).
        let (gap, at) = spv
            .windows(2)
            .map(|w| (w[1] - w[0], 0.5 * (w[0] + w[1])))
            .fold((0.0, spv[spv.len() / 2]), |best, g| if g.0 > best.0 { g } else { best });
        let t = if gap > 0.05 { at } else { spv[spv.len() / 2] };
        let (a, b): (Vec<_>, Vec<_>) = pts.iter().zip(&pv).partition(|(_, &x)| x <= t);
        if !a.is_empty() && !b.is_empty() {
            split_piece(a.into_iter().map(|(p, _)| *p).collect(), u, depth + 1, cfg, out);
            split_piece(b.into_iter().map(|(p, _)| *p).collect(), u, depth + 1, cfg, out);
            return;
        }
    }
    along_axis(&pts, c, u, cfg, out);
}

/// Strips of `pts` (at most a marking wide across `u`) along `u`: runs of points no more
/// than `link_m` apart along it, each cut into equal parts of at most `segment_m`. A
/// part's axis is the chord through its neighbours' centres (a 4 m baseline, so a few
/// sparse points do not tilt it, and a curve is followed), or its own when alone.
fn along_axis(pts: &[[f64; 2]], c: [f64; 2], u: [f64; 2], cfg: &MarkingConfig, out: &mut Vec<Strip>) {
    if pts.is_empty() {
        return;
    }
    let pu = project(pts, c, u);
    let mut order: Vec<usize> = (0..pts.len()).collect();
    order.sort_by(|&a, &b| pu[a].total_cmp(&pu[b]));
    let mut runs: Vec<Vec<usize>> = vec![vec![order[0]]];
    for w in order.windows(2) {
        if pu[w[1]] - pu[w[0]] > cfg.link_m {
            runs.push(Vec::new());
        }
        runs.last_mut().expect("a run").push(w[1]);
    }
    for run in runs {
        let (amin, amax) = (pu[run[0]], pu[run[run.len() - 1]]);
        let n = (((amax - amin) / cfg.segment_m).ceil() as usize).max(1);
        let step = (amax - amin) / n as f64;
        let mut parts: Vec<Vec<[f64; 2]>> = vec![Vec::new(); n];
        for &i in &run {
            let k = if step > 0.0 { ((pu[i] - amin) / step) as usize } else { 0 };
            parts[k.min(n - 1)].push(pts[i]);
        }
        parts.retain(|p| !p.is_empty());
        let centres: Vec<[f64; 2]> = parts.iter().map(|p| principal(p, u).0).collect();
        for (k, part) in parts.iter().enumerate() {
            let axis = if parts.len() > 1 {
                let (a, b) = (centres[k.saturating_sub(1)], centres[(k + 1).min(parts.len() - 1)]);
                let d = [b[0] - a[0], b[1] - a[1]];
                let l = d[0].hypot(d[1]);
                if l > 1e-9 {
                    [d[0] / l, d[1] / l]
                } else {
                    u
                }
            } else if part.len() >= 3 {
                principal(part, u).1
            } else {
                u
            };
            out.push(strip_on_axis(part, axis, cfg));
        }
    }
}

/// Pieces of points linked within `link` (a hash grid of `link` cells and union-find),
/// in a deterministic order (by their first point).
fn link_pieces(pts: &[[f64; 2]], link: f64) -> Vec<Vec<usize>> {
    let key = |p: &[f64; 2]| ((p[0] / link).floor() as i64, (p[1] / link).floor() as i64);
    let mut grid: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    for (i, p) in pts.iter().enumerate() {
        grid.entry(key(p)).or_default().push(i);
    }
    let mut uf = tjy_cloud::cluster::UnionFind::new(pts.len());
    let l2 = link * link;
    for (i, p) in pts.iter().enumerate() {
        let (kx, ky) = key(p);
        for dy in -1..=1 {
            for dx in -1..=1 {
                let Some(cell) = grid.get(&(kx + dx, ky + dy)) else { continue };
                for &j in cell.iter().filter(|&&j| j > i) {
                    let q = pts[j];
                    if (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) <= l2 {
                        uf.union(i as u32, j as u32);
                    }
                }
            }
        }
    }
    uf.components()
}

/// The strips of the marking points' pieces (see the module docs).
fn point_strips(xy: &[[f64; 2]], cfg: &MarkingConfig, stats: &mut MarkingStats) -> Vec<Strip> {
    let mut strips = Vec::new();
    for piece in link_pieces(xy, cfg.link_m) {
        if piece.len() < cfg.min_points {
            stats.dropped_specks += 1;
            continue;
        }
        stats.pieces += 1;
        split_piece(piece.iter().map(|&i| xy[i]).collect(), [1.0, 0.0], 0, cfg, &mut strips);
    }
    strips
}

/// The bars of the zebra crossings among the marking points, as the template path fits
/// them with `cfg` (non-finite points skipped): what the lane fit leaves out of its lines,
/// since a crossing's bars run along the road it crosses.
pub fn zebra_bars(points: &[[f64; 3]], cfg: &MarkingConfig) -> Vec<Strip> {
    let xy: Vec<[f64; 2]> = points.iter().filter(|p| p.iter().all(|v| v.is_finite())).map(|p| [p[0], p[1]]).collect();
    let mut strips = point_strips(&xy, cfg, &mut MarkingStats::default());
    zebra::fit_zebras(&xy, &mut strips, &cfg.zebra_bar_widths_m).into_iter().flatten().collect()
}

/// The template path, on finite points.
fn template(finite: &[[f64; 3]], guides: &LineGuides, heights: &Heights, cfg: &MarkingConfig) -> Markings {
    let mut stats = MarkingStats { points: finite.len(), ..MarkingStats::default() };
    let xy: Vec<[f64; 2]> = finite.iter().map(|p| [p[0], p[1]]).collect();
    let mut strips = point_strips(&xy, cfg, &mut stats);
    let mut bars = 0;
    if cfg.zebra_template {
        let zebras = zebra::fit_zebras(&xy, &mut strips, &cfg.zebra_bar_widths_m);
        stats.zebras = zebras.len();
        bars = zebras.iter().map(Vec::len).sum();
    }
    // The point strips (the zebra bars follow them) as wide as a stop line are one.
    let sw = cfg.stop_line_width_m;
    if sw > 0.0 {
        let own = strips.len() - bars;
        for p in &mut strips[..own] {
            let w = 2.0 * p.half_w;
            if w >= sw - 0.1 && w <= sw + 0.15 {
                p.half_w = 0.5 * sw;
                stats.stop_lines += 1;
            }
        }
    }
    // A dash's points say where along the line it lies; across, the fitted line (placed
    // with its neighbours, see `lanes::fit_layout`) knows better than a single ray track,
    // and the painted width is the template's.
    let hw = 0.5 * cfg.min_width_m;
    let dashed: Vec<Strip> = guides.dashed.iter().flat_map(|l| swept_strips(l, hw)).collect();
    let mut on_dashed = vec![false; strips.len()];
    for (p, snapped) in strips.iter_mut().zip(&mut on_dashed) {
        if let Some((i, b)) = on_swept(p, &dashed, cfg.min_width_m) {
            let v = dashed[i].v();
            p.c = [p.c[0] - b * v[0], p.c[1] - b * v[1]];
            p.half_w = hw;
            stats.snapped_dashes += 1;
            *snapped = true;
        }
    }
    if !guides.solid.is_empty() {
        let swept: Vec<Strip> = guides.solid.iter().flat_map(|l| swept_strips(l, hw)).collect();
        let beside = |p: &Strip| {
            cfg.beside_line_m > 0.0
                && p.half_w <= 2.0 * cfg.min_width_m + 1e-9
                && near_parallel(p, p.c, &swept, (cfg.beside_line_m - hw).max(0.0)).is_some()
        };
        let mut keep = on_dashed.iter();
        strips.retain(|p| {
            let snapped = keep.next().copied().unwrap_or(false);
            on_swept(p, &swept, cfg.min_width_m).is_none() && (snapped || !beside(p))
        });
        stats.swept_strips = swept.len();
        strips.extend(swept);
    }
    stats.strips = strips.len();
    let mut mesh = Mesh::default();
    let mut cells = Vec::new();
    let c = cfg.cell_m;
    for s in &strips {
        let n = ((s.a1 - s.a0) / cfg.drape_m).ceil().max(1.0) as usize;
        let mut prev: Option<(u32, u32)> = None;
        for k in 0..=n {
            let a = s.a0 + (s.a1 - s.a0) * k as f64 / n as f64;
            let [xr, yr] = s.point(a, -s.half_w);
            let [xl, yl] = s.point(a, s.half_w);
            let r = mesh.push_vertex([xr, yr, heights.at(xr, yr)]);
            let l = mesh.push_vertex([xl, yl, heights.at(xl, yl)]);
            if let Some((pr, pl)) = prev {
                mesh.push_quad(pr, r, l, pl);
            }
            prev = Some((r, l));
        }
        let corners =
            [s.point(s.a0, -s.half_w), s.point(s.a1, -s.half_w), s.point(s.a1, s.half_w), s.point(s.a0, s.half_w)];
        let (lo, hi) = corners.iter().fold(([f64::MAX; 2], [f64::MIN; 2]), |(lo, hi), p| {
            ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])])
        });
        for iy in (lo[1] / c).floor() as i64..=(hi[1] / c).floor() as i64 {
            for ix in (lo[0] / c).floor() as i64..=(hi[0] / c).floor() as i64 {
                if s.contains((ix as f64 + 0.5) * c, (iy as f64 + 0.5) * c) {
                    cells.push((ix, iy));
                }
            }
        }
    }
    cells.sort_unstable();
    cells.dedup();
    stats.cells = cells.len();
    stats.area_m2 = strips.iter().map(|s| (s.a1 - s.a0) * 2.0 * s.half_w).sum();
    stats.triangles = mesh.triangles.len();
    Markings { mesh, cells, stats }
}

/// The raster path, on finite points.
fn raster(finite: &[[f64; 3]], heights: &Heights, cfg: &MarkingConfig) -> Result<Markings> {
    let c = cfg.cell_m;
    let occ = &heights.mean;
    let mut stats = MarkingStats { points: finite.len(), ..MarkingStats::default() };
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
    let z_at = |x: f64, y: f64| heights.at(x, y);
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
    fn raster_a_dashed_line_becomes_one_rectangle_per_dash() {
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
        let cfg = MarkingConfig { method: MarkingMethod::Raster, ..MarkingConfig::default() };
        let m = markings(&pts, None, &cfg).unwrap();
        assert_eq!(m.stats.pieces, 3, "{:?}", m.stats);
        assert_eq!(m.stats.dropped_specks, 1);
        assert_eq!(m.stats.points, pts.len() - 1);
        assert!((m.stats.area_m2 - 3.0 * 6.0 * 0.2).abs() < 0.4, "{:?}", m.stats);
        assert!(m.mesh.triangles.len() <= 3 * 2 * 3, "{}", m.mesh.triangles.len());
        assert!(m.mesh.vertices.iter().all(|v| (v[2] - 1.005).abs() < 1e-9));
    }

    /// A 15 cm line crossed by one scan ray per profile: one point every 15 cm along it,
    /// anywhere across its width (a fixed pseudo-random sequence).
    fn sparse_line(x0: f64, x1: f64, y: f64, out: &mut Vec<[f64; 3]>) {
        let mut x = x0 + 0.05;
        let mut k = 0u32;
        while x < x1 {
            let across = f64::from((k * 7919) % 13) / 12.0 - 0.5; // -0.5..0.5
            out.push([x, y + across * 0.14, 1.0]);
            x += 0.15;
            k += 1;
        }
    }

    #[test]
    fn template_a_sparsely_hit_dashed_line_becomes_full_width_strips() {
        let mut pts = Vec::new();
        for dash in 0..3 {
            let x0 = dash as f64 * 15.0;
            sparse_line(x0, x0 + 6.0, 2.0, &mut pts);
        }
        pts.push([100.0, 100.0, 1.0]); // a speck
        let m = markings(&pts, None, &MarkingConfig::default()).unwrap();
        assert_eq!(m.stats.pieces, 3, "{:?}", m.stats);
        assert_eq!(m.stats.dropped_specks, 1);
        // Each 6 m dash: 3 strips of 2 m, 15 cm wide, along x, on the line.
        assert_eq!(m.stats.strips, 9, "{:?}", m.stats);
        let true_area = 3.0 * 6.0 * 0.15;
        assert!((m.stats.area_m2 - true_area).abs() < 0.15 * true_area, "{:?}", m.stats);
        let cfg = MarkingConfig::default();
        let strips = {
            let mut out = Vec::new();
            split_piece(pts[..40].iter().map(|p| [p[0], p[1]]).collect(), [1.0, 0.0], 0, &cfg, &mut out);
            out
        };
        for s in &strips {
            assert!(s.u[0].abs() > 0.999, "{s:?}");
            assert!((s.c[1] - 2.0).abs() < 0.03, "{s:?}");
            assert!((s.half_w - 0.075).abs() < 0.005, "{s:?}");
        }
        assert!(m.mesh.vertices.iter().all(|v| (v[2] - 1.005).abs() < 1e-9));
        // Every true dash cell centre (10 cm grid) inside the paint is covered.
        for dash in 0..3 {
            for i in 0..60 {
                let x = dash as f64 * 15.0 + 0.05 + i as f64 * 0.1;
                let key = ((x / 0.1).floor() as i64, (2.0f64 / 0.1).floor() as i64);
                assert!(m.cells.binary_search(&key).is_ok(), "dash {dash} at x {x}");
            }
        }
    }

    #[test]
    fn points_taken_for_paint_beside_a_swept_line_are_dropped() {
        // A solid line at y = 0 the lane fit followed, its points, and beside it two ray
        // tracks of verge points 25–30 cm off (labelled paint), and a stop line at x = 5
        // meeting the line square.
        let mut pts = Vec::new();
        sparse_line(0.0, 10.0, 0.0, &mut pts);
        for y in [-0.25, -0.3] {
            let mut x = 2.0;
            while x < 8.0 {
                pts.push([x, y, 1.0]);
                x += 0.15;
            }
        }
        let mut y = -3.0;
        while y <= -0.1 {
            for dx in [-0.15, -0.05, 0.05, 0.15] {
                pts.push([5.0 + dx, y, 1.0]);
            }
            y += 0.05;
        }
        let guides =
            LineGuides { solid: vec![(0..=20).map(|i| [f64::from(i) * 0.5, 0.0, 1.0]).collect()], dashed: Vec::new() };
        let covered = |m: &Markings, x: f64, y: f64| {
            m.cells.binary_search(&((x / m_cell()).floor() as i64, (y / m_cell()).floor() as i64)).is_ok()
        };
        let m = markings_with_lines(&pts, None, &guides, &MarkingConfig::default()).unwrap();
        assert!(covered(&m, 3.0, 0.0) && covered(&m, 9.0, 0.0), "the swept line");
        assert!(covered(&m, 5.0, -2.0), "the stop line");
        assert!(!covered(&m, 3.0, -0.27) && !covered(&m, 7.0, -0.27), "the verge points");
        let off = MarkingConfig { beside_line_m: 0.0, ..MarkingConfig::default() };
        let m = markings_with_lines(&pts, None, &guides, &off).unwrap();
        assert!(covered(&m, 3.0, -0.27), "kept without the test");
    }

    fn m_cell() -> f64 {
        MarkingConfig::default().cell_m
    }

    #[test]
    fn template_parts_parallel_lines_joined_by_a_stop_line() {
        let mut pts = Vec::new();
        sparse_line(0.0, 8.0, 0.0, &mut pts);
        sparse_line(0.0, 8.0, 3.5, &mut pts);
        // A stop line across both at x = 4 (30 cm wide, points every 5 cm).
        let mut y = 0.0;
        while y <= 3.5 {
            for dx in [-0.12, -0.04, 0.04, 0.12] {
                pts.push([4.0 + dx, y, 1.0]);
            }
            y += 0.05;
        }
        let m = markings(&pts, None, &MarkingConfig::default()).unwrap();
        assert_eq!(m.stats.pieces, 1, "{:?}", m.stats);
        // No strip spans the 3.5 m between the lines: each is at most a marking wide.
        let cfg = MarkingConfig::default();
        let mut strips = Vec::new();
        split_piece(pts.iter().map(|p| [p[0], p[1]]).collect(), [1.0, 0.0], 0, &cfg, &mut strips);
        assert!(strips.iter().all(|s| 2.0 * s.half_w <= cfg.max_width_m + 1e-9), "{strips:?}");
        assert!(m.stats.area_m2 < 2.0 * 8.0 * 0.2 + 3.5 * 0.4, "{:?}", m.stats);
        // The lines' paint is there.
        for x in [1.0, 2.5, 6.0, 7.5] {
            for yl in [0.0, 3.5] {
                assert!(strips.iter().any(|s| s.contains(x, yl)), "line at ({x}, {yl})");
            }
        }
    }

    #[test]
    fn bad_parameters_are_named() {
        let pts = [[0.0, 0.0, 0.0]];
        for (cfg, name) in [
            (MarkingConfig { link_m: 0.0, ..MarkingConfig::default() }, "markings.link_m"),
            (MarkingConfig { segment_m: f64::NAN, ..MarkingConfig::default() }, "markings.segment_m"),
            (MarkingConfig { max_width_m: 0.1, ..MarkingConfig::default() }, "markings.max_width_m"),
            (MarkingConfig { pad_m: -1.0, ..MarkingConfig::default() }, "markings.pad_m"),
            (
                MarkingConfig { zebra_bar_widths_m: vec![0.45, -0.4], ..MarkingConfig::default() },
                "markings.zebra_bar_widths_m",
            ),
            (MarkingConfig { stop_line_width_m: f64::NAN, ..MarkingConfig::default() }, "markings.stop_line_width_m"),
        ] {
            let e = markings(&pts, None, &cfg).unwrap_err().to_string();
            assert!(e.contains(name), "{e}");
        }
    }
}
