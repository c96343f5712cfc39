//! Lane centerlines from the road surface and road marking points (paper §5, "road
//! markings": segments, a 50 cm grid along each, cell centroids, a fitted centerline).
//!
//! **Segments.** The road footprint (road + marking points) is rasterised on a coarse grid
//! (`footprint_cell_m`, 50 cm), closed, its holes (cars, occlusion) filled and its specks
//! dropped, then thinned to a one-pixel skeleton (Zhang–Suen). Spurs shorter than
//! `min_branch_m` (footprint corners, ragged scan ends) are pruned; skeleton pixels where
//! three or more branches meet (crossing number ≥ 3) are junctions. The chains between
//! junctions are the road segments, each cut back from its junction by the junction's
//! inscribed radius (the distance from the junction to the footprint edge) plus
//! `junction_margin_m`, so a segment holds only its own road's markings. Every footprint
//! cell belongs to the segment (or junction) whose skeleton pixel is nearest (a
//! breadth-first Voronoi partition), and so does every point in it. A skeleton was chosen
//! over road-edge / branch detection because it needs no prior on the number of roads
//! and gives each segment an ordered axis to measure along.
//!
//! **Fits per segment.** The skeleton chain, fitted as a stiff smoothing spline, is the
//! segment's *reference curve*; every point gets its arc length `s` and signed lateral
//! offset `d` (positive to the left) from it. Along `s` the points are gridded every
//! `grid_m` (50 cm); each cell's centroid feeds
//! - the paper's height model z = A(x² + y²) + B√(x² + y²) + C, least squares in a
//!   segment-local frame (origin at the first centroid; r scaled by the segment length so
//!   the 3 × 3 system stays well conditioned). It gives the lanes their height where the
//!   road surface's height grid does not reach;
//! - the road axis: the centroids' offset as a smoothing spline in `s`.
//!
//! The paper's model is radial: alone it cannot follow a curve in plan. The planar fits are
//! therefore penalised cubic B-splines (P-splines: uniform knots every `knot_m`, a
//! second-difference penalty) of the lateral offset against arc length: local, linear in
//! the unknowns (one small banded least-squares solve), well conditioned even across the
//! gaps of a dashed line (the penalty bridges empty knots with a straight line), and
//! straight where the data are.
//!
//! **Marking lines and lanes.** The marking points of zebra crossings (found as
//! [`crate::markings`] finds them) are left out: a crossing's bars run along the road it
//! crosses and would be taken for its lines. The others are aligned to the strongest marking line
//! (so every line parallel to it is one sharp peak), and the peaks of their offset
//! histogram are the candidate lines; each is fitted as its own offset spline from per-cell
//! medians, kept when it spans at least `min_line_m` (zebra bars, 4 m, do not), and two
//! lines closer than `double_line_max_m` are one double line. Where the rays hit only one
//! half of a 4-lane road's double centre line, the layout completes it (see
//! `complete_double`: `double_line_sep_m`). The outermost solid line
//! near the footprint edge on each side is an edge line, and the carriageway edge lies
//! `edge_line_inset_m` outside it (the design standard); without one, the layout's equal
//! lane widths place it (`inferred_edge`: the outer lane as wide as the one beside it,
//! when the footprint edge agrees), else the footprint edge is used. The lines of a
//! segment with a centre line are then placed jointly as the bidirectional layout
//! (`fit_layout`, `layout_fit`): a line hit by a single ray track is known only to within
//! its painted width, and its neighbours hit by two or three tracks pin where. Lane boundaries are
//! the interior lines plus the two carriageway edges; a lane lies midway between
//! consecutive boundaries `min_lane_m`–`max_lane_m` apart whose width swings by no more
//! than `max_width_swing_m` along it. The centre line (a double line, else the interior solid line nearest the middle) separates the
//! directions: right-hand traffic, so lanes right of it run along the reference and
//! lanes left of it against it (without a centre line every lane runs along it). Lanes
//! come out every `sample_m` as 3-D polylines in driving order, z from the road surface's
//! height grid (else the segment's height model). A lane's successors are the lanes of
//! other segments that start within `successor_reach_m` ahead of its end.
//!
//! Invariants: deterministic (fixed orders everywhere, no hashing order leaks); bad input
//! (no road points, non-finite coordinates, a raster too large) gives an empty result or a
//! named error, never a panic.

use std::collections::{BTreeMap, VecDeque};

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

use crate::error::{ReconError, Result};
use crate::surface::{close_mask, open_mask, HeightGrid};

/// Parameters of [`lanes`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct LaneConfig {
    /// Footprint raster cell (m).
    pub footprint_cell_m: f64,
    /// Opening radius of the footprint raster (cells; 0: none), after a one-cell closing
    /// and before the closing below: strips thinner than `2·open_cells + 1` cells go. The
    /// scan lines of far ground a segmentation took for road would otherwise close into
    /// road-wide blobs and bend the skeleton away from the carriageways; the one-cell
    /// closing first keeps sparsely scanned road, whose scan lines lie one cell apart.
    pub open_cells: usize,
    /// Closing radius of the footprint raster (cells).
    pub close_cells: usize,
    /// Footprint pieces smaller than this (m²) are dropped.
    pub min_footprint_m2: f64,
    /// Skeleton branches ending free and shorter than this (m) are pruned as spurs.
    pub min_branch_m: f64,
    /// A segment stops this far (m) beyond its junction's inscribed radius.
    pub junction_margin_m: f64,
    /// Segments shorter than this (m, after the cut at junctions) are dropped.
    pub min_segment_m: f64,
    /// The grid along a segment (m): the paper's 50 cm.
    pub grid_m: f64,
    /// Knot spacing of the marking-line and axis splines (m).
    pub knot_m: f64,
    /// Knot spacing of the reference curve spline (m).
    pub reference_knot_m: f64,
    /// Weight of the splines' second-difference penalty (relative to the data).
    pub smoothing: f64,
    /// Marking lines spanning less than this along the segment (m) are dropped.
    pub min_line_m: f64,
    /// Two lines closer than this (m) are one double line.
    pub double_line_max_m: f64,
    /// A fitted line whose marking points stand higher than this (m, their median) above
    /// the road points around them is a kerb (a bright raised edge taken for paint), not a
    /// line, and is dropped. Paint is millimetres thick; a kerb stands 10–20 cm.
    pub max_line_height_m: f64,
    /// The centres of a double line's two painted lines lie this far apart (m). A 4-lane
    /// bidirectional layout (dashed dividers on both sides) has a double centre line, so a
    /// solid line found off the dividers' midpoint by about half this is the one half of
    /// it the scan rays hit, and the other half is added at this spacing (0: never).
    pub double_line_sep_m: f64,
    /// The carriageway edge lies this far (m) outside an edge line.
    pub edge_line_inset_m: f64,
    /// The painted width of a marking line (m): what the layout fit (`layout_fit`) knows
    /// of where in the paint a scan ray's hit lies.
    pub line_width_m: f64,
    /// Leave the marking points of zebra crossings (found as [`crate::markings`]'s
    /// template path finds them, with its default parameters) out of the marking lines.
    pub exclude_zebras: bool,
    /// Place the lines of a segment jointly as a symmetric bidirectional layout (see
    /// `fit_layout`) rather than each where its points' median lies.
    pub layout_fit: bool,
    /// A segment whose marking points are too few for a guide line of its own (a side
    /// road seen only from afar, hit by a few rays every metre or two) takes the
    /// reference of a segment it continues straight through a junction, so its scattered
    /// hits line up along that segment's lines, and its lines take those lines' kinds.
    pub continue_through_junctions: bool,
    /// Lane widths accepted between consecutive boundaries (m).
    pub min_lane_m: f64,
    pub max_lane_m: f64,
    /// A lane whose width (between its boundaries) varies by more than this along it (m)
    /// is dropped: its boundaries are not one carriageway's parallel lines.
    pub max_width_swing_m: f64,
    /// Spacing of the output polylines (m).
    pub sample_m: f64,
    /// A lane's successors start within this distance (m) of its end.
    pub successor_reach_m: f64,
}

impl Default for LaneConfig {
    fn default() -> Self {
        Self {
            footprint_cell_m: 0.5,
            open_cells: 1,
            close_cells: 2,
            min_footprint_m2: 50.0,
            min_branch_m: 12.0,
            junction_margin_m: 1.0,
            min_segment_m: 8.0,
            grid_m: 0.5,
            knot_m: 5.0,
            reference_knot_m: 10.0,
            smoothing: 1.0,
            min_line_m: 5.0,
            double_line_max_m: 0.45,
            max_line_height_m: 0.05,
            double_line_sep_m: 0.3,
            edge_line_inset_m: 0.25,
            line_width_m: 0.15,
            exclude_zebras: true,
            layout_fit: true,
            continue_through_junctions: true,
            min_lane_m: 2.5,
            max_lane_m: 5.0,
            max_width_swing_m: 0.6,
            sample_m: 1.0,
            successor_reach_m: 30.0,
        }
    }
}

impl LaneConfig {
    /// Checks every parameter.
    ///
    /// # Errors
    /// [`ReconError::Param`] naming the first bad one.
    pub fn validate(&self) -> Result<()> {
        let pos = [
            ("lanes.footprint_cell_m", self.footprint_cell_m),
            ("lanes.grid_m", self.grid_m),
            ("lanes.knot_m", self.knot_m),
            ("lanes.reference_knot_m", self.reference_knot_m),
            ("lanes.smoothing", self.smoothing),
            ("lanes.sample_m", self.sample_m),
            ("lanes.max_lane_m", self.max_lane_m),
            ("lanes.max_width_swing_m", self.max_width_swing_m),
            ("lanes.line_width_m", self.line_width_m),
        ];
        for (name, v) in pos {
            if !(v.is_finite() && v > 0.0) {
                return Err(ReconError::param(name, v, "must be finite and > 0"));
            }
        }
        let non_neg = [
            ("lanes.min_footprint_m2", self.min_footprint_m2),
            ("lanes.min_branch_m", self.min_branch_m),
            ("lanes.junction_margin_m", self.junction_margin_m),
            ("lanes.min_segment_m", self.min_segment_m),
            ("lanes.min_line_m", self.min_line_m),
            ("lanes.double_line_max_m", self.double_line_max_m),
            ("lanes.max_line_height_m", self.max_line_height_m),
            ("lanes.double_line_sep_m", self.double_line_sep_m),
            ("lanes.edge_line_inset_m", self.edge_line_inset_m),
            ("lanes.min_lane_m", self.min_lane_m),
            ("lanes.successor_reach_m", self.successor_reach_m),
        ];
        for (name, v) in non_neg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ReconError::param(name, v, "must be finite and >= 0"));
            }
        }
        if self.min_lane_m >= self.max_lane_m {
            return Err(ReconError::param("lanes.min_lane_m", self.min_lane_m, "must be < lanes.max_lane_m"));
        }
        Ok(())
    }
}

/// One lane centerline.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Lane {
    pub id: u32,
    /// The segment it lies on ([`RoadSegment::id`]).
    pub segment: u32,
    /// +1: along the segment's reference curve; -1: against it.
    pub direction: i8,
    /// 1-based from the centre line outward, signed like `direction`.
    pub index: i32,
    /// Mean distance between its two boundaries (m).
    pub width_m: f64,
    /// The centerline in driving order (m).
    pub points: Vec<[f64; 3]>,
    /// Ids of the lanes it leads into.
    pub successors: Vec<u32>,
}

/// A marking line found on a segment.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MarkingLine {
    /// Mean offset from the reference curve (m, left positive).
    pub offset_m: f64,
    /// `double`, `solid`, `dashed`; `edge` for the outermost solid lines.
    pub kind: String,
    /// The part of the segment its points span (m).
    pub length_m: f64,
    /// Fraction of that span's grid cells holding its points.
    pub coverage: f64,
    /// Each painted line's centre over the span, every `grid_m` (one for a single line,
    /// two for a double line), z from the road; what [`crate::markings`] sweeps a painted
    /// line along where the scan rays missed it. Not serialised.
    #[serde(skip)]
    pub parts: Vec<Vec<[f64; 3]>>,
}

/// A road segment between junctions (or free ends).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RoadSegment {
    pub id: u32,
    /// The fitted road axis (the centroids' spline), every `sample_m`.
    pub axis: Vec<[f64; 3]>,
    /// Height model z = A r² + B r + C, r the distance (m) from `origin`.
    pub height_abc: [f64; 3],
    pub origin: [f64; 2],
    /// RMS of the height model at the cell centroids (m).
    pub height_rms_m: f64,
    pub lines: Vec<MarkingLine>,
}

/// What [`lanes`] found.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct LaneStats {
    pub road_points: usize,
    pub marking_points: usize,
    pub skeleton_pixels: usize,
    pub junctions: usize,
    pub segments: usize,
    pub marking_lines: usize,
    pub lanes: usize,
    pub lane_length_m: f64,
}

/// The lane graph.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Lanes {
    pub lanes: Vec<Lane>,
    pub segments: Vec<RoadSegment>,
    pub stats: LaneStats,
}

