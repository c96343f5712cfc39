//! Lane centerlines: against the test world's true lanes (`roads.json`) on the demo drive's
//! road and marking points, on a synthetic curved road, and on bad input. The figures are
//! [`tjy_reconstructor::lane_score`]'s (the ones `tjy report` shows for the demo).

mod common;

use tjy_reconstructor::lane_score::{self, LaneScore, Polyline};
use tjy_reconstructor::lanes::{lanes, LaneConfig, Lanes};
use tjy_reconstructor::surface::{reconstruct_surface, SurfaceConfig};

/// Scores `rec` against the true lanes over the road `ground` covers.
fn score(rec: &Lanes, truth: &[Polyline], ground: &[[f64; 3]]) -> LaneScore {
    let polylines: Vec<Polyline> = rec.lanes.iter().map(|l| l.points.iter().map(|p| [p[0], p[1]]).collect()).collect();
    lane_score::score(&polylines, truth, ground)
}

/// The demo drive's lanes from `pts` (georeferenced points with their true class),
/// scored against the true lanes.
fn drive_lanes(d: &common::DemoDrive, pts: &[(tjy_lidar_ingest::GeoPoint, u8)], name: &str) -> LaneScore {
    let road = common::of_class(pts, &[1]);
    let marks = common::of_class(pts, &[0]);
    let ground = common::of_class(pts, &[0, 1]);
    let surface = reconstruct_surface(&ground, &SurfaceConfig::default()).expect("surface");
    let rec = lanes(&road, &marks, Some(&surface.grid), &LaneConfig::default()).expect("lanes");
    let js: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.truth_dir.join("roads.json")).expect("roads.json"))
            .expect("json");
    let truth = lane_score::true_lanes(&js).expect("true lanes");
    let s = score(&rec, &truth, &ground);
    eprintln!("== {name}");
    for seg in &rec.segments {
        let a = seg.axis.first().copied().unwrap_or_default();
        let b = seg.axis.last().copied().unwrap_or_default();
        eprintln!(
            "segment {}: axis ({:.1}, {:.1}) -> ({:.1}, {:.1}), height rms {:.3} m, lines {:?}",
            seg.id,
            a[0],
            a[1],
            b[0],
            b[1],
            seg.height_rms_m,
            seg.lines.iter().map(|l| format!("{} {:.2} ({:.0} m)", l.kind, l.offset_m, l.length_m)).collect::<Vec<_>>()
        );
    }
    for l in &rec.lanes {
        eprintln!(
            "lane {} seg {} dir {} index {} width {:.2} m, {} points, successors {:?}",
            l.id,
            l.segment,
            l.direction,
            l.index,
            l.width_m,
            l.points.len(),
            l.successors
        );
    }
    eprintln!(
        "lanes: {:?}; centerline RMS {:.4} m over {} scanned true-lane samples, coverage {:.3}, {} lanes matched ({} unmatched), {} of {} true lanes found",
        rec.stats,
        s.rms_m,
        s.samples,
        s.coverage,
        s.matched,
        s.unmatched,
        s.true_lanes_found,
        s.true_lanes
    );
    s
}

