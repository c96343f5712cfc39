//! The zebra crossing template: a row of equal bars, evenly spaced, with aligned ends.
//!
//! A line scanner hits a 45 cm bar with three or four ray tracks, so each bar's own strip
//! is as wide as its outermost tracks plus half their spacing: its edges fall anywhere in
//! the last track gap, and its ends wherever the profiles stopped. A crossing is one
//! painted object, though, and its bars sample the gap at different phases. So strips at
//! least `ZEBRA_MIN_BAR_M` wide are joined end to end into bars; bars side by side (parallel,
//! overlapping along, `ZEBRA_PITCH_M` apart) into crossings of at least three; and each
//! crossing gets one template fitted to all its points:
//! - the bar centres on a lattice `b₀ + i·p` (least squares over the bars seen; a bar
//!   index the scan missed in between is filled in; beyond the outer bars, see below);
//! - the bar width from every point's offset to its lattice centre (the 5th–95th
//!   percentiles over all bars together, as for a uniform spread: a few centimetres of
//!   sampling where each bar alone has a track gap), then the standard width nearest it
//!   (`zebra_bar_widths_m`, by default GB 5768.3's 40 and 45 cm);
//! - common ends, the median of the bars' extreme points (a crossing's bars are all one
//!   length, so a bar seen only in part gets the whole; no `pad_m`: with 40 and more
//!   profiles over each bar the extremes are the ends, within a few centimetres).
//!
//! The bars beyond the outer ones, far across the road, are often hit by one ray track
//! each, along their length: a narrow strip a pitch further out, parallel and covering a
//! third of the bars' length, joins the lattice (`extend_outward`).
//!
//! A crossing the scan saw only from afar has no strip as wide as a bar: each ray track
//! crosses its bars as a row of short runs, one bar wide and a pitch apart. Two or more
//! such rows on one lattice are fitted as a crossing too (`track_crossings`), its bars
//! spanning the rows and at least `ZEBRA_MIN_LEN_M` long.
//!
//! On the demo drive (the `markings` test) the three crossings the scan saw are fitted
//! with bars measured 0.46–0.51 m wide (drawn at 0.45), 3.94–3.97 m long and 1.049–1.056 m apart (truth: 0.45,
//! 4.0 and 1.05 m); the zebra recall went 0.78 → 0.89 and the IoU of all markings
//! 0.623 → 0.670. The far crossing north of the junction, seen by three tracks, is found
//! from two of its rows (zebra recall 0.89 → 0.94, IoU 0.764 → 0.776). The standard
//! width took IoU 0.790 → 0.794, the outer bars 0.794 → 0.803 (zebra recall 0.95).

use tjy_cloud::cluster::UnionFind;

use super::{quantile, sorted, Strip};

/// Narrowest strip taken for a zebra bar (m); painted lines are 10–20 cm.
pub(super) const ZEBRA_MIN_BAR_M: f64 = 0.28;
/// Centre spacing of neighbouring bars (m): standards put bars of 40–45 cm 60–80 cm apart.
const ZEBRA_PITCH_M: (f64, f64) = (0.7, 1.6);
/// Fewest bars in a crossing.
const ZEBRA_MIN_BARS: usize = 3;
/// Axes this close are parallel.
const PARALLEL_DEG: f64 = 10.0;

/// A bar: strips end to end on one line, in a common frame.
#[derive(Debug, Clone)]
struct Bar {
    strips: Vec<usize>,
    c: [f64; 2],
    u: [f64; 2],
    a0: f64,
    a1: f64,
}

fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

fn left(u: [f64; 2]) -> [f64; 2] {
    [-u[1], u[0]]
}

fn parallel(a: [f64; 2], b: [f64; 2]) -> bool {
    dot(a, b).abs() >= PARALLEL_DEG.to_radians().cos()
}

/// `b` turned to point the way `a` does.
fn aligned(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    if dot(a, b) < 0.0 {
        [-b[0], -b[1]]
    } else {
        b
    }
}

fn unit(v: [f64; 2]) -> [f64; 2] {
    let l = v[0].hypot(v[1]);
    if l > 1e-12 {
        [v[0] / l, v[1] / l]
    } else {
        [1.0, 0.0]
    }
}

/// Connected groups of `0..n` under `linked`, each sorted, in order of their first member.
fn groups(n: usize, linked: impl Fn(usize, usize) -> bool) -> Vec<Vec<usize>> {
    let mut uf = UnionFind::new(n);
    for i in 0..n {
        for j in i + 1..n {
            if linked(i, j) {
                uf.union(i as u32, j as u32);
            }
        }
    }
    uf.components()
}

/// The middle of a strip's rectangle.
fn mid(s: &Strip) -> [f64; 2] {
    s.point(0.5 * (s.a0 + s.a1), 0.0)
}