impl Lanes {
    /// The centre polylines of every painted line the fit followed as solid, edge or
    /// double (two for a double line): what [`crate::markings::markings_with_lines`]
    /// sweeps. Dashed lines are left to their points.
    pub fn solid_lines(&self) -> Vec<Vec<[f64; 3]>> {
        self.lines_where(|kind| kind != "dashed")
    }

    /// The centre polylines of the dashed lines.
    pub fn dashed_lines(&self) -> Vec<Vec<[f64; 3]>> {
        self.lines_where(|kind| kind == "dashed")
    }

    /// Every line the fit followed, as [`crate::markings::markings_with_lines`] takes them.
    pub fn guides(&self) -> crate::markings::LineGuides {
        crate::markings::LineGuides { solid: self.solid_lines(), dashed: self.dashed_lines() }
    }

    fn lines_where(&self, keep: impl Fn(&str) -> bool) -> Vec<Vec<[f64; 3]>> {
        self.segments
            .iter()
            .flat_map(|sg| sg.lines.iter())
            .filter(|l| keep(&l.kind))
            .flat_map(|l| l.parts.iter().cloned())
            .collect()
    }

    /// The `centerlines.json` array: `[{"id", "points": [[x, y, z], ...], "segment",
    /// "direction", "index", "width_m", "successors"}]`, points in driving order.
    pub fn centerlines_json(&self) -> serde_json::Value {
        serde_json::Value::Array(
            self.lanes
                .iter()
                .map(|l| {
                    serde_json::json!({
                        "id": l.id,
                        "points": l.points,
                        "segment": l.segment,
                        "direction": l.direction,
                        "index": l.index,
                        "width_m": l.width_m,
                        "successors": l.successors,
                    })
                })
                .collect(),
        )
    }
}

// ---------------------------------------------------------------------------------------
// P-splines

/// A uniform cubic B-spline on `[s0, s0 + h·(n-3)]`, linear beyond its ends.
#[derive(Debug, Clone)]
struct Spline {
    s0: f64,
    h: f64,
    coef: Vec<f64>,
}

fn bspline_basis(f: f64) -> ([f64; 4], [f64; 4]) {
    let g = 1.0 - f;
    let b = [
        g * g * g / 6.0,
        (3.0 * f * f * f - 6.0 * f * f + 4.0) / 6.0,
        (-3.0 * f * f * f + 3.0 * f * f + 3.0 * f + 1.0) / 6.0,
        f * f * f / 6.0,
    ];
    let db = [-g * g / 2.0, (3.0 * f * f - 4.0 * f) / 2.0, (-3.0 * f * f + 2.0 * f + 1.0) / 2.0, f * f / 2.0];
    (b, db)
}

impl Spline {
    /// The same curve moved by `d` (the B-spline basis sums to one, and the linear
    /// extension beyond the ends keeps its slope).
    fn shifted(&self, d: f64) -> Spline {
        Spline { coef: self.coef.iter().map(|c| c + d).collect(), ..self.clone() }
    }

    fn spans(&self) -> usize {
        self.coef.len() - 3
    }

    fn end(&self) -> f64 {
        self.s0 + self.h * self.spans() as f64
    }

    /// Span index and local coordinate of `s` (clamped to the spline's range).
    fn locate(&self, s: f64) -> (usize, f64) {
        let u = ((s - self.s0) / self.h).clamp(0.0, self.spans() as f64);
        let i = (u.floor() as usize).min(self.spans() - 1);
        (i, u - i as f64)
    }

    fn inner(&self, s: f64) -> (f64, f64) {
        let (i, f) = self.locate(s);
        let (b, db) = bspline_basis(f);
        let mut v = 0.0;
        let mut dv = 0.0;
        for k in 0..4 {
            v += b[k] * self.coef[i + k];
            dv += db[k] * self.coef[i + k];
        }
        (v, dv / self.h)
    }

    /// Value at `s` (linear extrapolation beyond the ends).
    fn eval(&self, s: f64) -> f64 {
        let (lo, hi) = (self.s0, self.end());
        if s < lo {
            let (v, dv) = self.inner(lo);
            v + dv * (s - lo)
        } else if s > hi {
            let (v, dv) = self.inner(hi);
            v + dv * (s - hi)
        } else {
            self.inner(s).0
        }
    }

    /// Penalised least squares of `(s, y, w)` on `[s0, s1]`, knots every `h`: minimises
    /// Σ w (f(s) − y)² + λ Σ (Δ²c)², λ = `smoothing` × (Σw / coefficients), so the penalty
    /// keeps its weight whatever the point count. `None` without data.
    fn fit(data: &[(f64, f64, f64)], s0: f64, s1: f64, h: f64, smoothing: f64) -> Option<Spline> {
        Self::fit_order(data, s0, s1, h, smoothing, 2)
    }

    /// [`Spline::fit`] with a penalty on the differences of order `order` (2: curvature,
    /// so the fit runs on straight where data end; 3: change of curvature, so it runs on
    /// with the curvature it had).
    fn fit_order(data: &[(f64, f64, f64)], s0: f64, s1: f64, h: f64, smoothing: f64, order: usize) -> Option<Spline> {
        let wsum: f64 = data.iter().map(|d| d.2).sum();
        if data.is_empty() || !(wsum > 0.0) || !(s1 >= s0) || !s0.is_finite() || !s1.is_finite() {
            return None;
        }
        let spans = (((s1 - s0) / h).ceil() as usize).clamp(1, 10_000);
        let h = ((s1 - s0) / spans as f64).max(1e-6);
        let n = spans + 3;
        let mut sp = Spline { s0, h, coef: vec![0.0; n] };
        // Banded normal equations (bandwidth 3) solved densely: n is small (a segment is
        // at most a few hundred metres, knots every few metres).
        let mut a = DMatrix::<f64>::zeros(n, n);
        let mut rhs = DVector::<f64>::zeros(n);
        for &(s, y, w) in data {
            let (i, f) = sp.locate(s);
            let (b, _) = bspline_basis(f);
            for p in 0..4 {
                rhs[i + p] += w * b[p] * y;
                for q in 0..4 {
                    a[(i + p, i + q)] += w * b[p] * b[q];
                }
            }
        }
        let lambda = smoothing * wsum / n as f64;
        let d: &[f64] = if order >= 3 { &[-1.0, 3.0, -3.0, 1.0] } else { &[1.0, -2.0, 1.0] };
        for k in 0..n.saturating_sub(d.len() - 1) {
            for p in 0..d.len() {
                for q in 0..d.len() {
                    a[(k + p, k + q)] += lambda * d[p] * d[q];
                }
            }
        }
        // A tiny ridge keeps the system definite when the data sit on one span only.
        for k in 0..n {
            a[(k, k)] += 1e-9 * wsum;
        }
        let c = a.cholesky()?.solve(&rhs);
        if c.iter().any(|v| !v.is_finite()) {
            return None;
        }
        sp.coef = c.iter().copied().collect();
        Some(sp)
    }
}

// ---------------------------------------------------------------------------------------
// Rasters

/// A boolean raster with its placement.
struct Raster {
    x0: f64,
    y0: f64,
    c: f64,
    w: usize,
    h: usize,
}

impl Raster {
    fn centre(&self, k: usize) -> [f64; 2] {
        [self.x0 + ((k % self.w) as f64 + 0.5) * self.c, self.y0 + ((k / self.w) as f64 + 0.5) * self.c]
    }

    fn index(&self, x: f64, y: f64) -> Option<usize> {
        let i = ((x - self.x0) / self.c).floor();
        let j = ((y - self.y0) / self.c).floor();
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.w && (j as usize) < self.h)
            .then(|| j as usize * self.w + i as usize)
    }

    /// The 8 neighbours, 4-neighbours first (E, N, W, S, NE, NW, SW, SE).
    fn neighbours(&self, k: usize) -> impl Iterator<Item = usize> + '_ {
        let (i, j) = ((k % self.w) as i64, (k / self.w) as i64);
        const D: [(i64, i64); 8] = [(1, 0), (0, 1), (-1, 0), (0, -1), (1, 1), (-1, 1), (-1, -1), (1, -1)];
        D.iter().filter_map(move |&(di, dj)| {
            let (a, b) = (i + di, j + dj);
            (a >= 0 && b >= 0 && (a as usize) < self.w && (b as usize) < self.h)
                .then(|| b as usize * self.w + a as usize)
        })
    }

    /// The 8-ring of `k` in order N, NE, E, SE, S, SW, W, NW (outside = false).
    fn ring(&self, m: &[bool], k: usize) -> [bool; 8] {
        let (i, j) = ((k % self.w) as i64, (k / self.w) as i64);
        const D: [(i64, i64); 8] = [(0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)];
        D.map(|(di, dj)| {
            let (a, b) = (i + di, j + dj);
            a >= 0 && b >= 0 && (a as usize) < self.w && (b as usize) < self.h && m[b as usize * self.w + a as usize]
        })
    }
}

/// Number of 0 → 1 transitions around the ring: 1 at a branch end, 2 on a line, ≥ 3 at a
/// junction.
fn crossings(r: &[bool; 8]) -> usize {
    (0..8).filter(|&k| !r[k] && r[(k + 1) % 8]).count()
}

/// Fills the holes of `m` (empty cells not 4-connected to the border).
fn fill_holes(g: &Raster, m: &mut [bool]) {
    let mut outside = vec![false; m.len()];
    let mut q = VecDeque::new();
    for k in 0..m.len() {
        let (i, j) = (k % g.w, k / g.w);
        if (i == 0 || j == 0 || i + 1 == g.w || j + 1 == g.h) && !m[k] {
            outside[k] = true;
            q.push_back(k);
        }
    }
    while let Some(k) = q.pop_front() {
        for n in g.neighbours(k).take(4) {
            if !m[n] && !outside[n] {
                outside[n] = true;
                q.push_back(n);
            }
        }
    }
    for k in 0..m.len() {
        if !outside[k] {
            m[k] = true;
        }
    }
}

/// Drops 8-connected pieces of fewer than `min_cells` cells.
fn drop_small(g: &Raster, m: &mut [bool], min_cells: usize) {
    let mut seen = vec![false; m.len()];
    for start in 0..m.len() {
        if !m[start] || seen[start] {
            continue;
        }
        let mut piece = vec![start];
        seen[start] = true;
        let mut at = 0;
        while at < piece.len() {
            let k = piece[at];
            at += 1;
            for n in g.neighbours(k) {
                if m[n] && !seen[n] {
                    seen[n] = true;
                    piece.push(n);
                }
            }
        }
        if piece.len() < min_cells {
            for k in piece {
                m[k] = false;
            }
        }
    }
}

/// Zhang–Suen thinning.
fn thin(g: &Raster, m: &[bool]) -> Vec<bool> {
    let mut s = m.to_vec();
    loop {
        let mut changed = false;
        for pass in 0..2 {
            let del: Vec<usize> = (0..s.len())
                .filter(|&k| {
                    if !s[k] {
                        return false;
                    }
                    let r = g.ring(&s, k);
                    let b = r.iter().filter(|&&v| v).count();
                    if !(2..=6).contains(&b) || crossings(&r) != 1 {
                        return false;
                    }
                    // r: N NE E SE S SW W NW = P2 P3 P4 P5 P6 P7 P8 P9.
                    let (p2, p4, p6, p8) = (r[0], r[2], r[4], r[6]);
                    if pass == 0 {
                        !(p2 && p4 && p6) && !(p4 && p6 && p8)
                    } else {
                        !(p2 && p4 && p8) && !(p2 && p6 && p8)
                    }
                })
                .collect();
            changed |= !del.is_empty();
            for k in del {
                s[k] = false;
            }
        }
        if !changed {
            return s;
        }
    }
}

/// Chamfer (3-4) distance to the nearest empty cell, in metres.
fn distance(g: &Raster, m: &[bool]) -> Vec<f64> {
    let big = u32::MAX / 4;
    let mut d: Vec<u32> = m.iter().map(|&v| if v { big } else { 0 }).collect();
    let (w, h) = (g.w as i64, g.h as i64);
    let at = |i: i64, j: i64| (j * w + i) as usize;
    let fwd = [(-1i64, 0i64, 3u32), (-1, -1, 4), (0, -1, 3), (1, -1, 4)];
    for j in 0..h {
        for i in 0..w {
            for &(di, dj, c) in &fwd {
                let (a, b) = (i + di, j + dj);
                let v = if a < 0 || b < 0 || a >= w { 0 } else { d[at(a, b)] };
                d[at(i, j)] = d[at(i, j)].min(v + c);
            }
        }
    }
    for j in (0..h).rev() {
        for i in (0..w).rev() {
            for &(di, dj, c) in &fwd {
                let (a, b) = (i - di, j - dj);
                let v = if a < 0 || a >= w || b >= h { 0 } else { d[at(a, b)] };
                d[at(i, j)] = d[at(i, j)].min(v + c);
            }
        }
    }
    d.iter().map(|&v| f64::from(v) / 3.0 * g.c).collect()
}

