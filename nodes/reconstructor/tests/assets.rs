//! Plant, pole and building assets against the test world's ground truth, plus the
//! template library, the footprint geometry and degenerate inputs.
//!
//! The world test builds a labelled cloud in-process from `tjy_drive_sim`: the true hit
//! points of a simulated IP-S2 drive (`RayTruth`, label and instance per point, what
//! `truth/drive_rays.ply` holds) plus a top-down cast every 0.1 m over the whole scene
//! (what `truth/reference_top.ply` holds at that spacing: the UAV's view), i.e. a fused
//! laser + UAV cloud with perfect labels, so the figures measure the asset steps alone.
//!
//! Matching rules (printed with the figures):
//! - a true tree / pole is *scored* when the cloud holds ≥ 100 of its points (fewer is not
//!   enough to see a plant; the rest are reported as excluded, and a prediction matching
//!   one of them is neither a hit nor spurious);
//! - boxes are compared with the box of the true instance's *observed* points, not the
//!   scene's box: the scene's box holds the trunk's foot 0.2 m underground, a padding of a
//!   leaf cell round the crown and whatever side no sensor saw, none of which any method
//!   can recover from the points, so it would measure the sensor, not the splitting; the
//!   IoU against the scene's box is printed too;
//! - both boxes are padded by 5 cm per side (a sampling step: a thin pole seen from one
//!   side is nearly flat);
//! - one-to-one: pairs with IoU ≥ 0.5 taken greedily by decreasing IoU;
//! - spurious: predictions matched to nothing, over all predictions; a leftover prediction
//!   that matches an excluded instance, or whose box holds mostly that instance's points (a
//!   piece of an object seen too little to score), is counted apart, as neither.

use std::cmp::Reverse;
use std::collections::{BTreeMap, HashMap};

use tjy_drive_sim::drive::{DriveConfig, DriveSim};
use tjy_drive_sim::geom::{Crown, Cylinder, Material, Prim, Ray, Shape, Surface, V3};
use tjy_drive_sim::{Scene, SceneConfig};
use tjy_reconstructor::assets::{
    self, aabb_iou, buildings_with_stats, closest_plant, poles_with_stats, vegetation_with_stats, Asset,
    BuildingConfig, PoleConfig, VegetationConfig, PLANT_LIBRARY,
};

/// A labelled point of the test cloud.
#[derive(Clone, Copy)]
struct Pt {
    p: [f64; 3],
    class: u8,
    instance: u32,
}

/// The scene (the default preset's 220 m square, trees every 5 m, so that crowns touch;
/// at 4 m the shrubs planted between trees crowd most trees out) and its
/// fused labelled cloud (see the module docs).
fn world(seed: u64) -> (Scene, Vec<Pt>) {
    let cfg = SceneConfig { tree_spacing_m: 5.0, ..SceneConfig::default_preset() };
    let scene = Scene::generate(seed, &cfg).expect("scene");
    let mut pts = Vec::new();
    let drive = DriveConfig { max_duration_s: 40.0, ..DriveConfig::small() };
    let mut sim = DriveSim::new(&scene, drive, Default::default()).expect("drive");
    let (mut t, end) = (0.0, sim.duration());
    while t < end {
        let (_, truth) = sim.slice(t, t + 0.5);
        pts.extend(truth.iter().map(|r| Pt { p: [r.hit.x, r.hit.y, r.hit.z], class: r.class, instance: r.instance }));
        t += 0.5;
    }
    // The UAV's view: 100 points/m² from above (the points of the three object classes
    // only: nothing else is scored).
    let h = cfg.half_extent_m;
    let step = 0.1;
    let n = (2.0 * h / step) as i64;
    use rayon::prelude::*;
    let rows: Vec<Vec<Pt>> = (0..=n)
        .into_par_iter()
        .map(|j| {
            let mut row = Vec::new();
            for i in 0..=n {
                let (x, y) = (-h + i as f64 * step, -h + j as f64 * step);
                let r = Ray { o: V3::new(x, y, 200.0), d: V3::new(0.0, 0.0, -1.0) };
                if let Some(hit) = scene.cast(&r, 400.0, 0.0) {
                    if (4..=6).contains(&hit.surface.class) {
                        let p = r.at(hit.t);
                        row.push(Pt { p: [p.x, p.y, p.z], class: hit.surface.class, instance: hit.surface.instance });
                    }
                }
            }
            row
        })
        .collect();
    pts.extend(rows.into_iter().flatten());
    (scene, pts)
}