/// Bars from the wide strips (indices into `strips`).
fn bars(strips: &[Strip], wide: &[usize]) -> Vec<Bar> {
    let linked = |i: usize, j: usize| {
        let (a, b) = (&strips[wide[i]], &strips[wide[j]]);
        if !parallel(a.u, b.u) || dot(sub(mid(b), a.c), a.v()).abs() > 0.15 {
            return false;
        }
        // Gap between the two along a's axis.
        let (p, q) = (dot(sub(b.point(b.a0, 0.0), a.c), a.u), dot(sub(b.point(b.a1, 0.0), a.c), a.u));
        let (lo, hi) = (p.min(q), p.max(q));
        (lo - a.a1).max(a.a0 - hi) < 1.0
    };
    groups(wide.len(), linked)
        .into_iter()
        .map(|g| {
            let members: Vec<usize> = g.iter().map(|&k| wide[k]).collect();
            let longest = members
                .iter()
                .copied()
                .max_by(|&x, &y| (strips[x].a1 - strips[x].a0).total_cmp(&(strips[y].a1 - strips[y].a0)))
                .expect("a group has members");
            let u0 = strips[longest].u;
            let (mut su, mut sc, mut sl) = ([0.0; 2], [0.0; 2], 0.0);
            for &k in &members {
                let s = &strips[k];
                let l = s.a1 - s.a0;
                let u = aligned(u0, s.u);
                let m = mid(s);
                su = [su[0] + l * u[0], su[1] + l * u[1]];
                sc = [sc[0] + l * m[0], sc[1] + l * m[1]];
                sl += l;
            }
            let u = unit(su);
            let c = if sl > 0.0 { [sc[0] / sl, sc[1] / sl] } else { mid(&strips[longest]) };
            let (mut a0, mut a1) = (f64::INFINITY, f64::NEG_INFINITY);
            for &k in &members {
                let s = &strips[k];
                for a in [s.a0, s.a1] {
                    let t = dot(sub(s.point(a, 0.0), c), u);
                    a0 = a0.min(t);
                    a1 = a1.max(t);
                }
            }
            Bar { strips: members, c, u, a0, a1 }
        })
        .collect()
}

/// Replaces the strips of every zebra crossing among `strips` by its fitted template (see
/// the module docs); `xy` are the marking points the strips came from. The bars follow
/// the strips kept, at the end of `strips`. Returns each fitted crossing's bars.
pub(super) fn fit_zebras(xy: &[[f64; 2]], strips: &mut Vec<Strip>, widths: &[f64]) -> Vec<Vec<Strip>> {
    let wide: Vec<usize> = (0..strips.len()).filter(|&i| 2.0 * strips[i].half_w >= ZEBRA_MIN_BAR_M).collect();
    let bars = bars(strips, &wide);
    let neighbours = |i: usize, j: usize| {
        let (a, b) = (&bars[i], &bars[j]);
        if !parallel(a.u, b.u) {
            return false;
        }
        let d = dot(sub(b.c, a.c), left(a.u)).abs();
        let (p, q) = (dot(sub(b.c, a.c), a.u) + b.a0, dot(sub(b.c, a.c), a.u) + b.a1);
        let overlap = a.a1.min(p.max(q)) - a.a0.max(p.min(q));
        let shorter = (a.a1 - a.a0).min(b.a1 - b.a0);
        // Up to three bars the scan missed may lie between neighbours.
        (ZEBRA_PITCH_M.0..=4.0 * ZEBRA_PITCH_M.1).contains(&d) && overlap >= 0.5 * shorter
    };
    let mut drop = vec![false; strips.len()];
    let mut fitted = Vec::new();
    for crossing in groups(bars.len(), neighbours) {
        if crossing.len() < ZEBRA_MIN_BARS {
            continue;
        }
        let members: Vec<&Bar> = crossing.iter().map(|&k| &bars[k]).collect();
        let Some((mut template, used)) = fit_crossing(xy, &members, widths) else {
            continue;
        };
        for &k in &used {
            for &s in &members[k].strips {
                drop[s] = true;
            }
        }
        extend_outward(&mut template, strips, &mut drop);
        fitted.push(template);
    }
    // Crossings seen from afar: each ray track crosses the bars as a row of short runs.
    let left: Vec<usize> = (0..strips.len()).filter(|&i| !drop[i]).collect();
    for (members, template) in track_crossings(strips, &left) {
        for k in members {
            drop[k] = true;
        }
        fitted.push(template);
    }
    let mut dropped = drop.iter();
    strips.retain(|_| !dropped.next().is_some_and(|&d| d));
    strips.extend(fitted.iter().flatten().copied());
    fitted
}

