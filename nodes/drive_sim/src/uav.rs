//! The UAV five-route survey (PAPER.md §1): one nadir route and four 45° oblique routes
//! toward north, east, south and west, flown as lawnmower strips over the scene, each
//! image a pinhole camera rendered by ray casting the scene (one ray per pixel centre,
//! optionally k×k supersampled), with procedural textures on world coordinates (so every
//! view sees the same texture, which is what feature matching needs), sun + sky lighting
//! with cast shadows, and seeded sensor noise.
//!
//! Output: an MCAP bag with `/uav/image` (CompressedImage, jpeg), `/uav/camera_info`,
//! `/uav/fix` (NavSatFix with RTK noise) and `/uav/truth/pose` (PoseStamped: the true
//! camera pose in `map`), one of each per image at the image's stamp; and in the truth
//! folder `flight_poses.json` and `depth/NNNN.png` (16-bit, [`DEPTH_UNIT_M`] per unit).
//!
//! Conventions: camera axes x right, y down, z forward (optical frame); `R` is
//! world-from-camera, so `X_world = C + R x_cam` and `x_cam = Rᵀ (X_world − C)`; pixel
//! (u, v) with integers at pixel centres (OpenCV/ROS), `u = fx x/z + cx`, `v = fy y/z + cy`.
//!
//! Invariant: the output depends on the scene, the config and nothing else (no clock, no
//! thread scheduling): every pixel's noise comes from a generator seeded by (scene seed,
//! image, row).

use crate::common::{gauss, io_err, write_json, GeoOrigin, SimError};
use crate::geom::{hash64, Aabb, Bvh, Crown, Hit, Material, Obb, Prim, Ray, Shape, Surface, V3};
use crate::scene::{class, Scene};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;
use tjy_graph::bag::write::{BagCompression, BagOptions, BagWriter};
use tjy_msgs::{
    CameraInfo, CompressedImage, Header, NavSatFix, NavSatStatus, Point, Pose, PoseStamped, Quaternion,
    RegionOfInterest, RosMessage,
};

/// Depth maps: metres per unit of the 16-bit PNG (0 = no surface or beyond 327.675 m).
pub const DEPTH_UNIT_M: f64 = 0.005;

/// Frame of the images and camera infos (optical: x right, y down, z forward).
pub const CAMERA_FRAME: &str = "uav_camera_optical";

pub const TOPIC_IMAGE: &str = "/uav/image";
pub const TOPIC_CAMERA_INFO: &str = "/uav/camera_info";
pub const TOPIC_FIX: &str = "/uav/fix";
pub const TOPIC_TRUTH_POSE: &str = "/uav/truth/pose";

/// Flight knobs (the presets fill them; every one can be overridden).
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FlightConfig {
    /// Flying height above the ground at the scene origin (m); constant over the flight.
    pub altitude_m: f64,
    /// Overlap of successive images along a strip (0–0.95), on flat ground at nadir.
    pub forward_overlap: f64,
    /// Overlap of neighbouring strips (0–0.95), on flat ground at nadir.
    pub side_overlap: f64,
    /// The surveyed square is the scene's square shrunk by this much on every side (m):
    /// the nadir footprints cover it; the oblique routes aim at the same ground points.
    pub area_margin_m: f64,
    pub image_width: u32,
    pub image_height: u32,
    /// Horizontal field of view (°); square pixels, principal point at the centre.
    pub hfov_deg: f64,
    /// Tilt of the oblique routes' cameras from nadir (°).
    pub oblique_tilt_deg: f64,
    pub jpeg_quality: u8,
    /// Sensor noise, standard deviation in 8-bit digital numbers.
    pub noise_sigma: f64,
    /// RTK position noise of `/uav/fix` (σ, m): horizontal, and vertical.
    pub rtk_noise_m: f64,
    pub rtk_vertical_noise_m: f64,
    /// Flight-path deviation from the plan (σ, m, each axis) and attitude deviation of the
    /// gimbal (σ, °, each axis); the truth poses include both.
    pub position_jitter_m: f64,
    pub attitude_jitter_deg: f64,
    /// Ground speed along the strips (m/s); a turn between strips takes `turn_s`, and
    /// `route_gap_s` separates the five routes.
    pub speed_mps: f64,
    pub turn_s: f64,
    pub route_gap_s: f64,
    /// Scene time of the first image (s): moving cars are where they are then.
    pub start_time_s: f64,
    /// Stamp of scene time 0 (ns since the epoch): stamp = epoch + time.
    pub stamp_epoch_ns: u64,
    /// Sun direction: compass bearing (° clockwise from north) and elevation (°).
    pub sun_azimuth_deg: f64,
    pub sun_elevation_deg: f64,
    /// Cast shadow rays toward the sun.
    pub shadows: bool,
    /// k×k rays per pixel for the colour (1: one ray through the pixel centre).
    pub supersample: u32,
    /// Write the true depth maps.
    pub depth_maps: bool,
    /// Refuse plans with more images than this.
    pub max_images: usize,
}

impl FlightConfig {
    /// The shipped demo flight over the small scene: 5 routes × 12 = 60 images of 800×534
    /// (JPEG q85, 10 cm nadir GSD at 55 m); a bag of about 8 MB, depth maps about 5 MB.
    pub fn small() -> Self {
        Self {
            altitude_m: 55.0,
            forward_overlap: 0.8,
            side_overlap: 0.7,
            area_margin_m: 10.0,
            image_width: 800,
            image_height: 534,
            hfov_deg: 73.7,
            oblique_tilt_deg: 45.0,
            jpeg_quality: 85,
            noise_sigma: 1.5,
            rtk_noise_m: 0.02,
            rtk_vertical_noise_m: 0.03,
            position_jitter_m: 0.3,
            attitude_jitter_deg: 0.8,
            speed_mps: 6.0,
            turn_s: 8.0,
            route_gap_s: 60.0,
            start_time_s: 0.0,
            stamp_epoch_ns: 1_718_000_000_000_000_000,
            sun_azimuth_deg: 150.0,
            sun_elevation_deg: 55.0,
            shadows: true,
            supersample: 1,
            depth_maps: true,
            max_images: 400,
        }
    }

    /// The default flight over the default scene: 5 routes × 36 = 180 images of 1600×1067
    /// (24 mm-equivalent lens, JPEG q90, 5.6 cm nadir GSD at 60 m); a bag of about 95 MB.
    pub fn default_preset() -> Self {
        Self {
            altitude_m: 60.0,
            area_margin_m: 35.0,
            image_width: 1600,
            image_height: 1067,
            jpeg_quality: 90,
            ..Self::small()
        }
    }

