//! The whole reconstruction of a labelled cloud, and its output folder.
//!
//! Per class: road surface + marking points → [`surface`](crate::surface) (the accurate
//! model in `road.obj`, a plane-fitted level of detail in `scene.glb`); marking points →
//! [`markings`](crate::markings) and, with the road points, [`lanes`](crate::lanes) (the
//! lane centerlines of `centerlines.json`); trees → plant assets, traffic poles → pole
//! assets, buildings → extruded footprints ([`assets`](crate::assets)). Green belt and car points
//! are counted, not modelled (cars move; the green belt is ground under the plants).
//!
//! Before that, marking labels are checked against what paint is: on the road, and
//! millimetres thick. A marking point standing above the road points around it (a kerb)
//! is road; in a fused cloud, a laser marking point on what the image cloud calls lawn is
//! green belt. A fused cloud's lanes take the image cloud's road as their footprint.

use std::path::Path;
use std::time::Instant;

use serde_json::json;
use tjy_cloud::{label, Cloud};

use crate::assets::{self, Asset, BuildingConfig, PoleConfig, VegetationConfig};
use crate::error::{ReconError, Result};
use crate::gltf::{write_glb, GlbPart};
use crate::lanes::{lanes, LaneConfig, Lanes};
use crate::markings::{markings_with_lines, MarkingConfig, Markings};
use crate::mesh::{write_atomic, write_obj, Mesh, ObjPart};
use crate::surface::{reconstruct_surface, Surface, SurfaceConfig};

/// Every parameter of [`reconstruct`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ReconConfig {
    pub surface: SurfaceConfig,
    /// Simplification tolerance of the road's level of detail in `scene.glb` (m RMS).
    pub lod_simplify_m: LodTolerance,
    pub markings: MarkingConfig,
    pub lanes: LaneConfig,
    pub vegetation: VegetationConfig,
    pub poles: PoleConfig,
    pub buildings: BuildingConfig,
    /// Grid cell of the road's level of detail (m).
    pub lod_cell_m: f64,
    /// In a fused cloud, image-cloud road points are used only in cells of this size (m)
    /// that hold no laser road point.
    pub image_ground_cell_m: f64,
    /// Paint lies on the road: a marking point standing higher than this (m) above the
    /// road points around it, or three times their height noise where that is more (an
    /// image cloud's), is a kerb or some other bright raised thing taken for paint, and is
    /// modelled as road. 0 keeps every marking point.
    pub max_paint_height_m: f64,
    /// In a fused cloud, a laser marking point where the image cloud's ground points
    /// within this radius (m) are mostly green belt is green belt: beside an edge line a
    /// lawn at road level is as bright to a line scanner as the paint, while the image
    /// cloud's colours tell them apart. 0: off.
    pub image_paint_vote_m: f64,
}

impl Default for ReconConfig {
    fn default() -> Self {
        Self {
            surface: SurfaceConfig::default(),
            lod_simplify_m: LodTolerance::default(),
            markings: MarkingConfig::default(),
            lanes: LaneConfig::default(),
            vegetation: VegetationConfig::default(),
            poles: PoleConfig::default(),
            buildings: BuildingConfig::default(),
            image_ground_cell_m: 1.0,
            max_paint_height_m: 0.05,
            image_paint_vote_m: 0.3,
            lod_cell_m: 0.48,
        }
    }
}

/// The LOD tolerance (a newtype so its default is not 0).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(transparent)]
pub struct LodTolerance(pub f64);

impl Default for LodTolerance {
    fn default() -> Self {
        Self(0.005)
    }
}

/// A reconstructed scene.
#[derive(Debug, Clone)]
pub struct Reconstruction {
    pub road: Option<Surface>,
    pub road_lod: Mesh,
    pub markings: Markings,
    pub lanes: Lanes,
    pub vegetation: Mesh,
    pub poles: Mesh,
    pub buildings: Mesh,
    pub assets: Vec<Asset>,
    pub report: serde_json::Value,
}