fn of_class(pts: &[Pt], class: u8) -> Vec<[f64; 3]> {
    pts.iter().filter(|q| q.class == class).map(|q| q.p).collect()
}

/// Per instance of `class`: its observed points' box and count.
fn observed(pts: &[Pt], class: u8) -> BTreeMap<u32, ([f64; 3], [f64; 3], usize)> {
    let mut out: BTreeMap<u32, ([f64; 3], [f64; 3], usize)> = BTreeMap::new();
    for q in pts.iter().filter(|q| q.class == class && q.instance > 0) {
        let e = out.entry(q.instance).or_insert(([f64::INFINITY; 3], [f64::NEG_INFINITY; 3], 0));
        for k in 0..3 {
            e.0[k] = e.0[k].min(q.p[k]);
            e.1[k] = e.1[k].max(q.p[k]);
        }
        e.2 += 1;
    }
    out
}

const PAD: f64 = 0.05;

fn iou(a: ([f64; 3], [f64; 3]), b: ([f64; 3], [f64; 3])) -> f64 {
    let pad = |(lo, hi): ([f64; 3], [f64; 3])| (lo.map(|v| v - PAD), hi.map(|v| v + PAD));
    let (a, b) = (pad(a), pad(b));
    aabb_iou(a.0, a.1, b.0, b.1)
}

/// One-to-one greedy matching by IoU ≥ 0.5: (truth instance, prediction index, IoU).
fn greedy(truth: &BTreeMap<u32, ([f64; 3], [f64; 3], usize)>, pred: &[Asset]) -> Vec<(u32, usize, f64)> {
    let mut pairs = Vec::new();
    for (&inst, &(lo, hi, _)) in truth {
        for (k, a) in pred.iter().enumerate() {
            let v = iou((lo, hi), (a.min, a.max));
            if v >= 0.5 {
                pairs.push((inst, k, v));
            }
        }
    }
    pairs.sort_by(|a, b| b.2.total_cmp(&a.2).then(a.0.cmp(&b.0)).then(a.1.cmp(&b.1)));
    let (mut used_t, mut used_p) = (std::collections::HashSet::new(), std::collections::HashSet::new());
    let mut out = Vec::new();
    for (t, p, v) in pairs {
        if !used_t.contains(&t) && !used_p.contains(&p) {
            used_t.insert(t);
            used_p.insert(p);
            out.push((t, p, v));
        }
    }
    out
}

/// Detection figures of one class.
struct Score {
    scored: usize,
    excluded: usize,
    matched: usize,
    predicted: usize,
    spurious: usize,
    mean_iou: f64,
    /// (truth kind, predicted kind) of each match.
    kinds: Vec<(String, String)>,
}