fn step_len(g: &Raster, a: usize, b: usize) -> f64 {
    let diag = (a % g.w != b % g.w) && (a / g.w != b / g.w);
    if diag {
        g.c * std::f64::consts::SQRT_2
    } else {
        g.c
    }
}

/// Skeleton neighbours of `k`.
fn count(g: &Raster, s: &[bool], k: usize) -> usize {
    g.neighbours(k).filter(|&n| s[n]).count()
}

/// Removes the skeleton's redundant pixels (staircase corners: at least two neighbours,
/// all 8-connected to each other without it), in raster order until none is left, so that a
/// line pixel has exactly two neighbours, an end one, a junction three or more.
fn minimal(g: &Raster, s: &mut [bool]) {
    loop {
        let mut changed = false;
        for k in 0..s.len() {
            if !s[k] {
                continue;
            }
            let nb: Vec<usize> = g.neighbours(k).filter(|&n| s[n]).collect();
            if nb.len() < 2 {
                continue;
            }
            let xy = |n: usize| ((n % g.w) as i64, (n / g.w) as i64);
            // Union-find over at most 8 neighbours.
            let mut uf = tjy_cloud::cluster::UnionFind::new(nb.len());
            for a in 0..nb.len() {
                for b in a + 1..nb.len() {
                    let (pa, pb) = (xy(nb[a]), xy(nb[b]));
                    if (pa.0 - pb.0).abs() <= 1 && (pa.1 - pb.1).abs() <= 1 {
                        uf.union(a as u32, b as u32);
                    }
                }
            }
            let r0 = uf.find(0);
            if (1..nb.len()).all(|a| uf.find(a as u32) == r0) {
                s[k] = false;
                changed = true;
            }
        }
        if !changed {
            return;
        }
    }
}

/// Removes branches ending free and shorter than `min_m`, and isolated chains shorter than
/// `keep_m`, until none is left.
fn prune(g: &Raster, s: &mut [bool], min_m: f64, keep_m: f64) {
    for _ in 0..50 {
        let ends: Vec<usize> = (0..s.len()).filter(|&k| s[k] && count(g, s, k) <= 1).collect();
        let mut changed = false;
        for e in ends {
            if !s[e] {
                continue;
            }
            let mut path = vec![e];
            let mut len = 0.0;
            let mut junction = false;
            let mut cur = e;
            loop {
                let prev = if path.len() >= 2 { path[path.len() - 2] } else { usize::MAX };
                let Some(n) = g.neighbours(cur).find(|&n| s[n] && n != prev && n != cur && !path.contains(&n)) else {
                    break;
                };
                if count(g, s, n) >= 3 {
                    junction = true;
                    break;
                }
                len += step_len(g, cur, n);
                path.push(n);
                cur = n;
                if len > min_m.max(keep_m) {
                    break;
                }
            }
            let drop = if junction { len < min_m } else { len < keep_m };
            if drop {
                for k in path {
                    s[k] = false;
                }
                changed = true;
            }
        }
        if !changed {
            return;
        }
        minimal(g, s);
    }
}

// ---------------------------------------------------------------------------------------
// The reference curve

/// A dense polyline (every `STEP` metres) with arc length, for (s, d) ↔ (x, y).
#[derive(Clone)]
struct Reference {
    p: Vec<[f64; 2]>,
    s: Vec<f64>,
    /// The dense index of each chain pixel (the projection's starting guess).
    hint: Vec<usize>,
}

const STEP: f64 = 0.05;

impl Reference {
    /// Smoothing-spline fit of the chain pixel centres `pts` against their path length,
    /// extended linearly by `ext` metres at both ends.
    fn new(pts: &[[f64; 2]], knot: f64, smoothing: f64, ext: f64) -> Option<Reference> {
        if pts.len() < 2 {
            return None;
        }
        let mut t = vec![0.0];
        for w in pts.windows(2) {
            t.push(t[t.len() - 1] + ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt());
        }
        let total = t[t.len() - 1];
        let dx: Vec<_> = pts.iter().zip(&t).map(|(p, &t)| (t, p[0], 1.0)).collect();
        let dy: Vec<_> = pts.iter().zip(&t).map(|(p, &t)| (t, p[1], 1.0)).collect();
        let sx = Spline::fit(&dx, 0.0, total, knot, smoothing)?;
        let sy = Spline::fit(&dy, 0.0, total, knot, smoothing)?;
        let n = ((total + 2.0 * ext) / STEP).ceil() as usize + 1;
        let dense_t: Vec<f64> = (0..n).map(|k| -ext + k as f64 * (total + 2.0 * ext) / (n - 1) as f64).collect();
        let p: Vec<[f64; 2]> = dense_t.iter().map(|&t| [sx.eval(t), sy.eval(t)]).collect();
        let mut s = vec![0.0];
        for w in p.windows(2) {
            s.push(s[s.len() - 1] + ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt());
        }
        if !(s[s.len() - 1] > 0.0) || p.iter().any(|q| !q[0].is_finite() || !q[1].is_finite()) {
            return None;
        }
        let dt = (total + 2.0 * ext) / (n - 1) as f64;
        let hint = t.iter().map(|&t| (((t + ext) / dt).round() as usize).min(n - 1)).collect();
        Some(Reference { p, s, hint })
    }

    /// The straight line from `a` along the unit vector `t`, `len` metres long (no chain
    /// pixels, so no hints).
    fn straight(a: [f64; 2], t: [f64; 2], len: f64) -> Reference {
        let n = (len / STEP).ceil().max(1.0) as usize + 1;
        let s: Vec<f64> = (0..n).map(|k| len * k as f64 / (n - 1) as f64).collect();
        let p = s.iter().map(|&u| [a[0] + t[0] * u, a[1] + t[1] * u]).collect();
        Reference { p, s, hint: Vec::new() }
    }

    fn len(&self) -> f64 {
        self.s[self.s.len() - 1]
    }

    /// The dense vertex nearest arc length `s`.
    fn index_at(&self, s: f64) -> usize {
        self.s.partition_point(|&v| v < s).min(self.s.len() - 1)
    }

    fn dist2(&self, k: usize, q: [f64; 2]) -> f64 {
        (self.p[k][0] - q[0]).powi(2) + (self.p[k][1] - q[1]).powi(2)
    }

    /// (s, d) of `q`, walking downhill from the vertex `hint`.
    fn project(&self, q: [f64; 2], hint: usize) -> (f64, f64) {
        let last = self.p.len() - 1;
        let mut k = hint.min(last);
        let mut best = self.dist2(k, q);
        for dir in [1i64, -1] {
            loop {
                let n = k as i64 + dir;
                if n < 0 || n as usize > last {
                    break;
                }
                let dn = self.dist2(n as usize, q);
                if dn < best {
                    best = dn;
                    k = n as usize;
                } else {
                    break;
                }
            }
        }
        // The nearest of the two segments beside vertex k.
        let mut out = (self.s[k], 0.0, f64::INFINITY);
        for a in [k.saturating_sub(1), k] {
            if a >= last {
                continue;
            }
            let (p0, p1) = (self.p[a], self.p[a + 1]);
            let (tx, ty) = (p1[0] - p0[0], p1[1] - p0[1]);
            let l2 = tx * tx + ty * ty;
            if l2 <= 0.0 {
                continue;
            }
            let (vx, vy) = (q[0] - p0[0], q[1] - p0[1]);
            let u = ((vx * tx + vy * ty) / l2).clamp(0.0, 1.0);
            let (ex, ey) = (q[0] - p0[0] - u * tx, q[1] - p0[1] - u * ty);
            let e2 = ex * ex + ey * ey;
            if e2 < out.2 {
                let l = l2.sqrt();
                out = (self.s[a] + u * l, (tx * vy - ty * vx) / l, e2);
            }
        }
        (out.0, out.1)
    }

    /// The point at arc length `s` and offset `d` (left positive).
    fn point(&self, s: f64, d: f64) -> [f64; 2] {
        let last = self.p.len() - 1;
        let a = match self.s.binary_search_by(|v| v.total_cmp(&s)) {
            Ok(i) => i.min(last - 1),
            Err(i) => i.saturating_sub(1).min(last - 1),
        };
        let (p0, p1) = (self.p[a], self.p[a + 1]);
        let l = (self.s[a + 1] - self.s[a]).max(1e-12);
        let (tx, ty) = ((p1[0] - p0[0]) / l, (p1[1] - p0[1]) / l);
        let u = s - self.s[a];
        [p0[0] + tx * u - ty * d, p0[1] + ty * u + tx * d]
    }
}

// ---------------------------------------------------------------------------------------
// The pipeline

/// Points binned on a fine grid: (x, y, z, weight) per occupied cell, in key order.
fn aggregate<'a>(points: impl Iterator<Item = &'a [f64; 3]>, cell: f64) -> Vec<[f64; 4]> {
    let mut m: BTreeMap<(i64, i64), [f64; 4]> = BTreeMap::new();
    for p in points.filter(|p| p.iter().all(|v| v.is_finite()) && p[0].abs() < 1e8 && p[1].abs() < 1e8) {
        let e = m.entry(((p[0] / cell).floor() as i64, (p[1] / cell).floor() as i64)).or_insert([0.0; 4]);
        e[0] += p[0];
        e[1] += p[1];
        e[2] += p[2];
        e[3] += 1.0;
    }
    m.into_values().map(|v| [v[0] / v[3], v[1] / v[3], v[2] / v[3], v[3]]).collect()
}

/// Weighted median of `(value, weight)`.
fn median(v: &mut [(f64, f64)]) -> f64 {
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    let half = v.iter().map(|x| x.1).sum::<f64>() * 0.5;
    let mut acc = 0.0;
    for x in v.iter() {
        acc += x.1;
        if acc >= half {
            return x.0;
        }
    }
    v.last().map_or(0.0, |x| x.0)
}

/// A fitted marking line (one spline, or two for a double line).
struct Line {
    parts: Vec<Spline>,
    offset: f64,
    s_lo: f64,
    s_hi: f64,
    coverage: f64,
    kind: &'static str,
}

impl Line {
    fn eval(&self, s: f64) -> f64 {
        self.parts.iter().map(|p| p.eval(s)).sum::<f64>() / self.parts.len() as f64
    }
}

/// The edge line of a segment's `side` (-1: low offsets, +1: high) where no ray saw one:
/// the layout has equal lane widths, so the outermost lane is as wide as the one beside it
/// and its carriageway edge lies one neighbour-lane width beyond the outermost interior
/// line, with the edge line `edge_line_inset_m` inside that. Taken when the footprint
/// edge (`foot`, the mean offset of a sparsely scanned far side, which the 0.5 m raster
/// places to within a few decimetres) agrees to within `OUTER_LANE_TOL_M`. `lines` are
/// sorted by offset, edge lines marked. The line's coverage is 0: no point of it was seen.
fn inferred_edge(lines: &[Line], foot: f64, side: f64, cfg: &LaneConfig) -> Option<Line> {
    const OUTER_LANE_TOL_M: f64 = 0.75;
    let inner: Vec<&Line> = lines.iter().filter(|l| l.kind != "edge").collect();
    if inner.len() < 2 {
        return None;
    }
    let (outer, next) =
        if side < 0.0 { (inner[0], inner[1]) } else { (inner[inner.len() - 1], inner[inner.len() - 2]) };
    let w = (outer.offset - next.offset).abs();
    let to_foot = (foot - outer.offset) * side;
    let lane = (cfg.min_lane_m..=cfg.max_lane_m).contains(&w);
    if !lane || (to_foot - w).abs() > OUTER_LANE_TOL_M || outer.parts.len() != 1 {
        return None;
    }
    let shift = side * (w - cfg.edge_line_inset_m);
    Some(Line {
        parts: vec![outer.parts[0].shifted(shift)],
        offset: outer.offset + shift,
        s_lo: outer.s_lo,
        s_hi: outer.s_hi,
        coverage: 0.0,
        kind: "edge",
    })
}

/// The 4-lane layout's double centre line where the scan rays hit only one half of it:
/// a solid interior line with a dashed divider on each side, each a lane width away
/// (`min_lane_m`–`max_lane_m`), lying `sep / 2` (± `sep / 4`) off the dividers' midpoint,
/// becomes a double line with its other half `sep` further from that midpoint. Lines
/// are sorted by offset. A 2-lane road (no dividers) keeps its single centre line.
fn complete_double(lines: &mut [Line], cfg: &LaneConfig) {
    let sep = cfg.double_line_sep_m;
    if sep <= 0.0 || lines.iter().any(|l| l.kind == "double") {
        return;
    }
    let lane = |a: f64, b: f64| (cfg.min_lane_m..=cfg.max_lane_m).contains(&(b - a).abs());
    let mut best: Option<(usize, f64)> = None;
    for (i, l) in lines.iter().enumerate() {
        if l.kind != "solid" {
            continue;
        }
        let below = lines[..i].iter().rev().find(|o| o.kind == "dashed" && lane(o.offset, l.offset));
        let above = lines[i + 1..].iter().find(|o| o.kind == "dashed" && lane(o.offset, l.offset));
        let (Some(lo), Some(hi)) = (below, above) else {
            continue;
        };
        let delta = l.offset - 0.5 * (lo.offset + hi.offset);
        if (delta.abs() - 0.5 * sep).abs() <= 0.25 * sep && best.is_none_or(|(_, d)| delta.abs() < d.abs()) {
            best = Some((i, delta));
        }
    }
    if let Some((i, delta)) = best {
        let l = &mut lines[i];
        let shift = -sep * delta.signum();
        let other = l.parts[0].shifted(shift);
        l.parts.push(other);
        l.offset += 0.5 * shift;
        l.kind = "double";
    }
}