/// Class colours (linear RGBA) and material names, by label.
pub const CLASS_COLOURS: [(&str, [f32; 4]); 7] = [
    ("road_marking", [0.90, 0.90, 0.88, 1.0]),
    ("road_surface", [0.12, 0.12, 0.13, 1.0]),
    ("green_belt", [0.20, 0.45, 0.15, 1.0]),
    ("car", [0.60, 0.10, 0.10, 1.0]),
    ("traffic_pole", [0.45, 0.47, 0.50, 1.0]),
    ("tree", [0.10, 0.35, 0.08, 1.0]),
    ("building", [0.72, 0.66, 0.58, 1.0]),
];

/// Reconstructs a labelled cloud (`label` column required; label 255 = unlabelled is
/// skipped and counted).
///
/// # Errors
/// [`ReconError::Input`] when the cloud has no labels; a parameter error names the
/// parameter. A class with too few points is left empty, not an error.
pub fn reconstruct(cloud: &Cloud, cfg: &ReconConfig) -> Result<Reconstruction> {
    let t0 = Instant::now();
    let labels = cloud.label.as_ref().ok_or_else(|| {
        ReconError::input("input cloud", "has no 'label' column: segment it first (tjy segment infer)")
    })?;
    // A fused cloud says where each point came from (`fused_from`: 0 laser, 1 image).
    let from = cloud.extra("fused_from").map(|e| &e.values);
    let mut by_class: Vec<Vec<[f64; 3]>> = vec![Vec::new(); 7];
    let mut image_ground: Vec<[f64; 3]> = Vec::new();
    // Which of `image_ground` are marking paint.
    let mut image_paint: Vec<bool> = Vec::new();
    // The image cloud's green belt (also in `by_class`).
    let mut image_green: Vec<[f64; 3]> = Vec::new();
    let mut unlabelled = 0usize;
    let mut non_finite = 0usize;
    for (i, (p, &l)) in cloud.xyz.iter().zip(labels).enumerate() {
        if !p.iter().all(|c| c.is_finite()) {
            non_finite += 1;
        } else if (l as usize) < 7 {
            let image = from.is_some_and(|f| f[i] != 0.0);
            if image && (l == label::ROAD_SURFACE || l == label::ROAD_MARKING) {
                image_ground.push(*p);
                image_paint.push(l == label::ROAD_MARKING);
            } else {
                if image && l == label::GREEN_BELT {
                    image_green.push(*p);
                }
                by_class[l as usize].push(*p);
            }
        } else {
            unlabelled += 1;
        }
    }
    // Raised "paint" (kerbs) is road: the laser's marking points against its road, the
    // image cloud's against its own (each cloud with its own height noise).
    let raised_laser = if cfg.max_paint_height_m > 0.0 {
        let raised = raised_paint(
            &by_class[label::ROAD_MARKING as usize],
            &by_class[label::ROAD_SURFACE as usize],
            cfg.max_paint_height_m,
        );
        relabel(&mut by_class, label::ROAD_MARKING, label::ROAD_SURFACE, &raised)
    } else {
        0
    };
    let raised_image = if cfg.max_paint_height_m > 0.0 {
        let pick = |paint: bool| -> Vec<[f64; 3]> {
            image_ground.iter().zip(&image_paint).filter(|(_, &m)| m == paint).map(|(p, _)| *p).collect()
        };
        let raised = raised_paint(&pick(true), &pick(false), cfg.max_paint_height_m);
        let mut up = raised.into_iter();
        let mut n = 0;
        for m in image_paint.iter_mut().filter(|m| **m) {
            if up.next() == Some(true) {
                *m = false;
                n += 1;
            }
        }
        n
    } else {
        0
    };
    let on_lawn = if cfg.image_paint_vote_m > 0.0 && !image_green.is_empty() {
        let lawn =
            on_image_lawn(&by_class[label::ROAD_MARKING as usize], &image_ground, &image_green, cfg.image_paint_vote_m);
        relabel(&mut by_class, label::ROAD_MARKING, label::GREEN_BELT, &lawn)
    } else {
        0
    };
    // The road surface takes the laser's points (cm-accurate) wherever the laser saw the
    // road, and the image cloud's only where it did not (coverage beyond the drive).
    let image_ground_total = image_ground.len();
    // The laser's own road points (the image ground is appended after them below).
    let laser_road = by_class[label::ROAD_SURFACE as usize].len();
    // The lanes' input (below): the image cloud's road and its marking points.
    let (image_road, image_marks): (Vec<_>, Vec<_>) = image_ground.iter().zip(&image_paint).partition(|(_, &m)| !m);
    let image_road: Vec<[f64; 3]> = image_road.into_iter().map(|(p, _)| *p).collect();
    let image_marks: Vec<[f64; 3]> = image_marks.into_iter().map(|(p, _)| *p).collect();
    let image_ground_kept = {
        let cell = cfg.image_ground_cell_m;
        let key = |p: &[f64; 3]| ((p[0] / cell).floor() as i64, (p[1] / cell).floor() as i64);
        let laser: std::collections::HashSet<(i64, i64)> = by_class[label::ROAD_SURFACE as usize]
            .iter()
            .chain(&by_class[label::ROAD_MARKING as usize])
            .map(key)
            .collect();
        let mut kept = 0usize;
        for p in image_ground {
            if !laser.contains(&key(&p)) {
                kept += 1;
                by_class[label::ROAD_SURFACE as usize].push(p);
            }
        }
        kept
    };
    let mut timings = serde_json::Map::new();
    let mut tick = |name: &str, t: Instant| {
        timings.insert(name.to_string(), json!(t.elapsed().as_secs_f64()));
    };

    let t = Instant::now();
    let mut ground: Vec<[f64; 3]> = by_class[label::ROAD_SURFACE as usize].clone();
    ground.extend_from_slice(&by_class[label::ROAD_MARKING as usize]);
    let road = if ground.len() >= 3 { Some(reconstruct_surface(&ground, &cfg.surface)?) } else { None };
    // The level of detail: the same points solved on a coarser grid (more points averaged
    // per node, so the planar stretches merge), then simplified.
    let road_lod = match &road {
        Some(_) => {
            let lod_cfg = SurfaceConfig {
                depth: None,
                cell_m: Some(cfg.lod_cell_m),
                simplify_m: cfg.lod_simplify_m.0,
                close_cells: cfg.surface.close_cells.div_ceil(2),
                ..cfg.surface.clone()
            };
            reconstruct_surface(&ground, &lod_cfg)?.mesh
        }
        None => Mesh::default(),
    };
    tick("road_s", t);

    let t = Instant::now();
    // The lanes' footprint: the image cloud's road where the cloud has one. A survey
    // flight covers the scene evenly and its labels are the surer ones, while a line
    // scanner's far field is a few scan lines each seen from afar, and the ones its
    // labels put on the road beyond the kerb (a lawn at road level) run the footprint's
    // skeleton off the carriageways. The lines, and the marking meshes below, come from
    // both clouds' marking points: the laser's are the sharper, the image cloud's reach
    // the far side of the road, the side roads and the crossings the drive saw in part.
    // A laser-only cloud keeps its own road.
    let mut paint = by_class[label::ROAD_MARKING as usize].clone();
    paint.extend_from_slice(&image_marks);
    let lane_road =
        if image_road.is_empty() { &by_class[label::ROAD_SURFACE as usize][..laser_road] } else { &image_road[..] };
    let lane_graph = lanes(lane_road, &paint, road.as_ref().map(|s| &s.grid), &cfg.lanes)?;
    tick("lanes_s", t);

    let t = Instant::now();
    // The lines the lane fit followed: solid ones swept where the rays missed them,
    // dashes centred on the dashed ones.
    let marks = markings_with_lines(&paint, road.as_ref().map(|s| &s.grid), &lane_graph.guides(), &cfg.markings)?;
    tick("markings_s", t);

    let t = Instant::now();
    let (mut veg_assets, vegetation) = assets::vegetation(&by_class[label::TREE as usize], &cfg.vegetation)?;
    tick("vegetation_s", t);
    let t = Instant::now();
    let (mut pole_assets, poles) = assets::poles(&by_class[label::TRAFFIC_POLE as usize], &cfg.poles)?;
    tick("poles_s", t);
    let t = Instant::now();
    let (mut bld_assets, buildings) = assets::buildings(&by_class[label::BUILDING as usize], &cfg.buildings)?;
    tick("buildings_s", t);

    let mut all = Vec::new();
    for part in [&mut veg_assets, &mut pole_assets, &mut bld_assets] {
        assets::renumber(part, all.len() as u32);
        all.append(part);
    }
    let count = |k: &str| all.iter().filter(|a| a.kind.starts_with(k)).count();
    let report = json!({
        "input_points": cloud.len(),
        "non_finite": non_finite,
        "unlabelled": unlabelled,
        "image_road_points": {"total": image_ground_total, "used": image_ground_kept},
        "raised_marking_points": {"laser": raised_laser, "image": raised_image},
        "marking_points_on_image_lawn": on_lawn,
        "class_points": by_class.iter().map(Vec::len).collect::<Vec<_>>(),
        "not_modelled": {"green_belt": by_class[label::GREEN_BELT as usize].len(), "car": by_class[label::CAR as usize].len()},
        "road": road.as_ref().map(|s| serde_json::to_value(&s.stats).unwrap_or_default()),
        "road_lod_triangles": road_lod.triangles.len(),
        "markings": marks.stats,
        "lanes": lane_graph.stats,
        "assets": {"trees": count("tree"), "shrubs": count("shrub"), "poles": count("pole"), "buildings": count("building")},
        "triangles": {
            "road": road.as_ref().map(|s| s.mesh.triangles.len()).unwrap_or(0),
            "markings": marks.mesh.triangles.len(),
            "vegetation": vegetation.triangles.len(),
            "poles": poles.triangles.len(),
            "buildings": buildings.triangles.len(),
        },
        "timings_s": timings,
        "total_s": t0.elapsed().as_secs_f64(),
    });
    Ok(Reconstruction {
        road,
        road_lod,
        markings: marks,
        lanes: lane_graph,
        vegetation,
        poles,
        buildings,
        assets: all,
        report,
    })
}

