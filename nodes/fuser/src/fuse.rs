//! The fusion pipeline of paper §4: register the image cloud (source) onto the laser cloud
//! (target) and concatenate them.
//!
//! 1. **Preprocess.** Points with a NaN or infinite coordinate are dropped and counted per
//!    cloud. Both clouds are shifted by the centre of the target's bounding box (a map tile
//!    at UTM coordinates keeps its millimetres); every step works in that frame and the
//!    report converts back.
//! 2. **Coarse** ([`crate::coarse`]) on all points of all classes, unless disabled (then the
//!    initial transform is the start). An ambiguous or unsupported result makes the report
//!    degenerate.
//! 3. **Fine, all classes**: ICP of both clouds voxel-downsampled to `fine.voxel_m`. Its
//!    transform is the report's `transform_target_from_source`. It pairing fewer than
//!    `min_fitness` of the source means no overlap; a direction the scene does not
//!    constrain (one plane) means a degenerate scene: both make the report degenerate.
//! 4. **Fine, per class** (`per_class` and both clouds labelled), each starting from step 3:
//!    - road (`road.classes`): the source road thinned by a voxel grid to `keep_fraction` of
//!      its points (default: to the target road's count when it has more), ICP onto the
//!      full target road. A road fixes only height, roll and pitch,
//!      so only those move (`road.free`, default `vertical`); yaw and the horizontal shift
//!      keep step 3's values (see [`crate::icp`]), which is why the class steps start from
//!      the all-class result rather than the coarse one. (Left free, a crowned road's weak
//!      yaw information moved the test world's road by 0.07° and 5 cm.);
//!    - façades ([`crate::facade`]) extracted from the building class of both clouds, ICP
//!      from the road result moving only yaw and the horizontal shift (`facade.free`,
//!      default `horizontal`: walls say little about height, and the two sensors see their
//!      feet and tops differently; left free, the test world's façades moved 4–9 cm in z);
//!    - the road transform moves the source road points, the façade transform every other
//!      source point (poles, trees and vegetation are too few or irregular to register on
//!      their own). A class step that cannot run, or pairs too little, leaves its points on
//!      the all-class transform and says why.
//! 5. **Output**: the finite target points, then the finite source points moved, every
//!    attribute kept (normals rotated), with an extra `fused_from` column: 0 = target,
//!    1 = source.
//!
//! Timings come from an injected [`Stopwatch`]; they are reported and never read by the
//! algorithm, so the output depends on the inputs and the configuration only.

use std::collections::BTreeMap;
use std::time::Instant;

use nalgebra::{Isometry3, Vector3};
use tjy_cloud::voxel::voxel_centroids;
use tjy_cloud::{Cloud, Scalar};

use crate::coarse::coarse_register;
use crate::config::FuseConfig;
use crate::facade::extract_facades;
use crate::icp::{icp, Directions, IcpOptions, IcpTarget};
use crate::report::{ClassTransforms, CoarseReport, Dropped, FineReport, FuseReport, Points};
use crate::transform::{apply, from_local_frame, to_local_frame, to_rows};
use crate::{CloudRole, FuseError};

/// The name of the output column that says which cloud a point came from.
pub const FUSED_FROM: &str = "fused_from";

/// A source of elapsed seconds, for the report's timings only.
pub trait Stopwatch {
    fn elapsed_s(&self) -> f64;
}

/// Wall-clock seconds since [`WallClock::start`] (what the command and the node use).
#[derive(Debug, Clone, Copy)]
pub struct WallClock(Instant);

impl WallClock {
    pub fn start() -> Self {
        WallClock(Instant::now())
    }
}

impl Stopwatch for WallClock {
    fn elapsed_s(&self) -> f64 {
        self.0.elapsed().as_secs_f64()
    }
}

/// Always 0: reports with all-zero timings (tests that compare whole reports).
#[derive(Debug, Clone, Copy, Default)]
pub struct NoClock;

impl Stopwatch for NoClock {
    fn elapsed_s(&self) -> f64 {
        0.0
    }
}

/// The result of [`fuse`].
#[derive(Debug, Clone)]
pub struct Fused {
    /// Target points, then source points in the target frame (see the module docs).
    pub cloud: Cloud,
    pub report: FuseReport,
    /// The all-class transform, and those applied to road and non-road source points.
    pub target_from_source: Isometry3<f64>,
    pub road_target_from_source: Isometry3<f64>,
    pub non_road_target_from_source: Isometry3<f64>,
}