/// A run of one ray track across one bar: a strip this long (m, with its end pads)...
const RUN_M: (f64, f64) = (0.2, 0.7);
/// ...on a row whose runs lie within this (m) of one line.
const RUN_ROW_TOL_M: f64 = 0.25;
/// A run off its row's lattice by more than this (m) is not on it.
const RUN_LATTICE_TOL_M: f64 = 0.12;
/// Rows of one crossing have pitches this close (m).
const RUN_PITCH_TOL_M: f64 = 0.05;
/// Bars are at least this long (m): one lane, the narrowest crossing.
const ZEBRA_MIN_LEN_M: f64 = 3.0;
/// A crossing seen from afar: its bars run this far (m) beyond the outermost rows.
const ZEBRA_ROW_PAD_M: f64 = 0.25;

/// The crossing `template` (bars on a lattice, at least two) grown outward by the bars
/// beyond its outer ones that the scan saw from afar, one ray track along each: a bar
/// position a pitch further out holding point strips (not yet `drop`ped) parallel to the
/// bars, centred within half a bar width of it, and covering together at least
/// `OUTER_COVER` of the bars' length within their ends, becomes a bar of the template,
/// and its strips are dropped. At most `OUTER_MAX` bars are added on each side.
fn extend_outward(template: &mut Vec<Strip>, strips: &[Strip], drop: &mut [bool]) {
    const OUTER_COVER: f64 = 0.3;
    const OUTER_MAX: usize = 3;
    let (Some(&first), Some(&last)) = (template.first(), template.last()) else { return };
    if template.len() < 2 {
        return;
    }
    let (u, v) = (first.u, left(first.u));
    let pitch = dot(sub(last.c, first.c), v) / (template.len() - 1) as f64;
    let len = first.a1 - first.a0;
    for (edge, step) in [(last, pitch), (first, -pitch)] {
        let mut bar = edge;
        for _ in 0..OUTER_MAX {
            let c = [bar.c[0] + step * v[0], bar.c[1] + step * v[1]];
            let on: Vec<usize> = (0..strips.len())
                .filter(|&i| {
                    let s = &strips[i];
                    !drop[i] && parallel(s.u, u) && dot(sub(mid(s), c), v).abs() <= edge.half_w
                })
                .collect();
            let cover: f64 = on
                .iter()
                .map(|&i| {
                    let s = &strips[i];
                    let (p, q) = (dot(sub(s.point(s.a0, 0.0), c), u), dot(sub(s.point(s.a1, 0.0), c), u));
                    (edge.a1.min(p.max(q)) - edge.a0.max(p.min(q))).max(0.0)
                })
                .sum();
            if cover < OUTER_COVER * len {
                break;
            }
            for i in on {
                drop[i] = true;
            }
            bar = Strip { c, ..bar };
            if step > 0.0 {
                template.push(bar);
            } else {
                template.insert(0, bar);
            }
        }
    }
}