fn score(scene: &Scene, pts: &[Pt], class: u8, pred: &[Asset], min_points: usize) -> Score {
    let obs = observed(pts, class);
    let kind_of: HashMap<u32, String> =
        scene.assets.iter().filter(|a| a.class == class).map(|a| (a.instance, a.kind.clone())).collect();
    let scored: BTreeMap<u32, _> = obs.iter().filter(|(_, o)| o.2 >= min_points).map(|(k, v)| (*k, *v)).collect();
    let excluded: BTreeMap<u32, _> = obs.iter().filter(|(_, o)| o.2 < min_points).map(|(k, v)| (*k, *v)).collect();
    let m = greedy(&scored, pred);
    let taken: std::collections::HashSet<usize> = m.iter().map(|x| x.1).collect();
    // Predictions left over that match an excluded (barely seen) instance are neither.
    let rest: Vec<Asset> =
        pred.iter().enumerate().filter(|(k, _)| !taken.contains(k)).map(|(_, a)| a.clone()).collect();
    let mut to_excluded = greedy(&excluded, &rest).len();
    // A leftover whose points are mostly of one barely seen instance is a piece of a real
    // object seen too little to score, not a phantom: neither a hit nor spurious either.
    let matched_rest: std::collections::HashSet<usize> = greedy(&excluded, &rest).iter().map(|x| x.1).collect();
    for (k, a) in rest.iter().enumerate().filter(|(k, _)| !matched_rest.contains(k)) {
        let mut votes: BTreeMap<u32, usize> = BTreeMap::new();
        for q in pts.iter().filter(|q| q.class == class && (0..3).all(|d| q.p[d] >= a.min[d] && q.p[d] <= a.max[d])) {
            *votes.entry(q.instance).or_insert(0) += 1;
        }
        let top = votes.iter().max_by_key(|(i, n)| (**n, Reverse(**i))).map(|(i, _)| *i);
        if top.is_some_and(|i| excluded.contains_key(&i)) {
            to_excluded += 1;
            let _ = k;
        }
    }
    let never_seen = scene.assets.iter().filter(|a| a.class == class && !obs.contains_key(&a.instance)).count();
    if std::env::var("ASSETS_DEBUG").is_ok() {
        let mt: std::collections::HashSet<u32> = m.iter().map(|x| x.0).collect();
        for (t, o) in &scored {
            if !mt.contains(t) {
                let best = pred.iter().map(|a| iou((o.0, o.1), (a.min, a.max))).fold(0.0, f64::max);
                println!("  missed {t} {:?} n={} box {:?} {:?} best IoU {best:.2}", kind_of.get(t), o.2, o.0, o.1);
            }
        }
        for a in &rest {
            let near: Vec<_> =
                obs.iter().map(|(t, o)| (t, o.2, iou((o.0, o.1), (a.min, a.max)))).filter(|x| x.2 > 0.0).collect();
            println!("  unmatched pred {} {:?} {:?} {:?} near truths {near:?}", a.kind, a.min, a.max, a.size());
        }
    }
    let s = Score {
        scored: scored.len(),
        excluded: excluded.len() + never_seen,
        matched: m.len(),
        predicted: pred.len(),
        spurious: rest.len() - to_excluded,
        mean_iou: m.iter().map(|x| x.2).sum::<f64>() / m.len().max(1) as f64,
        kinds: m
            .iter()
            .map(|&(t, p, _)| (kind_of.get(&t).cloned().unwrap_or_default(), pred[p].kind.clone()))
            .collect(),
    };
    // IoU against the scene's own boxes, for the record.
    let true_box: HashMap<u32, ([f64; 3], [f64; 3])> =
        scene.assets.iter().filter(|a| a.class == class).map(|a| (a.instance, (a.aabb_min, a.aabb_max))).collect();
    let vs_scene: Vec<f64> = m.iter().map(|&(t, p, _)| iou(true_box[&t], (pred[p].min, pred[p].max))).collect();
    println!(
        "class {class}: {} true with ≥ {min_points} points scored, {} excluded (fewer or unseen); {} predicted; \
         {} matched one-to-one (recall {:.1} %), {} spurious ({:.1} %); mean IoU {:.3} vs observed box, {:.3} vs scene box",
        s.scored,
        s.excluded,
        s.predicted,
        s.matched,
        100.0 * s.matched as f64 / s.scored.max(1) as f64,
        s.spurious,
        100.0 * s.spurious as f64 / s.predicted.max(1) as f64,
        s.mean_iou,
        vs_scene.iter().sum::<f64>() / vs_scene.len().max(1) as f64,
    );
    s
}

/// Pairs of scored true trees whose observed points come within `d` metres of each other
/// (so Euclidean clustering at `d` cannot tell them apart).
fn touching_pairs(pts: &[Pt], class: u8, min_points: usize, d: f64) -> Vec<(u32, u32)> {
    let obs = observed(pts, class);
    let mut by: BTreeMap<u32, Vec<[f64; 3]>> = BTreeMap::new();
    for q in pts.iter().filter(|q| q.class == class && obs.get(&q.instance).is_some_and(|o| o.2 >= min_points)) {
        by.entry(q.instance).or_default().push(q.p);
    }
    let ids: Vec<u32> = by.keys().copied().collect();
    let mut out = Vec::new();
    for (i, &a) in ids.iter().enumerate() {
        let tree = tjy_cloud::KdTree::from_f64(&by[&a]);
        for &b in &ids[i + 1..] {
            let (oa, ob) = (obs[&a], obs[&b]);
            let gap = (0..2).map(|k| (oa.0[k] - ob.1[k]).max(ob.0[k] - oa.1[k])).fold(f64::NEG_INFINITY, f64::max);
            if gap > d {
                continue;
            }
            let close =
                by[&b].iter().any(|p| tree.nearest(tree.to_local(*p)).is_some_and(|n| f64::from(n.dist2) <= d * d));
            if close {
                out.push((a, b));
            }
        }
    }
    out
}