/// Moves the points of class `from` that `moved` flags (in order) to class `to`; returns
/// how many moved.
fn relabel(by_class: &mut [Vec<[f64; 3]>], from: u8, to: u8, moved: &[bool]) -> usize {
    let (go, stay): (Vec<_>, Vec<_>) = by_class[from as usize].iter().zip(moved).partition(|(_, &m)| m);
    let go: Vec<[f64; 3]> = go.into_iter().map(|(p, _)| *p).collect();
    by_class[from as usize] = stay.into_iter().map(|(p, _)| *p).collect();
    by_class[to as usize].extend_from_slice(&go);
    go.len()
}

/// Which of `marks` stand higher above the road than paint: more than `min_height`, or
/// three times the road points' own height noise where that is more, above the median
/// height of the road points in the 1.5 m square around them (0.5 m cells' medians). The
/// noise is the road points' spread about their cell's median (1.4826 × MAD over cells of
/// at least 8 points). A mark with no road point near is kept.
fn raised_paint(marks: &[[f64; 3]], road: &[[f64; 3]], min_height: f64) -> Vec<bool> {
    const CELL: f64 = 0.5;
    let key = |p: &[f64; 3]| ((p[0] / CELL).floor() as i64, (p[1] / CELL).floor() as i64);
    let mut cells: std::collections::HashMap<(i64, i64), Vec<f64>> = std::collections::HashMap::new();
    for p in road.iter().filter(|p| p.iter().all(|v| v.is_finite())) {
        cells.entry(key(p)).or_default().push(p[2]);
    }
    let median = |v: &mut [f64]| -> f64 {
        let mid = v.len() / 2;
        *v.select_nth_unstable_by(mid, f64::total_cmp).1
    };
    let mut dev: Vec<f64> = Vec::new();
    let mut level: std::collections::HashMap<(i64, i64), f64> = std::collections::HashMap::new();
    for (k, z) in cells.iter_mut() {
        let m = median(z);
        if z.len() >= 8 {
            dev.extend(z.iter().map(|h| (h - m).abs()));
        }
        level.insert(*k, m);
    }
    let sigma = if dev.is_empty() { 0.0 } else { 1.4826 * median(&mut dev) };
    let limit = min_height.max(3.0 * sigma);
    marks
        .iter()
        .map(|p| {
            let (i, j) = key(p);
            let mut near: Vec<f64> = (-1..=1)
                .flat_map(|di| (-1..=1).map(move |dj| (i + di, j + dj)))
                .filter_map(|c| level.get(&c).copied())
                .collect();
            !near.is_empty() && p[2] - median(&mut near) > limit
        })
        .collect()
}

