//! The procedural road scene: a road network (straight and curved, 2- and 4-lane
//! bidirectional roads meeting at a 4-way intersection and T-junctions) on a crowned,
//! gently sloping analytic ground; markings to a design standard; curbs, green belts,
//! trees and shrubs, poles, parked and moving cars, buildings with façade detail. Every
//! surface carries a class, an instance id and a material.

use crate::geom::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Project classes.
pub mod class {
    pub const MARKING: u8 = 0;
    pub const ROAD: u8 = 1;
    pub const GREEN_BELT: u8 = 2;
    pub const CAR: u8 = 3;
    pub const POLE: u8 = 4;
    pub const TREE: u8 = 5;
    pub const BUILDING: u8 = 6;
    pub const NAMES: [&str; 7] =
        ["road_marking", "road_surface", "green_belt", "car", "traffic_pole", "tree", "building"];
}

/// Scene knobs (the presets fill them; every one can be overridden).
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SceneConfig {
    /// Half the side of the square scene (m).
    pub half_extent_m: f64,
    /// Lane widths (3.5–3.75 m).
    pub lane_width_2lane_m: f64,
    pub lane_width_4lane_m: f64,
    /// Ground slope along x and y (rise / run; "gently": |s| ≤ 0.05).
    pub slope_x: f64,
    pub slope_y: f64,
    /// Road crown cross slope (≤ 0.04).
    pub crown: f64,
    /// Add the T-junction and second cross road (off in the one-intersection preset).
    pub t_junction: bool,
    pub tree_spacing_m: f64,
    pub lamp_spacing_m: f64,
    pub parked_cars: usize,
    pub moving_cars: usize,
    pub building_setback_m: f64,
}

impl SceneConfig {
    pub fn small() -> Self {
        Self {
            half_extent_m: 60.0,
            lane_width_2lane_m: 3.5,
            lane_width_4lane_m: 3.75,
            slope_x: 0.01,
            slope_y: -0.006,
            crown: 0.02,
            t_junction: false,
            tree_spacing_m: 9.0,
            lamp_spacing_m: 30.0,
            parked_cars: 6,
            moving_cars: 3,
            building_setback_m: 9.0,
        }
    }

    pub fn default_preset() -> Self {
        Self { half_extent_m: 110.0, t_junction: true, parked_cars: 16, moving_cars: 8, ..Self::small() }
    }

    /// Every knob in range, or the name of the first that is not.
    pub fn validate(&self) -> Result<(), String> {
        let check = crate::common::check_range;
        check("half_extent_m", self.half_extent_m, 40.0, 1000.0)?;
        check("lane_width_2lane_m", self.lane_width_2lane_m, 3.5, 3.75)?;
        check("lane_width_4lane_m", self.lane_width_4lane_m, 3.5, 3.75)?;
        check("slope_x", self.slope_x, -0.05, 0.05)?;
        check("slope_y", self.slope_y, -0.05, 0.05)?;
        check("crown", self.crown, 0.0, 0.04)?;
        check("tree_spacing_m", self.tree_spacing_m, 4.0, 100.0)?;
        check("lamp_spacing_m", self.lamp_spacing_m, 10.0, 200.0)?;
        check("building_setback_m", self.building_setback_m, 6.0, 50.0)?;
        if self.parked_cars > 500 || self.moving_cars > 200 {
            return Err("parked_cars ≤ 500 and moving_cars ≤ 200".into());
        }
        if self.t_junction && self.half_extent_m < 80.0 {
            return Err(format!("t_junction needs half_extent_m ≥ 80 (got {})", self.half_extent_m));
        }
        Ok(())
    }
}

/// A road: centreline polyline (sampled every metre), lanes per direction, lane width.
#[derive(Debug, Clone, Serialize)]
pub struct Road {
    pub id: u32,
    pub name: String,
    pub centerline: Vec<[f64; 2]>,
    pub lanes_per_direction: u32,
    pub lane_width: f64,
}

impl Road {
    pub fn half_width(&self) -> f64 {
        self.lanes_per_direction as f64 * self.lane_width
    }

    fn pts(&self) -> impl Iterator<Item = V2> + '_ {
        self.centerline.iter().map(|p| V2::new(p[0], p[1]))
    }

    /// The centreline offset by `off` to the right of travel (negative: left), sampled.
    pub fn offset_line(&self, off: f64) -> Vec<V2> {
        let p: Vec<V2> = self.pts().collect();
        (0..p.len())
            .map(|i| {
                let a = p[i.saturating_sub(1)];
                let b = p[(i + 1).min(p.len() - 1)];
                let t = (b - a).normalize();
                p[i] + V2::new(t.y, -t.x) * off
            })
            .collect()
    }
}

/// A lane: its centreline in the direction of travel, and what it connects to.
#[derive(Debug, Clone, Serialize)]
pub struct Lane {
    pub id: u32,
    pub road: u32,
    /// 1-based from the centre line outward; positive: along the road's direction.
    pub index: i32,
    pub centerline: Vec<[f64; 2]>,
    pub width: f64,
    /// Lanes whose start is near this lane's end (turns at intersections included).
    pub successors: Vec<u32>,
}

/// A marking piece: an oriented rectangle on the ground.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Marking {
    pub center: [f64; 2],
    pub dir: [f64; 2],
    pub half_len: f64,
    pub half_wid: f64,
    pub kind: MarkingKind,
    pub instance: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MarkingKind {
    CenterLine,
    LaneDivider,
    EdgeLine,
    StopLine,
    Zebra,
}

impl Marking {
    pub fn contains(&self, p: V2) -> bool {
        let d = p - V2::from(self.center);
        let dir = V2::from(self.dir);
        let along = d.dot(&dir);
        let across = d.x * dir.y - d.y * dir.x;
        along.abs() <= self.half_len && across.abs() <= self.half_wid
    }

    pub fn corners(&self) -> [[f64; 2]; 4] {
        let c = V2::from(self.center);
        let u = V2::from(self.dir) * self.half_len;
        let v = V2::new(-self.dir[1], self.dir[0]) * self.half_wid;
        [(c - u - v).into(), (c + u - v).into(), (c + u + v).into(), (c - u + v).into()]
    }
}