#[test]
fn trees_poles_and_buildings_against_the_truth() {
    let (scene, pts) = world(1);
    println!("cloud: {} points", pts.len());

    // Crowns touch: pairs of trees closer than the clustering tolerance.
    let vcfg = VegetationConfig::default();
    let touching = touching_pairs(&pts, 5, 100, vcfg.tolerance_m);
    println!(
        "{} pairs of true trees within {} m of each other (one Euclidean cluster each)",
        touching.len(),
        vcfg.tolerance_m
    );
    assert!(touching.len() >= 2, "the scene must have touching crowns: {touching:?}");

    // Trees.
    let trees = of_class(&pts, 5);
    let (veg, veg_mesh, vstats) = vegetation_with_stats(&trees, &vcfg).expect("vegetation");
    println!("vegetation stats: {vstats:?}");
    let s = score(&scene, &pts, 5, &veg, 100);
    let (_, _, unsplit_stats) =
        vegetation_with_stats(&trees, &VegetationConfig { split_touching: false, ..vcfg.clone() }).expect("unsplit");
    let (unsplit, _) =
        assets::vegetation(&trees, &VegetationConfig { split_touching: false, ..vcfg.clone() }).expect("unsplit");
    print!("  without splitting touching crowns: ");
    let u = score(&scene, &pts, 5, &unsplit, 100);
    assert!(u.matched < s.matched, "splitting must pay on this scene ({unsplit_stats:?})");
    let recall = s.matched as f64 / s.scored.max(1) as f64;
    let spurious = s.spurious as f64 / s.predicted.max(1) as f64;
    assert!(s.scored >= 20, "too few scored trees: {}", s.scored);
    assert!(recall >= 0.95, "tree recall {recall:.3}");
    assert!(spurious <= 0.05, "tree spurious {spurious:.3}");
    assert!(!veg_mesh.is_empty());
    assert!(veg_mesh.triangles.len() <= 200 * veg.len());

    // Species (the template's) against the truth's kind.
    let right = s.kinds.iter().filter(|(t, p)| t == p).count();
    println!("  species right for {right} of {} matched trees", s.kinds.len());
    let mut confusion: BTreeMap<(String, String), usize> = BTreeMap::new();
    for k in &s.kinds {
        *confusion.entry(k.clone()).or_insert(0) += 1;
    }
    println!("  (truth, template species): {confusion:?}");
    assert!(right as f64 >= 0.6 * s.kinds.len() as f64, "species accuracy");

    // Poles.
    let pcfg = PoleConfig::default();
    let (pol, pol_mesh, pstats) = poles_with_stats(&of_class(&pts, 4), &pcfg).expect("poles");
    println!("pole stats: {pstats:?}");
    let p = score(&scene, &pts, 4, &pol, 100);
    let precall = p.matched as f64 / p.scored.max(1) as f64;
    assert!(p.scored >= 5, "too few scored poles: {}", p.scored);
    assert!(precall >= 0.95, "pole recall {precall:.3}");
    assert!(p.spurious as f64 <= 0.05 * p.predicted as f64, "pole spurious");
    let typed = p.kinds.iter().filter(|(t, k)| t == k).count();
    println!("  pole type right for {typed} of {} matched: {:?}", p.kinds.len(), p.kinds);
    assert!(typed as f64 >= 0.9 * p.kinds.len() as f64, "pole type accuracy");
    assert!(!pol_mesh.is_empty());

    // Buildings: count, box, footprint area (hull of the mesh's vertices in the box) and
    // height against the scene's building bodies, and the triangle budget.
    let (bld, bld_mesh, bstats) =
        buildings_with_stats(&of_class(&pts, 6), &BuildingConfig::default()).expect("buildings");
    println!("building stats: {bstats:?}");
    let b = score(&scene, &pts, 6, &bld, 200);
    assert_eq!(b.matched, b.scored, "every seen building found");
    assert_eq!(b.spurious, 0);
    assert!(bld_mesh.triangles.len() <= 200 * bld.len().max(1));
    let bodies: Vec<_> = scene
        .prims
        .iter()
        .filter_map(|q| match &q.shape {
            Shape::Building(bb) => Some(bb.body),
            _ => None,
        })
        .collect();
    let mut worst_area = 0.0f64;
    for a in &bld {
        let c = [0.5 * (a.min[0] + a.max[0]), 0.5 * (a.min[1] + a.max[1])];
        let Some(body) = bodies.iter().min_by(|x, y| {
            (x.center[0] - c[0]).hypot(x.center[1] - c[1]).total_cmp(&(y.center[0] - c[0]).hypot(y.center[1] - c[1]))
        }) else {
            continue;
        };
        let xy: Vec<[f64; 2]> = bld_mesh
            .vertices
            .iter()
            .filter(|v| (0..2).all(|k| v[k] >= a.min[k] - 0.3 && v[k] <= a.max[k] + 0.3))
            .map(|v| [v[0], v[1]])
            .collect();
        let got = assets::buildings::area(&assets::buildings::convex_hull(&xy));
        let want = 4.0 * body.half[0] * body.half[1];
        worst_area = worst_area.max((got / want - 1.0).abs());
    }
    println!("  building footprint area: worst relative error {:.1} %", 100.0 * worst_area);
    assert!(worst_area < 0.1, "footprint area");
}

