//! A photogrammetry-like cloud: what dense MVS from the UAV survey would give, for fusion
//! and segmentation work before the SfM node exists. Surfaces are sampled where a UAV
//! sees them:
//! - a nadir pass: vertical rays on a jittered grid (`density_per_m2`) give the first
//!   surface from above (ground, markings, roofs, canopy tops, car roofs);
//! - the sides of solid primitives (façades with their window recesses, car sides, poles,
//!   trunks, curbs) sampled on their faces at the same density, kept where a 45° oblique
//!   view along the face's normal sees them;
//! - crown sides, from four 45° oblique ray grids, thinned so that the density stays the
//!   target one.
//!
//! and then degraded as MVS is: noise (mostly along the normal), dropout patches, glass
//! mostly missing, sparse ground under canopy (only where an oblique view reaches it),
//! gaps at building feet; no points under cars or under canopy from below. Moving cars
//! are not in it (MVS drops what moves between views). Colours come from the same
//! textures and lighting as the UAV images ([`crate::uav::albedo`]).
//!
//! The points are then moved into the `uav_map` frame by a seeded rigid transform
//! `T_map_uavmap` (a few degrees of yaw, tilt under a degree, metres of shift): the
//! registration the fuser must find. Output: `uav_cloud.ply` (uav_map) and
//! `uav_cloud_transform.json` in the truth folder (optionally `uav_cloud_map_exact.ply`),
//! and a bag with one PointCloud2 per 40 m tile on `/uav/cloud`.
//!
//! Deterministic: each tile has its own generator seeded from the scene seed and the tile
//! index, tiles are sampled in parallel and written in order.