    /// Every knob in range, or the name of the first that is not, with its range.
    pub fn validate(&self) -> Result<(), String> {
        let check = crate::common::check_range;
        check("altitude_m", self.altitude_m, 10.0, 500.0)?;
        check("forward_overlap", self.forward_overlap, 0.0, 0.95)?;
        check("side_overlap", self.side_overlap, 0.0, 0.95)?;
        check("area_margin_m", self.area_margin_m, 0.0, 1000.0)?;
        check("image_width", self.image_width as f64, 16.0, 8192.0)?;
        check("image_height", self.image_height as f64, 16.0, 8192.0)?;
        check("hfov_deg", self.hfov_deg, 10.0, 120.0)?;
        check("oblique_tilt_deg", self.oblique_tilt_deg, 10.0, 60.0)?;
        check("jpeg_quality", self.jpeg_quality as f64, 1.0, 100.0)?;
        check("noise_sigma", self.noise_sigma, 0.0, 50.0)?;
        check("rtk_noise_m", self.rtk_noise_m, 0.0, 10.0)?;
        check("rtk_vertical_noise_m", self.rtk_vertical_noise_m, 0.0, 10.0)?;
        check("position_jitter_m", self.position_jitter_m, 0.0, 5.0)?;
        check("attitude_jitter_deg", self.attitude_jitter_deg, 0.0, 10.0)?;
        check("speed_mps", self.speed_mps, 0.5, 30.0)?;
        check("turn_s", self.turn_s, 0.0, 600.0)?;
        check("route_gap_s", self.route_gap_s, 0.0, 3600.0)?;
        check("start_time_s", self.start_time_s, 0.0, 1e6)?;
        check("sun_azimuth_deg", self.sun_azimuth_deg, 0.0, 360.0)?;
        check("sun_elevation_deg", self.sun_elevation_deg, 5.0, 90.0)?;
        check("supersample", self.supersample as f64, 1.0, 4.0)?;
        check("max_images", self.max_images as f64, 1.0, 100_000.0)?;
        let vfov = self.vfov_deg();
        if self.oblique_tilt_deg + vfov * 0.5 >= 89.0 {
            return Err(format!(
                "oblique_tilt_deg = {} plus half the vertical field of view ({:.1}°) must stay below 89°",
                self.oblique_tilt_deg,
                vfov * 0.5
            ));
        }
        Ok(())
    }

    pub fn focal_px(&self) -> f64 {
        self.image_width as f64 * 0.5 / (self.hfov_deg.to_radians() * 0.5).tan()
    }

    pub fn vfov_deg(&self) -> f64 {
        2.0 * (self.image_height as f64 * 0.5 / self.focal_px()).atan().to_degrees()
    }

    /// Unit vector toward the sun in `map` (ENU).
    pub fn sun_dir(&self) -> V3 {
        let (az, el) = (self.sun_azimuth_deg.to_radians(), self.sun_elevation_deg.to_radians());
        V3::new(az.sin() * el.cos(), az.cos() * el.cos(), el.sin())
    }
}

// ---------------------------------------------------------------------------------------
// Cameras

/// A pinhole camera: centre, world-from-camera rotation, intrinsics, and the scene time
/// of the exposure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub center: V3,
    /// Columns: the camera's x (right), y (down), z (forward) axes in `map`.
    pub r_world_from_cam: Matrix3<f64>,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub time_s: f64,
}

impl Camera {
    /// A camera looking along `forward` with its x axis horizontal (to the right of the
    /// view); straight down, image top is `up_hint`'s direction.
    pub fn looking(center: V3, forward: V3, up_hint: V3, width: u32, height: u32, hfov_deg: f64) -> Self {
        let z = forward.normalize();
        let mut x = z.cross(&V3::z());
        if x.norm() < 1e-6 {
            // Looking straight down (or up): image top toward `up_hint`.
            x = up_hint.cross(&z);
        }
        let x = x.normalize();
        let y = z.cross(&x);
        let f = width as f64 * 0.5 / (hfov_deg.to_radians() * 0.5).tan();
        Self {
            center,
            r_world_from_cam: Matrix3::from_columns(&[x, y, z]),
            width,
            height,
            fx: f,
            fy: f,
            cx: (width as f64 - 1.0) * 0.5,
            cy: (height as f64 - 1.0) * 0.5,
            time_s: 0.0,
        }
    }

    /// Row-major K.
    pub fn k(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    /// The ray through image point (u, v) (pixel units, integers at pixel centres).
    pub fn ray(&self, u: f64, v: f64) -> Ray {
        let d = V3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0);
        Ray { o: self.center, d: (self.r_world_from_cam * d).normalize() }
    }

    /// (u, v, depth along the optical axis) of a world point in front of the camera.
    pub fn project(&self, p: &V3) -> Option<(f64, f64, f64)> {
        let q = self.r_world_from_cam.transpose() * (p - self.center);
        (q.z > 1e-9).then(|| (self.fx * q.x / q.z + self.cx, self.fy * q.y / q.z + self.cy, q.z))
    }

    /// The world point at pixel (u, v) with depth `z` along the optical axis.
    pub fn unproject(&self, u: f64, v: f64, z: f64) -> V3 {
        let d = V3::new((u - self.cx) / self.fx * z, (v - self.cy) / self.fy * z, z);
        self.center + self.r_world_from_cam * d
    }
}

// ---------------------------------------------------------------------------------------
// Procedural textures: value noise on world coordinates.