/// Points spread up to this much wider than the paint (m) still pin its middle (the
/// scanner's range noise widens every track); wider, they are not one line's.
const NOISE_EXCESS_M: f64 = 0.03;

/// The shifts `[lo, hi]` (m) of the painted line along `part` that keep every one of its
/// marking points `(s, d, w)` on the paint (`hw` each side of the line): a line hit by
/// one ray track is pinned only to within its width, one hit by two tracks much closer.
/// Robust extremes (2nd and 98th percentiles of the points within `hw` + 4 cm of the
/// line); where they spread wider than the paint by up to `NOISE_EXCESS_M`, a 1 cm
/// interval about their midpoint, wider still their midpoint alone (no bound). `None`
/// below 20 points.
fn shift_interval(part: &Spline, marks: &[(f64, f64, f64)], span: (f64, f64), hw: f64) -> Option<(f64, f64)> {
    let tol = hw + 0.04;
    let mut r: Vec<f64> = marks
        .iter()
        .filter(|m| m.0 >= span.0 - 0.5 && m.0 <= span.1 + 0.5)
        .map(|m| m.1 - part.eval(m.0))
        .filter(|r| r.abs() <= tol)
        .collect();
    if r.len() < 20 {
        return None;
    }
    r.sort_by(f64::total_cmp);
    let at = |q: f64| r[((r.len() - 1) as f64 * q).round() as usize];
    let (lo, hi) = (at(0.02), at(0.98));
    let (mid, excess) = (0.5 * (lo + hi), hi - lo - 2.0 * hw);
    Some(if excess <= 0.0 {
        (hi - hw, lo + hw)
    } else if excess <= NOISE_EXCESS_M {
        (mid - 0.005, mid + 0.005)
    } else {
        (mid, mid)
    })
}

/// Intersection of two intervals (`None` when empty).
fn meet(a: (f64, f64), b: (f64, f64)) -> Option<(f64, f64)> {
    let m = (a.0.max(b.0), a.1.min(b.1));
    (m.0 <= m.1 + 1e-12).then_some(m)
}

/// The middle of an interval, 0 where it is unbounded.
fn middle(i: (f64, f64)) -> f64 {
    if i.0.is_finite() && i.1.is_finite() {
        0.5 * (i.0 + i.1)
    } else {
        0.0
    }
}

/// A convex polygon clipped to the half-plane `n · x ≤ c` (Sutherland–Hodgman).
fn clip(poly: &[[f64; 2]], n: [f64; 2], c: f64) -> Vec<[f64; 2]> {
    let f = |p: [f64; 2]| n[0] * p[0] + n[1] * p[1] - c;
    let mut out = Vec::with_capacity(poly.len() + 1);
    for (i, &p) in poly.iter().enumerate() {
        let q = poly[(i + 1) % poly.len()];
        let (fp, fq) = (f(p), f(q));
        if fp <= 0.0 {
            out.push(p);
        }
        if (fp < 0.0 && fq > 0.0) || (fp > 0.0 && fq < 0.0) {
            let t = fp / (fp - fq);
            out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
        }
    }
    out
}

/// The centroid of a convex polygon (its vertices' mean where it has no area).
fn centroid(poly: &[[f64; 2]]) -> [f64; 2] {
    let (mut a, mut cx, mut cy) = (0.0, 0.0, 0.0);
    let o = poly[0];
    for w in poly.windows(2).skip(1).chain(std::iter::once(&[poly[poly.len() - 1], poly[0]][..])) {
        let (p, q) = ([w[0][0] - o[0], w[0][1] - o[1]], [w[1][0] - o[0], w[1][1] - o[1]]);
        let cr = p[0] * q[1] - q[0] * p[1];
        a += cr;
        cx += (p[0] + q[0]) * cr;
        cy += (p[1] + q[1]) * cr;
    }
    if a.abs() < 1e-12 {
        let n = poly.len() as f64;
        return [poly.iter().map(|p| p[0]).sum::<f64>() / n, poly.iter().map(|p| p[1]).sum::<f64>() / n];
    }
    [o[0] + cx / (3.0 * a), o[1] + cy / (3.0 * a)]
}

/// The segment's lines placed jointly as the bidirectional layout (the 2-lane and 4-lane
/// templates): from the centre line `C` (the double line, else the one solid line between
/// two edge lines) the `k`-th line out on either side lies `k·L` away, `L` the lane width,
/// and an edge line `edge_line_inset_m` less (the same rule [`inferred_edge`] places an
/// unseen edge line by). A line hit by a single ray track is known only to within its
/// painted width ([`shift_interval`]): every profile's ray hits the same place of a line
/// the vehicle drives along, so its points' median is off by up to half a line width for
/// its whole length. Each line's points bound `C ± (k·L − inset)` to an interval; their
/// intersection is a convex polygon in `(C, L)`, and its centroid places every line of the
/// segment, the unseen ones (inferred edge lines, the completed half of a double line)
/// included, and the edge lines run along the centre line's span. Where the bounds do
/// not meet (a layout with unequal lanes) or there is no centre line, each line keeps the
/// middle of its own bounds.
fn fit_layout(lines: &mut [Line], marks: &[(f64, f64, f64)], cfg: &LaneConfig) {
    const INF: (f64, f64) = (f64::NEG_INFINITY, f64::INFINITY);
    let hw = 0.5 * cfg.line_width_m;
    // Each line's bounds on its shift; `None` where its points say nothing (none seen, or
    // spread wider than the paint), with the shift it takes alone.
    let own: Vec<(Option<(f64, f64)>, f64, bool)> = lines
        .iter()
        .map(|l| {
            let iv: Vec<(f64, f64)> =
                l.parts.iter().filter_map(|p| shift_interval(p, marks, (l.s_lo, l.s_hi), hw)).collect();
            if iv.is_empty() {
                return (None, 0.0, false);
            }
            match iv.iter().try_fold(INF, |a, &i| meet(a, i)) {
                Some(m) if m.1 > m.0 => (Some(m), middle(m), true),
                Some(m) => (None, middle(m), true),
                None => (None, iv.iter().map(|&i| middle(i)).sum::<f64>() / iv.len() as f64, true),
            }
        })
        .collect();
    let mut shift: Vec<f64> = own.iter().map(|o| o.1).collect();
    let n = lines.len();
    let centre = {
        let doubles: Vec<usize> = (0..n).filter(|&i| lines[i].kind == "double").collect();
        match doubles.as_slice() {
            [c] => Some(*c),
            [] if n == 3 && lines[0].kind == "edge" && lines[1].kind == "solid" && lines[2].kind == "edge" => Some(1),
            _ => None,
        }
    };
    if let Some(c) = centre {
        // Line i at C + side·(k·L − inset·[edge]); bounds lo ≤ that − p_i ≤ hi.
        let place = |i: usize| -> (f64, f64) {
            let side = if i < c { -1.0 } else { 1.0 };
            let k = i.abs_diff(c) as f64;
            let inset = if lines[i].kind == "edge" { cfg.edge_line_inset_m } else { 0.0 };
            (side * k, -side * inset)
        };
        let pc = lines[c].offset;
        let mut poly = vec![
            [pc - 1.0, cfg.min_lane_m],
            [pc + 1.0, cfg.min_lane_m],
            [pc + 1.0, cfg.max_lane_m],
            [pc - 1.0, cfg.max_lane_m],
        ];
        for (i, (b, _, _)) in own.iter().enumerate() {
            let Some((lo, hi)) = *b else { continue };
            let (a, e) = place(i);
            let p = lines[i].offset;
            // C + a·L + e ≤ p + hi  and  −(C + a·L + e) ≤ −(p + lo).
            poly = clip(&poly, [1.0, a], p + hi - e);
            poly = clip(&poly, [-1.0, -a], -(p + lo - e));
            if poly.is_empty() {
                break;
            }
        }
        let seen = own.iter().filter(|o| o.0.is_some()).count();
        if !poly.is_empty() && seen >= 2 {
            let [cc, lw] = centroid(&poly);
            for (i, s) in shift.iter_mut().enumerate() {
                let (a, e) = place(i);
                // A line its points place only roughly (spread wider than the paint)
                // moves to the layout where that pins it to within half a line width;
                // an unseen line always (the layout placed it in the first place).
                let (lo, hi) = poly.iter().fold((f64::MAX, f64::MIN), |(lo, hi), v| {
                    let x = v[0] + a * v[1];
                    (lo.min(x), hi.max(x))
                });
                if own[i].0.is_some() || !own[i].2 || hi - lo <= hw {
                    *s = cc + a * lw + e - lines[i].offset;
                }
            }
        }
    }
    for (l, d) in lines.iter_mut().zip(shift) {
        if d != 0.0 {
            l.parts = l.parts.iter().map(|p| p.shifted(d)).collect();
            l.offset += d;
        }
    }
    // An edge line is painted along the whole carriageway: where the rays reached it only
    // on part of the segment (a far edge seen at the end of the drive), it runs as far as
    // the centre line does.
    if let Some(c) = centre {
        let (lo, hi) = (lines[c].s_lo, lines[c].s_hi);
        for l in lines.iter_mut().filter(|l| l.kind == "edge") {
            l.s_lo = l.s_lo.min(lo);
            l.s_hi = l.s_hi.max(hi);
        }
    }
}

/// A lane boundary: a line shifted by `shift`, or a footprint edge.
enum Boundary<'a> {
    Line { line: &'a Line, shift: f64 },
    Edge(&'a Spline),
}

impl Boundary<'_> {
    fn eval(&self, s: f64) -> f64 {
        match self {
            Boundary::Line { line, shift } => line.eval(s) + shift,
            Boundary::Edge(sp) => sp.eval(s),
        }
    }
}

/// A fitted marking line: offset spline, the span of its data, the share of grid cells
/// in that span holding data, its mean offset and its number of cells.
struct Fitted {
    sp: Spline,
    s_lo: f64,
    s_hi: f64,
    coverage: f64,
    offset: f64,
    cells: usize,
}

/// One marking line from the marking points `(s, d, w)` whose aligned offsets lie near
/// `d0`: per-cell medians fitted, then tracked (points near the current fit, extrapolated
/// beyond its data by the spline's penalty, join it) until the fit stops growing.
///
/// `order` is the spline's penalty order ([`Spline::fit_order`]): the guide line is
/// tracked with 2 and with 3 (which runs on round a bend beyond the reference's reach),
/// the lines themselves with 2, whose patchy data a curvature penalty holds straighter.
fn fit_line(
    marks: &[(f64, f64, f64)],
    aligned: &[f64],
    d0: f64,
    range: (f64, f64),
    cfg: &LaneConfig,
    order: usize,
) -> Option<Fitted> {
    let g = cfg.grid_m;
    let bins = |sel: &dyn Fn(usize) -> bool| -> Vec<(f64, f64, f64)> {
        let mut by: BTreeMap<i64, Vec<(f64, f64)>> = BTreeMap::new();
        for (i, m) in marks.iter().enumerate() {
            if sel(i) {
                by.entry((m.0 / g).floor() as i64).or_default().push((m.1, m.2));
            }
        }
        by.into_iter()
            .map(|(b, mut v)| {
                let w: f64 = v.iter().map(|x| x.1).sum();
                ((b as f64 + 0.5) * g, median(&mut v), w.sqrt())
            })
            .collect()
    };
    let mut data = bins(&|i| (aligned[i] - d0).abs() < 0.15);
    if data.len() < 3 {
        return None;
    }
    let mut sp = Spline::fit_order(&data, range.0, range.1, cfg.knot_m, cfg.smoothing, order)?;
    let mut last = 0;
    for round in 0..8 {
        let tol = if round < 4 { 0.15 } else { 0.1 };
        data = bins(&|i| (marks[i].1 - sp.eval(marks[i].0)).abs() < tol);
        if data.len() < 3 {
            return None;
        }
        sp = Spline::fit_order(&data, range.0, range.1, cfg.knot_m, cfg.smoothing, order)?;
        if round >= 4 && data.len() == last {
            break;
        }
        last = data.len();
    }
    let s_lo = data[0].0;
    let s_hi = data[data.len() - 1].0;
    let coverage = data.len() as f64 / (((s_hi - s_lo) / g).round() + 1.0);
    let offset = data.iter().map(|b| sp.eval(b.0)).sum::<f64>() / data.len() as f64;
    Some(Fitted { sp, s_lo, s_hi, coverage, offset, cells: data.len() })
}