use crate::common::{check_range, gauss, io_err, write_json, SimError};
use crate::geom::{hash3, hash64, unit, Crown, Material, Obb, Ray, Shape, Surface, V3};
use crate::scene::{class, Scene};
use crate::uav::{albedo, irradiance, Accel, Caster};
use nalgebra::{Matrix4, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::io::{Seek, SeekFrom, Write};
use std::path::Path;
use std::time::Instant;
use tjy_graph::bag::write::{BagCompression, BagOptions, BagWriter};
use tjy_msgs::{CloudLayout, Header, PointCloud2, PointField, RosMessage};

pub const TOPIC_CLOUD: &str = "/uav/cloud";
pub const FRAME: &str = "uav_map";

/// Photogrammetry cloud knobs (the presets fill them; every one can be overridden).
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct UavCloudConfig {
    /// Points per m² of surface seen from above (and of façades seen obliquely).
    pub density_per_m2: f64,
    /// Noise σ along the surface normal, and within the surface (m).
    pub noise_m: f64,
    pub tangential_noise_m: f64,
    /// Dropout patches: cells of `hole_cell_m`, each holding with probability
    /// `hole_fraction` a spherical hole of radius up to `hole_max_radius_m`.
    pub hole_cell_m: f64,
    pub hole_fraction: f64,
    pub hole_max_radius_m: f64,
    /// Fraction kept of the ground under canopy that an oblique view reaches.
    pub under_canopy_keep: f64,
    /// Within this height above the ground (vertical surfaces) or distance from a wall
    /// (ground), the density falls linearly to `foot_keep` at the foot.
    pub foot_gap_m: f64,
    pub foot_keep: f64,
    /// Fraction of glass points kept (MVS fails on reflections).
    pub glass_keep: f64,
    /// Colour noise (σ, 8-bit numbers) and sun shadows in the colours.
    pub colour_noise: f64,
    pub shadows: bool,
    pub sun_azimuth_deg: f64,
    pub sun_elevation_deg: f64,
    /// The uav_map frame: |yaw| drawn in [yaw_min_deg, yaw_max_deg] with a random sign,
    /// roll and pitch in ±tilt_max_deg, horizontal shift in ±shift_max_m (vertical a third
    /// of it).
    pub yaw_min_deg: f64,
    pub yaw_max_deg: f64,
    pub tilt_max_deg: f64,
    pub shift_max_m: f64,
    /// Side of the square tiles, one PointCloud2 each (m).
    pub tile_m: f64,
    /// Header stamp of the cloud messages (ns).
    pub stamp_ns: u64,
    /// Also write the exact points (before noise and transform) in `map` with normals.
    pub exact_ply: bool,
    /// Refuse a cloud expected to exceed this many points (memory and disk guard).
    pub max_points: u64,
}

impl UavCloudConfig {
    /// The shipped demo cloud over the small scene: 50 points/m², about 1 M points, a bag
    /// of about 14 MB.
    pub fn small() -> Self {
        Self { density_per_m2: 20.0, ..Self::default_preset() }
    }

    /// The default: 1000 points/m², like dense MVS from 2–3 cm imagery.
    pub fn default_preset() -> Self {
        Self {
            density_per_m2: 1000.0,
            noise_m: 0.04,
            tangential_noise_m: 0.01,
            hole_cell_m: 4.0,
            hole_fraction: 0.12,
            hole_max_radius_m: 1.5,
            under_canopy_keep: 0.25,
            foot_gap_m: 1.5,
            foot_keep: 0.3,
            glass_keep: 0.3,
            colour_noise: 3.0,
            shadows: true,
            sun_azimuth_deg: 150.0,
            sun_elevation_deg: 55.0,
            yaw_min_deg: 1.0,
            yaw_max_deg: 4.0,
            tilt_max_deg: 0.6,
            shift_max_m: 6.0,
            tile_m: 40.0,
            stamp_ns: 1_718_003_600_000_000_000,
            exact_ply: false,
            max_points: 200_000_000,
        }
    }

    /// Every knob in range, or the name of the first that is not, with its range.
    pub fn validate(&self) -> Result<(), String> {
        check_range("density_per_m2", self.density_per_m2, 1.0, 20_000.0)?;
        check_range("noise_m", self.noise_m, 0.0, 1.0)?;
        check_range("tangential_noise_m", self.tangential_noise_m, 0.0, 1.0)?;
        check_range("hole_cell_m", self.hole_cell_m, 0.5, 100.0)?;
        check_range("hole_fraction", self.hole_fraction, 0.0, 1.0)?;
        check_range("hole_max_radius_m", self.hole_max_radius_m, 0.0, self.hole_cell_m * 0.5)?;
        check_range("under_canopy_keep", self.under_canopy_keep, 0.0, 1.0)?;
        check_range("foot_gap_m", self.foot_gap_m, 0.0, 10.0)?;
        check_range("foot_keep", self.foot_keep, 0.0, 1.0)?;
        check_range("glass_keep", self.glass_keep, 0.0, 1.0)?;
        check_range("colour_noise", self.colour_noise, 0.0, 50.0)?;
        check_range("sun_azimuth_deg", self.sun_azimuth_deg, 0.0, 360.0)?;
        check_range("sun_elevation_deg", self.sun_elevation_deg, 5.0, 90.0)?;
        check_range("yaw_min_deg", self.yaw_min_deg, 0.0, 45.0)?;
        check_range("yaw_max_deg", self.yaw_max_deg, self.yaw_min_deg, 45.0)?;
        check_range("tilt_max_deg", self.tilt_max_deg, 0.0, 5.0)?;
        check_range("shift_max_m", self.shift_max_m, 0.0, 1000.0)?;
        check_range("tile_m", self.tile_m, 5.0, 1000.0)?;
        check_range("max_points", self.max_points as f64, 1.0, 2e9)?;
        Ok(())
    }

    fn sun_dir(&self) -> V3 {
        let (az, el) = (self.sun_azimuth_deg.to_radians(), self.sun_elevation_deg.to_radians());
        V3::new(az.sin() * el.cos(), az.cos() * el.cos(), el.sin())
    }
}

/// What the cloud holds and what it cost.
#[derive(Debug, Clone, Serialize)]
pub struct CloudSummary {
    pub points: u64,
    pub points_per_class: Vec<(String, u64)>,
    pub tiles: usize,
    pub rays: u64,
    pub seconds: f64,
    pub ply_bytes: u64,
    pub bag_bytes: u64,
    pub yaw_deg: f64,
    pub translation_m: [f64; 3],
}

/// The truth of the frame change, in `uav_cloud_transform.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CloudTransform {
    pub convention: String,
    /// Row-major 4×4: p_map = T_map_uavmap · p_uavmap.
    pub t_map_uavmap: [[f64; 4]; 4],
    pub yaw_deg: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
    pub translation_m: [f64; 3],
    pub noise_m: f64,
}