#[inline]
fn lattice2(seed: u32, i: i32, j: i32) -> f32 {
    let mut h = (i as u32).wrapping_mul(0x27d4_eb2d) ^ (j as u32).wrapping_mul(0x1656_67b1) ^ seed;
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^= h >> 15;
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

#[inline]
fn lattice3(seed: u32, i: i32, j: i32, k: i32) -> f32 {
    lattice2(seed ^ (k as u32).wrapping_mul(0x9e37_79b9), i, j)
}

#[inline]
fn smooth(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

/// Smooth value noise in [0, 1) at (x, y) (lattice spacing 1).
#[inline]
fn vnoise2(seed: u32, x: f64, y: f64) -> f32 {
    let (fx, fy) = (x.floor(), y.floor());
    let (i, j) = (fx as i32, fy as i32);
    let (tx, ty) = (smooth((x - fx) as f32), smooth((y - fy) as f32));
    let a = lattice2(seed, i, j);
    let b = lattice2(seed, i + 1, j);
    let c = lattice2(seed, i, j + 1);
    let d = lattice2(seed, i + 1, j + 1);
    let ab = a + (b - a) * tx;
    let cd = c + (d - c) * tx;
    ab + (cd - ab) * ty
}

#[inline]
fn vnoise3(seed: u32, x: f64, y: f64, z: f64) -> f32 {
    let (fx, fy, fz) = (x.floor(), y.floor(), z.floor());
    let (i, j, k) = (fx as i32, fy as i32, fz as i32);
    let (tx, ty, tz) = (smooth((x - fx) as f32), smooth((y - fy) as f32), smooth((z - fz) as f32));
    let plane = |k: i32| {
        let a = lattice3(seed, i, j, k);
        let b = lattice3(seed, i + 1, j, k);
        let c = lattice3(seed, i, j + 1, k);
        let d = lattice3(seed, i + 1, j + 1, k);
        let ab = a + (b - a) * tx;
        let cd = c + (d - c) * tx;
        ab + (cd - ab) * ty
    };
    let (p0, p1) = (plane(k), plane(k + 1));
    p0 + (p1 - p0) * tz
}

/// Fractal noise in about [-1, 1]: `oct` octaves from frequency `f` (1/m), each doubling.
#[inline]
fn fbm2(seed: u32, x: f64, y: f64, f: f64, oct: u32) -> f32 {
    let (mut sum, mut amp, mut norm, mut fr) = (0.0f32, 1.0f32, 0.0f32, f);
    for o in 0..oct {
        sum += amp * (vnoise2(seed.wrapping_add(o * 0x51ed), x * fr, y * fr) * 2.0 - 1.0);
        norm += amp;
        amp *= 0.55;
        fr *= 2.03;
    }
    sum / norm
}

/// A spot pattern: in each `cell`-metre cell, with probability `p`, a disc of radius up to
/// 0.35 cell; returns 0..1 inside it (1 at the centre), 0 elsewhere.
#[inline]
fn spots(seed: u32, x: f64, y: f64, cell: f64, p: f32) -> f32 {
    let (gx, gy) = (x / cell, y / cell);
    let (i, j) = (gx.floor() as i32, gy.floor() as i32);
    let h = lattice2(seed, i, j);
    if h >= p {
        return 0.0;
    }
    let cx = i as f64 + 0.3 + 0.4 * lattice2(seed ^ 0x1234, i, j) as f64;
    let cy = j as f64 + 0.3 + 0.4 * lattice2(seed ^ 0x4321, i, j) as f64;
    let r = 0.12 + 0.23 * lattice2(seed ^ 0x7777, i, j) as f64;
    let d = ((gx - cx).powi(2) + (gy - cy).powi(2)).sqrt() / r;
    if d >= 1.0 {
        0.0
    } else {
        (1.0 - d * d) as f32
    }
}

/// Square blocks: in each `cell`-metre cell, with probability `p`, an axis-aligned square
/// of side 0.2–0.45 cell; 1 inside, 0 outside.
#[inline]
fn blocks(seed: u32, x: f64, y: f64, cell: f64, p: f32) -> f32 {
    let (gx, gy) = (x / cell, y / cell);
    let (i, j) = (gx.floor() as i32, gy.floor() as i32);
    if lattice2(seed, i, j) >= p {
        return 0.0;
    }
    let half = 0.1 + 0.125 * lattice2(seed ^ 0x7777, i, j) as f64;
    let cx = i as f64 + 0.5 + (lattice2(seed ^ 0x1234, i, j) as f64 - 0.5) * (1.0 - 2.0 * half);
    let cy = j as f64 + 0.5 + (lattice2(seed ^ 0x4321, i, j) as f64 - 0.5) * (1.0 - 2.0 * half);
    ((gx - cx).abs() < half && (gy - cy).abs() < half) as u8 as f32
}

#[inline]
fn mul(c: [f32; 3], k: f32) -> [f32; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

#[inline]
fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

const CAR_COLOURS: [[f32; 3]; 8] = [
    [0.80, 0.80, 0.80],
    [0.04, 0.04, 0.05],
    [0.50, 0.52, 0.55],
    [0.55, 0.05, 0.04],
    [0.06, 0.14, 0.45],
    [0.28, 0.28, 0.30],
    [0.05, 0.22, 0.11],
    [0.62, 0.52, 0.38],
];

const FACADE_COLOURS: [[f32; 3]; 8] = [
    [0.68, 0.60, 0.46],
    [0.52, 0.26, 0.18],
    [0.50, 0.50, 0.50],
    [0.80, 0.79, 0.75],
    [0.52, 0.60, 0.68],
    [0.68, 0.48, 0.24],
    [0.70, 0.54, 0.50],
    [0.30, 0.30, 0.33],
];

const ROOF_COLOURS: [[f32; 3]; 4] = [[0.36, 0.35, 0.34], [0.22, 0.22, 0.24], [0.45, 0.25, 0.18], [0.30, 0.36, 0.32]];

const LEAF_COLOURS: [[f32; 3]; 4] = [[0.10, 0.26, 0.06], [0.05, 0.16, 0.07], [0.26, 0.30, 0.08], [0.12, 0.30, 0.10]];

/// Horizontal coordinate along a vertical surface with normal `n` (continuous over a
/// plane wall).
#[inline]
fn along_wall(p: &V3, n: &V3) -> f64 {
    let l = (n.x * n.x + n.y * n.y).sqrt().max(1e-9);
    (-p.x * n.y + p.y * n.x) / l
}

/// Linear RGB albedo of the surface at world point `p` with outward normal `n`; depends
/// on nothing else, so every view (and the photogrammetry cloud) sees the same colour.
pub fn albedo(s: &Surface, p: &V3, n: &V3) -> [f32; 3] {
    let inst = s.instance;
    match s.material {
        Material::Asphalt => {
            let base = [0.19f32, 0.19, 0.20];
            let large = fbm2(11, p.x, p.y, 0.12, 2) * 0.12;
            let mid = fbm2(12, p.x, p.y, 0.9, 3) * 0.25;
            let grain = (vnoise2(13, p.x * 6.0, p.y * 6.0) - 0.5) * 0.35;
            let patch = spots(14, p.x, p.y, 2.5, 0.15) * -0.4;
            let light = spots(15, p.x, p.y, 0.9, 0.12) * 0.45;
            // Sealed cracks: thin dark meandering lines.
            let crack = if vnoise2(17, p.x * 0.07, p.y * 0.07) > 0.72
                && (vnoise2(16, p.x * 0.45, p.y * 0.45) - 0.5).abs() < 0.012
            {
                -0.45
            } else {
                0.0
            };
            mul(base, (1.0 + large + mid + grain + patch + light + crack).max(0.2))
        }
        Material::Paint | Material::YellowPaint => {
            let base = if s.material == Material::Paint { [0.82f32, 0.82, 0.80] } else { [0.80f32, 0.60, 0.10] };
            let wear = (fbm2(21, p.x, p.y, 1.5, 3) * 0.5 + 0.5).powi(3);
            let grain = (vnoise2(22, p.x * 8.0, p.y * 8.0) - 0.5) * 0.12;
            mix(mul(base, 1.0 + grain), [0.25, 0.25, 0.25], wear * 0.6)
        }
        Material::Grass => {
            let green = [0.15f32, 0.30, 0.07];
            let dry = [0.36f32, 0.33, 0.16];
            let t = (fbm2(31, p.x, p.y, 0.25, 3) * 0.7 + 0.5).clamp(0.0, 1.0);
            let fine = (vnoise2(32, p.x * 4.0, p.y * 4.0) - 0.5) * 0.35;
            let dirt = spots(33, p.x, p.y, 3.0, 0.15);
            let c = mix(mix(green, dry, t), [0.30, 0.24, 0.17], dirt * 0.8);
            mul(c, 1.0 + fine)
        }
        Material::Concrete => {
            let k = 1.0 + fbm2(41, p.x + p.z, p.y - p.z, 2.0, 3) * 0.15;
            mul([0.56, 0.55, 0.52], k)
        }
        Material::CarPaint(k) => {
            let c = CAR_COLOURS[k as usize % 8];
            mul(c, 1.0 + (vnoise3(51, p.x * 2.0, p.y * 2.0, p.z * 2.0) - 0.5) * 0.12)
        }
        Material::Glass => [0.035, 0.045, 0.055],
        Material::Metal => mul([0.46, 0.47, 0.49], 1.0 + (vnoise3(61, p.x * 3.0, p.y * 3.0, p.z * 3.0) - 0.5) * 0.2),
        Material::SignFace => match hash64(inst as u64) % 3 {
            0 => [0.08, 0.22, 0.65],
            1 => [0.70, 0.08, 0.06],
            _ => [0.80, 0.65, 0.05],
        },
        Material::Bark => {
            let k = 1.0 + (vnoise3(71, p.x * 9.0, p.y * 9.0, p.z * 1.2) - 0.5) * 0.5;
            mul([0.26, 0.19, 0.12], k)
        }
        Material::Leaves(k) => {
            let base = LEAF_COLOURS[k as usize % 4];
            let a = (vnoise3(81, p.x * 1.5, p.y * 1.5, p.z * 1.5) - 0.5) * 0.7;
            let b = (vnoise3(82, p.x * 5.0, p.y * 5.0, p.z * 5.0) - 0.5) * 0.5;
            let c = mul(base, (1.0 + a + b).max(0.2));
            // Sunlit leaf tips are yellower.
            mix(c, [0.35, 0.40, 0.12], ((a + b) * 0.8).clamp(0.0, 0.4))
        }
        Material::Facade(k) => {
            let h = hash64(inst as u64);
            let base = mul(FACADE_COLOURS[k as usize % 8], 0.92 + (h % 1000) as f32 * 0.00016);
            let u = along_wall(p, n);
            if n.z.abs() > 0.5 {
                return mul(base, 0.8);
            }
            // Floor slab bands every storey, vertical dirt streaks, blotches, pilasters.
            let storey = (p.z.rem_euclid(3.2)) as f32;
            let band = if storey < 0.35 { 0.82 } else { 1.0 };
            let pil_w = 4.0 + (h % 3) as f64;
            let pil = if (u.rem_euclid(pil_w)) < 0.4 { 0.88 } else { 1.0 };
            let streak = (vnoise2(91, u * 2.5, p.z * 0.3) - 0.5) * 0.22;
            let blotch = fbm2(92, u, p.z, 0.5, 3) * 0.12;
            let fine = (vnoise2(93, u * 7.0, p.z * 7.0) - 0.5) * 0.10;
            mul(base, band * pil * (1.0 + streak + blotch + fine))
        }
        Material::Roof => {
            let h = hash64(inst as u64 ^ 0xabc);
            let base = ROOF_COLOURS[(h % 4) as usize];
            let gravel = (vnoise2(101, p.x * 7.0, p.y * 7.0) - 0.5) * 0.3;
            let stain = fbm2(102, p.x, p.y, 0.3, 3) * 0.2;
            let seam = if p.x.rem_euclid(3.0) < 0.1 || p.y.rem_euclid(3.0) < 0.1 { 0.8 } else { 1.0 };
            // Roof equipment and skylights: dark and light squares.
            let dark = blocks(103, p.x, p.y, 4.0, 0.2);
            let light = blocks(104, p.x, p.y, 5.0, 0.1);
            let c = mul(base, seam * (1.0 + gravel + stain));
            let c = mix(c, [0.14, 0.14, 0.15], dark * 0.9);
            mix(c, [0.62, 0.63, 0.62], light * 0.8)
        }
    }
}

/// Sky radiance along a direction (linear RGB).
pub fn sky(d: &V3) -> [f32; 3] {
    let t = d.z.clamp(0.0, 1.0) as f32;
    mix([0.78, 0.82, 0.88], [0.32, 0.48, 0.80], t.sqrt())
}

// ---------------------------------------------------------------------------------------
// Ray casting: static primitives (BVH), moving cars at the exposure time, the ground.

/// The ground as a raster of exact heights, bilinear between samples, so that a ray finds
/// the ground with a handful of lookups; outside the raster it falls back to
/// [`Scene::ground_hit`]. The ground is piecewise planar (a plane, the roads' crowns), so
/// the raster is exact except in the cells a crease crosses, where it is off by at most
/// (change of slope) × cell / 4: 1 mm with 0.1 m cells and a 2 % crown.
pub struct Ground<'a> {
    scene: &'a Scene,
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    z: Vec<f32>,
    /// Per 1 m cell: no road within reach, so the ground there is plain green belt.
    grass: Vec<bool>,
    gn: usize,
}

impl<'a> Ground<'a> {
    /// Sample the scene's ground every `cell` metres over its square plus `margin`.
    pub fn new(scene: &'a Scene, cell: f64, margin: f64) -> Self {
        let h = scene.config.half_extent_m + margin;
        let n = (2.0 * h / cell).ceil() as usize + 1;
        let (x0, y0) = (-h, -h);
        let mut z = vec![0.0f32; n * n];
        z.par_chunks_mut(n).enumerate().for_each(|(j, row)| {
            for (i, v) in row.iter_mut().enumerate() {
                *v = scene.height(x0 + i as f64 * cell, y0 + j as f64 * cell) as f32;
            }
        });
        let gn = (2.0 * h).ceil() as usize;
        let mut grass = vec![false; gn * gn];
        grass.par_chunks_mut(gn).enumerate().for_each(|(j, row)| {
            for (i, g) in row.iter_mut().enumerate() {
                let c = nalgebra::Vector2::new(x0 + i as f64 + 0.5, y0 + j as f64 + 0.5);
                *g = scene.road_at(c, 1.0).is_none();
            }
        });
        Self { scene, x0, y0, cell, nx: n, ny: n, z, grass, gn }
    }

    /// What the ground is at (x, y): `Scene::ground_surface`, skipping the road search
    /// where no road is near.
    #[inline]
    pub fn surface(&self, x: f64, y: f64) -> Surface {
        let (i, j) = ((x - self.x0).floor(), (y - self.y0).floor());
        if i >= 0.0
            && j >= 0.0
            && (i as usize) < self.gn
            && (j as usize) < self.gn
            && self.grass[j as usize * self.gn + i as usize]
        {
            return Surface { class: class::GREEN_BELT, instance: 0, material: Material::Grass };
        }
        self.scene.ground_surface(x, y)
    }

    /// Bilinear height and gradient, or `None` outside the raster.
    #[inline]
    fn sample(&self, x: f64, y: f64) -> Option<(f64, f64, f64)> {
        let gx = (x - self.x0) / self.cell;
        let gy = (y - self.y0) / self.cell;
        if !(gx >= 0.0 && gy >= 0.0) {
            return None;
        }
        let (i, j) = (gx as usize, gy as usize);
        if i + 1 >= self.nx || j + 1 >= self.ny {
            return None;
        }
        let (tx, ty) = (gx - i as f64, gy - j as f64);
        let k = j * self.nx + i;
        let (a, b, c, d) =
            (self.z[k] as f64, self.z[k + 1] as f64, self.z[k + self.nx] as f64, self.z[k + self.nx + 1] as f64);
        let ab = a + (b - a) * tx;
        let cd = c + (d - c) * tx;
        let h = ab + (cd - ab) * ty;
        let dhx = ((b - a) * (1.0 - ty) + (d - c) * ty) / self.cell;
        let dhy = (cd - ab) / self.cell;
        Some((h, dhx, dhy))
    }

    /// First hit of the ground closer than `tmax`.
    pub fn hit(&self, r: &Ray, tmax: f64) -> Option<Hit> {
        if r.d.z >= -1e-3 {
            return if r.d.z >= -1e-6 { None } else { self.scene.ground_hit(r, tmax) };
        }
        // Start on the plane of the scene's slopes (the crowns add at most a few cm).
        let c = &self.scene.config;
        let dz = r.d.z - c.slope_x * r.d.x - c.slope_y * r.d.y;
        if dz > -1e-6 {
            return self.scene.ground_hit(r, tmax);
        }
        let mut t = (c.slope_x * r.o.x + c.slope_y * r.o.y - r.o.z) / dz;
        let mut converged = None;
        for _ in 0..12 {
            if !(t > 0.0 && t < tmax + 50.0) {
                return None;
            }
            let (x, y) = (r.o.x + r.d.x * t, r.o.y + r.d.y * t);
            let Some((h, gx, gy)) = self.sample(x, y) else { return self.scene.ground_hit(r, tmax) };
            let f = r.o.z + r.d.z * t - h;
            if f.abs() < 1e-7 {
                converged = Some((gx, gy));
                break;
            }
            let df = r.d.z - gx * r.d.x - gy * r.d.y;
            if df > -1e-6 {
                return self.scene.ground_hit(r, tmax);
            }
            t -= f / df;
        }
        let Some((gx, gy)) = converged else { return self.scene.ground_hit(r, tmax) };
        if t <= 1e-6 || t >= tmax {
            return None;
        }
        let p = r.at(t);
        Some(Hit { t, n: V3::new(-gx, -gy, 1.0).normalize(), surface: self.surface(p.x, p.y) })
    }
}

/// A leaf cluster of a crown: a sphere.
#[derive(Debug, Clone, Copy)]
struct Leaf {
    c: V3,
    r: f64,
    surface: u32,
}

#[derive(Debug, Clone, Copy)]
struct LeafNode {
    bb: Aabb,
    /// Leaf: first leaf and count; inner: count 0, left child = this + 1, right child.
    start: u32,
    count: u32,
    right: u32,
    axis: u8,
}

/// The scene prepared for many rays: the solid primitives in a BVH, every crown's leaf
/// clusters (the same spheres `Crown::cluster` defines) in a second BVH, and the ground
/// raster. It answers what `Scene::cast` answers, faster (a ray through a crown tests a
/// few spheres instead of hashing 27 cells per grid step).
pub struct Accel<'a> {
    pub scene: &'a Scene,
    solid: Vec<Prim>,
    solid_bvh: Bvh,
    leaves: Vec<Leaf>,
    leaf_surfaces: Vec<Surface>,
    nodes: Vec<LeafNode>,
    pub ground: Ground<'a>,
}

impl<'a> Accel<'a> {
    pub fn new(scene: &'a Scene) -> Self {
        let solid: Vec<Prim> = scene.prims.iter().filter(|p| !matches!(p.shape, Shape::Crown(_))).copied().collect();
        let crowns: Vec<(Crown, Surface)> = scene
            .prims
            .iter()
            .filter_map(|p| match p.shape {
                Shape::Crown(c) => Some((c, p.surface)),
                _ => None,
            })
            .collect();
        let per_crown: Vec<Vec<(V3, f64)>> = crowns
            .par_iter()
            .map(|(c, _)| {
                let s = c.cell;
                let (lo, hi) = (V3::from(c.center) - V3::from(c.radii), V3::from(c.center) + V3::from(c.radii));
                let mut out = Vec::new();
                for k in (lo.z / s).floor() as i64 - 1..=(hi.z / s).floor() as i64 + 1 {
                    for j in (lo.y / s).floor() as i64 - 1..=(hi.y / s).floor() as i64 + 1 {
                        for i in (lo.x / s).floor() as i64 - 1..=(hi.x / s).floor() as i64 + 1 {
                            if let Some(cl) = c.cluster(i, j, k) {
                                out.push(cl);
                            }
                        }
                    }
                }
                out
            })
            .collect();
        let mut leaves = Vec::new();
        for (ci, list) in per_crown.iter().enumerate() {
            leaves.extend(list.iter().map(|&(c, r)| Leaf { c, r, surface: ci as u32 }));
        }
        let mut nodes = Vec::new();
        if !leaves.is_empty() {
            let n = leaves.len();
            Self::split(&mut leaves, 0, n, &mut nodes);
        }
        Self {
            scene,
            solid_bvh: Bvh::build(&solid),
            solid,
            leaves,
            leaf_surfaces: crowns.iter().map(|c| c.1).collect(),
            nodes,
            ground: Ground::new(scene, GROUND_CELL_M, GROUND_MARGIN_M),
        }
    }

    fn split(leaves: &mut [Leaf], start: usize, end: usize, nodes: &mut Vec<LeafNode>) -> u32 {
        let bb = leaves[start..end]
            .iter()
            .fold(Aabb::empty(), |a, l| a.union(&Aabb { min: l.c - V3::repeat(l.r), max: l.c + V3::repeat(l.r) }));
        let id = nodes.len() as u32;
        nodes.push(LeafNode { bb, start: start as u32, count: (end - start) as u32, right: 0, axis: 0 });
        if end - start <= 4 {
            return id;
        }
        let ext = bb.max - bb.min;
        let axis = if ext.x >= ext.y && ext.x >= ext.z {
            0
        } else if ext.y >= ext.z {
            1
        } else {
            2
        };
        let mid = (start + end) / 2;
        leaves[start..end].select_nth_unstable_by(mid - start, |a, b| a.c[axis].total_cmp(&b.c[axis]));
        Self::split(leaves, start, mid, nodes);
        let r = Self::split(leaves, mid, end, nodes);
        let n = &mut nodes[id as usize];
        n.count = 0;
        n.right = r;
        n.axis = axis as u8;
        id
    }

    /// Nearest leaf cluster closer than `tmax`: (t, normal, surface).
    fn cast_leaves(&self, r: &Ray, inv: &V3, tmax: f64) -> Option<Hit> {
        if self.nodes.is_empty() {
            return None;
        }
        let mut best: Option<(f64, usize)> = None;
        let mut limit = tmax;
        let mut stack = [0u32; 64];
        let mut sp = 1usize;
        while sp > 0 {
            sp -= 1;
            let n = &self.nodes[stack[sp] as usize];
            if n.bb.hit(r, inv, limit).is_none() {
                continue;
            }
            if n.count > 0 {
                for li in n.start as usize..(n.start + n.count) as usize {
                    let l = &self.leaves[li];
                    let oc = r.o - l.c;
                    let b = oc.dot(&r.d);
                    let cc = oc.norm_squared() - l.r * l.r;
                    let disc = b * b - cc;
                    if disc >= 0.0 {
                        let t = -b - disc.sqrt();
                        if t > 1e-9 && t < limit {
                            limit = t;
                            best = Some((t, li));
                        }
                    }
                }
            } else if sp + 2 <= stack.len() {
                // Near child last, so it is popped first.
                let (left, right) = (stack[sp] + 1, n.right);
                let (near, far) = if r.d[n.axis as usize] >= 0.0 { (left, right) } else { (right, left) };
                stack[sp] = far;
                stack[sp + 1] = near;
                sp += 2;
            }
        }
        best.map(|(t, li)| {
            let l = &self.leaves[li];
            Hit { t, n: (r.at(t) - l.c) / l.r, surface: self.leaf_surfaces[l.surface as usize] }
        })
    }

    /// Nearest hit of the static primitives (no ground, no moving cars).
    pub fn cast_prims(&self, r: &Ray, tmax: f64) -> Option<Hit> {
        let best = self.solid_bvh.cast(&self.solid, r, tmax).map(|(h, _)| h);
        let limit = best.map_or(tmax, |h| h.t);
        let inv = V3::new(1.0 / r.d.x, 1.0 / r.d.y, 1.0 / r.d.z);
        self.cast_leaves(r, &inv, limit).or(best)
    }

    /// Nearest hit of the static scene and the ground (no moving cars).
    pub fn cast_static(&self, r: &Ray, tmax: f64) -> Option<Hit> {
        let best = self.cast_prims(r, tmax);
        self.ground.hit(r, best.map_or(tmax, |h| h.t)).or(best)
    }
}

/// The scene frozen at one exposure time.
pub struct Caster<'a> {
    pub accel: &'a Accel<'a>,
    movers: Vec<(Obb, Aabb, Surface)>,
}