/// The marking lines of a segment from its marking points `(s, d, w)`, sorted by offset:
/// the offsets are aligned to the strongest line, the peaks of their histogram fitted
/// ([`fit_line`]), lines shorter than `min_line_m` dropped, and of two fits of one line
/// (closer than 10 cm) the one with more cells kept.
fn detect_lines(marks: &[(f64, f64, f64)], range: (f64, f64), cfg: &LaneConfig, order: usize) -> Vec<Fitted> {
    if marks.len() < 10 {
        return Vec::new();
    }
    const BIN: f64 = 0.05;
    let hist = |vals: &[f64]| -> (f64, Vec<f64>) {
        let a = vals.iter().copied().fold(f64::MAX, f64::min);
        let b = vals.iter().copied().fold(f64::MIN, f64::max);
        let n = (((b - a) / BIN).ceil() as usize + 1).min(100_000);
        let mut h = vec![0.0; n];
        for (v, m) in vals.iter().zip(marks) {
            h[(((v - a) / BIN).floor() as usize).min(n - 1)] += m.2;
        }
        let h = (0..n).map(|k| 0.25 * h[k.saturating_sub(1)] + 0.5 * h[k] + 0.25 * h[(k + 1).min(n - 1)]).collect();
        (a, h)
    };
    let argmax = |h: &[f64]| (0..h.len()).max_by(|&a, &b| h[a].total_cmp(&h[b]).then(b.cmp(&a))).unwrap_or(0);
    let raw: Vec<f64> = marks.iter().map(|m| m.1).collect();
    let (a0, h0) = hist(&raw);
    let d_strong = a0 + (argmax(&h0) as f64 + 0.5) * BIN;
    let aligned: Vec<f64> = match fit_line(marks, &raw, d_strong, range, cfg, order) {
        Some(f) => marks.iter().map(|m| m.1 - (f.sp.eval(m.0) - d_strong)).collect(),
        None => raw,
    };
    let (a1, h1) = hist(&aligned);
    let top = h1.iter().copied().fold(0.0, f64::max);
    let mut by_height: Vec<usize> = (0..h1.len()).filter(|&k| h1[k] > 0.0 && h1[k] >= 0.03 * top).collect();
    by_height.sort_by(|&a, &b| h1[b].total_cmp(&h1[a]).then(a.cmp(&b)));
    let mut peaks: Vec<usize> = Vec::new();
    for k in by_height {
        // Local maxima only, 20 cm apart (a double line's two lines are 30 cm apart).
        let local = (k == 0 || h1[k - 1] <= h1[k]) && (k + 1 == h1.len() || h1[k + 1] <= h1[k]);
        if local && peaks.iter().all(|&p| p.abs_diff(k) > 4) {
            peaks.push(k);
        }
    }
    let mut found: Vec<Fitted> = Vec::new();
    for p in peaks {
        let d0 = a1 + (p as f64 + 0.5) * BIN;
        let Some(f) = fit_line(marks, &aligned, d0, range, cfg, order) else {
            continue;
        };
        if f.s_hi - f.s_lo < cfg.min_line_m || f.cells < 6 {
            continue;
        }
        let same = |o: &Fitted| {
            let (lo, hi) = (f.s_lo.max(o.s_lo), f.s_hi.min(o.s_hi));
            let mid = if hi > lo { 0.5 * (lo + hi) } else { 0.5 * (f.s_lo + f.s_hi) };
            (f.sp.eval(mid) - o.sp.eval(mid)).abs() < 0.1
        };
        match found.iter().position(same) {
            Some(i) if found[i].cells >= f.cells => {}
            Some(i) => found[i] = f,
            None => found.push(f),
        }
    }
    found.sort_by(|a, b| a.offset.total_cmp(&b.offset));
    found
}

/// The road points' heights around a segment, for telling paint from kerbs: median z
/// per `cell` × `cell` square of (s, d).
struct RoadHeight {
    cell: f64,
    z: BTreeMap<(i64, i64), Vec<f64>>,
}

impl RoadHeight {
    fn new(road_sd: &[(f64, f64, f64, f64)], cell: f64) -> Self {
        let mut z: BTreeMap<(i64, i64), Vec<f64>> = BTreeMap::new();
        for &(s, d, h, _) in road_sd {
            z.entry(((s / cell).floor() as i64, (d / cell).floor() as i64)).or_default().push(h);
        }
        Self { cell, z }
    }

    /// The median road height in the 3 × 3 cells around `(s, d)`; `None` with no road there.
    fn at(&self, s: f64, d: f64) -> Option<f64> {
        let (i, j) = ((s / self.cell).floor() as i64, (d / self.cell).floor() as i64);
        let mut v: Vec<f64> = Vec::new();
        for di in -1..=1 {
            for dj in -1..=1 {
                if let Some(c) = self.z.get(&(i + di, j + dj)) {
                    v.extend_from_slice(c);
                }
            }
        }
        if v.is_empty() {
            return None;
        }
        let mid = v.len() / 2;
        Some(*v.select_nth_unstable_by(mid, f64::total_cmp).1)
    }

    /// Whether the marks of line `f` (within 10 cm of it, along its data) stand, by
    /// their median, more than `max` above the road beside them. Lines with under five
    /// such marks are kept (too few to tell).
    fn raised(&self, f: &Fitted, marks: &[(f64, f64, f64, f64)], max: f64) -> bool {
        let mut lift: Vec<f64> = marks
            .iter()
            .filter(|m| m.0 >= f.s_lo && m.0 <= f.s_hi && (m.1 - f.sp.eval(m.0)).abs() < 0.1)
            .filter_map(|m| Some(m.2 - self.at(m.0, m.1)?))
            .collect();
        if lift.len() < 5 {
            return false;
        }
        let mid = lift.len() / 2;
        *lift.select_nth_unstable_by(mid, f64::total_cmp).1 > max
    }
}

/// How far (m) a continuation runs past the end of the sparse segment's skeleton: a
/// patchy footprint's skeleton stops short of its road's scanned end.
const CONTINUATION_PAD_M: f64 = 10.0;

/// The straight continuation of the reference `donor` past one end of its data (arc
/// lengths `data`) along the skeleton chain (pixel centres) of another segment, from the
/// chain's start to `pad` metres past its end, oriented as `donor` (so offsets keep their
/// side), and the chain's mean distance from it; `None` where no end fits. The direction
/// is the chord over 20 m of the data stopping 5 m short of its end (where an edge line
/// that guided the reference turns round the junction's corner). An end fits when the
/// whole chain lies beyond it (within 60 m), runs within 15° of that direction, and lies
/// on average within `max_lat` of the continuation (the donor road's half-width: the
/// chain of a sparsely scanned footprint wanders across its road).
fn continuation(
    donor: &Reference,
    data: (f64, f64),
    chain: &[[f64; 2]],
    pad: f64,
    max_lat: f64,
) -> Option<(Reference, f64)> {
    const CHORD_M: f64 = 20.0;
    const END_M: f64 = 5.0;
    const MAX_REACH_M: f64 = 60.0;
    const MAX_ANGLE_DEG: f64 = 15.0;
    let (first, last) = (*chain.first()?, *chain.last()?);
    let (cx, cy) = (last[0] - first[0], last[1] - first[1]);
    let chain_len = cx.hypot(cy);
    if data.1 - data.0 < CHORD_M || chain_len <= 0.0 {
        return None;
    }
    let mut best: Option<(Reference, f64)> = None;
    for at_end in [false, true] {
        let (near, far) = if at_end {
            ((data.1 - END_M).max(data.0), (data.1 - END_M - CHORD_M).max(data.0))
        } else {
            ((data.0 + END_M).min(data.1), (data.0 + END_M + CHORD_M).min(data.1))
        };
        let (q, back) = (donor.point(near, 0.0), donor.point(far, 0.0));
        let (tx, ty) = (q[0] - back[0], q[1] - back[1]);
        let tn = tx.hypot(ty);
        if tn <= 0.0 {
            continue;
        }
        let t = [tx / tn, ty / tn];
        let reach = if at_end { data.1 - near } else { near - data.0 };
        let e = [q[0] + t[0] * reach, q[1] + t[1] * reach];
        if (t[0] * cy - t[1] * cx).abs() / chain_len > MAX_ANGLE_DEG.to_radians().sin() {
            continue;
        }
        let (mut a_lo, mut a_hi, mut lat_sum) = (f64::MAX, f64::MIN, 0.0);
        for c in chain {
            let v = [c[0] - e[0], c[1] - e[1]];
            let along = v[0] * t[0] + v[1] * t[1];
            a_lo = a_lo.min(along);
            a_hi = a_hi.max(along);
            lat_sum += (t[0] * v[1] - t[1] * v[0]).abs();
        }
        let lat = lat_sum / chain.len() as f64;
        if a_lo <= 0.0 || a_hi > MAX_REACH_M || lat > max_lat || best.as_ref().is_some_and(|b| b.1 <= lat) {
            continue;
        }
        let at = |a: f64| [e[0] + t[0] * a, e[1] + t[1] * a];
        let (a0, a1) = (a_lo, a_hi + pad);
        let r = if at_end {
            Reference::straight(at(a0), t, a1 - a0)
        } else {
            Reference::straight(at(a1), [-t[0], -t[1]], a1 - a0)
        };
        best = Some((r, lat));
    }
    best
}

/// The lines of a segment that continues another (`donor`'s lines: offset and kind, in
/// the frame the continuation shares with it) where the scan hit them only here and
/// there: the donor's layout, moved by a common shift and turn `d = o + c + b·s` (the
/// continuation's direction is a chord of the donor's end, a fraction of a degree off),
/// fitted to the marking points `(s, d, w)` near its lines; each donor line with hits in
/// `MIN_CELLS` grid cells spanning `min_line_m` runs the segment's `range`. A double
/// line's hits lie on either of its halves.
fn continued_lines(
    donor: &[(f64, &'static str)],
    marks: &[(f64, f64, f64)],
    range: (f64, f64),
    cfg: &LaneConfig,
) -> Vec<Line> {
    const MIN_CELLS: usize = 3;
    const SEARCH_M: f64 = 1.0;
    if donor.is_empty() || marks.is_empty() {
        return Vec::new();
    }
    let sep = 0.5 * cfg.double_line_sep_m;
    let tol = 0.5 * cfg.line_width_m + 0.05;
    // The nearest donor line to `d` at `s` under the shift (c, b), and the residual.
    let nearest = |m: &(f64, f64, f64), c: f64, b: f64| -> (usize, f64) {
        let mut best = (0, f64::INFINITY);
        for (k, (o, kind)) in donor.iter().enumerate() {
            let at = o + c + b * m.0;
            let r = if *kind == "double" {
                let (r1, r2) = (m.1 - (at - sep), m.1 - (at + sep));
                if r1.abs() < r2.abs() {
                    r1
                } else {
                    r2
                }
            } else {
                m.1 - at
            };
            if r.abs() < best.1.abs() {
                best = (k, r);
            }
        }
        best
    };
    // The shift: the one that puts the most hits on the layout (2 cm steps), then least
    // squares on shift and turn over the hits within `tol`, twice.
    let n = (2.0 * SEARCH_M / 0.02).round() as usize;
    let score = |c: f64| marks.iter().filter(|m| nearest(m, c, 0.0).1.abs() <= tol).count();
    let mut c = (0..=n)
        .map(|k| -SEARCH_M + k as f64 * 0.02)
        .map(|c| (score(c), -c.abs(), c))
        .max_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)))
        .map_or(0.0, |t| t.2);
    let mut b = 0.0;
    for _ in 0..2 {
        let (mut ata, mut atb) = (nalgebra::Matrix2::<f64>::zeros(), nalgebra::Vector2::<f64>::zeros());
        for m in marks {
            let (_, r) = nearest(m, c, b);
            if r.abs() <= tol {
                let row = nalgebra::Vector2::new(1.0, m.0);
                ata += row * row.transpose();
                atb += row * (r + c + b * m.0);
            }
        }
        match ata.try_inverse() {
            Some(inv) => {
                let x = inv * atb;
                c = x[0];
                b = x[1];
            }
            None => break,
        }
    }
    let g = cfg.grid_m;
    let mut lines = Vec::new();
    for (k, (o, kind)) in donor.iter().enumerate() {
        let mut cells: Vec<i64> = marks
            .iter()
            .filter(|m| {
                let (j, r) = nearest(m, c, b);
                j == k && r.abs() <= tol
            })
            .map(|m| (m.0 / g).floor() as i64)
            .collect();
        cells.sort_unstable();
        cells.dedup();
        let (Some(lo), Some(hi)) = (cells.first(), cells.last()) else { continue };
        if cells.len() < MIN_CELLS || ((hi - lo) as f64 + 1.0) * g < cfg.min_line_m {
            continue;
        }
        let at = |s: f64| o + c + b * s;
        let line = |d: f64| {
            let mid = 0.5 * (range.0 + range.1);
            let data = [(range.0, at(range.0) + d, 1.0), (mid, at(mid) + d, 1.0), (range.1, at(range.1) + d, 1.0)];
            Spline::fit(&data, range.0, range.1, cfg.knot_m, cfg.smoothing)
        };
        let parts: Option<Vec<Spline>> =
            if *kind == "double" { [-sep, sep].into_iter().map(line).collect() } else { line(0.0).map(|l| vec![l]) };
        let Some(parts) = parts else { continue };
        lines.push(Line {
            parts,
            offset: at(0.5 * (range.0 + range.1)),
            s_lo: range.0,
            s_hi: range.1,
            coverage: cells.len() as f64 * g / (range.1 - range.0).max(g),
            kind,
        });
    }
    lines
}