/// Stage timer over the injected stopwatch.
struct Timings<'a> {
    clock: &'a dyn Stopwatch,
    start: f64,
    last: f64,
    out: BTreeMap<String, f64>,
}

impl<'a> Timings<'a> {
    fn new(clock: &'a dyn Stopwatch) -> Self {
        let t = clock.elapsed_s();
        Timings { clock, start: t, last: t, out: BTreeMap::new() }
    }

    fn mark(&mut self, stage: &str) {
        let now = self.clock.elapsed_s();
        self.out.insert(stage.to_string(), now - self.last);
        self.last = now;
    }

    fn finish(mut self) -> BTreeMap<String, f64> {
        let now = self.clock.elapsed_s();
        self.out.insert("total".to_string(), now - self.start);
        self.out
    }
}

/// Registers `source` onto `target` and concatenates them (see the module docs).
///
/// # Errors
/// [`FuseError::MalformedCloud`] for a cloud whose columns disagree in length;
/// [`FuseError::TooFewPoints`] when a cloud has fewer than `min_points` finite points (or
/// too few after downsampling); [`FuseError::InvalidParameter`] /
/// [`FuseError::InvalidTransform`] for a bad configuration. Geometric failures (no overlap,
/// one plane, a symmetric scene) are not errors: see [`FuseReport::degenerate`].
pub fn fuse(source: &Cloud, target: &Cloud, config: &FuseConfig, clock: &dyn Stopwatch) -> Result<Fused, FuseError> {
    let mut timings = Timings::new(clock);
    config.check()?;
    for (cloud, c) in [(CloudRole::Source, source), (CloudRole::Target, target)] {
        c.check().map_err(|error| FuseError::MalformedCloud { cloud, error })?;
    }

    // 1. Preprocess.
    let finite =
        |c: &Cloud| -> Vec<usize> { (0..c.len()).filter(|&i| c.xyz[i].iter().all(|v| v.is_finite())).collect() };
    let (src_index, tgt_index) = (finite(source), finite(target));
    let dropped = Dropped {
        source_non_finite: source.len() - src_index.len(),
        target_non_finite: target.len() - tgt_index.len(),
    };
    for (cloud, n) in [(CloudRole::Source, src_index.len()), (CloudRole::Target, tgt_index.len())] {
        if n < config.min_points {
            return Err(FuseError::TooFewPoints { cloud, step: "fusion", points: n, needed: config.min_points });
        }
    }
    let offset = target.bounds().map_or([0.0; 3], |(lo, hi)| std::array::from_fn(|d| 0.5 * (lo[d] + hi[d])));
    let local = |c: &Cloud, idx: &[usize]| -> Vec<[f64; 3]> {
        idx.iter().map(|&i| std::array::from_fn(|d| c.xyz[i][d] - offset[d])).collect()
    };
    let (src, tgt) = (local(source, &src_index), local(target, &tgt_index));
    let init = to_local_frame(&config.init()?, offset);
    timings.mark("preprocess");

    // 2. Coarse.
    let mut reasons: Vec<String> = Vec::new();
    let (start, coarse_report) = if config.coarse.enabled {
        let r = coarse_register(&src, &tgt, &config.coarse_options(&init, offset))?;
        if let Some(why) = &r.degenerate {
            reasons.push(format!("coarse: {why}"));
        }
        let t = if r.best.inliers > 0 { r.best.target_from_source } else { init };
        (t, CoarseReport::from_result(&r, config.coarse.voxel_m, &from_local_frame(&t, offset)))
    } else {
        (init, CoarseReport::disabled(config.coarse.voxel_m))
    };
    timings.mark("coarse");

    // 3. Fine, all classes.
    let opts = config.icp_options();
    let sv = voxel_centroids(&src, config.fine.voxel_m)?.points;
    let tv = voxel_centroids(&tgt, config.fine.voxel_m)?.points;
    let all = icp(&sv, &IcpTarget::new(&tv, opts.neighbours)?, &start, &opts)?;
    let t_all = all.target_from_source;
    let mut fine = vec![FineReport::ran("all", opts.method, &all, &from_local_frame(&t_all, offset))];
    if all.fitness < config.min_fitness {
        reasons.push(format!(
            "no overlap: the all-class ICP paired {:.1}% of the source points ({:.1}% needed)",
            100.0 * all.fitness,
            100.0 * config.min_fitness
        ));
    }
    if all.unconstrained > 0 {
        reasons.push(format!(
            "the scene constrains only {} of 6 directions (a single plane or a corridor); the others kept their start value",
            6 - all.unconstrained
        ));
    }
    timings.mark("fine_all");

    // 4. Fine, per class.
    let labels = match (&source.label, &target.label) {
        (Some(s), Some(t)) if config.per_class => Some((s, t)),
        _ => None,
    };
    let (mut t_road, mut t_non_road) = (t_all, t_all);
    if let Some((src_labels, tgt_labels)) = labels {
        let pick = |pts: &[[f64; 3]], idx: &[usize], labels: &[u8], classes: &[u8]| -> Vec<[f64; 3]> {
            pts.iter().zip(idx).filter(|(_, &i)| classes.contains(&labels[i])).map(|(p, _)| *p).collect()
        };
        let classes = &config.road.classes;
        let src_road = pick(&src, &src_index, src_labels, classes);
        let tgt_road = pick(&tgt, &tgt_index, tgt_labels, classes);
        let fraction = config
            .road
            .keep_fraction
            .unwrap_or_else(|| (tgt_road.len() as f64 / src_road.len().max(1) as f64).clamp(1e-6, 1.0));
        let src_road = thin_to_fraction(&src_road, fraction)?;
        let (report, t) = class_step(
            "road_surface",
            &src_road,
            &tgt_road,
            config.road.min_points,
            config.road.free,
            &t_all,
            config,
            offset,
        )?;
        fine.push(report);
        t_road = t;
        timings.mark("fine_road");

        let classes = &config.facade.classes;
        let voxel = config.facade.voxel_m.unwrap_or(config.fine.voxel_m);
        let src_f = extract_facades(&pick(&src, &src_index, src_labels, classes), voxel, &config.facade)?;
        let tgt_f = extract_facades(&pick(&tgt, &tgt_index, tgt_labels, classes), voxel, &config.facade)?;
        let (report, t) = class_step(
            "building_facade",
            &src_f.points,
            &tgt_f.points,
            config.facade.min_points,
            config.facade.free,
            &t_road,
            config,
            offset,
        )?;
        fine.push(report);
        t_non_road = t;
        timings.mark("fine_facade");
    }

    // 5. Output.
    let g_all = from_local_frame(&t_all, offset);
    let g_road = from_local_frame(&t_road, offset);
    let g_non_road = from_local_frame(&t_non_road, offset);
    let mut moved = source.clone();
    moved.retain_indices(|i| is_finite_point(source, i));
    let moved_labels = moved.label.clone();
    let road_classes = &config.road.classes;
    let transform_of = |i: usize| -> &Isometry3<f64> {
        match (&labels, &moved_labels) {
            (Some(_), Some(l)) if road_classes.contains(&l[i]) => &g_road,
            (Some(_), _) => &g_non_road,
            _ => &g_all,
        }
    };
    for (i, p) in moved.xyz.iter_mut().enumerate() {
        *p = apply(transform_of(i), *p);
    }
    if let Some(normals) = moved.normals.as_mut() {
        for (i, n) in normals.iter_mut().enumerate() {
            let r = transform_of(i).rotation * Vector3::new(f64::from(n[0]), f64::from(n[1]), f64::from(n[2]));
            *n = [r.x as f32, r.y as f32, r.z as f32];
        }
    }
    let mut kept_target = target.clone();
    kept_target.retain_indices(|i| is_finite_point(target, i));
    kept_target.set_extra(FUSED_FROM, Scalar::U8, vec![0.0; kept_target.len()]);
    moved.set_extra(FUSED_FROM, Scalar::U8, vec![1.0; moved.len()]);
    let cloud = Cloud::concat(vec![kept_target, moved]);
    timings.mark("apply");

    let degenerate = !reasons.is_empty();
    let report = FuseReport {
        transform_target_from_source: to_rows(&g_all),
        transforms: labels.map(|_| ClassTransforms { road: to_rows(&g_road), non_road: to_rows(&g_non_road) }),
        coarse: coarse_report,
        fine,
        degenerate,
        reason: degenerate.then(|| reasons.join("; ")),
        timings_s: timings.finish(),
        dropped,
        points: Points { source: source.len(), target: target.len(), output: cloud.len() },
        config: config.clone(),
    };
    Ok(Fused {
        cloud,
        report,
        target_from_source: g_all,
        road_target_from_source: g_road,
        non_road_target_from_source: g_non_road,
    })
}