#[test]
fn deterministic_and_thread_count_free() {
    let mut pts = Vec::new();
    for (c, r) in [([0.0, 0.0], 2.5), ([4.6, 0.5], 2.0), ([8.5, -0.3], 1.6)] {
        dome(c, r, 6.0 + r, 0.07, &mut pts);
    }
    let cfg = VegetationConfig::default();
    let a = assets::vegetation(&pts, &cfg).expect("a");
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
    let b = one.install(|| assets::vegetation(&pts, &cfg)).expect("b");
    assert_eq!(a, b);
    assert_eq!(a.0.len(), 3, "{:?}", a.0);
}

/// A dome (a spherical cap of radius `r`, top at `top`) over a trunk, sampled every `step`.
fn dome(c: [f64; 2], r: f64, top: f64, step: f64, out: &mut Vec<[f64; 3]>) {
    let n = (r / step).ceil() as i64;
    for i in -n..=n {
        for j in -n..=n {
            let (x, y) = (i as f64 * step, j as f64 * step);
            let d2 = x * x + y * y;
            if d2 <= r * r {
                out.push([c[0] + x, c[1] + y, top - r + (r * r - d2).sqrt()]);
            }
        }
    }
    let mut z = top - 0.5;
    while z > 0.0 {
        out.push([c[0], c[1], z]);
        z -= 0.05;
    }
}

#[test]
fn touching_domes_are_split_and_a_lone_one_is_not() {
    let mut pts = Vec::new();
    dome([0.0, 0.0], 2.0, 8.0, 0.1, &mut pts);
    dome([3.9, 0.0], 2.0, 7.0, 0.1, &mut pts);
    let (a, m, s) = vegetation_with_stats(&pts, &VegetationConfig::default()).expect("veg");
    assert_eq!(s.clusters, 1, "{s:?}");
    assert_eq!(a.len(), 2, "{a:?}");
    assert!(!m.is_empty());
    let mut one = Vec::new();
    dome([0.0, 0.0], 3.0, 8.0, 0.1, &mut one);
    let (a, _) = assets::vegetation(&one, &VegetationConfig::default()).expect("veg");
    assert_eq!(a.len(), 1);
}

#[test]
fn the_density_threshold_follows_the_density() {
    let mut sparse = Vec::new();
    dome([0.0, 0.0], 2.5, 8.0, 0.12, &mut sparse);
    let mut dense = Vec::new();
    dome([0.0, 0.0], 2.5, 8.0, 0.04, &mut dense);
    let cfg = VegetationConfig { voxel_m: 0.01, ..Default::default() };
    let (a, _, s1) = vegetation_with_stats(&sparse, &cfg).expect("sparse");
    let (b, _, s2) = vegetation_with_stats(&dense, &cfg).expect("dense");
    assert_eq!((a.len(), b.len()), (1, 1));
    assert!(s2.density_threshold > s1.density_threshold, "{s1:?} {s2:?}");
    // The paper's absolute threshold wipes a sparse cloud out.
    let paper = VegetationConfig { density_threshold: Some(500.0), ..cfg };
    assert!(assets::vegetation(&sparse, &paper).expect("paper").0.is_empty());
}

#[test]
fn empty_and_non_finite_inputs() {
    let nan = [[f64::NAN, 0.0, 0.0], [1.0, f64::INFINITY, 0.0], [0.0, 0.0, f64::NEG_INFINITY]];
    for pts in [&[][..], &nan[..]] {
        let (a, m, s) = vegetation_with_stats(pts, &VegetationConfig::default()).expect("veg");
        assert!(a.is_empty() && m.is_empty() && s.non_finite == pts.len());
        let (a, m, s) = poles_with_stats(pts, &PoleConfig::default()).expect("poles");
        assert!(a.is_empty() && m.is_empty() && s.non_finite == pts.len());
        let (a, m, s) = buildings_with_stats(pts, &BuildingConfig::default()).expect("buildings");
        assert!(a.is_empty() && m.is_empty() && s.non_finite == pts.len());
    }
    // NaN among good points: dropped, counted, the rest unchanged.
    let mut pts = Vec::new();
    dome([0.0, 0.0], 2.0, 7.0, 0.1, &mut pts);
    let clean = assets::vegetation(&pts, &VegetationConfig::default()).expect("clean");
    pts.extend_from_slice(&nan);
    let (a, m, s) = vegetation_with_stats(&pts, &VegetationConfig::default()).expect("dirty");
    assert_eq!((a, m), clean);
    assert_eq!(s.non_finite, 3);
    // Bad parameters are errors, not panics.
    assert!(assets::vegetation(&pts, &VegetationConfig { tolerance_m: f64::NAN, ..Default::default() }).is_err());
    assert!(assets::vegetation(&pts, &VegetationConfig { cell_m: 0.0, ..Default::default() }).is_err());
    assert!(assets::poles(&pts, &PoleConfig { voxel_m: -1.0, ..Default::default() }).is_err());
    assert!(assets::buildings(&pts, &BuildingConfig { max_vertices: 2, ..Default::default() }).is_err());
}