/// The segment's reference refitted along its guide line (see [`lanes`]) in rounds, with
/// the guide's penalty `order`, and the guide's final span (0 when no round took).
fn track_guide(r0: Reference, marks0: &[[f64; 6]], cfg: &LaneConfig, order: usize) -> (f64, Reference) {
    let mut reference = r0;
    let mut span = 0.0;
    for round in 0..4 {
        let on_ref: Vec<(f64, f64, f64)> = if round == 0 {
            marks0.iter().map(|m| (m[4], m[5], m[3])).collect()
        } else {
            marks0
                .iter()
                .filter_map(|m| {
                    let (s, d) = reference.project([m[0], m[1]], reference.index_at(m[4]));
                    (s > 0.0 && s < reference.len()).then_some((s, d, m[3]))
                })
                .collect()
        };
        let Some(f) = detect_lines(&on_ref, (0.0, reference.len()), cfg, order)
            .into_iter()
            .max_by(|a, b| a.cells.cmp(&b.cells).then(b.offset.total_cmp(&a.offset)))
        else {
            break;
        };
        let f_span = f.s_hi - f.s_lo;
        if f_span < 0.3 * reference.len() || f_span <= span + cfg.grid_m {
            break;
        }
        span = f_span;
        let n = (reference.len() / cfg.grid_m).ceil().max(2.0) as usize;
        let pts: Vec<[f64; 2]> = (0..=n)
            .map(|k| {
                let s = reference.len() * k as f64 / n as f64;
                reference.point(s, f.sp.eval(s) - f.offset)
            })
            .collect();
        match Reference::new(&pts, cfg.knot_m, cfg.smoothing, 0.0) {
            Some(r) => reference = r,
            None => break,
        }
    }
    (span, reference)
}