impl<'a> Caster<'a> {
    pub fn new(accel: &'a Accel<'a>, time_s: f64) -> Self {
        let scene = accel.scene;
        let movers = scene
            .moving
            .iter()
            .map(|m| {
                let (c, yaw) = scene.moving_pose(m, time_s);
                let b = Obb::new(c, V3::from(m.half), yaw);
                (
                    b,
                    b.aabb(),
                    Surface { class: class::CAR, instance: m.instance, material: Material::CarPaint(m.material) },
                )
            })
            .collect();
        Self { accel, movers }
    }

    /// The static scene only (no moving cars).
    pub fn static_only(accel: &'a Accel<'a>) -> Self {
        Self { accel, movers: Vec::new() }
    }

    fn cast_movers(&self, r: &Ray, best: &mut Option<Hit>, limit: &mut f64) {
        if self.movers.is_empty() {
            return;
        }
        let inv = V3::new(1.0 / r.d.x, 1.0 / r.d.y, 1.0 / r.d.z);
        for (b, bb, s) in &self.movers {
            if bb.hit(r, &inv, *limit).is_none() {
                continue;
            }
            if let Some((t, n)) = b.hit(r, *limit) {
                *limit = t;
                *best = Some(Hit { t, n, surface: *s });
            }
        }
    }