#[test]
fn asset_table_keys() {
    let mut pts = Vec::new();
    dome([0.0, 0.0], 2.0, 7.0, 0.1, &mut pts);
    let (mut a, _) = assets::vegetation(&pts, &VegetationConfig::default()).expect("veg");
    assets::renumber(&mut a, 7);
    let v = serde_json::to_value(&a[0]).expect("json");
    let mut keys: Vec<&str> = v.as_object().expect("object").keys().map(|k| k.as_str()).collect();
    keys.sort_unstable();
    assert_eq!(keys, ["bottom_center", "class", "id", "max", "min", "template", "type"]);
    assert_eq!(v["id"], 7);
    assert_eq!(v["class"], 5);
    assert!(v["type"].as_str().expect("type").starts_with("tree/"));
}

#[test]
fn plant_library() {
    for t in &PLANT_LIBRARY {
        let m = t.unit_mesh();
        let (lo, hi) = m.bounds().expect("bounds");
        for k in 0..3 {
            let (elo, ehi) = if k < 2 { (-0.5, 0.5) } else { (0.0, 1.0) };
            assert!((lo[k] - elo).abs() < 1e-9 && (hi[k] - ehi).abs() < 1e-9, "{} {lo:?} {hi:?}", t.name);
        }
        assert!(m.triangles.len() <= 200, "{}: {}", t.name, m.triangles.len());
        assert!(m.triangles.iter().flatten().all(|&i| (i as usize) < m.vertices.len()));
        assert_eq!(closest_plant(t.size_m).name, t.name);
        assert_eq!(closest_plant([t.size_m[1], t.size_m[0], t.size_m[2]]).name, t.name);
    }
    let _ = closest_plant([f64::NAN, 0.0, -1.0]);
    let m = PLANT_LIBRARY[4].fit([1.0, 2.0, 3.0], [2.0, 6.0, 10.0]);
    let (lo, hi) = m.bounds().expect("bounds");
    for k in 0..3 {
        assert!((lo[k] - [1.0, 2.0, 3.0][k]).abs() < 1e-9 && (hi[k] - [2.0, 6.0, 10.0][k]).abs() < 1e-9);
    }
    let species: std::collections::BTreeSet<&str> = PLANT_LIBRARY.iter().map(|t| t.species.kind()).collect();
    assert_eq!(species.len(), 4);
}

fn column(x: f64, y: f64, h: f64, out: &mut Vec<[f64; 3]>) {
    for k in 0..(h / 0.05) as usize {
        for a in 0..6 {
            let t = a as f64 * std::f64::consts::TAU / 6.0;
            out.push([x + 0.1 * t.cos(), y + 0.1 * t.sin(), k as f64 * 0.05]);
        }
    }
}

#[test]
fn pole_types_from_height_and_reach() {
    use tjy_reconstructor::assets::library::PoleKind;
    use tjy_reconstructor::assets::poles::pole_shape;
    let cfg = PoleConfig::default();
    let mut lamp = Vec::new();
    column(0.0, 0.0, 8.0, &mut lamp);
    for k in 0..36 {
        lamp.push([k as f64 * 0.05, 0.0, 7.9]);
    }
    let s = pole_shape(&lamp, &cfg).expect("lamp");
    assert_eq!(s.kind, PoleKind::Lamp);
    assert!((s.reach_m - 1.75).abs() < 0.1 && s.yaw.abs() < 0.1, "{s:?}");
    let mut signal = Vec::new();
    column(0.0, 0.0, 6.0, &mut signal);
    for k in 0..100 {
        signal.push([0.0, -(k as f64) * 0.05, 5.9]);
    }
    let s = pole_shape(&signal, &cfg).expect("signal");
    assert_eq!(s.kind, PoleKind::Signal);
    assert!((s.yaw + std::f64::consts::FRAC_PI_2).abs() < 0.1);
    let mut sign = Vec::new();
    column(0.0, 0.0, 3.0, &mut sign);
    assert_eq!(pole_shape(&sign, &cfg).expect("sign").kind, PoleKind::Sign);
    assert!(pole_shape(&[], &cfg).is_none());
    let (a, m) = assets::poles(&sign, &cfg).expect("poles");
    assert_eq!(a.len(), 1);
    assert_eq!(a[0].kind, "pole/sign");
    assert!(!m.is_empty());
}