/// Crossings the scan saw only from afar, where each bar is hit by one or two ray tracks
/// and none gives a strip as wide as a bar: a track crosses the bars as a row of short
/// runs (`RUN_M` long, the bar's width) on one line, spaced by the bars' pitch. Rows of
/// at least `ZEBRA_MIN_BARS` runs on one lattice, and at least two such rows parallel,
/// within two bar lengths of each other, overlapping along (by half the shorter) and on
/// one common lattice (pitches within `RUN_PITCH_TOL_M`), are a crossing: bars
/// across the rows at the lattice (least squares over every run; missed ones in between
/// filled in), as wide as the runs' median length, spanning the rows plus
/// `ZEBRA_ROW_PAD_M` and at least `ZEBRA_MIN_LEN_M`. `among` indexes the strips not yet
/// taken; returns each crossing's runs (indices into `strips`) and its bars.
fn track_crossings(strips: &[Strip], among: &[usize]) -> Vec<(Vec<usize>, Vec<Strip>)> {
    let runs: Vec<usize> = among
        .iter()
        .copied()
        .filter(|&i| {
            let s = &strips[i];
            (RUN_M.0..=RUN_M.1).contains(&(s.a1 - s.a0)) && 2.0 * s.half_w < ZEBRA_MIN_BAR_M
        })
        .collect();
    let linked = |i: usize, j: usize| {
        let (a, b) = (&strips[runs[i]], &strips[runs[j]]);
        let d = sub(mid(b), mid(a));
        // A run's own axis is a few points' worth: the pair's mean axis.
        let bu = aligned(a.u, b.u);
        let u = unit([a.u[0] + bu[0], a.u[1] + bu[1]]);
        parallel(a.u, b.u)
            && dot(d, left(u)).abs() <= RUN_ROW_TOL_M
            && (ZEBRA_PITCH_M.0..=4.0 * ZEBRA_PITCH_M.1).contains(&dot(d, u).abs())
    };
    // Each row: its runs (indices into `strips`), its axis and its lattice along it.
    struct Row {
        runs: Vec<usize>,
        o: [f64; 2],
        u: [f64; 2],
        b0: f64,
        p: f64,
    }
    let row_of = |members: Vec<usize>| -> Option<Row> {
        // One sense for every row's axis, so rows' lattices compare.
        let u = aligned([1.0, 1e-9], strips[members[0]].u);
        let o = mid(&strips[members[0]]);
        let mut t: Vec<(f64, usize)> = members.iter().map(|&k| (dot(sub(mid(&strips[k]), o), u), k)).collect();
        t.sort_by(|a, b| a.0.total_cmp(&b.0));
        let spacings = sorted(
            t.windows(2).map(|w| w[1].0 - w[0].0).filter(|d| (ZEBRA_PITCH_M.0..=ZEBRA_PITCH_M.1).contains(d)).collect(),
        );
        let p0 = *spacings.get(spacings.len() / 2)?;
        let pairs: Vec<(f64, f64)> = t.iter().map(|&(x, _)| (((x - t[0].0) / p0).round(), x)).collect();
        if pairs.iter().map(|q| q.0 as i64).collect::<std::collections::BTreeSet<_>>().len() < ZEBRA_MIN_BARS {
            return None;
        }
        let (b0, p) = lattice(&pairs);
        let on = pairs.iter().all(|&(i, x)| (x - b0 - i * p).abs() <= RUN_LATTICE_TOL_M);
        (on && (ZEBRA_PITCH_M.0..=ZEBRA_PITCH_M.1).contains(&p)).then(|| Row {
            runs: t.iter().map(|q| q.1).collect(),
            o,
            u,
            b0,
            p,
        })
    };
    let rows: Vec<Row> = groups(runs.len(), linked)
        .into_iter()
        .filter(|g| g.len() >= ZEBRA_MIN_BARS)
        .filter_map(|g| row_of(g.into_iter().map(|k| runs[k]).collect()))
        .collect();
    // Rows of one crossing: parallel, near across, overlapping along, on one lattice.
    let same = |i: usize, j: usize| {
        let (a, b) = (&rows[i], &rows[j]);
        if !parallel(a.u, b.u) {
            return false;
        }
        let d = sub(b.o, a.o);
        let across = dot(d, left(a.u)).abs();
        let (along, p) = (dot(d, a.u), 0.5 * (a.p + b.p));
        let phase = (along + b.b0 - a.b0) / p;
        // Overlapping along: the spans of their runs on a's axis.
        let span = |r: &Row| {
            r.runs.iter().fold((f64::MAX, f64::MIN), |(lo, hi), &k| {
                let t = dot(sub(mid(&strips[k]), a.o), a.u);
                (lo.min(t), hi.max(t))
            })
        };
        let ((alo, ahi), (blo, bhi)) = (span(a), span(b));
        let overlap = ahi.min(bhi) - alo.max(blo);
        across <= 2.0 * ZEBRA_MIN_LEN_M
            && (a.p - b.p).abs() <= RUN_PITCH_TOL_M
            && overlap >= 0.5 * (ahi - alo).min(bhi - blo)
            && (phase - phase.round()).abs() * p <= RUN_LATTICE_TOL_M
    };
    let mut out = Vec::new();
    for group in groups(rows.len(), same) {
        if group.len() < 2 {
            continue;
        }
        let (o, u) = (rows[group[0]].o, rows[group[0]].u);
        let v = left(u);
        let (b0, p) = (rows[group[0]].b0, rows[group[0]].p);
        let members: Vec<usize> = group.iter().flat_map(|&r| rows[r].runs.iter().copied()).collect();
        let at: Vec<([f64; 2], f64)> = members
            .iter()
            .map(|&k| {
                let s = &strips[k];
                let d = sub(mid(s), o);
                ([dot(d, u), dot(d, v)], s.a1 - s.a0)
            })
            .collect();
        let pairs: Vec<(f64, f64)> = at.iter().map(|(x, _)| (((x[0] - b0) / p).round(), x[0])).collect();
        let (b0, p) = lattice(&pairs);
        if !(ZEBRA_PITCH_M.0..=ZEBRA_PITCH_M.1).contains(&p) {
            continue;
        }
        let (lo_i, hi_i) = pairs.iter().fold((f64::MAX, f64::MIN), |(lo, hi), q| (lo.min(q.0), hi.max(q.0)));
        let width = sorted(at.iter().map(|x| x.1).collect());
        let width = quantile(&width, 0.5).clamp(ZEBRA_MIN_BAR_M, 0.8 * p);
        let (mut a0, mut a1) = at.iter().fold((f64::MAX, f64::MIN), |(lo, hi), x| (lo.min(x.0[1]), hi.max(x.0[1])));
        a0 -= ZEBRA_ROW_PAD_M;
        a1 += ZEBRA_ROW_PAD_M;
        let grow = (ZEBRA_MIN_LEN_M - (a1 - a0)).max(0.0) / 2.0;
        let (a0, a1) = (a0 - grow, a1 + grow);
        let bars = (lo_i as i64..=hi_i as i64)
            .map(|i| {
                let b = b0 + i as f64 * p;
                Strip { c: [o[0] + b * u[0], o[1] + b * u[1]], u: v, a0, a1, half_w: 0.5 * width }
            })
            .collect();
        out.push((members, bars));
    }
    out
}