    /// Nearest hit closer than `tmax`: what `Scene::cast` answers at this time.
    pub fn cast(&self, r: &Ray, tmax: f64) -> Option<Hit> {
        let mut best = self.accel.cast_prims(r, tmax);
        let mut limit = best.map_or(tmax, |h| h.t);
        self.cast_movers(r, &mut best, &mut limit);
        if let Some(g) = self.accel.ground.hit(r, limit) {
            best = Some(g);
        }
        best
    }

    /// Whether anything but the ground blocks the ray before `tmax` (shadow and
    /// visibility rays go upward, where the gentle ground cannot block them).
    pub fn occluded(&self, r: &Ray, tmax: f64) -> bool {
        let mut best = self.accel.cast_prims(r, tmax);
        if best.is_some() {
            return true;
        }
        let mut limit = tmax;
        self.cast_movers(r, &mut best, &mut limit);
        best.is_some()
    }
}

/// Lighting of a diffuse surface: sun (with shadow) + sky ambient, linear RGB.
pub fn irradiance(caster: &Caster, p: &V3, n: &V3, sun: &V3, shadows: bool) -> [f32; 3] {
    irradiance_rays(caster, p, n, sun, shadows).0
}

/// [`irradiance`], and whether it cast a shadow ray.
fn irradiance_rays(caster: &Caster, p: &V3, n: &V3, sun: &V3, shadows: bool) -> ([f32; 3], bool) {
    let ndl = n.dot(sun).max(0.0) as f32;
    let mut vis = 1.0f32;
    let cast = shadows && ndl > 0.0;
    if cast {
        let r = Ray { o: p + n * 2e-3 + sun * 1e-3, d: *sun };
        if caster.occluded(&r, 400.0) {
            vis = 0.0;
        }
    }
    let amb = 0.30 * (0.75 + 0.25 * n.z as f32);
    let s = ndl * vis * 1.05;
    ([s + amb * 0.92, s * 0.97 + amb * 0.98, s * 0.90 + amb * 1.15], cast)
}