#[test]
fn a_turned_box_building_gives_its_rectangle() {
    use tjy_reconstructor::assets::buildings::{area, convex_hull, footprint};
    let (c, s) = (0.4f64.cos(), 0.4f64.sin());
    let mut pts = Vec::new();
    for i in 0..=40 {
        for j in 0..=24 {
            for k in 0..10 {
                let (u, v) = (i as f64 * 0.5 - 10.0, j as f64 * 0.5 - 6.0);
                if i == 0 || j == 0 || i == 40 || j == 24 || k == 9 {
                    pts.push([100.0 + c * u - s * v, 50.0 + s * u + c * v, 3.0 + k as f64]);
                }
            }
        }
    }
    let (a, m, st) = buildings_with_stats(&pts, &BuildingConfig::default()).expect("buildings");
    assert_eq!(a.len(), 1, "{st:?}");
    assert_eq!(a[0].template, "extrusion_rect");
    assert_eq!(m.triangles.len(), 12);
    let xy: Vec<[f64; 2]> = pts.iter().map(|p| [p[0], p[1]]).collect();
    let (poly, rect) = footprint(&xy, 0.85, 32);
    assert!(rect && (area(&poly) - 240.0).abs() < 1.0, "{}", area(&poly));
    let (lo, hi) = m.bounds().expect("bounds");
    assert!((lo[2] - 3.0).abs() < 1e-9 && (hi[2] - 12.0).abs() < 1e-9, "{lo:?} {hi:?}");
    assert!(convex_hull(&[]).is_empty());
    assert_eq!(convex_hull(&[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]).len(), 2);
    let sq = convex_hull(&[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.5, 0.5]]);
    assert_eq!(sq.len(), 4);
    assert!((area(&sq) - 1.0).abs() < 1e-12);
    // An L-shaped footprint is not a rectangle; a hull fits it (within the vertex budget).
    let mut l = Vec::new();
    for i in 0..40 {
        for j in 0..40 {
            if i < 10 || j < 10 {
                l.push([i as f64 * 0.5, j as f64 * 0.5]);
            }
        }
    }
    let (poly, rect) = footprint(&l, 0.85, 32);
    assert!(!rect && poly.len() >= 5 && poly.len() <= 32);
}