/// The least-squares line `b = b₀ + i·p` through `(i, b)` pairs (at least two distinct
/// `i`): `(b₀, p)`.
fn lattice(pairs: &[(f64, f64)]) -> (f64, f64) {
    let n = pairs.len() as f64;
    let (mi, mb) = pairs.iter().fold((0.0, 0.0), |s, c| (s.0 + c.0 / n, s.1 + c.1 / n));
    let sii: f64 = pairs.iter().map(|c| (c.0 - mi).powi(2)).sum();
    let sib: f64 = pairs.iter().map(|c| (c.0 - mi) * (c.1 - mb)).sum();
    let p = sib / sii;
    (mb - p * mi, p)
}

/// The template strips of one crossing, or `None` when its bars do not sit on a lattice.
fn fit_crossing(xy: &[[f64; 2]], bars: &[&Bar], widths: &[f64]) -> Option<(Vec<Strip>, Vec<usize>)> {
    let u0 = bars[0].u;
    let u = unit(bars.iter().fold([0.0; 2], |s, b| {
        let w = b.a1 - b.a0;
        let v = aligned(u0, b.u);
        [s[0] + w * v[0], s[1] + w * v[1]]
    }));
    let v = left(u);
    let o = bars[0].c;
    // Bar centres across, on the lattice b₀ + i·p: the pitch is the median spacing of
    // neighbours in the pitch range; the lattice is the one through some bar that the most
    // bars fit (within 12 cm), refitted by least squares on those. Bars off it (a double
    // centre line running through the crossing, a bar's stray piece) stay as they were.
    let across: Vec<f64> = bars.iter().map(|b| dot(sub(b.c, o), v)).collect();
    let by_across = sorted(across.clone());
    let spacings = sorted(
        by_across.windows(2).map(|w| w[1] - w[0]).filter(|d| (ZEBRA_PITCH_M.0..=ZEBRA_PITCH_M.1).contains(d)).collect(),
    );
    if spacings.is_empty() {
        return None;
    }
    let p0 = spacings[spacings.len() / 2];
    let fits = |r: f64| -> Vec<usize> {
        (0..bars.len())
            .filter(|&k| {
                let t = (across[k] - r) / p0;
                (t - t.round()).abs() * p0 <= 0.12
            })
            .collect()
    };
    let r = across.iter().copied().max_by_key(|&r| fits(r).len()).expect("a crossing has bars");
    let mut inliers = fits(r);
    // One bar per lattice index: the closest.
    inliers.sort_by(|&a, &b| {
        let (ia, ib) = (((across[a] - r) / p0).round(), ((across[b] - r) / p0).round());
        let (ea, eb) = ((across[a] - r - ia * p0).abs(), (across[b] - r - ib * p0).abs());
        ia.total_cmp(&ib).then(ea.total_cmp(&eb))
    });
    inliers.dedup_by_key(|k| ((across[*k] - r) / p0).round() as i64);
    if inliers.len() < ZEBRA_MIN_BARS {
        return None;
    }
    let first = ((across[inliers[0]] - r) / p0).round();
    let index: Vec<f64> = inliers.iter().map(|&k| ((across[k] - r) / p0).round() - first).collect();
    let at: Vec<f64> = inliers.iter().map(|&k| across[k]).collect();
    let (b0, p) = lattice(&index.iter().copied().zip(at.iter().copied()).collect::<Vec<_>>());
    if !(ZEBRA_PITCH_M.0..=ZEBRA_PITCH_M.1).contains(&p) {
        return None;
    }
    let bars: Vec<&Bar> = inliers.iter().map(|&k| bars[k]).collect();
    let (lo_a, hi_a) = bars.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), b| {
        let t = dot(sub(b.c, o), u);
        (lo.min(t + b.a0), hi.max(t + b.a1))
    });
    let (mut u, mut v, mut b0, mut p) = (u, v, b0, p);
    let (first, last) = (0i64, index[index.len() - 1] as i64);
    // Refined on the points, three rounds: each point goes to its nearest lattice bar
    // (within 0.3 pitch across); the axis is the principal axis of the points about their
    // own bar's mean (pooled over the bars seen: ≥ 10 points over a quarter of the
    // crossing's length; the bars' common direction from thousands of points instead of a
    // few strips); the lattice is refitted to those bars' centres across (the middle of
    // each bar's 5th–95th percentiles). Adding bars beyond the outer ones where points
    // lie one pitch out was tried: it found the crossings' missed end bars and as many
    // that are not there (IoU 0.670 → 0.654 on the demo drive).
    let assign = |u: [f64; 2], v: [f64; 2], b0: f64, p: f64, first: i64, last: i64| {
        let mut by_bar: std::collections::BTreeMap<i64, Vec<[f64; 2]>> = Default::default();
        for q in xy {
            let d = sub(*q, o);
            let (a, b) = (dot(d, u), dot(d, v));
            let i = ((b - b0) / p).round();
            if a < lo_a - 0.5 || a > hi_a + 0.5 || (i as i64) < first || (i as i64) > last {
                continue;
            }
            if (b - b0 - i * p).abs() <= 0.3 * p {
                by_bar.entry(i as i64).or_default().push([a, b]);
            }
        }
        by_bar
    };
    let enough = |ab: &[[f64; 2]]| {
        let (lo, hi) = ab.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), q| (lo.min(q[0]), hi.max(q[0])));
        ab.len() >= 10 && hi - lo >= 0.25 * (hi_a - lo_a)
    };
    for _ in 0..3 {
        let by_bar = assign(u, v, b0, p, first, last);
        let seen: Vec<(i64, &Vec<[f64; 2]>)> =
            by_bar.iter().filter(|(i, ab)| (first..=last).contains(*i) && enough(ab)).map(|(i, ab)| (*i, ab)).collect();
        if seen.len() < ZEBRA_MIN_BARS {
            return None;
        }
        // Pooled within-bar scatter, in the (u, v) frame.
        let (mut saa, mut sab, mut sbb) = (0.0, 0.0, 0.0);
        for (_, ab) in &seen {
            let n = ab.len() as f64;
            let m = ab.iter().fold([0.0; 2], |s, q| [s[0] + q[0] / n, s[1] + q[1] / n]);
            for q in ab.iter() {
                let (da, db) = (q[0] - m[0], q[1] - m[1]);
                saa += da * da;
                sab += da * db;
                sbb += db * db;
            }
        }
        let t = 0.5 * (2.0 * sab).atan2(saa - sbb);
        let (nu, nv) = {
            let w = [t.cos() * u[0] + t.sin() * v[0], t.cos() * u[1] + t.sin() * v[1]];
            let w = aligned(u, unit(w));
            (w, left(w))
        };
        // Bar centres across in the turned frame, and the lattice through them.
        let centres: Vec<(f64, f64)> = seen
            .iter()
            .map(|(i, ab)| {
                let across = sorted(
                    ab.iter()
                        .map(|q| {
                            let x = [o[0] + q[0] * u[0] + q[1] * v[0], o[1] + q[0] * u[1] + q[1] * v[1]];
                            dot(sub(x, o), nv)
                        })
                        .collect(),
                );
                (*i as f64, 0.5 * (quantile(&across, 0.05) + quantile(&across, 0.95)))
            })
            .collect();
        let (nb0, np) = lattice(&centres);
        if !(ZEBRA_PITCH_M.0..=ZEBRA_PITCH_M.1).contains(&np) {
            return None;
        }
        (u, v, p, b0) = (nu, nv, np, nb0);
    }
    // Every point over the crossing, by bar: its offset from its bar's lattice centre.
    let by_bar = assign(u, v, b0, p, first, last);
    let mut offsets = Vec::new();
    let mut ends = Vec::new();
    for (&i, ab) in by_bar.range(first..=last) {
        offsets.extend(ab.iter().map(|q| q[1] - b0 - i as f64 * p));
        if enough(ab) {
            ends.push(ab.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), q| (lo.min(q[0]), hi.max(q[0]))));
        }
    }
    if offsets.len() < 20 || ends.is_empty() {
        return None;
    }
    let offsets = sorted(offsets);
    // The offsets fill the bar evenly: its width from the 5th–95th percentiles (robust to
    // a tenth of stray points), as for a uniform spread, is a few centimetres off (the
    // ray tracks sample it, 3–4 per bar): the template's bar width is the standard one
    // nearest it (`MarkingConfig::zebra_bar_widths_m`).
    let (rlo, rhi) = (quantile(&offsets, 0.05), quantile(&offsets, 0.95));
    let measured = ((rhi - rlo) / 0.9).clamp(ZEBRA_MIN_BAR_M, 0.8 * p);
    let width =
        widths.iter().copied().min_by(|a, b| (a - measured).abs().total_cmp(&(b - measured).abs())).unwrap_or(measured);
    let shift = 0.5 * (rlo + rhi);
    let a0 = sorted(ends.iter().map(|e| e.0).collect());
    let a1 = sorted(ends.iter().map(|e| e.1).collect());
    let (a0, a1) = (a0[a0.len() / 2], a1[a1.len() / 2]);
    let template = (first..=last)
        .map(|i| {
            let b = b0 + i as f64 * p + shift;
            Strip { c: [o[0] + b * v[0], o[1] + b * v[1]], u, a0, a1, half_w: 0.5 * width }
        })
        .collect();
    Some((template, inliers))
}