/// Which of `marks` have, within `radius` in the plane, more of the image cloud's green
/// belt points (`green`) than of its road and marking points (`ground`).
fn on_image_lawn(marks: &[[f64; 3]], ground: &[[f64; 3]], green: &[[f64; 3]], radius: f64) -> Vec<bool> {
    let key = |x: f64, y: f64| ((x / radius).floor() as i64, (y / radius).floor() as i64);
    let mut cells: std::collections::HashMap<(i64, i64), Vec<([f64; 2], bool)>> = std::collections::HashMap::new();
    for (pts, is_green) in [(ground, false), (green, true)] {
        for p in pts.iter().filter(|p| p[0].is_finite() && p[1].is_finite()) {
            cells.entry(key(p[0], p[1])).or_default().push(([p[0], p[1]], is_green));
        }
    }
    let r2 = radius * radius;
    marks
        .iter()
        .map(|p| {
            let (i, j) = key(p[0], p[1]);
            let mut vote = 0i64;
            for c in (-1..=1).flat_map(|di| (-1..=1).map(move |dj| (i + di, j + dj))) {
                for (q, g) in cells.get(&c).into_iter().flatten() {
                    if (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) <= r2 {
                        vote += if *g { 1 } else { -1 };
                    }
                }
            }
            vote > 0
        })
        .collect()
}