/// A row of 14 street trees whose crowns overlap in xy (by up to 0.6 m), built from the
/// test world's own porous crown and trunk primitives and seen from above every 0.1 m and
/// from the street (horizontal rays from 12 m away, every 0.1 m): the generator itself
/// keeps its trees' boxes apart, so this is where crowns really interpenetrate. Returns
/// the tree points and how many neighbour pairs overlap.
fn crown_row(seed: u64) -> (Vec<Pt>, usize) {
    let mut rng = seed;
    let mut rnd = |lo: f64, hi: f64| {
        rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        lo + (hi - lo) * ((rng >> 11) as f64 / (1u64 << 53) as f64)
    };
    let mut prims = Vec::new();
    let mut crowns: Vec<([f64; 2], f64)> = Vec::new();
    let mut x = 0.0;
    let mut overlapping = 0;
    for k in 0..14u32 {
        // The test world's three species (`tjy_drive_sim::scene`), in turn.
        let (trunk_h, trunk_r, radii, leaf) = match k % 3 {
            0 => {
                let r = rnd(2.0, 3.5);
                (rnd(2.0, 3.2), rnd(0.12, 0.25), [r, r, r * 0.85], 0u8)
            }
            1 => {
                let r = rnd(1.2, 2.0);
                (rnd(1.5, 2.5), rnd(0.1, 0.2), [r, r, r * 2.2], 1)
            }
            _ => {
                let r = rnd(1.0, 1.6);
                (rnd(1.2, 1.8), rnd(0.06, 0.1), [r, r, r], 2)
            }
        };
        if let Some(&(c, r)) = crowns.last() {
            let overlap = rnd(0.0, 0.6);
            x = c[0] + r + radii[0] - overlap;
            if overlap > 0.05 {
                overlapping += 1;
            }
        }
        let y = rnd(-0.3, 0.3);
        crowns.push(([x, y], radii[0]));
        let s = Surface { class: 5, instance: k + 1, material: Material::Bark };
        prims.push(Prim {
            shape: Shape::Cylinder(Cylinder {
                base: [x, y, -0.2],
                radius: trunk_r,
                height: trunk_h + radii[2] * 0.6 + 0.2,
            }),
            surface: s,
        });
        prims.push(Prim {
            shape: Shape::Crown(Crown {
                center: [x, y, trunk_h + radii[2]],
                radii,
                cell: rnd(0.22, 0.32),
                density: rnd(0.25, 0.4),
                seed: u64::from(k) * 7919 + 1,
            }),
            surface: Surface { material: Material::Leaves(leaf), ..s },
        });
    }
    let cast = |r: &Ray| {
        prims.iter().filter_map(|p| p.hit(r, 100.0)).min_by(|a, b| a.t.total_cmp(&b.t)).map(|h| {
            let p = r.at(h.t);
            Pt { p: [p.x, p.y, p.z], class: h.surface.class, instance: h.surface.instance }
        })
    };
    let mut pts = Vec::new();
    let x_end = x + 4.0;
    let mut gx = -4.0;
    while gx < x_end {
        let mut gy = -4.0;
        while gy < 4.0 {
            pts.extend(cast(&Ray { o: V3::new(gx, gy, 50.0), d: V3::new(0.0, 0.0, -1.0) }));
            gy += 0.1;
        }
        let mut gz = 0.1;
        while gz < 14.0 {
            pts.extend(cast(&Ray { o: V3::new(gx, -12.0, gz), d: V3::new(0.0, 1.0, 0.0) }));
            gz += 0.1;
        }
        gx += 0.1;
    }
    (pts, overlapping)
}

/// Six seeded rows of [`crown_row`] (84 trees): the goal (≥ 95 % matched, ≤ 5 %
/// spurious) over all of them, and the splitting's parts each shown to matter.
#[test]
fn overlapping_crowns_are_split_into_their_trees() {
    let cfg = VegetationConfig::default();
    let variants = [
        ("default (trunk paths + Gaussian refinement)", cfg.clone()),
        ("canopy watershed alone", VegetationConfig { geodesic_radius_m: 0.0, gaussian_iterations: 0, ..cfg.clone() }),
        ("trunk paths, no refinement", VegetationConfig { gaussian_iterations: 0, ..cfg.clone() }),
    ];
    let mut totals = vec![(0usize, 0usize, 0usize); variants.len()];
    // (Seed 5's row has a gap of over 1 m: three Euclidean clusters, not one.)
    for seed in [0x5eed_u64, 1, 2, 3, 4, 6] {
        let (pts, overlapping) = crown_row(seed);
        assert!(overlapping >= 8, "row {seed}: {overlapping} overlapping pairs");
        let trees = of_class(&pts, 5);
        let truth = observed(&pts, 5);
        let (unsplit, _) =
            assets::vegetation(&trees, &VegetationConfig { split_touching: false, ..cfg.clone() }).expect("unsplit");
        assert!(unsplit.len() <= 2, "row {seed} is one Euclidean cluster: {}", unsplit.len());
        print!("row {seed}: {} trees, {overlapping} pairs overlapping, {} points;", truth.len(), pts.len());
        for ((_, c), t) in variants.iter().zip(totals.iter_mut()) {
            let (veg, _) = assets::vegetation(&trees, c).expect("vegetation");
            let m = greedy(&truth, &veg).len();
            print!(" {m}/{}", veg.len());
            *t = (t.0 + truth.len(), t.1 + m, t.2 + veg.len() - m);
        }
        println!("  (matched / predicted per variant)");
    }
    for ((name, _), &(n, m, spurious)) in variants.iter().zip(&totals) {
        println!("  {name}: {m} of {n} matched one-to-one ({:.1} %), {spurious} spurious", 100.0 * m as f64 / n as f64);
    }
    let (n, m, spurious) = totals[0];
    let (recall, spurious) = (m as f64 / n as f64, spurious as f64 / (m + spurious).max(1) as f64);
    assert!(recall >= 0.95 && spurious <= 0.05, "recall {recall:.3}, spurious {spurious:.3}");
    assert!(totals[1].1 < m && totals[2].1 < m, "each part of the splitting pays: {totals:?}");
}