#[cfg(test)]
mod tests {
    use crate::markings::{markings, MarkingConfig};

    /// A crossing of 0.45 m bars every 1.05 m, 4 m long along x, sampled by ray tracks
    /// along x every 0.13 m (3–4 per bar, at a different phase on each) and profiles every
    /// 0.05 m; the bar at index 3 is never hit.
    fn crossing() -> Vec<[f64; 3]> {
        let mut pts = Vec::new();
        let mut y: f64 = -0.3;
        while y < 7.0 {
            let i = ((y + 0.225) / 1.05).floor();
            let r = y - i * 1.05;
            if (0.0..=6.0).contains(&i) && i != 3.0 && r.abs() <= 0.225 {
                let mut x = 0.0;
                while x <= 4.0 {
                    pts.push([x, y, 0.0]);
                    x += 0.05;
                }
            }
            y += 0.13;
        }
        pts
    }

    /// IoU of `cells` (of size `c`) against the cells whose centre `truth` holds, over
    /// `ix` × `iy` (half-open), and the cells of both.
    fn cell_iou(
        cells: &[(i64, i64)],
        c: f64,
        truth: impl Fn(f64, f64) -> bool,
        ix: (i64, i64),
        iy: (i64, i64),
    ) -> (f64, usize) {
        let got: std::collections::HashSet<(i64, i64)> = cells.iter().copied().collect();
        let (mut inter, mut union) = (0, 0);
        for j in iy.0..iy.1 {
            for i in ix.0..ix.1 {
                let (x, y) = ((i as f64 + 0.5) * c, (j as f64 + 0.5) * c);
                let (t, p) = (truth(x, y), got.contains(&(i, j)));
                inter += usize::from(t && p);
                union += usize::from(t || p);
            }
        }
        (inter as f64 / union as f64, inter)
    }