#[test]
fn demo_drive_centerlines_match_the_true_lanes() {
    let d = common::demo_drive();
    // The same rays georeferenced with the true trajectory: what the lane fit alone does,
    // apart from the trajectory's error.
    let t = drive_lanes(&d, &d.true_track, "true trajectory");
    // The drive's own georeferencing error across the road, for scale: each ray's
    // estimated minus its true position, horizontally.
    let key = |p: &tjy_lidar_ingest::GeoPoint| (p.scanner, p.scan_ns, p.ray);
    let truth_at: std::collections::HashMap<_, [f64; 3]> = d.true_track.iter().map(|(p, _)| (key(p), p.xyz)).collect();
    let (mut h2, mut n) = (0.0, 0usize);
    for (p, _) in &d.estimated {
        if let Some(b) = truth_at.get(&key(p)) {
            h2 += (p.xyz[0] - b[0]).powi(2) + (p.xyz[1] - b[1]).powi(2);
            n += 1;
        }
    }
    let h2 = h2 / n.max(1) as f64;
    eprintln!("estimated vs true trajectory: horizontal point RMS {:.4} m over {n} rays", h2.sqrt());
    let s = drive_lanes(&d, &d.estimated, "estimated trajectory");
    // Issue 8 asks for 5 cm RMS (reached: 1.7 cm on the estimated trajectory, 4.2 cm on
    // the true one, whose rays place the side road's lines a little differently; all 6
    // true lanes found, coverage 0.82 on both, 12 lanes matched). What it took,
    // beyond the lines' own fits: the scan pattern (each ray of a line scanner traces one
    // line along the road, 10-15 cm from the next at the road's middle) hits one half of
    // the centre's double line and misses the other for 50 m, so the 4-lane layout
    // completes the double line from its seen half; a far side without a seen edge line
    // takes its outer lane's width from the lane beside it; a lane whose width swings
    // (a line fitted across a junction's corner) is dropped; the lines of a segment are
    // placed jointly as the layout (a line hit by one ray track is pinned by its
    // neighbours, `layout_fit`); a zebra crossing's bars, which run along the road it
    // crosses, are left out of the lines (before that the side road's lines were bars);
    // the far side road, hit a few times per line, continues the near one through the
    // junction (`continue_through_junctions`: its two lanes, coverage 0.80 → 0.82).
    assert!(s.rms_m <= 0.03, "RMS {:.4}", s.rms_m);
    assert!(s.coverage >= 0.8, "coverage {:.3}", s.coverage);
    assert_eq!(s.true_lanes_found, s.true_lanes, "every true lane found");
    assert_eq!(s.unmatched, 0);
    assert!(
        t.rms_m <= 0.05 && t.coverage >= 0.75 && t.unmatched == 0,
        "true trajectory: RMS {:.4}, coverage {:.3}, {} unmatched",
        t.rms_m,
        t.coverage,
        t.unmatched
    );
}