fn is_finite_point(c: &Cloud, i: usize) -> bool {
    c.xyz[i].iter().all(|v| v.is_finite())
}

/// One class step from `t_all` (points and transforms in the working frame, shifted by
/// `-offset`), moving only the `free` directions: its report (transform in the input
/// frame) and the transform its points get (`t_all` when the step cannot run).
#[allow(clippy::too_many_arguments)]
fn class_step(
    class: &str,
    src: &[[f64; 3]],
    tgt: &[[f64; 3]],
    min_points: usize,
    free: Directions,
    t_all: &Isometry3<f64>,
    config: &FuseConfig,
    offset: [f64; 3],
) -> Result<(FineReport, Isometry3<f64>), FuseError> {
    let opts = IcpOptions { free, ..config.icp_options() };
    let min_points = min_points.max(3);
    if src.len() < min_points || tgt.len() < min_points {
        let why = format!(
            "too few points ({} source, {} target; {} needed): the all-class transform is applied",
            src.len(),
            tgt.len(),
            min_points
        );
        return Ok((FineReport::skipped(class, opts.method, src.len(), tgt.len(), why), *t_all));
    }
    let r = icp(src, &IcpTarget::new(tgt, opts.neighbours)?, t_all, &opts)?;
    let mut report = FineReport::ran(class, opts.method, &r, &from_local_frame(&r.target_from_source, offset));
    if r.fitness < config.min_fitness {
        report.skipped = Some(format!(
            "paired {:.1}% of its points ({:.1}% needed): the all-class transform is applied",
            100.0 * r.fitness,
            100.0 * config.min_fitness
        ));
        return Ok((report, *t_all));
    }
    Ok((report, r.target_from_source))
}