    #[test]
    fn a_sparsely_hit_crossing_becomes_its_template() {
        let pts = crossing();
        let cfg = MarkingConfig::default();
        let m = markings(&pts, None, &cfg).expect("markings");
        assert_eq!(m.stats.zebras, 1, "{:?}", m.stats);
        // Cells of the true bars (all seven) against the mesh's cells.
        let c = cfg.cell_m;
        let truth = |x: f64, y: f64| {
            let i = ((y + 0.225) / 1.05).floor();
            (0.0..=6.0).contains(&i) && (y - i * 1.05).abs() <= 0.225 && (0.0..=4.0).contains(&x)
        };
        let (iou, inter) = cell_iou(&m.cells, c, truth, (-10, 50), (-10, 80));
        assert!(iou >= 0.85, "IoU {iou:.3}");
        // Without the template the missed bar stays missing and the widths are the tracks'.
        let plain = markings(&pts, None, &MarkingConfig { zebra_template: false, ..cfg }).expect("markings");
        let plain_cells: std::collections::HashSet<(i64, i64)> = plain.cells.iter().copied().collect();
        let plain_inter = plain_cells.iter().filter(|k| truth((k.0 as f64 + 0.5) * c, (k.1 as f64 + 0.5) * c)).count();
        println!("crossing: template IoU {iou:.3} ({inter} cells of the truth), without it {plain_inter} cells");
        assert!(plain_inter < inter, "{plain_inter} vs {inter}");
    }