impl CloudTransform {
    /// Draw the transform for `seed`.
    pub fn draw(seed: u64, cfg: &UavCloudConfig) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(hash64(seed ^ 0x5541_565f_4d41_5054));
        let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let yaw = sign * (cfg.yaw_min_deg + (cfg.yaw_max_deg - cfg.yaw_min_deg) * rng.random::<f64>());
        let tilt = |r: &mut ChaCha8Rng| (r.random::<f64>() * 2.0 - 1.0) * cfg.tilt_max_deg;
        let (roll, pitch) = (tilt(&mut rng), tilt(&mut rng));
        let s = cfg.shift_max_m;
        let t = [
            (rng.random::<f64>() * 2.0 - 1.0) * s,
            (rng.random::<f64>() * 2.0 - 1.0) * s,
            (rng.random::<f64>() * 2.0 - 1.0) * s / 3.0,
        ];
        let r = Rotation3::from_euler_angles(roll.to_radians(), pitch.to_radians(), yaw.to_radians());
        let mut m = [[0.0; 4]; 4];
        for (i, row) in m.iter_mut().enumerate().take(3) {
            for (j, v) in row.iter_mut().enumerate().take(3) {
                *v = r[(i, j)];
            }
            row[3] = t[i];
        }
        m[3][3] = 1.0;
        Self {
            convention: "p_map = T_map_uavmap * p_uavmap (homogeneous, row-major); R = Rz(yaw) Ry(pitch) Rx(roll); uav_cloud.ply holds p_uavmap".into(),
            t_map_uavmap: m,
            yaw_deg: yaw,
            pitch_deg: pitch,
            roll_deg: roll,
            translation_m: t,
            noise_m: cfg.noise_m,
        }
    }

    pub fn matrix(&self) -> Matrix4<f64> {
        Matrix4::from_fn(|i, j| self.t_map_uavmap[i][j])
    }

    /// uav_map → map.
    pub fn to_map(&self, p: &V3) -> V3 {
        let m = self.matrix();
        m.fixed_view::<3, 3>(0, 0) * p + Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)])
    }

    /// map → uav_map.
    pub fn to_uav(&self, p: &V3) -> V3 {
        let m = self.matrix();
        let r = m.fixed_view::<3, 3>(0, 0);
        r.transpose() * (p - Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]))
    }
}

/// One point: exact position and normal in map, noisy position in uav_map, colour, class.
#[derive(Debug, Clone, Copy)]
struct Pt {
    exact: V3,
    normal: V3,
    uav: [f32; 3],
    rgb: [u8; 3],
    label: u8,
    instance: u32,
}

/// View directions (surface → camera) of the four 45° obliques.
fn oblique_views() -> [V3; 4] {
    let c = std::f64::consts::FRAC_1_SQRT_2;
    [V3::new(0.0, -c, c), V3::new(-c, 0.0, c), V3::new(0.0, c, c), V3::new(c, 0.0, c)]
}

struct Sampler<'a> {
    scene: &'a Scene,
    accel: &'a Accel<'a>,
    caster: Caster<'a>,
    cfg: &'a UavCloudConfig,
    tf: &'a CloudTransform,
    sun: V3,
    z_top: f64,
    spacing: f64,
    /// Buildings' footprints (for the gaps at their feet) and crowns' (centre, horizontal
    /// radius) near the tile.
    buildings: Vec<Obb>,
    crowns: Vec<(f64, f64, f64)>,
    seed: u64,
}

#[inline]
fn gamma(v: f32) -> f32 {
    v.max(0.0).powf(1.0 / 2.2) * 255.0
}