/// An asset of the ground truth (trees, poles, cars, buildings, shrubs).
#[derive(Debug, Clone, Serialize)]
pub struct Asset {
    pub instance: u32,
    pub class: u8,
    /// e.g. "tree/broadleaf", "pole/lamp", "pole/sign", "pole/signal", "car/sedan".
    pub kind: String,
    pub position: [f64; 3],
    pub aabb_min: [f64; 3],
    pub aabb_max: [f64; 3],
}

/// A car that drives a lane at constant speed during the recording.
#[derive(Debug, Clone, Serialize)]
pub struct MovingCar {
    pub instance: u32,
    pub lane: u32,
    /// Arc length on the lane at t = 0 and speed (m/s).
    pub s0: f64,
    pub speed: f64,
    pub half: [f64; 3],
    pub material: u8,
}

/// A uniform grid over the plane for looking up nearby items.
#[derive(Debug, Clone, Default)]
pub struct Grid2 {
    cell: f64,
    min: V2,
    nx: usize,
    ny: usize,
    cells: Vec<Vec<u32>>,
}

impl Grid2 {
    fn new(half: f64, cell: f64) -> Self {
        let n = ((2.0 * half) / cell).ceil() as usize + 2;
        Self { cell, min: V2::repeat(-half - cell), nx: n, ny: n, cells: vec![Vec::new(); n * n] }
    }

    fn idx(&self, p: V2) -> Option<usize> {
        let i = ((p.x - self.min.x) / self.cell).floor();
        let j = ((p.y - self.min.y) / self.cell).floor();
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.nx && (j as usize) < self.ny)
            .then(|| j as usize * self.nx + i as usize)
    }

    fn insert_box(&mut self, lo: V2, hi: V2, id: u32) {
        let i0 = ((lo.x - self.min.x) / self.cell).floor().max(0.0) as usize;
        let j0 = ((lo.y - self.min.y) / self.cell).floor().max(0.0) as usize;
        let i1 = (((hi.x - self.min.x) / self.cell).floor().max(0.0) as usize).min(self.nx - 1);
        let j1 = (((hi.y - self.min.y) / self.cell).floor().max(0.0) as usize).min(self.ny - 1);
        for j in j0..=j1 {
            for i in i0..=i1 {
                self.cells[j * self.nx + i].push(id);
            }
        }
    }

    fn at(&self, p: V2) -> &[u32] {
        self.idx(p).map(|i| self.cells[i].as_slice()).unwrap_or(&[])
    }
}

/// The whole scene.
#[derive(Debug)]
pub struct Scene {
    pub seed: u64,
    pub config: SceneConfig,
    pub roads: Vec<Road>,
    pub lanes: Vec<Lane>,
    pub markings: Vec<Marking>,
    pub prims: Vec<Prim>,
    pub assets: Vec<Asset>,
    pub moving: Vec<MovingCar>,
    bvh: Bvh,
    by_instance: std::collections::HashMap<u32, Vec<u32>>,
    /// Cumulative arc length at each lane centreline point.
    lane_cum: Vec<Vec<f64>>,
    /// Road centreline segments (road, a, b) and a grid over them.
    segs: Vec<(u32, V2, V2)>,
    seg_grid: Grid2,
    mark_grid: Grid2,
}

/// Position and heading of the point `s` metres along a polyline (clamped to its ends).
pub fn along(line: &[[f64; 2]], s: f64) -> (V2, V2) {
    let n = line.len();
    if n < 2 {
        return (line.first().map(|p| V2::from(*p)).unwrap_or_else(V2::zeros), V2::new(1.0, 0.0));
    }
    let mut acc = 0.0;
    for i in 0..n - 1 {
        let (a, b) = (V2::from(line[i]), V2::from(line[i + 1]));
        let l = (b - a).norm();
        if acc + l >= s || i == n - 2 {
            let t = if l > 0.0 { ((s - acc) / l).clamp(0.0, 1.0) } else { 0.0 };
            return (a + (b - a) * t, (b - a) / l.max(1e-12));
        }
        acc += l;
    }
    (V2::from(line[0]), V2::new(1.0, 0.0))
}

pub fn length(line: &[[f64; 2]]) -> f64 {
    line.windows(2).map(|w| (V2::from(w[1]) - V2::from(w[0])).norm()).sum()
}

fn seg_dist(p: V2, a: V2, b: V2) -> f64 {
    let ab = b - a;
    let t = ((p - a).dot(&ab) / ab.norm_squared().max(1e-18)).clamp(0.0, 1.0);
    (p - (a + ab * t)).norm()
}

fn line_pts(a: V2, b: V2) -> Vec<[f64; 2]> {
    let n = ((b - a).norm().ceil() as usize).max(1);
    (0..=n).map(|i| (a + (b - a) * (i as f64 / n as f64)).into()).collect()
}

/// Straight from `a` toward `dir` for `l1`, then a circular arc of radius `r` turning by
/// `angle` (positive: left).
fn straight_then_arc(a: V2, dir: V2, l1: f64, r: f64, angle: f64) -> Vec<[f64; 2]> {
    let mut pts = line_pts(a, a + dir * l1);
    let start = a + dir * l1;
    let left = V2::new(-dir.y, dir.x) * angle.signum();
    let center = start + left * r;
    let n = ((r * angle.abs()).ceil() as usize).max(2);
    let rel = start - center;
    for i in 1..=n {
        let th = angle * i as f64 / n as f64;
        let (s, c) = th.sin_cos();
        let q = V2::new(c * rel.x - s * rel.y, s * rel.x + c * rel.y);
        pts.push((center + q).into());
    }
    pts
}

/// Clip a polyline to the square |x|,|y| ≤ h.
fn clip(pts: Vec<[f64; 2]>, h: f64) -> Vec<[f64; 2]> {
    pts.into_iter().filter(|p| p[0].abs() <= h && p[1].abs() <= h).collect()
}