/// A 4-lane road: straight 40 m, then a left arc of radius 60 m through 60°. Road points
/// every 10 cm over ±7.7 m, a double centre line (±0.15), dashed dividers (6 m / 9 m) at
/// ±3.75, edge lines at ±7.25, all 15 cm wide; height a gentle slope. The lines at the
/// offsets in `unseen` give road points, as where no scan ray crossed them.
fn curved_road(unseen: &[f64]) -> (Vec<[f64; 3]>, Vec<[f64; 3]>, Vec<Polyline>) {
    let r = 60.0;
    let straight = 40.0;
    let arc = r * std::f64::consts::FRAC_PI_3;
    let total = straight + arc;
    // Position and left normal at arc length s.
    let at = |s: f64, d: f64| -> [f64; 2] {
        if s <= straight {
            [s, d]
        } else {
            let th = (s - straight) / r;
            // Centre of the arc at (straight, r); the left normal is (-sin θ, cos θ).
            [straight + (r - d) * th.sin(), r - (r - d) * th.cos()]
        }
    };
    let z = |p: [f64; 2]| 0.01 * p[0] - 0.004 * p[1];
    let mut road = Vec::new();
    let mut marks = Vec::new();
    let lines: [(f64, bool); 7] =
        [(-7.25, false), (-3.75, true), (-0.15, false), (0.15, false), (3.75, true), (7.25, false), (99.0, false)];
    let mut s = 0.0;
    let mut k = 0u64;
    while s < total {
        let mut d = -7.7;
        while d <= 7.7 {
            // A little deterministic jitter so the samples are not a lattice.
            k = k.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let j = ((k >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 0.05;
            let p = at(s + j, d - j);
            let q = [p[0], p[1], z(p)];
            let on = lines.iter().any(|&(o, dashed)| {
                (d - j - o).abs() <= 0.075 && (!dashed || (s % 15.0) < 6.0) && !unseen.contains(&o)
            });
            if on {
                marks.push(q);
            } else {
                road.push(q);
            }
            d += 0.05;
        }
        s += 0.1;
    }
    // True lanes: right of the centre along s, left against it.
    let mut truth = Vec::new();
    for off in [-5.625, -1.875, 1.875, 5.625] {
        let mut l: Polyline = (0..=(total as usize)).map(|i| at(i as f64, off)).collect();
        if off > 0.0 {
            l.reverse();
        }
        truth.push(l);
    }
    (road, marks, truth)
}

/// Measured 1.7 cm RMS, coverage 0.996 (0.55 m before the guide line was also tracked
/// with a penalty on the change of curvature: a curvature penalty ran it on straight past
/// the skeleton's end, 12 m short of the road's).
#[test]
fn curved_synthetic_road_gives_its_four_lanes() {
    let (road, marks, truth) = curved_road(&[]);
    let rec = lanes(&road, &marks, None, &LaneConfig::default()).expect("lanes");
    let ground: Vec<[f64; 3]> = road.iter().chain(&marks).copied().collect();
    let s = score(&rec, &truth, &ground);
    eprintln!(
        "synthetic: {:?}, lines {:?}; RMS {:.4} m, coverage {:.3}, matched {}",
        rec.stats,
        rec.segments
            .iter()
            .map(|s| s.lines.iter().map(|l| (l.kind.clone(), l.offset_m)).collect::<Vec<_>>())
            .collect::<Vec<_>>(),
        s.rms_m,
        s.coverage,
        s.matched
    );
    assert_eq!(rec.stats.segments, 1);
    assert_eq!(rec.lanes.len(), 4);
    assert_eq!(s.unmatched, 0);
    assert_eq!(s.true_lanes_found, 4);
    assert!(s.rms_m < 0.03, "RMS {:.4}", s.rms_m);
    assert!(s.coverage > 0.9, "coverage {:.3}", s.coverage);
    // Heights follow the slope (no surface given: the segment's height model).
    for l in &rec.lanes {
        for p in &l.points {
            assert!((p[2] - (0.01 * p[0] - 0.004 * p[1])).abs() < 0.05, "{p:?}");
        }
    }
    // Deterministic.
    assert_eq!(lanes(&road, &marks, None, &LaneConfig::default()).expect("again"), rec);
}

/// The curved road with one half of its double centre line and the left edge line never
/// hit: the 4-lane layout (dashed dividers on both sides) completes the double line from
/// its seen half, and the left edge line is placed one neighbour-lane width out.
#[test]
fn unseen_double_line_half_and_edge_line_are_completed() {
    let (road, marks, truth) = curved_road(&[0.15, 7.25]);
    let ground: Vec<[f64; 3]> = road.iter().chain(&marks).copied().collect();
    let run = |cfg: &LaneConfig| {
        let rec = lanes(&road, &marks, None, cfg).expect("lanes");
        let kinds: Vec<(String, f64)> =
            rec.segments.iter().flat_map(|s| s.lines.iter().map(|l| (l.kind.clone(), l.offset_m))).collect();
        let s = score(&rec, &truth, &ground);
        eprintln!(
            "double_line_sep_m {}: lines {kinds:?}; RMS {:.4} m, coverage {:.3}",
            cfg.double_line_sep_m, s.rms_m, s.coverage
        );
        (rec, kinds, s)
    };
    let (rec, kinds, s) = run(&LaneConfig::default());
    let double = kinds.iter().find(|(k, _)| k == "double").expect("a double line");
    assert!(double.1.abs() < 0.05, "double line at {:.3}", double.1);
    // The unseen left edge line is placed by the layout (its lane as wide as the next).
    assert!(kinds.iter().any(|(k, o)| k == "edge" && (o - 7.25).abs() < 0.1), "no edge line near 7.25: {kinds:?}");
    let parts = &rec.segments[0].lines.iter().find(|l| l.kind == "double").expect("double").parts;
    assert_eq!(parts.len(), 2, "both halves swept");
    assert_eq!(rec.lanes.len(), 4);
    assert_eq!(s.unmatched, 0);
    assert!(s.rms_m < 0.03, "RMS {:.4}", s.rms_m);
    // Without the layout's completion the seen half is the centre line (measured 6.8 cm
    // RMS against 2.4 cm).
    let (_, _, off) = run(&LaneConfig { double_line_sep_m: 0.0, ..LaneConfig::default() });
    assert!(off.rms_m > s.rms_m + 0.03, "without completion RMS {:.4}", off.rms_m);
}

/// A straight 2-lane road, 60 m along x: road points every 5 cm over ±3.5 m, a solid
/// centre line and (with `edge_lines`) edge lines at ±3.25 (15 cm of paint, marking
/// points), and beyond each edge a kerb 0.3–0.5 m outside it, 12 cm high, which the
/// labels took for paint (bright, like the line). Lanes 3.5 m wide (the carriageway edge
/// `edge_line_inset_m` outside the edge line, as the test world paints it): true lanes at
/// ±1.75, right-hand traffic.
fn kerbed_road(edge_lines: bool) -> (Vec<[f64; 3]>, Vec<[f64; 3]>, Vec<Polyline>) {
    let (mut road, mut marks) = (Vec::new(), Vec::new());
    let painted: &[f64] = if edge_lines { &[-3.25, 0.0, 3.25] } else { &[0.0] };
    let mut k = 7u64;
    for i in 0..1200 {
        for j in -72..=72 {
            k = k.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let jit = ((k >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 0.04;
            let (x, y) = (i as f64 * 0.05 + jit, j as f64 * 0.05 - jit);
            if (3.55..=3.75).contains(&y.abs()) {
                marks.push([x, y, 0.12]);
            } else if painted.iter().any(|o| (y - o).abs() <= 0.075) {
                marks.push([x, y, 0.0]);
            } else if y.abs() <= 3.5 {
                road.push([x, y, 0.0]);
            }
        }
    }
    let right: Polyline = (0..=60).map(|i| [i as f64, -1.75]).collect();
    let left: Polyline = (0..=60).rev().map(|i| [i as f64, 1.75]).collect();
    (road, marks, vec![right, left])
}

/// The lines `lanes` finds on `kerbed_road(edge_lines)`, with and without the kerb height
/// test, and the lanes' score.
fn kerbed_lines(edge_lines: bool, max_line_height_m: f64) -> (Vec<(String, f64)>, LaneScore) {
    let (road, marks, truth) = kerbed_road(edge_lines);
    let ground: Vec<[f64; 3]> = road.iter().chain(&marks).copied().collect();
    let cfg = LaneConfig { max_line_height_m, ..LaneConfig::default() };
    let rec = lanes(&road, &marks, None, &cfg).expect("lanes");
    let kinds: Vec<(String, f64)> =
        rec.segments.iter().flat_map(|s| s.lines.iter().map(|l| (l.kind.clone(), l.offset_m))).collect();
    let s = score(&rec, &truth, &ground);
    eprintln!("edge lines {edge_lines}, max_line_height_m {max_line_height_m}: lines {kinds:.2?}; {s:?}");
    (kinds, s)
}

/// Kerbs taken for paint stand 12 cm above the road: the lane fit drops them
/// (`max_line_height_m`), the edge lines stay edge lines and the centre line parts the
/// directions. A kerb beside an edge line is also caught without the height test: an
/// outermost "double" line at the footprint's edge (edge line + kerb, which the fit once
/// took for the centre line, so both lanes ran one way) keeps its inner half. Where no
/// edge line is painted, only the height test keeps the kerbs out of the lines.
#[test]
fn raised_kerbs_are_not_lane_lines() {
    for height in [LaneConfig::default().max_line_height_m, 1.0] {
        let (kinds, s) = kerbed_lines(true, height);
        let names: Vec<&str> = kinds.iter().map(|k| k.0.as_str()).collect();
        assert_eq!(names, ["edge", "solid", "edge"], "{kinds:?}");
        assert_eq!((s.matched, s.unmatched, s.true_lanes_found), (2, 0, 2), "one lane each way: {s:?}");
        assert!(s.rms_m < 0.03, "RMS {:.4}", s.rms_m);
    }
    let (kinds, s) = kerbed_lines(false, LaneConfig::default().max_line_height_m);
    assert!(kinds.iter().all(|k| k.1.abs() < 0.5), "only the centre line: {kinds:?}");
    assert_eq!((s.unmatched, s.true_lanes_found), (0, 2), "{s:?}");
    let (kinds, off) = kerbed_lines(false, 1.0);
    assert!(kinds.iter().any(|k| k.1.abs() > 3.0), "without the height test the kerbs are lines: {kinds:?}");
    // Measured: 5.8 cm RMS (lanes from the footprint's edges) against 16.8 cm.
    assert!(s.rms_m + 0.05 < off.rms_m, "RMS {:.4} with the height test, {:.4} without", s.rms_m, off.rms_m);
}

#[test]
fn no_road_points_give_no_lanes() {
    let cfg = LaneConfig::default();
    let empty = lanes(&[], &[], None, &cfg).expect("empty");
    assert!(empty.lanes.is_empty() && empty.segments.is_empty());
    let bad = vec![[f64::NAN, 0.0, 0.0], [f64::INFINITY, 1.0, 2.0], [1e300, 0.0, 0.0]];
    assert!(lanes(&bad, &bad, None, &cfg).expect("non-finite").lanes.is_empty());
    // A speck, and markings without road.
    let speck: Vec<[f64; 3]> = (0..20).map(|i| [i as f64 * 0.01, 0.0, 0.0]).collect();
    assert!(lanes(&speck, &[], None, &cfg).expect("speck").lanes.is_empty());
    assert!(lanes(&[], &speck, None, &cfg).expect("marks only").lanes.is_empty());
    let mut bad_cfg = cfg.clone();
    bad_cfg.grid_m = 0.0;
    assert!(lanes(&speck, &[], None, &bad_cfg).is_err());
}