/// `points` voxel-downsampled to about `fraction` of their number: the leaf is found by
/// bisection in log scale (24 steps at most, stopping within 5 % of the target count).
///
/// # Errors
/// [`FuseError::Geom`] when a leaf is too small for the coordinates.
pub fn thin_to_fraction(points: &[[f64; 3]], fraction: f64) -> Result<Vec<[f64; 3]>, FuseError> {
    if fraction >= 1.0 || points.len() < 2 {
        return Ok(points.to_vec());
    }
    let want = ((points.len() as f64 * fraction).round() as usize).max(1);
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in points {
        for d in 0..3 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    let extent = (0..3).map(|d| hi[d] - lo[d]).fold(0.0, f64::max);
    if extent.is_nan() || extent <= 0.0 {
        return Ok(vec![points[0]]);
    }
    let (mut small, mut large) = ((extent * 1e-6).ln(), (extent * 2.0).ln());
    let mut best: Option<(usize, Vec<[f64; 3]>)> = None;
    for _ in 0..24 {
        let leaf = (0.5 * (small + large)).exp();
        let v = voxel_centroids(points, leaf)?.points;
        let miss = v.len().abs_diff(want);
        if v.len() > want {
            small = leaf.ln();
        } else {
            large = leaf.ln();
        }
        if best.as_ref().is_none_or(|(m, _)| miss < *m) {
            best = Some((miss, v));
        }
        if miss * 20 <= want {
            break;
        }
    }
    Ok(best.map(|(_, v)| v).unwrap_or_default())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thinning_hits_the_fraction() {
        let pts: Vec<[f64; 3]> =
            (0..200).flat_map(|i| (0..100).map(move |j| [i as f64 * 0.01, j as f64 * 0.01, 0.0])).collect();
        let thin = thin_to_fraction(&pts, 0.05).unwrap();
        let want = 1000.0;
        assert!((thin.len() as f64 - want).abs() <= 0.1 * want, "{}", thin.len());
        assert_eq!(thin_to_fraction(&pts, 1.0).unwrap().len(), pts.len());
        assert_eq!(thin_to_fraction(&[[1.0; 3]; 10], 0.5).unwrap().len(), 1);
    }
}