impl Scene {
    /// Ground height (analytic): a plane, lowered on roads by the crown's cross slope.
    pub fn height(&self, x: f64, y: f64) -> f64 {
        let c = &self.config;
        let base = c.slope_x * x + c.slope_y * y;
        let p = V2::new(x, y);
        let mut crown = 0.0f64;
        for &si in self.seg_grid.at(p) {
            let (road, a, b) = self.segs[si as usize];
            let w = self.roads[road as usize].half_width();
            let d = seg_dist(p, a, b);
            if d < w + 1.0 {
                crown = crown.max(c.crown * (w - d).max(0.0));
            }
        }
        base + crown
    }

    /// The nearest road within its surface (plus `margin`), with the distance.
    pub fn road_at(&self, p: V2, margin: f64) -> Option<(u32, f64)> {
        let mut best: Option<(u32, f64)> = None;
        for &si in self.seg_grid.at(p) {
            let (road, a, b) = self.segs[si as usize];
            let d = seg_dist(p, a, b);
            if d <= self.roads[road as usize].half_width() + margin && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((road, d));
            }
        }
        best
    }

    /// What the ground is at (x, y).
    pub fn ground_surface(&self, x: f64, y: f64) -> Surface {
        let p = V2::new(x, y);
        if let Some((road, _)) = self.road_at(p, 0.0) {
            for &mi in self.mark_grid.at(p) {
                let m = &self.markings[mi as usize];
                if m.contains(p) {
                    let mat = if m.kind == MarkingKind::CenterLine { Material::YellowPaint } else { Material::Paint };
                    return Surface { class: class::MARKING, instance: m.instance, material: mat };
                }
            }
            return Surface { class: class::ROAD, instance: 1000 + road, material: Material::Asphalt };
        }
        Surface { class: class::GREEN_BELT, instance: 0, material: Material::Grass }
    }

    /// First hit of the ground: fixed-point iteration on the local tangent plane (the
    /// ground is smooth and gentle, so it converges in a few steps).
    pub fn ground_hit(&self, r: &Ray, tmax: f64) -> Option<Hit> {
        if r.d.z >= -1e-6 {
            return None;
        }
        let mut t = (self.height(r.o.x, r.o.y) - r.o.z) / r.d.z;
        // Newton-like steps on the plane of the base slope (the crown adds at most a few
        // per cent, so this contracts fast even for grazing rays).
        let (gx, gy) = (self.config.slope_x, self.config.slope_y);
        let denom = r.d.z - gx * r.d.x - gy * r.d.y;
        if denom.abs() < 1e-9 {
            return None;
        }
        let mut converged = false;
        for _ in 0..60 {
            if !(0.0..=tmax * 1.5 + 10.0).contains(&t) {
                return None;
            }
            let p = r.at(t);
            let dt = (self.height(p.x, p.y) - p.z) / denom;
            t += dt;
            if dt.abs() < 1e-8 {
                converged = true;
                break;
            }
        }
        if !converged {
            return None;
        }
        if t <= 1e-6 || t >= tmax {
            return None;
        }
        let p = r.at(t);
        if (p.z - self.height(p.x, p.y)).abs() > 1e-4 {
            return None;
        }
        let e = 0.01;
        let gx = (self.height(p.x + e, p.y) - self.height(p.x - e, p.y)) / (2.0 * e);
        let gy = (self.height(p.x, p.y + e) - self.height(p.x, p.y - e)) / (2.0 * e);
        Some(Hit { t, n: V3::new(-gx, -gy, 1.0).normalize(), surface: self.ground_surface(p.x, p.y) })
    }

    /// Pose of a moving car at time `t` (s): centre and heading.
    pub fn moving_pose(&self, m: &MovingCar, t: f64) -> (V3, f64) {
        let lane = &self.lanes[m.lane as usize];
        let cum = &self.lane_cum[m.lane as usize];
        let len = cum.last().copied().unwrap_or(0.0);
        let s = (m.s0 + m.speed * t).rem_euclid(len.max(1.0));
        let i = cum.partition_point(|c| *c <= s).clamp(1, cum.len().max(2) - 1);
        let (a, b) = (V2::from(lane.centerline[i - 1]), V2::from(lane.centerline[i]));
        let l = (cum[i] - cum[i - 1]).max(1e-12);
        let d = (b - a) / l;
        let p = a + d * (s - cum[i - 1]).clamp(0.0, l);
        let z = self.height(p.x, p.y) + 0.25 + m.half[2];
        (V3::new(p.x, p.y, z), d.y.atan2(d.x))
    }

    /// Nearest hit of anything at time `t` (moving cars are where they are then).
    pub fn cast(&self, r: &Ray, tmax: f64, t: f64) -> Option<Hit> {
        let mut best = self.bvh.cast(&self.prims, r, tmax).map(|(h, _)| h);
        let mut limit = best.map_or(tmax, |h| h.t);
        for m in &self.moving {
            let (c, yaw) = self.moving_pose(m, t);
            let b = Obb::new(c, V3::from(m.half), yaw);
            if let Some((th, n)) = b.hit(r, limit) {
                limit = th;
                best = Some(Hit {
                    t: th,
                    n,
                    surface: Surface {
                        class: class::CAR,
                        instance: m.instance,
                        material: Material::CarPaint(m.material),
                    },
                });
            }
        }
        if let Some(g) = self.ground_hit(r, limit) {
            best = Some(g);
        }
        best
    }

    /// Distance from `p` to the surface of instance `instance` (for checking truth).
    pub fn distance_to_instance(&self, p: &V3, class_id: u8, instance: u32, t: f64) -> f64 {
        let prims = self
            .by_instance
            .get(&instance)
            .map(|v| v.iter().map(|&i| self.prims[i as usize].surface_distance(p)).fold(f64::INFINITY, f64::min))
            .unwrap_or(f64::INFINITY);
        if class_id == class::ROAD || class_id == class::MARKING || (class_id == class::GREEN_BELT && instance == 0) {
            return (p.z - self.height(p.x, p.y)).abs().min(prims);
        }
        if let Some(m) = self.moving.iter().find(|m| m.instance == instance) {
            let (c, yaw) = self.moving_pose(m, t);
            return Obb::new(c, V3::from(m.half), yaw).surface_distance(p);
        }
        prims
    }

    /// Generate the scene for `seed`.
    pub fn generate(seed: u64, config: &SceneConfig) -> Result<Scene, String> {
        config.validate()?;
        let mut b = Builder::new(seed, config.clone());
        b.roads();
        b.index_roads();
        b.lanes();
        b.markings();
        b.curbs();
        b.buildings();
        b.vegetation_and_poles();
        b.cars();
        Ok(b.finish())
    }
}