/// Lane centerlines from road surface and road marking points (non-finite points
/// skipped); `surface` gives them their height where it covers them.
///
/// # Errors
/// [`ReconError::Param`] for a bad parameter, [`ReconError::Input`] for a footprint raster
/// too large. No road points: an empty result.
pub fn lanes(road: &[[f64; 3]], marking: &[[f64; 3]], surface: Option<&HeightGrid>, cfg: &LaneConfig) -> Result<Lanes> {
    cfg.validate()?;
    let road_cells = aggregate(road.iter().chain(marking), 0.1);
    // A zebra crossing's bars run along the road it crosses: left out of the lines.
    let bars = if cfg.exclude_zebras { crate::markings::zebra_bars(marking, &Default::default()) } else { Vec::new() };
    let grown: Vec<crate::markings::Strip> = bars
        .iter()
        .map(|b| crate::markings::Strip { a0: b.a0 - 0.05, a1: b.a1 + 0.05, half_w: b.half_w + 0.05, ..*b })
        .collect();
    let line_marks: Vec<[f64; 3]> =
        marking.iter().filter(|p| !grown.iter().any(|b| b.contains(p[0], p[1]))).copied().collect();
    let mark_cells = aggregate(line_marks.iter(), 0.05);
    let mut out = Lanes::default();
    out.stats.road_points = road.len() + marking.len();
    out.stats.marking_points = marking.len();
    if road_cells.len() < 3 {
        return Ok(out);
    }
    // Footprint raster.
    let c = cfg.footprint_cell_m;
    let pad = (cfg.close_cells + 2) as f64 * c;
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for p in &road_cells {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let x0 = (lo[0] / c).floor() * c - pad;
    let y0 = (lo[1] / c).floor() * c - pad;
    let w = ((hi[0] + pad - x0) / c).ceil() as usize + 1;
    let h = ((hi[1] + pad - y0) / c).ceil() as usize + 1;
    if w.saturating_mul(h) > 50_000_000 {
        return Err(ReconError::input(
            "lanes",
            format!("a {w} x {h} footprint raster is too large; raise lanes.footprint_cell_m"),
        ));
    }
    let g = Raster { x0, y0, c, w, h };
    let mut mask = vec![false; w * h];
    for p in &road_cells {
        if let Some(k) = g.index(p[0], p[1]) {
            mask[k] = true;
        }
    }
    // One-cell gaps (between the scan lines of sparsely scanned road) closed first, so the
    // opening keeps that road.
    let mask = match cfg.open_cells {
        0 => mask,
        r => open_mask(&close_mask(&mask, w, h, 1), w, h, r),
    };
    let mut mask = close_mask(&mask, w, h, cfg.close_cells);
    fill_holes(&g, &mut mask);
    drop_small(&g, &mut mask, (cfg.min_footprint_m2 / (c * c)).ceil() as usize);
    let dist = distance(&g, &mask);
    let mut skel = thin(&g, &mask);
    minimal(&g, &mut skel);
    prune(&g, &mut skel, cfg.min_branch_m, cfg.min_segment_m);
    out.stats.skeleton_pixels = skel.iter().filter(|&&v| v).count();

    // Junction clusters and the chains between them.
    let is_junction: Vec<bool> = (0..skel.len()).map(|k| skel[k] && count(&g, &skel, k) >= 3).collect();
    let mut junction_of = vec![usize::MAX; skel.len()];
    let mut junction_centre: Vec<usize> = Vec::new();
    for start in 0..skel.len() {
        if !is_junction[start] || junction_of[start] != usize::MAX {
            continue;
        }
        let id = junction_centre.len();
        let mut cluster = vec![start];
        junction_of[start] = id;
        let mut at = 0;
        while at < cluster.len() {
            let k = cluster[at];
            at += 1;
            for n in g.neighbours(k) {
                if is_junction[n] && junction_of[n] == usize::MAX {
                    junction_of[n] = id;
                    cluster.push(n);
                }
            }
        }
        let centre =
            cluster.iter().copied().max_by(|&a, &b| dist[a].total_cmp(&dist[b]).then(b.cmp(&a))).unwrap_or(start);
        junction_centre.push(centre);
    }
    out.stats.junctions = junction_centre.len();
    let mut chain_seen = vec![false; skel.len()];
    let mut chains: Vec<Vec<usize>> = Vec::new();
    for start in 0..skel.len() {
        if !skel[start] || is_junction[start] || chain_seen[start] {
            continue;
        }
        // The component, then a walk from one of its ends.
        let mut comp = vec![start];
        chain_seen[start] = true;
        let mut at = 0;
        while at < comp.len() {
            let k = comp[at];
            at += 1;
            for n in g.neighbours(k) {
                if skel[n] && !is_junction[n] && !chain_seen[n] {
                    chain_seen[n] = true;
                    comp.push(n);
                }
            }
        }
        comp.sort_unstable();
        let in_comp = |k: usize| comp.binary_search(&k).is_ok();
        let degree = |k: usize| g.neighbours(k).filter(|&n| in_comp(n)).count();
        let first = comp.iter().copied().find(|&k| degree(k) <= 1).unwrap_or(comp[0]);
        let mut path = vec![first];
        let mut visited = vec![first];
        let mut cur = first;
        while let Some(n) = g.neighbours(cur).find(|&n| in_comp(n) && !visited.contains(&n)) {
            visited.push(n);
            path.push(n);
            cur = n;
        }
        if path.len() >= 2 {
            chains.push(path);
        }
    }
    // Cut each chain back from the junctions it touches.
    let mut segs: Vec<Vec<usize>> = Vec::new();
    for chain in chains {
        let mut a = 0usize;
        let mut b = chain.len();
        for end in [0usize, 1] {
            let pix = if end == 0 { chain[0] } else { chain[chain.len() - 1] };
            let Some(j) = g.neighbours(pix).find(|&n| is_junction[n]).map(|n| junction_of[n]) else { continue };
            let jc = junction_centre[j];
            let cut = dist[jc] + cfg.junction_margin_m;
            let cp = g.centre(jc);
            let far = |k: usize| {
                let p = g.centre(k);
                ((p[0] - cp[0]).powi(2) + (p[1] - cp[1]).powi(2)).sqrt() >= cut
            };
            if end == 0 {
                while a < b && !far(chain[a]) {
                    a += 1;
                }
            } else {
                while b > a && !far(chain[b - 1]) {
                    b -= 1;
                }
            }
        }
        if b > a + 1 {
            let part = chain[a..b].to_vec();
            let len: f64 = part.windows(2).map(|w| step_len(&g, w[0], w[1])).sum();
            if len >= cfg.min_segment_m {
                segs.push(part);
            }
        }
    }
    // Voronoi partition of the footprint: each cell takes the label of its nearest
    // skeleton pixel (segment, chain index), or none (junctions and cut-back parts).
    const NONE: u32 = u32::MAX;
    let mut label = vec![(NONE, 0u32); skel.len()];
    let mut reached = vec![false; skel.len()];
    let mut q = VecDeque::new();
    for (si, seg) in segs.iter().enumerate() {
        for (pi, &k) in seg.iter().enumerate() {
            label[k] = (si as u32, pi as u32);
            reached[k] = true;
        }
    }
    for k in 0..skel.len() {
        if skel[k] && !reached[k] {
            reached[k] = true;
        }
    }
    for k in 0..skel.len() {
        if reached[k] {
            q.push_back(k);
        }
    }
    while let Some(k) = q.pop_front() {
        for n in g.neighbours(k) {
            if mask[n] && !reached[n] {
                reached[n] = true;
                label[n] = label[k];
                q.push_back(n);
            }
        }
    }

    // Per segment: the reference its lines are measured along.
    struct SegRef {
        road0: Vec<[f64; 6]>,
        marks0: Vec<[f64; 6]>,
        /// The span of the guide line the reference was refitted along (0: none tracked).
        span: f64,
        reference: Reference,
        /// The arc lengths of its first and last marking cell, and the largest distance
        /// from its skeleton to the footprint edge.
        data: (f64, f64),
        half_width: f64,
        /// The segment whose reference this one's continues.
        donor: Option<usize>,
    }
    let mut refs: Vec<Option<SegRef>> = segs
        .iter()
        .enumerate()
        .map(|(si, seg)| {
            let centres: Vec<[f64; 2]> = seg.iter().map(|&k| g.centre(k)).collect();
            let half_width = seg.iter().map(|&k| dist[k]).fold(0.0, f64::max);
            let r0 = Reference::new(&centres, cfg.reference_knot_m, cfg.smoothing, half_width + 2.0)?;
            // (x, y, z, w, s0, d0) of the segment's cells on the skeleton's reference.
            let on_r0 = |cells: &[[f64; 4]], unit: bool| -> Vec<[f64; 6]> {
                cells
                    .iter()
                    .filter_map(|p| {
                        let k = g.index(p[0], p[1])?;
                        if label[k].0 != si as u32 {
                            return None;
                        }
                        let (s, d) = r0.project([p[0], p[1]], r0.hint[label[k].1 as usize]);
                        (s > 0.0 && s < r0.len()).then_some([p[0], p[1], p[2], if unit { 1.0 } else { p[3] }, s, d])
                    })
                    .collect()
            };
            let road0 = on_r0(&road_cells, false);
            let marks0 = on_r0(&mark_cells, true);
            if road0.len() < 10 {
                return None;
            }
            // The skeleton follows the footprint, which may bend where the road does not (a
            // ragged scan end): the reference is refitted along the segment's best-covered
            // marking line (shifted back to its mean offset), so every line runs parallel to
            // it. The guide line is tracked only while it stays near the extrapolation of its
            // fit, so where the road bends away from the reference (a curve beyond the
            // skeleton's end) a fit that runs on straight stops short; refitting along it and
            // tracking it again on the new reference follows the bend further, round by
            // round, while its span grows. Tracked twice: with a curvature penalty (the guide
            // runs on straight where its data end) and with a penalty on the change of
            // curvature (it runs on round a bend: the synthetic 60 m arc 0.55 m → 1.7 cm
            // RMS); the reference whose guide line spans further is kept, the first on a tie.
            let mut best: Option<(f64, Reference)> = None;
            for order in [2, 3] {
                let (span, reference) = track_guide(r0.clone(), &marks0, cfg, order);
                if best.as_ref().is_none_or(|b| span > b.0) {
                    best = Some((span, reference));
                }
            }
            let (span, reference) = best?;
            let data = marks0.iter().fold((f64::MAX, f64::MIN), |(lo, hi), m| (lo.min(m[4]), hi.max(m[4])));
            Some(SegRef { road0, marks0, span, reference, data, half_width, donor: None })
        })
        .collect();
    // A segment scanned too sparsely for a guide line of its own (a side road seen from
    // afar) that continues another through a junction takes that one's reference, run on
    // straight past its end (see `continuation`).
    if cfg.continue_through_junctions {
        let found: Vec<Option<(usize, Reference)>> = (0..segs.len())
            .map(|si| {
                refs[si].as_ref().filter(|r| r.span <= 0.0)?;
                let chain: Vec<[f64; 2]> = segs[si].iter().map(|&k| g.centre(k)).collect();
                (0..segs.len())
                    .filter(|&di| di != si)
                    .filter_map(|di| {
                        let d = refs[di].as_ref().filter(|r| r.span > 0.0)?;
                        let (r, lat) = continuation(&d.reference, d.data, &chain, CONTINUATION_PAD_M, d.half_width)?;
                        Some((lat, di, r))
                    })
                    .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
                    .map(|(_, di, r)| (di, r))
            })
            .collect();
        for (si, f) in found.into_iter().enumerate() {
            let Some((di, reference)) = f else { continue };
            let reach = refs[di].as_ref().map_or(0.0, |d| d.half_width) + 1.0;
            let Some(sr) = refs[si].as_mut() else { continue };
            // The cells in the continuation's corridor that no other segment holds (the
            // sparse footprint is patchy: its Voronoi region leaves out hits off it).
            let len = reference.len();
            let (p0, p1) = (reference.p[0], reference.p[reference.p.len() - 1]);
            let t = [(p1[0] - p0[0]) / len, (p1[1] - p0[1]) / len];
            let corridor = |cells: &[[f64; 4]], unit: bool| -> Vec<[f64; 6]> {
                cells
                    .iter()
                    .filter_map(|p| {
                        if g.index(p[0], p[1]).is_some_and(|k| label[k].0 != NONE && label[k].0 != si as u32) {
                            return None;
                        }
                        let v = [p[0] - p0[0], p[1] - p0[1]];
                        let (s, d) = (v[0] * t[0] + v[1] * t[1], t[0] * v[1] - t[1] * v[0]);
                        (s > 0.0 && s < len && d.abs() <= reach).then_some([
                            p[0],
                            p[1],
                            p[2],
                            if unit { 1.0 } else { p[3] },
                            s,
                            d,
                        ])
                    })
                    .collect()
            };
            sr.road0 = corridor(&road_cells, false);
            sr.marks0 = corridor(&mark_cells, true);
            sr.reference = reference;
            sr.donor = Some(di);
        }
    }
    // Donors first: a continuing segment takes their lines' kinds.
    let mut order: Vec<usize> = (0..segs.len()).collect();
    order.sort_by_key(|&si| refs[si].as_ref().is_some_and(|r| r.donor.is_some()));
    let mut out_of: Vec<Option<usize>> = vec![None; segs.len()];
    let mut all_lanes: Vec<Lane> = Vec::new();
    let mut lane_ends: Vec<([f64; 2], [f64; 2], [f64; 2])> = Vec::new();
    for si in order {
        let Some(SegRef { road0, marks0, reference, donor, .. }) = &refs[si] else { continue };
        let sd = |cells: &[[f64; 6]]| -> Vec<(f64, f64, f64, f64)> {
            cells
                .iter()
                .filter_map(|p| {
                    let (s, d) = reference.project([p[0], p[1]], reference.index_at(p[4]));
                    (s > 0.0 && s < reference.len()).then_some((s, d, p[2], p[3]))
                })
                .collect()
        };
        let road_sd = sd(road0);
        let mark_sd = sd(marks0);
        if road_sd.len() < 10 {
            continue;
        }
        // The 50 cm grid along the segment: cell centroids and lateral extents.
        let gm = cfg.grid_m;
        let mut cells: BTreeMap<i64, ([f64; 6], f64, f64)> = BTreeMap::new();
        for &(s, d, z, wt) in &road_sd {
            let e = cells.entry((s / gm).floor() as i64).or_insert(([0.0; 6], f64::MAX, f64::MIN));
            e.0[0] += s * wt;
            e.0[1] += d * wt;
            e.0[2] += z * wt;
            e.0[3] += wt;
            e.0[4] += d * d * wt;
            e.0[5] += d * z * wt;
            e.1 = e.1.min(d);
            e.2 = e.2.max(d);
        }
        let centroids: Vec<[f64; 5]> =
            cells.values().map(|(a, dl, dh)| [a[0] / a[3], a[1] / a[3], a[2] / a[3], *dl, *dh]).collect();
        // Each cell's cross slope dz/dd (least squares over its points), where it is at
        // least 2 m wide.
        let cross: Vec<(f64, f64, f64)> = cells
            .values()
            .filter_map(|(a, dl, dh)| {
                let (sm, dm, zm) = (a[0] / a[3], a[1] / a[3], a[2] / a[3]);
                let var = a[4] / a[3] - dm * dm;
                (dh - dl >= 2.0 && var > 1e-6).then(|| (sm, (a[5] / a[3] - dm * zm) / var, 1.0))
            })
            .collect();
        if centroids.len() < 3 {
            continue;
        }
        let (s_lo, s_hi) = (centroids[0][0], centroids[centroids.len() - 1][0]);
        let range = (s_lo, s_hi.max(s_lo + gm));
        let fit = |col: usize| {
            let data: Vec<_> = centroids.iter().map(|c| (c[0], c[col], 1.0)).collect();
            Spline::fit(&data, range.0, range.1, cfg.knot_m, cfg.smoothing)
        };
        let (Some(axis), Some(edge_lo), Some(edge_hi)) = (fit(1), fit(3), fit(4)) else { continue };
        // Height model in the segment-local frame.
        let xyz: Vec<[f64; 3]> = centroids
            .iter()
            .map(|c| {
                let p = reference.point(c[0], c[1]);
                [p[0], p[1], c[2]]
            })
            .collect();
        let origin = [xyz[0][0], xyz[0][1]];
        let scale = (s_hi - s_lo).max(1.0);
        let r_of = |x: f64, y: f64| ((x - origin[0]).powi(2) + (y - origin[1]).powi(2)).sqrt() / scale;
        let mut ata = Matrix3::<f64>::zeros();
        let mut atb = Vector3::<f64>::zeros();
        for p in &xyz {
            let r = r_of(p[0], p[1]);
            let row = Vector3::new(r * r, r, 1.0);
            ata += row * row.transpose();
            atb += row * p[2];
        }
        let abc = ata.try_inverse().map(|m| m * atb).unwrap_or_else(|| Vector3::new(0.0, 0.0, xyz[0][2]));
        let z_model = |x: f64, y: f64| {
            let r = r_of(x, y);
            abc[0] * r * r + abc[1] * r + abc[2]
        };
        let height_rms =
            (xyz.iter().map(|p| (z_model(p[0], p[1]) - p[2]).powi(2)).sum::<f64>() / xyz.len() as f64).sqrt();
        // Heights: the surface where given; else along the road, the centroids' height
        // and the cells' cross slope as smoothing splines of s, i.e.
        // z(s, d) = z̄(s) + g(s) (d − axis(s)). The paper's radial model (above) is fitted
        // and reported, but one radial bowl cannot follow a road that climbs round a bend
        // (6 cm off at the end of the synthetic arc).
        let z_spline = fit(2);
        let slope =
            if cross.len() >= 3 { Spline::fit(&cross, range.0, range.1, cfg.knot_m, cfg.smoothing) } else { None };
        let z_at = |s: f64, d: f64, p: [f64; 2]| {
            surface.and_then(|sf| sf.height(p[0], p[1])).unwrap_or_else(|| match &z_spline {
                Some(zs) => zs.eval(s) + slope.as_ref().map_or(0.0, |g| g.eval(s)) * (d - axis.eval(s)),
                None => z_model(p[0], p[1]),
            })
        };

        // Marking lines; two lines closer than `double_line_max_m` are one double line.
        let marks: Vec<(f64, f64, f64)> = mark_sd.iter().map(|m| (m.0, m.1, m.3)).collect();
        // A continuing segment's lines are its donor's, matched to its few hits.
        let (mut lines, detected) = match donor {
            Some(d) => {
                let donor_lines: Vec<(f64, &'static str)> = out_of[*d]
                    .map(|oi| {
                        out.segments[oi]
                            .lines
                            .iter()
                            .filter_map(|m| {
                                let kind = ["edge", "solid", "dashed", "double"].into_iter().find(|k| *k == m.kind)?;
                                Some((m.offset_m, kind))
                            })
                            .collect()
                    })
                    .unwrap_or_default();
                (continued_lines(&donor_lines, &marks, range, cfg), Vec::new())
            }
            None => {
                let mut found = detect_lines(&marks, range, cfg, 2);
                let lift = RoadHeight::new(&road_sd, cfg.grid_m);
                found.retain(|f| !lift.raised(f, &mark_sd, cfg.max_line_height_m));
                (Vec::new(), found)
            }
        };
        let mut it = detected.into_iter().peekable();
        while let Some(f) = it.next() {
            if let Some(n) = it.next_if(|n| n.offset - f.offset <= cfg.double_line_max_m) {
                lines.push(Line {
                    offset: 0.5 * (f.offset + n.offset),
                    s_lo: f.s_lo.min(n.s_lo),
                    s_hi: f.s_hi.max(n.s_hi),
                    coverage: f.coverage.max(n.coverage),
                    kind: "double",
                    parts: vec![f.sp, n.sp],
                });
            } else {
                let kind = if f.coverage >= 0.6 { "solid" } else { "dashed" };
                lines.push(Line {
                    offset: f.offset,
                    s_lo: f.s_lo,
                    s_hi: f.s_hi,
                    coverage: f.coverage,
                    kind,
                    parts: vec![f.sp],
                });
            }
        }
        complete_double(&mut lines, cfg);
        // A patchy fit of a double line's half, off the pair and so left unpaired, is part
        // of the double line, not a lane boundary of its own.
        let doubles: Vec<f64> = lines.iter().filter(|l| l.kind == "double").map(|l| l.offset).collect();
        lines.retain(|l| l.kind == "double" || doubles.iter().all(|d| (l.offset - d).abs() > cfg.double_line_max_m));
        // Edge lines: the outermost lines within 0.8 m of the footprint edge (a far edge line
        // is seen in pieces, so its kind does not count).
        let mean = |sp: &Spline| centroids.iter().map(|c| sp.eval(c[0])).sum::<f64>() / centroids.len() as f64;
        let (foot_lo, foot_hi) = (mean(&edge_lo), mean(&edge_hi));
        let n_lines = lines.len();
        // An outermost double line at the footprint's edge, with a double or solid line
        // inside the layout to part the directions, is an edge line and a strip beside it
        // taken for paint (a kerb, a verge at road level): its inner half is the edge line.
        let inner_centre = (1..n_lines.saturating_sub(1)).any(|i| matches!(lines[i].kind, "double" | "solid"));
        if n_lines >= 3 && inner_centre {
            for (i, inner, gap) in
                [(0, 1, lines[0].offset - foot_lo), (n_lines - 1, 0, foot_hi - lines[n_lines - 1].offset)]
            {
                let l = &mut lines[i];
                if l.kind == "double" && l.parts.len() == 2 && gap < 0.8 {
                    let part = l.parts.swap_remove(inner);
                    let n = 20;
                    l.offset =
                        (0..=n).map(|k| part.eval(l.s_lo + (l.s_hi - l.s_lo) * k as f64 / n as f64)).sum::<f64>()
                            / (n + 1) as f64;
                    l.parts = vec![part];
                    l.kind = "solid";
                }
            }
        }
        let mut edge_first = n_lines >= 2 && lines[0].kind != "double" && lines[0].offset - foot_lo < 0.8;
        let mut edge_last =
            n_lines >= 2 && lines[n_lines - 1].kind != "double" && foot_hi - lines[n_lines - 1].offset < 0.8;
        if edge_first {
            lines[0].kind = "edge";
        }
        if edge_last {
            lines[n_lines - 1].kind = "edge";
        }
        if !edge_first {
            if let Some(l) = inferred_edge(&lines, foot_lo, -1.0, cfg) {
                lines.insert(0, l);
                edge_first = true;
            }
        }
        if !edge_last {
            if let Some(l) = inferred_edge(&lines, foot_hi, 1.0, cfg) {
                lines.push(l);
                edge_last = true;
            }
        }
        if cfg.layout_fit {
            fit_layout(&mut lines, &marks, cfg);
        }
        let n_lines = lines.len();
        let mut bounds: Vec<Boundary<'_>> = Vec::new();
        let inner: Vec<&Line> = lines.iter().filter(|l| l.kind != "edge").collect();
        if edge_first {
            bounds.push(Boundary::Line { line: &lines[0], shift: -cfg.edge_line_inset_m });
        } else if inner.first().is_none_or(|l| l.offset - foot_lo > cfg.min_lane_m) {
            bounds.push(Boundary::Edge(&edge_lo));
        }
        for l in &inner {
            bounds.push(Boundary::Line { line: l, shift: 0.0 });
        }
        if edge_last {
            bounds.push(Boundary::Line { line: &lines[n_lines - 1], shift: cfg.edge_line_inset_m });
        } else if inner.last().is_none_or(|l| foot_hi - l.offset > cfg.min_lane_m) {
            bounds.push(Boundary::Edge(&edge_hi));
        }
        // The centre line: a double line, else the interior solid line nearest the middle.
        let samples: Vec<f64> = {
            let n = ((s_hi - s_lo) / cfg.sample_m).ceil().max(1.0) as usize;
            (0..=n).map(|k| s_lo + (s_hi - s_lo) * k as f64 / n as f64).collect()
        };
        let mean_b = |b: &Boundary<'_>| samples.iter().map(|&s| b.eval(s)).sum::<f64>() / samples.len() as f64;
        let offsets: Vec<f64> = bounds.iter().map(mean_b).collect();
        let middle = match (offsets.first(), offsets.last()) {
            (Some(a), Some(b)) => 0.5 * (a + b),
            _ => 0.0,
        };
        let centre = {
            let pick = |kind: &str| {
                bounds
                    .iter()
                    .enumerate()
                    .filter(|(_, b)| matches!(b, Boundary::Line { line, shift } if line.kind == kind && *shift == 0.0))
                    .min_by(|a, b| (offsets[a.0] - middle).abs().total_cmp(&(offsets[b.0] - middle).abs()))
                    .map(|(i, _)| i)
            };
            pick("double").or_else(|| pick("solid")).or_else(|| pick("dashed"))
        };
        let mut seg_lanes: Vec<(i32, Lane)> = Vec::new();
        for k in 0..bounds.len().saturating_sub(1) {
            let width = offsets[k + 1] - offsets[k];
            if !(width >= cfg.min_lane_m && width <= cfg.max_lane_m) {
                continue;
            }
            // Lines of one carriageway run parallel: a lane whose width swings along it is
            // bounded by a line fitted to something else (a junction's corner, another
            // road's edge line).
            let (w_lo, w_hi) = samples.iter().fold((f64::MAX, f64::MIN), |(lo, hi), &s| {
                let w = bounds[k + 1].eval(s) - bounds[k].eval(s);
                (lo.min(w), hi.max(w))
            });
            if w_hi - w_lo > cfg.max_width_swing_m {
                continue;
            }
            // Right of the centre (smaller offsets): along the reference.
            let forward = centre.is_none_or(|c| k < c);
            let index = match centre {
                Some(c) if k < c => (c - k) as i32,
                Some(c) => -((k + 1 - c) as i32),
                None => (k + 1) as i32,
            };
            let mut pts: Vec<[f64; 3]> = samples
                .iter()
                .map(|&s| {
                    let d = 0.5 * (bounds[k].eval(s) + bounds[k + 1].eval(s));
                    let p = reference.point(s, d);
                    [p[0], p[1], z_at(s, d, p)]
                })
                .collect();
            if !forward {
                pts.reverse();
            }
            if pts.iter().any(|p| !p.iter().all(|v| v.is_finite())) {
                continue;
            }
            seg_lanes.push((
                index,
                Lane {
                    id: 0,
                    segment: out.segments.len() as u32,
                    direction: if forward { 1 } else { -1 },
                    index: if forward { index.abs() } else { -index.abs() },
                    width_m: width,
                    points: pts,
                    successors: Vec::new(),
                },
            ));
        }
        for (_, mut l) in seg_lanes {
            l.id = all_lanes.len() as u32;
            let n = l.points.len();
            let (a, b) = (l.points[n - 2], l.points[n - 1]);
            let t = [b[0] - a[0], b[1] - a[1]];
            lane_ends.push(([l.points[0][0], l.points[0][1]], [b[0], b[1]], t));
            all_lanes.push(l);
        }
        let axis_pts = samples
            .iter()
            .map(|&s| {
                let p = reference.point(s, axis.eval(s));
                [p[0], p[1], z_at(s, axis.eval(s), p)]
            })
            .collect();
        out_of[si] = Some(out.segments.len());
        out.segments.push(RoadSegment {
            id: out.segments.len() as u32,
            axis: axis_pts,
            height_abc: [abc[0] / (scale * scale), abc[1] / scale, abc[2]],
            origin,
            height_rms_m: height_rms,
            lines: lines
                .iter()
                .map(|l| MarkingLine {
                    offset_m: l.offset,
                    kind: l.kind.to_string(),
                    length_m: l.s_hi - l.s_lo,
                    coverage: l.coverage,
                    parts: l
                        .parts
                        .iter()
                        .map(|sp| {
                            let n = ((l.s_hi - l.s_lo) / cfg.grid_m).ceil().max(1.0) as usize;
                            (0..=n)
                                .map(|k| {
                                    let s = l.s_lo + (l.s_hi - l.s_lo) * k as f64 / n as f64;
                                    let d = sp.eval(s);
                                    let p = reference.point(s, d);
                                    [p[0], p[1], z_at(s, d, p)]
                                })
                                .filter(|p| p.iter().all(|v| v.is_finite()))
                                .collect()
                        })
                        .collect(),
                })
                .collect(),
        });
    }
    // Successors: lanes of other segments starting within reach ahead of a lane's end.
    for i in 0..all_lanes.len() {
        let (_, end, t) = lane_ends[i];
        let mut succ = Vec::new();
        for j in 0..all_lanes.len() {
            if all_lanes[j].segment == all_lanes[i].segment {
                continue;
            }
            let start = lane_ends[j].0;
            let v = [start[0] - end[0], start[1] - end[1]];
            let dist = (v[0] * v[0] + v[1] * v[1]).sqrt();
            if dist <= cfg.successor_reach_m && v[0] * t[0] + v[1] * t[1] > 0.0 {
                succ.push(j as u32);
            }
        }
        all_lanes[i].successors = succ;
    }
    out.stats.segments = out.segments.len();
    out.stats.marking_lines = out.segments.iter().map(|s| s.lines.len()).sum();
    out.stats.lanes = all_lanes.len();
    out.stats.lane_length_m = all_lanes
        .iter()
        .map(|l| {
            l.points.windows(2).map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt()).sum::<f64>()
        })
        .sum();
    out.lanes = all_lanes;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A straight line at offset `d` over `[0, 40]` m, and its marking points: one profile
    /// every 15 cm, each hitting the paint at the given ray tracks (offsets within the
    /// paint), with ±5 mm of noise (seeded).
    fn line(kind: &'static str, d: f64, tracks: &[f64], rng: &mut u64) -> (Line, Vec<(f64, f64, f64)>) {
        let mut pts = Vec::new();
        let mut noise = || {
            *rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((*rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.01
        };
        for k in 0..267 {
            let s = k as f64 * 0.15;
            for t in tracks {
                pts.push((s, d + t + noise(), 1.0));
            }
        }
        // The fit follows the points' median, as `fit_line` does.
        let mut v: Vec<(f64, f64)> = pts.iter().map(|p| (p.1, 1.0)).collect();
        let at = if pts.is_empty() { d } else { median(&mut v) };
        let sp = Spline::fit(&[(0.0, at, 1.0), (20.0, at, 1.0), (40.0, at, 1.0)], 0.0, 40.0, 5.0, 1.0).expect("spline");
        (Line { parts: vec![sp], offset: at, s_lo: 0.0, s_hi: 40.0, coverage: 1.0, kind }, pts)
    }

    #[test]
    fn continued_lines_follow_a_donor_layout_from_a_few_hits() {
        // The donor's 2-lane layout; here it lies 0.3 m further left and turns by 0.6°
        // (the continuation's chord error), and the scan hit each line 4–5 times over 12 m,
        // anywhere in its 15 cm of paint. The right edge line was hit only twice.
        let donor = [(-3.25, "edge"), (0.0, "solid"), (3.25, "edge")];
        let truth = |o: f64, s: f64| o + 0.3 + 0.0105 * s;
        let mut rng = 11u64;
        let mut paint = || {
            rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.14
        };
        let mut marks = Vec::new();
        for s in [0.6, 3.1, 5.4, 8.2, 11.7] {
            marks.push((s, truth(-3.25, s) + paint(), 1.0));
            marks.push((s + 0.9, truth(0.0, s + 0.9) + paint(), 1.0));
        }
        for s in [2.0, 9.0] {
            marks.push((s, truth(3.25, s) + paint(), 1.0));
        }
        marks.push((6.0, 1.6, 1.0)); // a stray hit between the lines
        let cfg = LaneConfig::default();
        let lines = continued_lines(&donor, &marks, (0.0, 12.5), &cfg);
        let kinds: Vec<_> = lines.iter().map(|l| (l.kind, l.offset)).collect();
        eprintln!("continued lines: {kinds:.3?}");
        assert_eq!(lines.len(), 2, "the twice-hit line is not taken: {kinds:?}");
        for (l, o) in lines.iter().zip([-3.25, 0.0]) {
            assert_eq!(l.kind, if o == 0.0 { "solid" } else { "edge" });
            assert_eq!((l.s_lo, l.s_hi), (0.0, 12.5), "runs the whole segment");
            for s in [0.0, 6.0, 12.5] {
                let e = (l.parts[0].eval(s) - truth(o, s)).abs();
                assert!(e <= 0.03, "line {o} at s {s}: {e:.3} m off");
            }
        }
        // No hits near the layout: nothing.
        assert!(continued_lines(&donor, &[(1.0, 1.6, 1.0), (5.0, 1.7, 1.0)], (0.0, 12.5), &cfg).is_empty());
    }

    #[test]
    fn layout_fit_places_single_track_lines_from_their_neighbours() {
        // A 4-lane road: centre 0.10, lanes 3.6 m, edge lines 0.25 m inside the edges.
        let (c, lw, inset) = (0.10, 3.6, 0.25);
        let truth = [c - 2.0 * lw + inset, c - lw, c, c + lw, c + 2.0 * lw - inset];
        let mut rng = 7u64;
        let specs: [(&str, &[f64]); 5] = [
            ("edge", &[-0.05, 0.05]),        // two tracks: pinned to ±2.5 cm
            ("dashed", &[0.055]),            // one track near the paint's edge
            ("double", &[-0.06]),            // one track on one half...
            ("dashed", &[-0.06, 0.0, 0.06]), // three tracks
            ("edge", &[]),                   // never hit
        ];
        let mut lines = Vec::new();
        let mut marks = Vec::new();
        for (k, (kind, tracks)) in specs.iter().enumerate() {
            let (l, p) = line(kind, truth[k], tracks, &mut rng);
            lines.push(l);
            marks.extend(p);
        }
        let before: Vec<f64> = lines.iter().zip(truth).map(|(l, t)| (l.offset - t).abs()).collect();
        // The unseen edge line where `inferred_edge` would put it (from the unshifted lines).
        lines[4].offset = lines[3].offset + (lines[3].offset - lines[2].offset) - inset;
        lines[4].parts = vec![lines[3].parts[0].shifted(lines[4].offset - lines[3].offset)];
        fit_layout(&mut lines, &marks, &LaneConfig::default());
        let after: Vec<f64> = lines.iter().zip(truth).map(|(l, t)| (l.offset - t).abs()).collect();
        eprintln!("layout fit: line errors before {before:.3?}, after {after:.3?}");
        for (k, e) in after.iter().enumerate() {
            assert!(*e <= 0.02, "line {k} {e:.3} m off after the layout fit");
            assert!((lines[k].parts[0].eval(10.0) - truth[k]).abs() <= 0.02, "line {k}'s spline moved with it");
        }
        assert!(before[1] > 0.05 && before[2] > 0.05, "the single-track lines start off: {before:.3?}");

        // Lines that do not fit the layout (outer lanes 60 cm wider) are not pulled off
        // their own points: every line still covers all its points.
        let mut rng = 7u64;
        let mut lines = Vec::new();
        let mut per_line = Vec::new();
        let wide = [truth[0] - 0.6, truth[1], truth[2], truth[3], truth[4] + 0.6];
        for (k, (kind, tracks)) in specs.iter().enumerate() {
            let tracks: &[f64] = if k == 4 { &[-0.05, 0.05] } else { tracks };
            let (l, p) = line(kind, wide[k], tracks, &mut rng);
            lines.push(l);
            per_line.push(p);
        }
        let marks: Vec<(f64, f64, f64)> = per_line.iter().flatten().copied().collect();
        fit_layout(&mut lines, &marks, &LaneConfig::default());
        for (k, (l, pts)) in lines.iter().zip(&per_line).enumerate() {
            let worst = pts.iter().map(|p| (p.1 - l.offset).abs()).fold(0.0, f64::max);
            assert!(worst <= 0.075 + 0.006, "line {k} at {:.3} leaves a point {worst:.3} m off", l.offset);
        }
    }
}