    #[test]
    fn outer_bars_seen_by_one_track_join_the_crossing() {
        // Bars 0–4 as in `crossing` (3–4 tracks each); bars 5 and 6, far across the road,
        // hit by one track each 10 cm off their centre lines, and a 0.8 m piece of line a
        // pitch beyond bar 6 (too short to be a bar).
        let mut pts: Vec<[f64; 3]> = crossing().into_iter().filter(|p| p[1] < 4.5).collect();
        for (y, x1) in [(5.25 - 0.1, 4.0), (6.3 - 0.1, 4.0), (7.35, 0.8)] {
            let mut x = 0.0;
            while x <= x1 {
                pts.push([x, y, 0.0]);
                x += 0.05;
            }
        }
        let cfg = MarkingConfig::default();
        let m = markings(&pts, None, &cfg).expect("markings");
        assert_eq!(m.stats.zebras, 1, "{:?}", m.stats);
        let c = cfg.cell_m;
        let bar = |lo: f64, hi: f64| {
            move |x: f64, y: f64| {
                let i = ((y + 0.225) / 1.05).floor();
                (lo..=hi).contains(&i) && (y - i * 1.05).abs() <= 0.225 && (0.0..=4.0).contains(&x)
            }
        };
        let (outer, _) = cell_iou(&m.cells, c, bar(5.0, 6.0), (-10, 50), (50, 69));
        let (all, _) = cell_iou(&m.cells, c, bar(0.0, 6.0), (-10, 50), (-10, 69));
        println!("outer bars: IoU {outer:.3}, all seven {all:.3}");
        // Measured 0.80 and 0.91: the bars are full template bars, the width the tracks'
        // sampling gives (the standard 0.40 m nearest) a cell row short of the true 0.45.
        // A one-track strip alone covers a third of its bar.
        assert!(outer >= 0.75, "the one-track bars are template bars: IoU {outer:.3}");
        assert!(all >= 0.85, "IoU {all:.3}");
        // The short piece beyond stays a line: no eighth bar.
        let eighth = m.cells.iter().filter(|k| k.1 as f64 * c > 7.2 && k.0 as f64 * c > 1.0).count();
        assert_eq!(eighth, 0, "no bar grown from the 0.8 m piece");
    }

    /// Three ray tracks along x (slightly slanted) crossing seven 0.45 m bars that run
    /// along y (1.05 m apart, 4 m long), a point every 0.15 m: three points per bar and
    /// track, no strip as wide as a bar.
    fn far_crossing(runs_at: impl Fn(usize, f64) -> bool) -> Vec<[f64; 3]> {
        let mut pts = Vec::new();
        for (k, y0) in [0.7, 2.0, 3.3].into_iter().enumerate() {
            let mut x = -0.3 + 0.05 * k as f64;
            while x < 7.0 {
                let i = ((x + 0.225) / 1.05).floor();
                if (0.0..=6.0).contains(&i) && (x - i * 1.05).abs() <= 0.225 && runs_at(k, x) {
                    pts.push([x, y0 + 0.02 * x, 0.0]);
                }
                x += 0.15;
            }
        }
        pts
    }

    #[test]
    fn a_crossing_seen_from_afar_is_found_from_its_track_rows() {
        // The middle track misses bar 3.
        let pts = far_crossing(|k, x| !(k == 1 && (x - 3.15).abs() < 0.3));
        let cfg = MarkingConfig::default();
        let m = markings(&pts, None, &cfg).expect("markings");
        assert_eq!(m.stats.zebras, 1, "{:?}", m.stats);
        let c = cfg.cell_m;
        let truth = |x: f64, y: f64| {
            let i = ((x + 0.225) / 1.05).floor();
            (0.0..=6.0).contains(&i) && (x - i * 1.05).abs() <= 0.225 && (0.0..=4.0).contains(&y)
        };
        let iou = |cells: &[(i64, i64)]| cell_iou(cells, c, truth, (-20, 160), (-20, 100)).0;
        let plain = markings(&pts, None, &MarkingConfig { zebra_template: false, ..cfg }).expect("markings");
        let (with, without) = (iou(&m.cells), iou(&plain.cells));
        println!("crossing from afar: template IoU {with:.3}, runs alone {without:.3}");
        // Bars of at least 3 m across the rows' 2.7 m of the true 4 m.
        assert!(with >= 0.65 && with > without + 0.4, "IoU {with:.3} (runs alone {without:.3})");

        // Runs not on one lattice (spacings 0.75, 1.25, 0.75 m) are no crossing.
        let mut pts = Vec::new();
        for y in [0.7, 2.0] {
            for x0 in [0.0, 0.75, 2.0, 2.75] {
                for k in 0..3 {
                    pts.push([x0 + 0.15 * f64::from(k), y, 0.0]);
                }
            }
        }
        let m = markings(&pts, None, &MarkingConfig::default()).expect("markings");
        assert_eq!(m.stats.zebras, 0, "{:?}", m.stats);
    }

    #[test]
    fn parallel_lines_are_not_a_crossing() {
        // Three 15 cm lines 1 m apart (lane lines) are too narrow to be bars.
        let mut pts = Vec::new();
        for k in 0..3 {
            for t in 0..200 {
                for dy in [-0.05, 0.0, 0.05] {
                    pts.push([f64::from(t) * 0.05, f64::from(k) + dy, 0.0]);
                }
            }
        }
        let m = markings(&pts, None, &MarkingConfig::default()).expect("markings");
        assert_eq!(m.stats.zebras, 0);
    }
}