impl Reconstruction {
    /// Writes the output folder: `road.obj`, `markings.obj`, `buildings.obj`,
    /// `vegetation.obj`, `poles.obj` (each with its `.mtl`), `scene.glb`, `assets.json`,
    /// `centerlines.json` (see [`Lanes::centerlines_json`]), `report.json`. Every file goes
    /// through a temporary name and a rename, so a failure (a full disk) leaves no
    /// half-written file under a final name. Returns the report
    /// with the bytes of each file added.
    pub fn write(&self, dir: &Path) -> Result<serde_json::Value> {
        std::fs::create_dir_all(dir).map_err(|source| ReconError::Write { path: dir.to_path_buf(), source })?;
        let empty = Mesh::default();
        let road = self.road.as_ref().map(|s| &s.mesh).unwrap_or(&empty);
        let c = |l: u8| CLASS_COLOURS[l as usize];
        let obj = |name: &str, l: u8, mesh: &Mesh| -> Result<u64> {
            let (mat, col) = c(l);
            write_obj(
                &dir.join(format!("{name}.obj")),
                &[ObjPart { name, material: mat, colour: [col[0], col[1], col[2]], mesh }],
            )
        };
        let mut bytes = serde_json::Map::new();
        bytes.insert("road.obj".into(), json!(obj("road", label::ROAD_SURFACE, road)?));
        bytes.insert("markings.obj".into(), json!(obj("markings", label::ROAD_MARKING, &self.markings.mesh)?));
        bytes.insert("buildings.obj".into(), json!(obj("buildings", label::BUILDING, &self.buildings)?));
        bytes.insert("vegetation.obj".into(), json!(obj("vegetation", label::TREE, &self.vegetation)?));
        bytes.insert("poles.obj".into(), json!(obj("poles", label::TRAFFIC_POLE, &self.poles)?));
        let parts = [
            ("road", label::ROAD_SURFACE, &self.road_lod),
            ("markings", label::ROAD_MARKING, &self.markings.mesh),
            ("buildings", label::BUILDING, &self.buildings),
            ("vegetation", label::TREE, &self.vegetation),
            ("poles", label::TRAFFIC_POLE, &self.poles),
        ];
        let glb: Vec<GlbPart<'_>> =
            parts.iter().map(|&(name, l, mesh)| GlbPart { name, material: c(l).0, colour: c(l).1, mesh }).collect();
        bytes.insert("scene.glb".into(), json!(write_glb(&dir.join("scene.glb"), &glb)?));
        let js = |v: &serde_json::Value| serde_json::to_vec_pretty(v).unwrap_or_default();
        let assets = js(&serde_json::to_value(&self.assets).unwrap_or_default());
        write_atomic(&dir.join("assets.json"), &assets)
            .map_err(|source| ReconError::Write { path: dir.join("assets.json"), source })?;
        bytes.insert("assets.json".into(), json!(assets.len()));
        let centerlines = js(&self.lanes.centerlines_json());
        write_atomic(&dir.join("centerlines.json"), &centerlines)
            .map_err(|source| ReconError::Write { path: dir.join("centerlines.json"), source })?;
        bytes.insert("centerlines.json".into(), json!(centerlines.len()));
        let mut report = self.report.clone();
        report["bytes"] = serde_json::Value::Object(bytes);
        write_atomic(&dir.join("report.json"), &js(&report))
            .map_err(|source| ReconError::Write { path: dir.join("report.json"), source })?;
        Ok(report)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A flat road, 10 × 6 m, points every 5 cm at z = ±1 cm (or ±4 cm: an image cloud's
    /// noise), deterministic.
    fn road(noise: f64) -> Vec<[f64; 3]> {
        let mut k = 3u64;
        let mut out = Vec::new();
        for i in 0..200 {
            for j in 0..120 {
                k = k.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let u = (k >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
                out.push([i as f64 * 0.05, j as f64 * 0.05, 2.0 * noise * u]);
            }
        }
        out
    }

    #[test]
    fn paint_standing_above_the_road_is_a_kerb() {
        let marks = [[5.0, 3.0, 0.005], [5.0, 3.0, 0.12], [5.0, 3.0, 0.04], [50.0, 50.0, 1.0]];
        // Laser-like road: the 5 cm floor applies.
        assert_eq!(raised_paint(&marks, &road(0.01), 0.05), [false, true, false, false]);
        // Image-like road (uniform ±4 cm: σ ≈ 2.3 cm): the limit is 3σ, so 4 cm paint noise stays paint.
        let noisy = raised_paint(&[[5.0, 3.0, 0.06], [5.0, 3.0, 0.12]], &road(0.04), 0.05);
        assert_eq!(noisy, [false, true]);
        assert!(raised_paint(&marks, &[], 0.05).iter().all(|r| !r), "no road: nothing to tell");
    }

    #[test]
    fn laser_paint_on_the_image_clouds_lawn_is_lawn() {
        // The image cloud: road left of x = 5, lawn right of it.
        let pts = road(0.0);
        let (ground, green): (Vec<[f64; 3]>, Vec<[f64; 3]>) = pts.iter().partition(|p| p[0] < 5.0);
        let marks = [[4.0, 3.0, 0.0], [6.0, 3.0, 0.0], [4.95, 3.0, 0.0], [5.2, 3.0, 0.0], [20.0, 3.0, 0.0]];
        assert_eq!(on_image_lawn(&marks, &ground, &green, 0.3), [false, true, false, true, false]);
    }
}