struct Builder {
    rng: ChaCha8Rng,
    s: Scene,
    next_instance: u32,
}

impl Builder {
    fn new(seed: u64, config: SceneConfig) -> Self {
        let h = config.half_extent_m;
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            s: Scene {
                seed,
                config,
                roads: Vec::new(),
                lanes: Vec::new(),
                markings: Vec::new(),
                prims: Vec::new(),
                assets: Vec::new(),
                moving: Vec::new(),
                bvh: Bvh::default(),
                by_instance: Default::default(),
                lane_cum: Vec::new(),
                segs: Vec::new(),
                seg_grid: Grid2::new(h + 20.0, 3.0),
                mark_grid: Grid2::new(h + 20.0, 4.0),
            },
            next_instance: 10_000,
        }
    }

    fn instance(&mut self) -> u32 {
        self.next_instance += 1;
        self.next_instance
    }

    fn roads(&mut self) {
        let h = self.s.config.half_extent_m;
        let c = self.s.config.clone();
        let jitter = self.rng.random_range(-0.08..0.08f64);
        // Main road: 4 lanes, west–east through the origin, slightly turned per seed.
        let dir = V2::new(jitter.cos(), jitter.sin());
        let main = clip(line_pts(-dir * (h * 1.5), dir * (h * 1.5)), h);
        self.s.roads.push(Road {
            id: 0,
            name: "main".into(),
            centerline: main,
            lanes_per_direction: 2,
            lane_width: c.lane_width_4lane_m,
        });
        // Cross road: 2 lanes, south–north through the origin (4-way intersection), curving
        // east beyond the north arm's straight part.
        let north = V2::new(-dir.y, dir.x);
        let l1 = h * self.rng.random_range(0.35..0.5);
        let radius = self.rng.random_range(45.0..70.0);
        let mut cross = line_pts(-north * (h * 1.5), V2::zeros());
        cross.pop();
        cross.extend(straight_then_arc(V2::zeros(), north, l1, radius, -std::f64::consts::FRAC_PI_2 * 0.6));
        let cross = clip(cross, h);
        self.s.roads.push(Road {
            id: 1,
            name: "cross".into(),
            centerline: cross,
            lanes_per_direction: 1,
            lane_width: c.lane_width_2lane_m,
        });
        if c.t_junction {
            // A 2-lane road from the south ending on the main road: a T-junction.
            let x = h * self.rng.random_range(0.45..0.6);
            let start = dir * x - north * (h * 1.5);
            let end = dir * x;
            let t = clip(line_pts(start, end), h);
            self.s.roads.push(Road {
                id: 2,
                name: "t_branch".into(),
                centerline: t,
                lanes_per_direction: 1,
                lane_width: c.lane_width_2lane_m,
            });
        }
    }

    fn index_roads(&mut self) {
        for r in &self.s.roads {
            for w in r.centerline.windows(2) {
                let (a, b) = (V2::from(w[0]), V2::from(w[1]));
                let m = r.half_width() + 2.0;
                let id = self.s.segs.len() as u32;
                self.s.segs.push((r.id, a, b));
                self.s.seg_grid.insert_box(a.inf(&b) - V2::repeat(m), a.sup(&b) + V2::repeat(m), id);
            }
        }
    }

    /// Distance to the nearest *other* road's centreline minus its half width.
    fn clearance_to_other_roads(&self, p: V2, own: u32) -> f64 {
        let mut best = f64::INFINITY;
        for &si in self.s.seg_grid.at(p) {
            let (road, a, b) = self.s.segs[si as usize];
            if road != own {
                best = best.min(seg_dist(p, a, b) - self.s.roads[road as usize].half_width());
            }
        }
        best
    }

    fn lanes(&mut self) {
        let mut lanes = Vec::new();
        for r in &self.s.roads {
            for k in 1..=r.lanes_per_direction as i32 {
                let off = (k as f64 - 0.5) * r.lane_width;
                let fwd: Vec<[f64; 2]> = r.offset_line(off).into_iter().map(Into::into).collect();
                let mut back: Vec<[f64; 2]> = r.offset_line(-off).into_iter().map(Into::into).collect();
                back.reverse();
                for (index, line) in [(k, fwd), (-k, back)] {
                    lanes.push(Lane {
                        id: lanes.len() as u32,
                        road: r.id,
                        index,
                        centerline: line,
                        width: r.lane_width,
                        successors: vec![],
                    });
                }
            }
        }
        // Topology: a lane's successors are lanes of other roads (or its own road's
        // continuation) starting within an intersection's reach of its end.
        let ends: Vec<(V2, V2)> = lanes
            .iter()
            .map(|l| (V2::from(l.centerline[0]), V2::from(*l.centerline.last().unwrap_or(&l.centerline[0]))))
            .collect();
        for i in 0..lanes.len() {
            let mut succ = Vec::new();
            let end = ends[i].1;
            for (j, l) in lanes.iter().enumerate() {
                if i == j || l.road == lanes[i].road {
                    continue;
                }
                // Lanes crossing near this lane's end point: those passing within 15 m.
                let near = l.centerline.iter().any(|p| (V2::from(*p) - end).norm() < 15.0);
                if near {
                    succ.push(j as u32);
                }
            }
            lanes[i].successors = succ;
        }
        self.s.lanes = lanes;
    }

    fn add_marking(&mut self, a: V2, b: V2, half_wid: f64, kind: MarkingKind, instance: u32) {
        let l = (b - a).norm();
        if l < 1e-6 {
            return;
        }
        let dir = (b - a) / l;
        let c = (a + b) * 0.5;
        let id = self.s.markings.len() as u32;
        let m = Marking { center: c.into(), dir: dir.into(), half_len: l * 0.5, half_wid, kind, instance };
        let r = V2::repeat(l * 0.5 + half_wid);
        self.s.mark_grid.insert_box(c - r, c + r, id);
        self.s.markings.push(m);
    }

    /// A line along `pts` (1 m pieces), dashed when `dash` = (on, off).
    fn line_along(&mut self, pts: &[V2], own: u32, half_wid: f64, kind: MarkingKind, dash: Option<(f64, f64)>) {
        let mut s = 0.0;
        let mut inst = self.instance();
        let mut was_on = false;
        for w in pts.windows(2) {
            let (a, b) = (w[0], w[1]);
            let l = (b - a).norm();
            let mid = (a + b) * 0.5;
            // No markings inside intersections (other roads' surfaces plus a margin).
            let clear = self.clearance_to_other_roads(mid, own) > 1.0;
            let on = match dash {
                None => true,
                Some((on, off)) => (s % (on + off)) < on,
            };
            if on && clear {
                if !was_on {
                    inst = self.instance();
                }
                self.add_marking(a, b, half_wid, kind, inst);
            }
            was_on = on && clear;
            s += l;
        }
    }

    fn markings(&mut self) {
        let roads = self.s.roads.clone();
        for r in &roads {
            let w = r.half_width();
            let hw = 0.075; // 15 cm lines
                            // Centre: single solid (2-lane) or double solid (4-lane).
            if r.lanes_per_direction == 1 {
                self.line_along(&r.offset_line(0.0), r.id, hw, MarkingKind::CenterLine, None);
            } else {
                for off in [-0.15, 0.15] {
                    self.line_along(&r.offset_line(off), r.id, hw, MarkingKind::CenterLine, None);
                }
            }
            // Lane dividers: dashed 6 m line / 9 m gap.
            for k in 1..r.lanes_per_direction {
                for side in [-1.0, 1.0] {
                    let off = side * k as f64 * r.lane_width;
                    self.line_along(&r.offset_line(off), r.id, hw, MarkingKind::LaneDivider, Some((6.0, 9.0)));
                }
            }
            // Edge lines, solid, just inside the road edge.
            for side in [-1.0, 1.0] {
                self.line_along(&r.offset_line(side * (w - 0.25)), r.id, hw, MarkingKind::EdgeLine, None);
            }
            // Stop lines and zebra crossings on each approach to another road.
            let pts: Vec<V2> = r.centerline.iter().map(|p| V2::from(*p)).collect();
            for i in 1..pts.len() {
                let (prev, cur) = (pts[i - 1], pts[i]);
                let (cp, cc) = (self.clearance_to_other_roads(prev, r.id), self.clearance_to_other_roads(cur, r.id));
                // Crossing the 4 m line (zebra) and the 8.5 m line (stop) toward an intersection.
                for (level, what) in [(4.0, 0), (8.5, 1)] {
                    for (outside, inside, fwd) in [(cp, cc, true), (cc, cp, false)] {
                        if outside > level && inside <= level && inside > -50.0 {
                            let at = if fwd { cur } else { prev };
                            let dir = (cur - prev).normalize() * if fwd { 1.0 } else { -1.0 };
                            let right = V2::new(dir.y, -dir.x);
                            if what == 1 {
                                // Stop line: 0.4 m wide across the approach lanes (right half).
                                let inst = self.instance();
                                self.add_marking(
                                    at + right * 0.3,
                                    at + right * (w - 0.3),
                                    0.2,
                                    MarkingKind::StopLine,
                                    inst,
                                );
                            } else {
                                // Zebra: 0.45 m bars, 0.6 m gaps, 4 m long, across the road.
                                let inst = self.instance();
                                let mut o = -w + 0.5;
                                while o + 0.45 <= w - 0.5 {
                                    let c = at + right * (o + 0.225) + dir * 2.0;
                                    self.add_marking(c - dir * 2.0, c + dir * 2.0, 0.225, MarkingKind::Zebra, inst);
                                    o += 1.05;
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    fn curbs(&mut self) {
        let roads = self.s.roads.clone();
        for r in &roads {
            let inst = self.instance();
            for side in [-1.0, 1.0] {
                let line = r.offset_line(side * (r.half_width() + 0.1));
                for w in line.windows(2).step_by(2) {
                    let (a, b) = (w[0], w[1]);
                    let mid = (a + b) * 0.5;
                    if self.clearance_to_other_roads(mid, r.id) < 0.5 || self.s.road_at(mid, -0.05).is_some() {
                        continue;
                    }
                    let l = (b - a).norm();
                    let yaw = (b.y - a.y).atan2(b.x - a.x);
                    let z = self.s.height(mid.x, mid.y);
                    let obb = Obb::new(V3::new(mid.x, mid.y, z + 0.05), V3::new(l * 0.5 + 0.01, 0.1, 0.1), yaw);
                    self.s.prims.push(Prim {
                        shape: Shape::Box(obb),
                        surface: Surface { class: class::ROAD, instance: inst, material: Material::Concrete },
                    });
                }
            }
        }
    }

    /// Clear of every road by `m` metres (footprint corners and centre).
    fn clear_of_roads(&self, pts: &[V2], m: f64) -> bool {
        pts.iter().all(|p| self.s.road_at(*p, m).is_none())
    }

    fn overlaps_assets(&self, bb: &Aabb) -> bool {
        self.s.assets.iter().any(|a| {
            let o = Aabb { min: V3::from(a.aabb_min), max: V3::from(a.aabb_max) };
            o.overlaps(bb)
        })
    }

    fn buildings(&mut self) {
        let roads = self.s.roads.clone();
        let h = self.s.config.half_extent_m;
        for r in &roads {
            for side in [-1.0, 1.0] {
                let mut s = self.rng.random_range(0.0..10.0);
                let len = length(&r.centerline);
                while s < len {
                    let width = self.rng.random_range(10.0..24.0);
                    let depth = self.rng.random_range(10.0..16.0);
                    let height = 3.2 * self.rng.random_range(2..8) as f64;
                    let (p, d) = along(&r.centerline, s + width * 0.5);
                    let right = V2::new(d.y, -d.x) * side;
                    let off = r.half_width() + self.s.config.building_setback_m + depth * 0.5;
                    let c2 = p + right * off;
                    s += width + self.rng.random_range(4.0..12.0);
                    let yaw = d.y.atan2(d.x);
                    let (u, v) = (d * (width * 0.5), right * (depth * 0.5));
                    let corners = [c2 + u + v, c2 + u - v, c2 - u + v, c2 - u - v, c2];
                    if corners.iter().any(|q| q.x.abs() > h - 2.0 || q.y.abs() > h - 2.0) {
                        continue;
                    }
                    if !self.clear_of_roads(&corners, self.s.config.building_setback_m - 1.0) {
                        continue;
                    }
                    let z0 = corners.iter().map(|q| self.s.height(q.x, q.y)).fold(f64::INFINITY, f64::min) - 0.3;
                    let body = Obb::new(
                        V3::new(c2.x, c2.y, z0 + height * 0.5),
                        V3::new(width * 0.5, depth * 0.5, height * 0.5),
                        yaw,
                    );
                    let bb = body.aabb();
                    if self.overlaps_assets(&bb) {
                        continue;
                    }
                    let windows = Windows {
                        width: self.rng.random_range(1.0..1.8),
                        height: self.rng.random_range(1.2..1.8),
                        spacing: self.rng.random_range(2.8..4.0),
                        storey: 3.2,
                        sill: 0.9,
                        depth: self.rng.random_range(0.15..0.35),
                    };
                    let inst = self.instance();
                    let colour = self.rng.random_range(0..8u8);
                    self.s.prims.push(Prim {
                        shape: Shape::Building(Building { body, windows }),
                        surface: Surface { class: class::BUILDING, instance: inst, material: Material::Facade(colour) },
                    });
                    self.s.assets.push(Asset {
                        instance: inst,
                        class: class::BUILDING,
                        kind: "building".into(),
                        position: [c2.x, c2.y, z0],
                        aabb_min: bb.min.into(),
                        aabb_max: bb.max.into(),
                    });
                }
            }
        }
    }

    fn push_asset(&mut self, inst: u32, class_id: u8, kind: &str, pos: V3, parts: &[Prim]) {
        let bb = parts.iter().fold(Aabb::empty(), |a, p| a.union(&p.aabb()));
        self.s.prims.extend_from_slice(parts);
        self.s.assets.push(Asset {
            instance: inst,
            class: class_id,
            kind: kind.into(),
            position: pos.into(),
            aabb_min: bb.min.into(),
            aabb_max: bb.max.into(),
        });
    }

    fn tree(&mut self, p: V2) {
        let z = self.s.height(p.x, p.y);
        let inst = self.instance();
        let species = self.rng.random_range(0..3);
        let (kind, trunk_h, trunk_r, radii, leaf) = match species {
            0 => {
                let r = self.rng.random_range(2.0..3.5);
                (
                    "tree/broadleaf",
                    self.rng.random_range(2.0..3.2),
                    self.rng.random_range(0.12..0.25),
                    [r, r, r * 0.85],
                    0u8,
                )
            }
            1 => {
                let r = self.rng.random_range(1.2..2.0);
                ("tree/conifer", self.rng.random_range(1.5..2.5), self.rng.random_range(0.1..0.2), [r, r, r * 2.2], 1)
            }
            _ => {
                let r = self.rng.random_range(1.0..1.6);
                ("tree/ornamental", self.rng.random_range(1.2..1.8), self.rng.random_range(0.06..0.1), [r, r, r], 2)
            }
        };
        let s = Surface { class: class::TREE, instance: inst, material: Material::Bark };
        let trunk = Prim {
            shape: Shape::Cylinder(Cylinder {
                base: [p.x, p.y, z - 0.2],
                radius: trunk_r,
                height: trunk_h + radii[2] * 0.6 + 0.2,
            }),
            surface: s,
        };
        let crown = Crown {
            center: [p.x, p.y, z + trunk_h + radii[2]],
            radii,
            cell: self.rng.random_range(0.22..0.32),
            density: self.rng.random_range(0.25..0.4),
            seed: self.rng.random(),
        };
        let leaves = Prim { shape: Shape::Crown(crown), surface: Surface { material: Material::Leaves(leaf), ..s } };
        let bb = trunk.aabb().union(&leaves.aabb());
        if self.overlaps_assets(&bb) {
            return;
        }
        self.push_asset(inst, class::TREE, kind, V3::new(p.x, p.y, z), &[trunk, leaves]);
    }

    fn shrub(&mut self, p: V2) {
        let z = self.s.height(p.x, p.y);
        let inst = self.instance();
        let r = self.rng.random_range(0.5..1.0);
        let crown = Crown {
            center: [p.x, p.y, z + r * 0.6],
            radii: [r * 1.4, r, r * 0.7],
            cell: 0.18,
            density: 0.45,
            seed: self.rng.random(),
        };
        let prim = Prim {
            shape: Shape::Crown(crown),
            surface: Surface { class: class::GREEN_BELT, instance: inst, material: Material::Leaves(3) },
        };
        if self.overlaps_assets(&prim.aabb()) {
            return;
        }
        self.push_asset(inst, class::GREEN_BELT, "shrub", V3::new(p.x, p.y, z), &[prim]);
    }

    /// A pole: a cylinder, plus an arm toward the road with a head (lamp), a plate (sign)
    /// or signal heads.
    fn pole(&mut self, p: V2, toward: V2, kind: &str) {
        let z = self.s.height(p.x, p.y);
        let inst = self.instance();
        let metal = Surface { class: class::POLE, instance: inst, material: Material::Metal };
        let yaw = toward.y.atan2(toward.x);
        let mut parts = Vec::new();
        match kind {
            "pole/lamp" => {
                let h = self.rng.random_range(7.0..10.0);
                parts.push(Prim {
                    shape: Shape::Cylinder(Cylinder { base: [p.x, p.y, z - 0.2], radius: 0.1, height: h + 0.2 }),
                    surface: metal,
                });
                let arm = 1.8;
                let c = p + toward * (arm * 0.5);
                parts.push(Prim {
                    shape: Shape::Box(Obb::new(V3::new(c.x, c.y, z + h - 0.1), V3::new(arm * 0.5, 0.05, 0.05), yaw)),
                    surface: metal,
                });
                let hc = p + toward * arm;
                parts.push(Prim {
                    shape: Shape::Box(Obb::new(V3::new(hc.x, hc.y, z + h - 0.2), V3::new(0.35, 0.15, 0.08), yaw)),
                    surface: metal,
                });
            }
            "pole/sign" => {
                let h = self.rng.random_range(2.5..3.2);
                parts.push(Prim {
                    shape: Shape::Cylinder(Cylinder { base: [p.x, p.y, z - 0.2], radius: 0.04, height: h + 0.2 }),
                    surface: metal,
                });
                let plate = Surface { material: Material::SignFace, ..metal };
                let (w, hh) = (self.rng.random_range(0.3..0.45), self.rng.random_range(0.3..0.45));
                let c = p + toward * 0.06;
                parts.push(Prim {
                    shape: Shape::Box(Obb::new(V3::new(c.x, c.y, z + h - hh), V3::new(0.02, w, hh), yaw)),
                    surface: plate,
                });
            }
            _ => {
                let h = 6.0;
                parts.push(Prim {
                    shape: Shape::Cylinder(Cylinder { base: [p.x, p.y, z - 0.2], radius: 0.15, height: h + 0.2 }),
                    surface: metal,
                });
                let arm = self.rng.random_range(4.0..6.0);
                let c = p + toward * (arm * 0.5);
                parts.push(Prim {
                    shape: Shape::Box(Obb::new(V3::new(c.x, c.y, z + h - 0.15), V3::new(arm * 0.5, 0.08, 0.08), yaw)),
                    surface: metal,
                });
                for k in [0.6, 0.95] {
                    let hc = p + toward * (arm * k);
                    parts.push(Prim {
                        shape: Shape::Box(Obb::new(V3::new(hc.x, hc.y, z + h - 0.75), V3::new(0.15, 0.2, 0.5), yaw)),
                        surface: metal,
                    });
                }
            }
        }
        let bb = parts.iter().fold(Aabb::empty(), |a, q| a.union(&q.aabb()));
        if self.overlaps_assets(&bb) {
            return;
        }
        self.push_asset(inst, class::POLE, kind, V3::new(p.x, p.y, z), &parts);
    }

    fn vegetation_and_poles(&mut self) {
        let roads = self.s.roads.clone();
        let cfg = self.s.config.clone();
        let h = cfg.half_extent_m;
        // Signal poles at the corners of intersections: where two roads' edges meet.
        for r in &roads {
            let pts: Vec<V2> = r.centerline.iter().map(|p| V2::from(*p)).collect();
            for i in 1..pts.len() {
                let (cp, cc) =
                    (self.clearance_to_other_roads(pts[i - 1], r.id), self.clearance_to_other_roads(pts[i], r.id));
                for (outside, inside, fwd) in [(cp, cc, true), (cc, cp, false)] {
                    if outside > 1.5 && inside <= 1.5 {
                        let at = if fwd { pts[i] } else { pts[i - 1] };
                        let dir = (pts[i] - pts[i - 1]).normalize() * if fwd { 1.0 } else { -1.0 };
                        let right = V2::new(dir.y, -dir.x);
                        let p = at + right * (r.half_width() + 1.2) - dir * 2.0;
                        self.pole(p, -right, "pole/signal");
                        let s = at + right * (r.half_width() + 1.0) - dir * 14.0;
                        self.pole(s, -right, "pole/sign");
                    }
                }
            }
        }
        for r in &roads {
            let len = length(&r.centerline);
            for side in [-1.0, 1.0] {
                // Trees and shrubs in the green belt, lamps at the curb.
                let mut s = self.rng.random_range(2.0..cfg.tree_spacing_m);
                while s < len {
                    let (p, d) = along(&r.centerline, s);
                    let right = V2::new(d.y, -d.x) * side;
                    let q = p + right * (r.half_width() + 2.6 + self.rng.random_range(-0.3..0.3));
                    if q.x.abs() < h - 3.0
                        && q.y.abs() < h - 3.0
                        && self.clearance_to_other_roads(q, r.id) > 5.0
                        && self.clear_of_roads(&[q], 1.5)
                    {
                        self.tree(q);
                    }
                    let q2 = p + right * (r.half_width() + 2.6) + d * (cfg.tree_spacing_m * 0.5);
                    if q2.x.abs() < h - 3.0
                        && q2.y.abs() < h - 3.0
                        && self.clearance_to_other_roads(q2, r.id) > 4.0
                        && self.clear_of_roads(&[q2], 1.2)
                    {
                        self.shrub(q2);
                    }
                    s += cfg.tree_spacing_m * self.rng.random_range(0.85..1.15);
                }
                let mut s = self.rng.random_range(5.0..cfg.lamp_spacing_m)
                    + if side > 0.0 { cfg.lamp_spacing_m * 0.5 } else { 0.0 };
                while s < len {
                    let (p, d) = along(&r.centerline, s);
                    let right = V2::new(d.y, -d.x) * side;
                    let q = p + right * (r.half_width() + 0.7);
                    if q.x.abs() < h - 2.0
                        && q.y.abs() < h - 2.0
                        && self.clearance_to_other_roads(q, r.id) > 3.0
                        && self.clear_of_roads(&[q], 0.5)
                    {
                        self.pole(q, -right, "pole/lamp");
                    }
                    s += cfg.lamp_spacing_m;
                }
            }
        }
    }

    fn car_half(&mut self) -> (&'static str, V3) {
        match self.rng.random_range(0..10) {
            0..=4 => ("car/sedan", V3::new(2.3, 0.9, 0.6)),
            5..=7 => ("car/suv", V3::new(2.4, 0.95, 0.8)),
            8 => ("car/van", V3::new(2.6, 1.0, 1.0)),
            _ => ("car/bus", V3::new(5.5, 1.25, 1.5)),
        }
    }

    fn cars(&mut self) {
        let roads = self.s.roads.clone();
        let h = self.s.config.half_extent_m;
        let mut tries = 0;
        let mut placed = 0;
        while placed < self.s.config.parked_cars && tries < 400 {
            tries += 1;
            let r = &roads[self.rng.random_range(0..roads.len())];
            let len = length(&r.centerline);
            let s = self.rng.random_range(0.0..len);
            let side = if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let (p, d) = along(&r.centerline, s);
            let right = V2::new(d.y, -d.x) * side;
            let (kind, half) = self.car_half();
            if kind == "car/bus" {
                continue;
            }
            // Parking bays in the green belt beside the curb.
            let c = p + right * (r.half_width() + 0.4 + half.y + 0.2);
            if c.x.abs() > h - 5.0
                || c.y.abs() > h - 5.0
                || self.clearance_to_other_roads(c, r.id) < 8.0
                || !self.clear_of_roads(&[c], half.y)
            {
                continue;
            }
            let z = self.s.height(c.x, c.y);
            let inst = self.instance();
            let yaw = d.y.atan2(d.x);
            let colour = self.rng.random_range(0..8u8);
            let paint = Surface { class: class::CAR, instance: inst, material: Material::CarPaint(colour) };
            let body = Prim {
                shape: Shape::Box(Obb::new(
                    V3::new(c.x, c.y, z + 0.25 + half.z * 0.55),
                    V3::new(half.x, half.y, half.z * 0.55),
                    yaw,
                )),
                surface: paint,
            };
            let cabin = Prim {
                shape: Shape::Box(Obb::new(
                    V3::new(c.x, c.y, z + 0.25 + half.z * 1.55),
                    V3::new(half.x * 0.55, half.y * 0.92, half.z * 0.45),
                    yaw,
                )),
                surface: Surface { material: Material::Glass, ..paint },
            };
            let bb = body.aabb().union(&cabin.aabb());
            if self.overlaps_assets(&bb) {
                continue;
            }
            self.push_asset(inst, class::CAR, kind, V3::new(c.x, c.y, z), &[body, cabin]);
            placed += 1;
        }
        // Moving cars on the main road's inner lanes; the survey vehicle keeps to the outer
        // lanes and the cross roads (see drive.rs).
        let lanes: Vec<u32> = self.s.lanes.iter().filter(|l| l.road == 0 && l.index.abs() == 1).map(|l| l.id).collect();
        for k in 0..self.s.config.moving_cars {
            if lanes.is_empty() {
                break;
            }
            let lane = lanes[k % lanes.len()];
            let len = length(&self.s.lanes[lane as usize].centerline);
            let (_, half) = self.car_half();
            let inst = self.instance();
            let m = MovingCar {
                instance: inst,
                lane,
                s0: self.rng.random_range(0.0..len),
                speed: self.rng.random_range(8.0..14.0),
                half: half.into(),
                material: self.rng.random_range(0..8u8),
            };
            self.s.moving.push(m);
        }
    }

    fn finish(mut self) -> Scene {
        self.s.bvh = Bvh::build(&self.s.prims);
        for (i, p) in self.s.prims.iter().enumerate() {
            self.s.by_instance.entry(p.surface.instance).or_default().push(i as u32);
        }
        self.s.lane_cum = self
            .s
            .lanes
            .iter()
            .map(|l| {
                let mut acc = 0.0;
                let mut v = vec![0.0];
                for w in l.centerline.windows(2) {
                    acc += (V2::from(w[1]) - V2::from(w[0])).norm();
                    v.push(acc);
                }
                v
            })
            .collect();
        self.s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_has_what_the_issue_lists() {
        let s = Scene::generate(1, &SceneConfig::default_preset()).expect("scene");
        assert!(s.roads.len() >= 3);
        assert!(
            s.roads.iter().any(|r| r.lanes_per_direction == 2) && s.roads.iter().any(|r| r.lanes_per_direction == 1)
        );
        for k in [
            MarkingKind::CenterLine,
            MarkingKind::LaneDivider,
            MarkingKind::EdgeLine,
            MarkingKind::StopLine,
            MarkingKind::Zebra,
        ] {
            assert!(s.markings.iter().any(|m| m.kind == k), "{k:?}");
        }
        for kind in ["tree/", "pole/lamp", "pole/sign", "pole/signal", "car/", "building", "shrub"] {
            assert!(s.assets.iter().any(|a| a.kind.starts_with(kind)), "{kind}");
        }
        assert!(!s.moving.is_empty());
        // The ground is continuous across a road edge (the crown meets the plane).
        let r = &s.roads[0];
        let (p, d) = along(&r.centerline, 30.0);
        let n = V2::new(d.y, -d.x);
        let e = p + n * r.half_width();
        assert!(
            (s.height(e.x + n.x * 1e-4, e.y + n.y * 1e-4) - s.height(e.x - n.x * 1e-4, e.y - n.y * 1e-4)).abs() < 1e-5
        );
        // Dashes: 6 m on, 9 m off.
        let dash: Vec<&Marking> = s.markings.iter().filter(|m| m.kind == MarkingKind::LaneDivider).collect();
        let mut per: std::collections::BTreeMap<u32, f64> = Default::default();
        for m in &dash {
            *per.entry(m.instance).or_default() += 2.0 * m.half_len;
        }
        let full = per.values().filter(|l| (**l - 6.0).abs() < 1.01).count();
        assert!(full * 2 > per.len(), "most dashes are 6 m: {per:?}");
    }

    #[test]
    fn rays_hit_ground_and_objects() {
        let s = Scene::generate(3, &SceneConfig::small()).expect("scene");
        let r = Ray { o: V3::new(0.0, 0.0, 50.0), d: V3::new(0.0, 0.0, -1.0) };
        let h = s.cast(&r, 100.0, 0.0).expect("ground");
        assert!(matches!(h.surface.class, class::ROAD | class::MARKING));
        assert!((r.at(h.t).z - s.height(0.0, 0.0)).abs() < 1e-6);
        let a = s.assets.iter().find(|a| a.class == class::BUILDING).expect("a building");
        let c = V3::from(a.aabb_max) * 0.5 + V3::from(a.aabb_min) * 0.5;
        let r = Ray { o: V3::new(c.x, c.y, 200.0), d: V3::new(0.0, 0.0, -1.0) };
        let h = s.cast(&r, 500.0, 0.0).expect("roof");
        assert_eq!(h.surface.class, class::BUILDING);
    }
}