/// Radiance leaving a hit toward the viewer (linear RGB).
fn shade(caster: &Caster, r: &Ray, hit: &Hit, sun: &V3, shadows: bool, rays: &mut u64) -> [f32; 3] {
    let p = r.at(hit.t);
    let n = if hit.n.dot(&r.d) > 0.0 { -hit.n } else { hit.n };
    let a = albedo(&hit.surface, &p, &n);
    let (e, cast) = irradiance_rays(caster, &p, &n, sun, shadows);
    *rays += cast as u64;
    let mut c = [a[0] * e[0], a[1] * e[1], a[2] * e[2]];
    if matches!(hit.surface.material, Material::Glass | Material::CarPaint(_)) {
        // Mirror-ish: reflect the sky (or a dim ground) with a Fresnel-like weight.
        let cos = (-r.d.dot(&n)).clamp(0.0, 1.0) as f32;
        let f0 = if hit.surface.material == Material::Glass { 0.12 } else { 0.04 };
        let f = f0 + (1.0 - f0) * (1.0 - cos).powi(5);
        let refl = r.d - n * (2.0 * r.d.dot(&n));
        let env = if refl.z > 0.0 { sky(&refl) } else { [0.18, 0.18, 0.16] };
        c = mix(c, env, f.min(0.9));
    }
    c
}

/// Linear → 8-bit (gamma 2.2), tabulated over sqrt(v) in [0, 1.25].
struct Gamma {
    lut: Vec<f32>,
}

const GAMMA_STEPS: f32 = 4096.0;

impl Gamma {
    fn new() -> Self {
        let lut = (0..=GAMMA_STEPS as usize + 1)
            .map(|i| {
                let s = i as f64 / GAMMA_STEPS as f64 * 1.25;
                ((s * s).powf(1.0 / 2.2) * 255.0) as f32
            })
            .collect();
        Self { lut }
    }

    #[inline]
    fn encode(&self, v: f32) -> f32 {
        let x = v.max(0.0).sqrt().min(1.25) * (GAMMA_STEPS / 1.25);
        let i = x as usize;
        let f = x - i as f32;
        self.lut[i] + (self.lut[i + 1] - self.lut[i]) * f
    }
}

/// A cheap standard-normal-like sample (Irwin–Hall of 4 uniforms, scaled to unit
/// variance) from one 64-bit draw: mild sensor noise needs no exact tails.
#[inline]
fn noise4(rng: &mut ChaCha8Rng) -> f32 {
    let v = rng.next_u64();
    let s = (v & 0xffff) + ((v >> 16) & 0xffff) + ((v >> 32) & 0xffff) + (v >> 48);
    (s as f32 * (1.0 / 65536.0) - 2.0) * 1.732_050_8
}

/// What [`render`] needs besides the scene and the camera.
#[derive(Debug, Clone, Copy)]
pub struct RenderOptions {
    pub sun: V3,
    pub shadows: bool,
    pub supersample: u32,
    pub noise_sigma: f64,
    /// Seed of the sensor noise.
    pub seed: u64,
}

/// One rendered image: RGB8 rows, and depth along the optical axis (m, 0 = nothing).
#[derive(Debug, Clone, PartialEq)]
pub struct Rendered {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    pub depth_m: Vec<f32>,
    /// Rays cast: primary and shadow.
    pub rays: u64,
}

const TMAX: f64 = 2000.0;

/// Ground raster used by the simulators: 0.1 m samples, 30 m beyond the scene (farther
/// out there are no roads and the ground is the plain plane, cheap to intersect).
pub const GROUND_CELL_M: f64 = 0.1;
pub const GROUND_MARGIN_M: f64 = 30.0;