impl Sampler<'_> {
    /// Inside a dropout patch?
    fn in_hole(&self, p: &V3) -> bool {
        let c = self.cfg.hole_cell_m;
        if self.cfg.hole_fraction <= 0.0 || self.cfg.hole_max_radius_m <= 0.0 {
            return false;
        }
        let g = p / c;
        let base = [(g.x - 0.5).floor() as i64, (g.y - 0.5).floor() as i64, (g.z - 0.5).floor() as i64];
        for di in 0..2 {
            for dj in 0..2 {
                for dk in 0..2 {
                    let (i, j, k) = (base[0] + di, base[1] + dj, base[2] + dk);
                    let h = hash3(self.seed ^ 0x484f_4c45, i, j, k);
                    if unit(h) >= self.cfg.hole_fraction {
                        continue;
                    }
                    let u = |s: u32| unit(hash64(h.rotate_left(s)));
                    let centre = V3::new(i as f64 + u(7), j as f64 + u(19), k as f64 + u(31)) * c;
                    let r = self.cfg.hole_max_radius_m * (0.3 + 0.7 * u(43));
                    if (p - centre).norm_squared() < r * r {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Horizontal distance from (x, y) to the nearest building footprint (∞ if far).
    fn building_distance(&self, p: &V3) -> f64 {
        let mut best = f64::INFINITY;
        for b in &self.buildings {
            let q = b.to_local(p);
            let dx = (q.x.abs() - b.half[0]).max(0.0);
            let dy = (q.y.abs() - b.half[1]).max(0.0);
            best = best.min((dx * dx + dy * dy).sqrt());
        }
        best
    }

    fn under_crown(&self, x: f64, y: f64) -> bool {
        self.crowns.iter().any(|&(cx, cy, r)| (x - cx).powi(2) + (y - cy).powi(2) < r * r)
    }

    fn foot_keep(&self, d: f64) -> f64 {
        if self.cfg.foot_gap_m <= 0.0 || d >= self.cfg.foot_gap_m {
            1.0
        } else {
            self.cfg.foot_keep + (1.0 - self.cfg.foot_keep) * (d.max(0.0) / self.cfg.foot_gap_m)
        }
    }

    /// Visible along `view` (toward the sky) from the surface point `p` with normal `n`?
    fn sees(&self, p: &V3, n: &V3, view: &V3) -> bool {
        let r = Ray { o: p + n * 2e-3 + view * 1e-3, d: *view };
        !self.caster.occluded(&r, 500.0)
    }

    /// Degrade and record a surface point (exact `p`, outward normal `n`).
    fn emit(&mut self, rng: &mut ChaCha8Rng, out: &mut Vec<Pt>, p: V3, n: V3, s: Surface, rays: &mut u64) {
        if s.material == Material::Glass && rng.random::<f64>() >= self.cfg.glass_keep {
            return;
        }
        if self.in_hole(&p) {
            return;
        }
        let a = albedo(&s, &p, &n);
        let e = irradiance(&self.caster, &p, &n, &self.sun, self.cfg.shadows);
        *rays += (self.cfg.shadows && n.dot(&self.sun) > 0.0) as u64;
        let mut rgb = [0u8; 3];
        for q in 0..3 {
            let v = gamma(a[q] * e[q]) as f64 + gauss(rng) * self.cfg.colour_noise;
            rgb[q] = v.round().clamp(0.0, 255.0) as u8;
        }
        // Noise: mostly along the normal (MVS depth error), a little within the surface.
        let t1 = if n.z.abs() < 0.9 { n.cross(&V3::z()).normalize() } else { n.cross(&V3::x()).normalize() };
        let t2 = n.cross(&t1);
        let noisy = p
            + n * (gauss(rng) * self.cfg.noise_m)
            + t1 * (gauss(rng) * self.cfg.tangential_noise_m)
            + t2 * (gauss(rng) * self.cfg.tangential_noise_m);
        let q = self.tf.to_uav(&noisy);
        out.push(Pt {
            exact: p,
            normal: n,
            uav: [q.x as f32, q.y as f32, q.z as f32],
            rgb,
            label: s.class,
            instance: s.instance,
        });
    }

    fn is_ground(s: &Surface) -> bool {
        matches!(s.material, Material::Asphalt | Material::Paint | Material::YellowPaint | Material::Grass)
            && (s.class != class::GREEN_BELT || s.instance == 0)
    }

    /// Nadir pass over the square [x0, x0 + w) × [y0, y0 + w).
    fn nadir(&mut self, rng: &mut ChaCha8Rng, out: &mut Vec<Pt>, x0: f64, y0: f64, w: f64, rays: &mut u64) {
        let s = self.spacing;
        let n = (w / s).round().max(1.0) as usize;
        let s = w / n as f64;
        let views = oblique_views();
        for j in 0..n {
            for i in 0..n {
                let x = x0 + (i as f64 + rng.random::<f64>()) * s;
                let y = y0 + (j as f64 + rng.random::<f64>()) * s;
                let r = Ray { o: V3::new(x, y, self.z_top), d: V3::new(0.0, 0.0, -1.0) };
                *rays += 1;
                let Some(h) = self.caster.cast(&r, self.z_top + 1000.0) else { continue };
                let p = r.at(h.t);
                let nn = if h.n.z < 0.0 { -h.n } else { h.n };
                if Self::is_ground(&h.surface) {
                    if rng.random::<f64>() >= self.foot_keep(self.building_distance(&p)) {
                        continue;
                    }
                    // Seen through a gap in foliage: MVS rarely gets it.
                    if self.under_crown(x, y) && rng.random::<f64>() >= self.cfg.under_canopy_keep {
                        continue;
                    }
                    self.emit(rng, out, p, nn, h.surface, rays);
                    continue;
                }
                self.emit(rng, out, p, nn, h.surface, rays);
                // Under a crown: the ground there, where an oblique view reaches it, sparsely.
                if matches!(h.surface.material, Material::Leaves(_)) && rng.random::<f64>() < self.cfg.under_canopy_keep
                {
                    let gz = self.scene.height(x, y);
                    let g = V3::new(x, y, gz);
                    *rays += 4;
                    if views.iter().any(|v| self.sees(&g, &V3::z(), v)) {
                        let surf = self.accel.ground.surface(x, y);
                        self.emit(rng, out, g, V3::z(), surf, rays);
                    }
                }
            }
        }
    }

    /// Sample a planar face: centre `c`, unit axes `u`, `v` with half extents `hu`, `hv`,
    /// outward normal `n`; each sample is found on the real surface by a short ray along
    /// the oblique view of the face and kept if that view reaches the sky.
    #[allow(clippy::too_many_arguments)]
    fn face(
        &mut self,
        rng: &mut ChaCha8Rng,
        out: &mut Vec<Pt>,
        instance: u32,
        c: V3,
        u: V3,
        v: V3,
        hu: f64,
        hv: f64,
        n: V3,
        rays: &mut u64,
    ) {
        let nh = V3::new(n.x, n.y, 0.0);
        if nh.norm() < 1e-6 {
            return;
        }
        let view = (nh.normalize() + V3::z()).normalize();
        let s = self.spacing;
        let (nu, nv) = (((2.0 * hu) / s).ceil().max(1.0) as usize, ((2.0 * hv) / s).ceil().max(1.0) as usize);
        let (su, sv) = (2.0 * hu / nu as f64, 2.0 * hv / nv as f64);
        // Keep the expected density: a cell's area is su·sv, the target 1/s².
        let keep = (su * sv) / (s * s);
        for b in 0..nv {
            for a in 0..nu {
                let pu = -hu + (a as f64 + rng.random::<f64>()) * su;
                let pv = -hv + (b as f64 + rng.random::<f64>()) * sv;
                if keep < 1.0 && rng.random::<f64>() >= keep {
                    continue;
                }
                let p = c + u * pu + v * pv;
                let above = p.z - self.scene.height(p.x, p.y);
                if above < -0.01 || rng.random::<f64>() >= self.foot_keep(above) {
                    continue;
                }
                self.surface_point(rng, out, instance, p, view, rays);
            }
        }
    }

    /// Find the surface near `p` along `view` (a short ray from outside), and keep it if
    /// the view from there is clear.
    fn surface_point(
        &mut self,
        rng: &mut ChaCha8Rng,
        out: &mut Vec<Pt>,
        instance: u32,
        p: V3,
        view: V3,
        rays: &mut u64,
    ) {
        let r = Ray { o: p + view * 0.8, d: -view };
        *rays += 2;
        let Some(h) = self.caster.cast(&r, 2.0) else { return };
        if h.surface.instance != instance {
            return;
        }
        let q = r.at(h.t);
        let n = if h.n.dot(&view) < 0.0 { -h.n } else { h.n };
        if !self.sees(&q, &n, &view) {
            return;
        }
        self.emit(rng, out, q, n, h.surface, rays);
    }

    /// The sides of a solid primitive.
    fn sides(&mut self, rng: &mut ChaCha8Rng, out: &mut Vec<Pt>, shape: &Shape, s: &Surface, rays: &mut u64) {
        match shape {
            Shape::Box(b) => self.box_sides(rng, out, b, s.instance, rays),
            Shape::Building(b) => self.box_sides(rng, out, &b.body, s.instance, rays),
            Shape::Cylinder(c) => {
                let base = V3::from(c.base);
                let circ = std::f64::consts::TAU * c.radius;
                let n_around = (circ / self.spacing).ceil().max(3.0) as usize;
                let n_up = (c.height / self.spacing).ceil().max(1.0) as usize;
                let (sa, sz) = (std::f64::consts::TAU / n_around as f64, c.height / n_up as f64);
                let keep = (circ / n_around as f64 * sz) / (self.spacing * self.spacing);
                for b in 0..n_up {
                    for a in 0..n_around {
                        let th = (a as f64 + rng.random::<f64>()) * sa;
                        let z = base.z + (b as f64 + rng.random::<f64>()) * sz;
                        if keep < 1.0 && rng.random::<f64>() >= keep {
                            continue;
                        }
                        let n = V3::new(th.cos(), th.sin(), 0.0);
                        let p = V3::new(base.x, base.y, z) + n * c.radius;
                        let above = p.z - self.scene.height(p.x, p.y);
                        if above < -0.01 || rng.random::<f64>() >= self.foot_keep(above) {
                            continue;
                        }
                        let view = (n + V3::z()).normalize();
                        self.surface_point(rng, out, s.instance, p, view, rays);
                    }
                }
            }
            Shape::Crown(_) => {}
        }
    }

    fn box_sides(&mut self, rng: &mut ChaCha8Rng, out: &mut Vec<Pt>, b: &Obb, instance: u32, rays: &mut u64) {
        let c = V3::from(b.center);
        let h = V3::from(b.half);
        let (ex, ey) = (b.dir_to_world(&V3::x()), b.dir_to_world(&V3::y()));
        for sgn in [-1.0, 1.0] {
            self.face(rng, out, instance, c + ex * (sgn * h.x), ey, V3::z(), h.y, h.z, ex * sgn, rays);
            self.face(rng, out, instance, c + ey * (sgn * h.y), ex, V3::z(), h.x, h.z, ey * sgn, rays);
        }
    }

    /// Crown sides: four oblique ray grids toward the crown; a hit with normal n is kept
    /// with probability (1 − max(0, n_z)) / max(1, Σ_k max(0, view_k · n)), so the obliques
    /// add the density the nadir pass does not give.
    fn crown_sides(&mut self, rng: &mut ChaCha8Rng, out: &mut Vec<Pt>, crown: &Crown, s: &Surface, rays: &mut u64) {
        let views = oblique_views();
        let c = V3::from(crown.center);
        let rad = crown.radii.iter().fold(0.0f64, |a, b| a.max(*b)) + crown.cell;
        let sp = self.spacing;
        let n = ((2.0 * rad) / sp).ceil() as usize;
        for view in views {
            // A grid on the plane through the centre, perpendicular to the view.
            let e1 = V3::z().cross(&view).normalize();
            let e2 = view.cross(&e1);
            for j in 0..n {
                for i in 0..n {
                    let a = -rad + (i as f64 + rng.random::<f64>()) * sp;
                    let b = -rad + (j as f64 + rng.random::<f64>()) * sp;
                    if a * a + b * b > rad * rad {
                        continue;
                    }
                    let o = c + e1 * a + e2 * b + view * (rad + 1.0);
                    let r = Ray { o, d: -view };
                    *rays += 1;
                    let Some(h) = self.caster.cast(&r, 2.0 * rad + 2.0) else { continue };
                    if h.surface != *s {
                        continue;
                    }
                    let q = r.at(h.t);
                    let nrm = h.n;
                    let sum: f64 = views.iter().map(|v| v.dot(&nrm).max(0.0)).sum();
                    let keep = (1.0 - nrm.z.max(0.0)) / sum.max(1.0);
                    if rng.random::<f64>() >= keep {
                        continue;
                    }
                    *rays += 1;
                    if !self.sees(&q, &nrm, &view) {
                        continue;
                    }
                    self.emit(rng, out, q, nrm, h.surface, rays);
                }
            }
        }
    }
}

/// Tile (i, j) of a grid of `n`×`n` tiles of side `w` from (x0, x0).
struct Tile {
    index: usize,
    x0: f64,
    y0: f64,
    w: f64,
}

fn bag_err(dir: &Path) -> impl Fn(tjy_graph::bag::write::BagWriteError) -> SimError + '_ {
    move |e| SimError::Bag { path: dir.display().to_string(), why: e.to_string() }
}

/// A binary little-endian PLY written as it goes; the vertex count (zero-padded to a
/// fixed width) is patched in at the end.
struct PlyStream {
    f: std::io::BufWriter<std::fs::File>,
    path: std::path::PathBuf,
    count_at: u64,
    rows: u64,
}

const COUNT_WIDTH: usize = 12;

impl PlyStream {
    fn create(path: &Path, comment: &str, props: &[(&str, &str)]) -> Result<Self, SimError> {
        let mut f = std::io::BufWriter::new(std::fs::File::create(path).map_err(io_err(path))?);
        let pre = format!("ply\nformat binary_little_endian 1.0\ncomment {comment}\nelement vertex ");
        let mut head = pre.clone() + &format!("{:0w$}\n", 0, w = COUNT_WIDTH);
        for (t, n) in props {
            head += &format!("property {t} {n}\n");
        }
        head += "end_header\n";
        f.write_all(head.as_bytes()).map_err(io_err(path))?;
        Ok(Self { f, path: path.to_path_buf(), count_at: pre.len() as u64, rows: 0 })
    }

    fn write(&mut self, row: &[u8]) -> Result<(), SimError> {
        self.rows += 1;
        self.f.write_all(row).map_err(io_err(&self.path))
    }

    fn finish(mut self) -> Result<u64, SimError> {
        let path = self.path.clone();
        self.f.flush().map_err(io_err(&path))?;
        let mut f = self
            .f
            .into_inner()
            .map_err(|e| SimError::Io { path: path.display().to_string(), source: e.into_error() })?;
        f.seek(SeekFrom::Start(self.count_at)).map_err(io_err(&path))?;
        f.write_all(format!("{:0w$}", self.rows, w = COUNT_WIDTH).as_bytes()).map_err(io_err(&path))?;
        let len = f.seek(SeekFrom::End(0)).map_err(io_err(&path))?;
        Ok(len)
    }
}

/// The PointCloud2 layout of `/uav/cloud`: x y z float32, rgb (packed float32), label
/// uint8, padded to 20 bytes.
pub fn cloud_layout() -> CloudLayout {
    CloudLayout::new()
        .with("x", PointField::FLOAT32, 1)
        .with("y", PointField::FLOAT32, 1)
        .with("z", PointField::FLOAT32, 1)
        .with("rgb", PointField::FLOAT32, 1)
        .with("label", PointField::UINT8, 1)
        .padded_to(4)
}

/// Make the cloud for `scene`: the bag folder `bag_dir` (new) with `/uav/cloud` tiles, and
/// `uav_cloud.ply`, `uav_cloud_transform.json` (and optionally `uav_cloud_map_exact.ply`)
/// in `truth_dir`.
pub fn photogrammetry_cloud(
    scene: &Scene,
    cfg: &UavCloudConfig,
    bag_dir: &Path,
    truth_dir: &Path,
) -> Result<CloudSummary, SimError> {
    let t_start = Instant::now();
    cfg.validate().map_err(SimError::Config)?;
    let h = scene.config.half_extent_m;
    // Expected size: ground and roofs, plus façades (about the scene's area again).
    let expected = (2.0 * h).powi(2) * 2.0 * cfg.density_per_m2;
    if expected > cfg.max_points as f64 {
        return Err(SimError::Config(format!(
            "about {expected:.0} points expected, more than max_points = {} (lower density_per_m2 or raise max_points)",
            cfg.max_points
        )));
    }
    std::fs::create_dir_all(truth_dir).map_err(io_err(truth_dir))?;
    let mut bag = BagWriter::create(bag_dir, BagOptions { compression: BagCompression::Zstd, ..Default::default() })
        .map_err(bag_err(bag_dir))?;
    let tf = CloudTransform::draw(scene.seed, cfg);
    write_json(&truth_dir.join("uav_cloud_transform.json"), &tf)?;
    let accel = Accel::new(scene);
    let z_top = scene.prims.iter().map(|p| p.aabb().max.z).fold(scene.height(0.0, 0.0), f64::max) + 5.0;
    let buildings: Vec<Obb> = scene
        .prims
        .iter()
        .filter_map(|p| match p.shape {
            Shape::Building(b) => Some(b.body),
            _ => None,
        })
        .collect();
    let crowns: Vec<(f64, f64, f64)> = scene
        .prims
        .iter()
        .filter_map(|p| match p.shape {
            Shape::Crown(c) => Some((c.center[0], c.center[1], c.radii[0].max(c.radii[1]))),
            _ => None,
        })
        .collect();
    let n = (2.0 * h / cfg.tile_m).ceil().max(1.0) as usize;
    let w = 2.0 * h / n as f64;
    let tiles: Vec<Tile> =
        (0..n * n).map(|k| Tile { index: k, x0: -h + (k % n) as f64 * w, y0: -h + (k / n) as f64 * w, w }).collect();
    // Which primitives each tile samples: those whose box centre lies in it (clamped, so
    // edge primitives belong to the edge tiles).
    let tile_of = |p: &V3| {
        let i = (((p.x + h) / w).floor().max(0.0) as usize).min(n - 1);
        let j = (((p.y + h) / w).floor().max(0.0) as usize).min(n - 1);
        j * n + i
    };
    let mut prims_of: Vec<Vec<usize>> = vec![Vec::new(); n * n];
    for (i, p) in scene.prims.iter().enumerate() {
        prims_of[tile_of(&p.aabb().center())].push(i);
    }
    let seed = hash64(scene.seed ^ 0x5541_565f_434c_4f55);
    let mut ply = PlyStream::create(
        &truth_dir.join("uav_cloud.ply"),
        "tjyroad UAV photogrammetry-like cloud, frame uav_map (see uav_cloud_transform.json)",
        &[
            ("float", "x"),
            ("float", "y"),
            ("float", "z"),
            ("uchar", "red"),
            ("uchar", "green"),
            ("uchar", "blue"),
            ("uchar", "label"),
            ("uint", "instance"),
        ],
    )?;
    let mut exact = if cfg.exact_ply {
        Some(PlyStream::create(
            &truth_dir.join("uav_cloud_map_exact.ply"),
            "tjyroad UAV cloud, exact points in map before noise and transform",
            &[
                ("double", "x"),
                ("double", "y"),
                ("double", "z"),
                ("float", "nx"),
                ("float", "ny"),
                ("float", "nz"),
                ("uchar", "red"),
                ("uchar", "green"),
                ("uchar", "blue"),
                ("uchar", "label"),
                ("uint", "instance"),
            ],
        )?)
    } else {
        None
    };
    let layout = cloud_layout();
    let (off_rgb, off_label) =
        (layout.offset_of("rgb").unwrap_or(12) as usize, layout.offset_of("label").unwrap_or(16) as usize);
    let step = layout.point_step as usize;
    let mut per_class = [0u64; 7];
    let (mut total, mut rays) = (0u64, 0u64);
    let batch = rayon::current_num_threads().max(2);
    for chunk in tiles.chunks(batch) {
        let results: Vec<(Vec<Pt>, u64)> = chunk
            .par_iter()
            .map(|t| {
                let mut rng = ChaCha8Rng::seed_from_u64(hash64(seed ^ (t.index as u64).wrapping_mul(0x9E37_79B9)));
                let mut sm = Sampler {
                    scene,
                    accel: &accel,
                    caster: Caster::static_only(&accel),
                    cfg,
                    tf: &tf,
                    sun: cfg.sun_dir(),
                    z_top,
                    spacing: 1.0 / cfg.density_per_m2.sqrt(),
                    buildings: buildings
                        .iter()
                        .filter(|b| {
                            let bb = b.aabb();
                            let m = cfg.foot_gap_m + 0.5;
                            bb.min.x < t.x0 + t.w + m
                                && bb.max.x > t.x0 - m
                                && bb.min.y < t.y0 + t.w + m
                                && bb.max.y > t.y0 - m
                        })
                        .copied()
                        .collect(),
                    crowns: crowns
                        .iter()
                        .filter(|c| {
                            c.0 + c.2 > t.x0 && c.0 - c.2 < t.x0 + t.w && c.1 + c.2 > t.y0 && c.1 - c.2 < t.y0 + t.w
                        })
                        .copied()
                        .collect(),
                    seed,
                };
                let mut out = Vec::new();
                let mut r = 0u64;
                sm.nadir(&mut rng, &mut out, t.x0, t.y0, t.w, &mut r);
                for &pi in &prims_of[t.index] {
                    let p = &scene.prims[pi];
                    match &p.shape {
                        Shape::Crown(c) => sm.crown_sides(&mut rng, &mut out, c, &p.surface, &mut r),
                        s => sm.sides(&mut rng, &mut out, s, &p.surface, &mut r),
                    }
                }
                (out, r)
            })
            .collect();
        for (t, (pts, r)) in chunk.iter().zip(results) {
            rays += r;
            if pts.is_empty() {
                continue;
            }
            let mut cloud = layout.zeroed_cloud(Header::new(cfg.stamp_ns as i64, FRAME), pts.len());
            cloud.is_dense = true;
            let mut row = Vec::with_capacity(64);
            for (k, p) in pts.iter().enumerate() {
                let d = &mut cloud.data[k * step..(k + 1) * step];
                d[0..4].copy_from_slice(&p.uav[0].to_le_bytes());
                d[4..8].copy_from_slice(&p.uav[1].to_le_bytes());
                d[8..12].copy_from_slice(&p.uav[2].to_le_bytes());
                let packed = ((p.rgb[0] as u32) << 16) | ((p.rgb[1] as u32) << 8) | p.rgb[2] as u32;
                d[off_rgb..off_rgb + 4].copy_from_slice(&packed.to_le_bytes());
                d[off_label] = p.label;
                row.clear();
                for c in p.uav {
                    row.extend_from_slice(&c.to_le_bytes());
                }
                row.extend_from_slice(&p.rgb);
                row.push(p.label);
                row.extend_from_slice(&p.instance.to_le_bytes());
                ply.write(&row)?;
                if let Some(e) = exact.as_mut() {
                    row.clear();
                    for c in [p.exact.x, p.exact.y, p.exact.z] {
                        row.extend_from_slice(&c.to_le_bytes());
                    }
                    for c in [p.normal.x, p.normal.y, p.normal.z] {
                        row.extend_from_slice(&(c as f32).to_le_bytes());
                    }
                    row.extend_from_slice(&p.rgb);
                    row.push(p.label);
                    row.extend_from_slice(&p.instance.to_le_bytes());
                    e.write(&row)?;
                }
                if let Some(c) = per_class.get_mut(p.label as usize) {
                    *c += 1;
                }
            }
            total += pts.len() as u64;
            bag.write(TOPIC_CLOUD, PointCloud2::DESCRIPTOR, cfg.stamp_ns + t.index as u64, &cloud.to_cdr())
                .map_err(bag_err(bag_dir))?;
        }
    }
    bag.finish().map_err(bag_err(bag_dir))?;
    let ply_bytes = ply.finish()?;
    if let Some(e) = exact {
        e.finish()?;
    }
    let bag_bytes = std::fs::read_dir(bag_dir)
        .map(|it| it.filter_map(|e| e.ok()).filter_map(|e| e.metadata().ok()).map(|m| m.len()).sum())
        .unwrap_or(0);
    Ok(CloudSummary {
        points: total,
        points_per_class: class::NAMES.iter().zip(per_class).map(|(n, c)| (n.to_string(), c)).collect(),
        tiles: tiles.len(),
        rays,
        seconds: t_start.elapsed().as_secs_f64(),
        ply_bytes,
        bag_bytes,
        yaw_deg: tf.yaw_deg,
        translation_m: tf.translation_m,
    })
}