/// Render one image: one ray per pixel centre for the depth (and the colour unless
/// supersampled), rows in parallel; deterministic for a given (scene, camera, options).
pub fn render(accel: &Accel, cam: &Camera, opts: &RenderOptions) -> Rendered {
    let caster = Caster::new(accel, cam.time_s);
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut rgb = vec![0u8; w * h * 3];
    let mut depth = vec![0f32; w * h];
    let zaxis = cam.r_world_from_cam.column(2).into_owned();
    let k = opts.supersample.max(1);
    let gamma = Gamma::new();
    let sigma = opts.noise_sigma as f32;
    let total = std::sync::atomic::AtomicU64::new(0);
    rgb.par_chunks_mut(w * 3).zip(depth.par_chunks_mut(w)).enumerate().for_each(|(row, (line, drow))| {
        let mut rays = 0u64;
        let mut rng = ChaCha8Rng::seed_from_u64(hash64(opts.seed ^ (row as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)));
        for col in 0..w {
            let r = cam.ray(col as f64, row as f64);
            let hit = caster.cast(&r, TMAX);
            rays += 1;
            drow[col] = hit.map_or(0.0, |hh| (hh.t * r.d.dot(&zaxis)) as f32);
            let mut c = [0f32; 3];
            if k == 1 {
                c = hit.map_or_else(|| sky(&r.d), |hh| shade(&caster, &r, &hh, &opts.sun, opts.shadows, &mut rays));
            } else {
                for sj in 0..k {
                    for si in 0..k {
                        let du = (si as f64 + 0.5) / k as f64 - 0.5;
                        let dv = (sj as f64 + 0.5) / k as f64 - 0.5;
                        let rs = cam.ray(col as f64 + du, row as f64 + dv);
                        rays += 1;
                        let s = caster.cast(&rs, TMAX).map_or_else(
                            || sky(&rs.d),
                            |hh| shade(&caster, &rs, &hh, &opts.sun, opts.shadows, &mut rays),
                        );
                        for q in 0..3 {
                            c[q] += s[q] / (k * k) as f32;
                        }
                    }
                }
            }
            for q in 0..3 {
                let n = if sigma > 0.0 { noise4(&mut rng) * sigma } else { 0.0 };
                line[col * 3 + q] = (gamma.encode(c[q]) + n + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
        total.fetch_add(rays, std::sync::atomic::Ordering::Relaxed);
    });
    Rendered { width: cam.width, height: cam.height, rgb, depth_m: depth, rays: total.into_inner() }
}

// ---------------------------------------------------------------------------------------
// The flight plan

/// The five routes, in flight order.
pub const ROUTES: [&str; 5] = ["nadir", "oblique_n", "oblique_e", "oblique_s", "oblique_w"];

/// One planned exposure.
#[derive(Debug, Clone, Copy)]
pub struct Shot {
    pub index: usize,
    pub route: usize,
    pub camera: Camera,
}

/// Where the strips go: aim points on the ground (shared by all routes) in strips along y.
fn axis_positions(half: f64, extent: f64, spacing: f64) -> Vec<f64> {
    let span = 2.0 * half - extent;
    if span <= 1e-9 {
        return vec![0.0];
    }
    let n = (span / spacing).ceil().max(1.0) as usize + 1;
    (0..n).map(|i| -span * 0.5 + span * i as f64 / (n - 1) as f64).collect()
}

/// Plan the five routes over `scene`: a lawnmower over the surveyed square for the nadir
/// route (footprint spacing from the overlaps), and the same ground aim points for each
/// oblique route, the camera set back by altitude × tan(tilt) against its look direction.
pub fn plan(scene: &Scene, cfg: &FlightConfig) -> Result<Vec<Shot>, SimError> {
    cfg.validate().map_err(SimError::Config)?;
    let half = scene.config.half_extent_m - cfg.area_margin_m;
    if half < 5.0 {
        return Err(SimError::Config(format!(
            "area_margin_m = {} leaves no area to survey in a scene of half extent {} m",
            cfg.area_margin_m, scene.config.half_extent_m
        )));
    }
    let z0 = scene.height(0.0, 0.0);
    let alt = cfg.altitude_m;
    let foot_w = 2.0 * alt * (cfg.hfov_deg.to_radians() * 0.5).tan();
    let foot_h = foot_w * cfg.image_height as f64 / cfg.image_width as f64;
    let xs = axis_positions(half, foot_w, (1.0 - cfg.side_overlap) * foot_w);
    let ys = axis_positions(half, foot_h, (1.0 - cfg.forward_overlap) * foot_h);
    let n = xs.len() * ys.len() * ROUTES.len();
    if n > cfg.max_images {
        return Err(SimError::Config(format!(
            "the plan needs {n} images, more than max_images = {} (raise it, the altitude or area_margin_m, or lower the overlaps)",
            cfg.max_images
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(hash64(scene.seed ^ 0x5541_565f_504c_414e));
    let tilt = cfg.oblique_tilt_deg.to_radians();
    let mut shots = Vec::with_capacity(n);
    let mut t = cfg.start_time_s;
    let along_step = (1.0 - cfg.forward_overlap) * foot_h;
    for (route, _) in ROUTES.iter().enumerate() {
        let look = match route {
            1 => V3::new(0.0, 1.0, 0.0),
            2 => V3::new(1.0, 0.0, 0.0),
            3 => V3::new(0.0, -1.0, 0.0),
            4 => V3::new(-1.0, 0.0, 0.0),
            _ => V3::zeros(),
        };
        let (forward, setback) = if route == 0 {
            (V3::new(0.0, 0.0, -1.0), V3::zeros())
        } else {
            (look * tilt.sin() - V3::z() * tilt.cos(), look * (alt * tilt.tan()))
        };
        for (li, &x) in xs.iter().enumerate() {
            // Serpentine: odd strips fly south.
            let line: Vec<f64> = if li % 2 == 0 { ys.clone() } else { ys.iter().rev().copied().collect() };
            for &y in &line {
                let jit = V3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * cfg.position_jitter_m;
                let center = V3::new(x, y, z0 + alt) - setback + jit;
                let mut cam =
                    Camera::looking(center, forward, V3::y(), cfg.image_width, cfg.image_height, cfg.hfov_deg);
                let a = cfg.attitude_jitter_deg.to_radians();
                let j = Rotation3::from_euler_angles(gauss(&mut rng) * a, gauss(&mut rng) * a, gauss(&mut rng) * a);
                cam.r_world_from_cam *= j.matrix();
                cam.time_s = t;
                shots.push(Shot { index: shots.len(), route, camera: cam });
                t += along_step / cfg.speed_mps;
            }
            t += cfg.turn_s + (1.0 - cfg.side_overlap) * foot_w / cfg.speed_mps;
        }
        t += cfg.route_gap_s;
    }
    Ok(shots)
}

// ---------------------------------------------------------------------------------------
// The survey

/// What a flight produced.
#[derive(Debug, Clone, Serialize)]
pub struct FlightSummary {
    pub images: usize,
    pub images_per_route: Vec<(String, usize)>,
    pub width: u32,
    pub height: u32,
    pub pixels: u64,
    /// Primary rays (colour and depth) plus shadow rays.
    pub rays: u64,
    pub render_s: f64,
    pub total_s: f64,
    pub rays_per_s: f64,
    pub images_per_s: f64,
    pub jpeg_bytes: u64,
    pub depth_png_bytes: u64,
    pub bag_bytes: u64,
    pub duration_s: f64,
    pub gsd_nadir_m: f64,
}

/// Per image in `flight_poses.json`.
#[derive(Debug, Clone, Serialize)]
pub struct PoseTruth {
    pub index: usize,
    pub stamp_ns: u64,
    pub route: String,
    pub center: [f64; 3],
    /// World-from-camera rotation, row-major.
    pub r_world_from_cam: [f64; 9],
    pub k: [f64; 9],
    pub depth_png: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
struct FlightTruth {
    convention: &'static str,
    frame: &'static str,
    camera_frame: &'static str,
    width: u32,
    height: u32,
    depth_unit_m: f64,
    depth_convention: &'static str,
    config: FlightConfig,
    images: Vec<PoseTruth>,
}

struct Encoded {
    jpeg: Vec<u8>,
    png: Option<Vec<u8>>,
    rays: u64,
}

fn encode_image(r: &Rendered, quality: u8, depth: bool) -> Result<Encoded, SimError> {
    use image::ImageEncoder;
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, quality)
        .write_image(&r.rgb, r.width, r.height, image::ExtendedColorType::Rgb8)
        .map_err(|e| SimError::Image { path: "jpeg".into(), why: e.to_string() })?;
    let png = if depth {
        let mut bytes = Vec::with_capacity(r.depth_m.len() * 2);
        for &d in &r.depth_m {
            let q = (d as f64 / DEPTH_UNIT_M).round();
            let v: u16 = if d > 0.0 && q <= 65535.0 { q.max(1.0) as u16 } else { 0 };
            bytes.extend_from_slice(&v.to_ne_bytes());
        }
        let mut png = Vec::new();
        image::codecs::png::PngEncoder::new_with_quality(
            &mut png,
            image::codecs::png::CompressionType::Default,
            image::codecs::png::FilterType::Adaptive,
        )
        .write_image(&bytes, r.width, r.height, image::ExtendedColorType::L16)
        .map_err(|e| SimError::Image { path: "png".into(), why: e.to_string() })?;
        Some(png)
    } else {
        None
    };
    Ok(Encoded { jpeg, png, rays: 0 })
}

fn bag_err(dir: &Path) -> impl Fn(tjy_graph::bag::write::BagWriteError) -> SimError + '_ {
    move |e| SimError::Bag { path: dir.display().to_string(), why: e.to_string() }
}

fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|it| it.filter_map(|e| e.ok()).filter_map(|e| e.metadata().ok()).map(|m| m.len()).sum())
        .unwrap_or(0)
}

/// Fly the survey over `scene`: images, camera infos, RTK fixes and truth poses into the
/// new bag folder `bag_dir`; `flight_poses.json` and `depth/NNNN.png` into `truth_dir`.
pub fn simulate_flight(
    scene: &Scene,
    cfg: &FlightConfig,
    geo: &GeoOrigin,
    bag_dir: &Path,
    truth_dir: &Path,
) -> Result<FlightSummary, SimError> {
    let t_start = Instant::now();
    let shots = plan(scene, cfg)?;
    std::fs::create_dir_all(truth_dir).map_err(io_err(truth_dir))?;
    let depth_dir = truth_dir.join("depth");
    if cfg.depth_maps {
        std::fs::create_dir_all(&depth_dir).map_err(io_err(&depth_dir))?;
    }
    let mut bag = BagWriter::create(bag_dir, BagOptions { compression: BagCompression::Zstd, ..Default::default() })
        .map_err(bag_err(bag_dir))?;
    let seed = hash64(scene.seed ^ 0x5541_565f_494d_4147);
    let mut fix_rng = ChaCha8Rng::seed_from_u64(hash64(scene.seed ^ 0x5541_565f_4649_5821));
    let sun = cfg.sun_dir();
    let opts_for = |i: usize| RenderOptions {
        sun,
        shadows: cfg.shadows,
        supersample: cfg.supersample,
        noise_sigma: cfg.noise_sigma,
        seed: hash64(seed ^ i as u64),
    };
    let mut truth = Vec::with_capacity(shots.len());
    let (mut jpeg_bytes, mut png_bytes, mut rays) = (0u64, 0u64, 0u64);
    let mut render_s = 0.0;
    let accel = Accel::new(scene);
    // Batches of images rendered in parallel (rows within each too), written in order.
    let batch = (rayon::current_num_threads() * 2).max(2);
    for chunk in shots.chunks(batch) {
        let t0 = Instant::now();
        let encoded: Vec<Result<Encoded, SimError>> = chunk
            .par_iter()
            .map(|s| {
                let opts = opts_for(s.index);
                let r = render(&accel, &s.camera, &opts);
                let mut e = encode_image(&r, cfg.jpeg_quality, cfg.depth_maps)?;
                e.rays = r.rays;
                Ok(e)
            })
            .collect();
        render_s += t0.elapsed().as_secs_f64();
        for (s, e) in chunk.iter().zip(encoded) {
            let e = e?;
            rays += e.rays;
            let cam = &s.camera;
            let stamp = cfg.stamp_epoch_ns + (cam.time_s * 1e9).round() as u64;
            let header = Header::new(stamp as i64, CAMERA_FRAME);
            let info = camera_info(cam, header.clone());
            bag.write(TOPIC_CAMERA_INFO, CameraInfo::DESCRIPTOR, stamp, &info.to_cdr()).map_err(bag_err(bag_dir))?;
            jpeg_bytes += e.jpeg.len() as u64;
            let img = CompressedImage { header: header.clone(), format: "jpeg".into(), data: e.jpeg };
            bag.write(TOPIC_IMAGE, CompressedImage::DESCRIPTOR, stamp, &img.to_cdr()).map_err(bag_err(bag_dir))?;
            let noisy = cam.center
                + V3::new(
                    gauss(&mut fix_rng) * cfg.rtk_noise_m,
                    gauss(&mut fix_rng) * cfg.rtk_noise_m,
                    gauss(&mut fix_rng) * cfg.rtk_vertical_noise_m,
                );
            let (lat, lon, alt) = geo.to_llh(&noisy);
            let (sh, sv) = (cfg.rtk_noise_m.max(1e-3).powi(2), cfg.rtk_vertical_noise_m.max(1e-3).powi(2));
            let fix = NavSatFix {
                header: Header::new(stamp as i64, "uav_gnss"),
                status: NavSatStatus { status: NavSatStatus::STATUS_GBAS_FIX, service: NavSatStatus::SERVICE_GPS },
                latitude: lat,
                longitude: lon,
                altitude: alt,
                position_covariance: [sh, 0.0, 0.0, 0.0, sh, 0.0, 0.0, 0.0, sv],
                position_covariance_type: NavSatFix::COVARIANCE_TYPE_DIAGONAL_KNOWN,
            };
            bag.write(TOPIC_FIX, NavSatFix::DESCRIPTOR, stamp, &fix.to_cdr()).map_err(bag_err(bag_dir))?;
            let q = UnitQuaternion::from_matrix(&cam.r_world_from_cam);
            let pose = PoseStamped {
                header: Header::new(stamp as i64, "map"),
                pose: Pose {
                    position: Point { x: cam.center.x, y: cam.center.y, z: cam.center.z },
                    orientation: Quaternion { x: q.i, y: q.j, z: q.k, w: q.w },
                },
            };
            bag.write(TOPIC_TRUTH_POSE, PoseStamped::DESCRIPTOR, stamp, &pose.to_cdr()).map_err(bag_err(bag_dir))?;
            let depth_png = match &e.png {
                Some(png) => {
                    let name = format!("depth/{:04}.png", s.index);
                    let path = truth_dir.join(&name);
                    std::fs::write(&path, png).map_err(io_err(&path))?;
                    png_bytes += png.len() as u64;
                    Some(name)
                }
                None => None,
            };
            let m = &cam.r_world_from_cam;
            truth.push(PoseTruth {
                index: s.index,
                stamp_ns: stamp,
                route: ROUTES[s.route].into(),
                center: cam.center.into(),
                r_world_from_cam: [
                    m[(0, 0)],
                    m[(0, 1)],
                    m[(0, 2)],
                    m[(1, 0)],
                    m[(1, 1)],
                    m[(1, 2)],
                    m[(2, 0)],
                    m[(2, 1)],
                    m[(2, 2)],
                ],
                k: cam.k(),
                depth_png,
            });
        }
    }
    bag.finish().map_err(bag_err(bag_dir))?;
    let doc = FlightTruth {
        convention: "camera axes x right, y down, z forward; r_world_from_cam is row-major R with X_map = center + R x_cam, x_cam = R^T (X_map - center); pixel (u, v) integers at pixel centres, u = fx x/z + cx, v = fy y/z + cy; no distortion",
        frame: "map",
        camera_frame: CAMERA_FRAME,
        width: cfg.image_width,
        height: cfg.image_height,
        depth_unit_m: DEPTH_UNIT_M,
        depth_convention: "16-bit PNG, value × depth_unit_m = depth along the optical axis (camera z) of the surface seen through the pixel centre; 0 = no surface or beyond 327.675 m",
        config: cfg.clone(),
        images: truth,
    };
    write_json(&truth_dir.join("flight_poses.json"), &doc)?;
    let mut per_route = Vec::new();
    for (i, name) in ROUTES.iter().enumerate() {
        per_route.push((name.to_string(), shots.iter().filter(|s| s.route == i).count()));
    }
    let pixels = shots.len() as u64 * cfg.image_width as u64 * cfg.image_height as u64;
    let total_s = t_start.elapsed().as_secs_f64();
    Ok(FlightSummary {
        images: shots.len(),
        images_per_route: per_route,
        width: cfg.image_width,
        height: cfg.image_height,
        pixels,
        rays,
        render_s,
        total_s,
        rays_per_s: rays as f64 / render_s.max(1e-9),
        images_per_s: shots.len() as f64 / render_s.max(1e-9),
        jpeg_bytes,
        depth_png_bytes: png_bytes,
        bag_bytes: dir_bytes(bag_dir),
        duration_s: shots.last().map_or(0.0, |s| s.camera.time_s - cfg.start_time_s),
        gsd_nadir_m: cfg.altitude_m / cfg.focal_px(),
    })
}

/// The CameraInfo of a camera: K, P = [K | 0], plumb_bob with zero distortion.
pub fn camera_info(cam: &Camera, header: Header) -> CameraInfo {
    let k = cam.k();
    CameraInfo {
        header,
        height: cam.height,
        width: cam.width,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k,
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [k[0], 0.0, k[2], 0.0, 0.0, k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0],
        binning_x: 0,
        binning_y: 0,
        roi: RegionOfInterest::default(),
    }
}
