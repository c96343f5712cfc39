//! Seeded synthetic scenes for the fuser's tests: labelled target clouds and sources made
//! from them by a known rigid motion plus noise.

#![allow(dead_code)]

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tjy_cloud::{label, Cloud};

/// Uniform and Gaussian draws from one seeded stream.
pub struct Draw(pub ChaCha8Rng);

impl Draw {
    pub fn new(seed: u64) -> Self {
        Draw(ChaCha8Rng::seed_from_u64(seed))
    }

    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0.random_range(lo..hi)
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1: f64 = self.0.random_range(f64::EPSILON..1.0);
        let u2: f64 = self.0.random_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

fn push(c: &mut (Vec<[f64; 3]>, Vec<u8>), p: [f64; 3], l: u8) {
    c.0.push(p);
    c.1.push(l);
}

fn cloud(c: (Vec<[f64; 3]>, Vec<u8>)) -> Cloud {
    let mut cloud = Cloud::from_xyz(c.0);
    cloud.label = Some(c.1);
    cloud
}

/// Road ground `[-half, half]²` at z = 0 with a gentle camber, `per_m2` points per m².
fn ground(c: &mut (Vec<[f64; 3]>, Vec<u8>), d: &mut Draw, half: f64, per_m2: f64) {
    let n = (4.0 * half * half * per_m2) as usize;
    for _ in 0..n {
        let (x, y) = (d.uniform(-half, half), d.uniform(-half, half));
        push(c, [x, y, 0.002 * x + 0.001 * y], label::ROAD_SURFACE);
    }
}

/// A vertical wall from `a` to `b` (xy), `height` m tall, `per_m2` points per m².
fn wall(c: &mut (Vec<[f64; 3]>, Vec<u8>), d: &mut Draw, a: [f64; 2], b: [f64; 2], height: f64, per_m2: f64) {
    let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
    let n = (len * height * per_m2) as usize;
    for _ in 0..n {
        let (s, z) = (d.uniform(0.0, 1.0), d.uniform(0.0, height));
        push(c, [a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), z], label::BUILDING);
    }
}

/// A pole of radius 0.15 m at `at`.
fn pole(c: &mut (Vec<[f64; 3]>, Vec<u8>), d: &mut Draw, at: [f64; 2], height: f64, n: usize) {
    for _ in 0..n {
        let (a, z) = (d.uniform(0.0, std::f64::consts::TAU), d.uniform(0.0, height));
        push(c, [at[0] + 0.15 * a.cos(), at[1] + 0.15 * a.sin(), z], label::TRAFFIC_POLE);
    }
}

/// A 40 m × 40 m road scene: ground, two façades at right angles (an L-shaped building
/// corner), six poles. About 70 k points.
pub fn corner_scene(seed: u64) -> Cloud {
    let mut d = Draw::new(seed);
    let mut c = (Vec::new(), Vec::new());
    ground(&mut c, &mut d, 20.0, 25.0);
    wall(&mut c, &mut d, [15.0, -18.0], [15.0, 18.0], 12.0, 25.0);
    wall(&mut c, &mut d, [-18.0, 15.0], [14.0, 15.0], 12.0, 25.0);
    for (i, at) in [[-10.0, -8.0], [-3.0, 9.0], [4.0, -12.0], [9.0, 3.0], [-14.0, 2.0], [0.0, -2.0]].iter().enumerate()
    {
        pole(&mut c, &mut d, *at, 5.0 + i as f64, 400);
    }
    cloud(c)
}

/// A cross intersection: ground and four L-shaped building corners placed with 4-fold
/// rotational symmetry about the origin (the worst case for a coarse search).
pub fn intersection_scene(seed: u64) -> Cloud {
    let mut d = Draw::new(seed);
    let mut c = (Vec::new(), Vec::new());
    ground(&mut c, &mut d, 20.0, 25.0);
    for k in 0..4 {
        let (s, co) = ((k as f64) * std::f64::consts::FRAC_PI_2).sin_cos();
        let rot = |p: [f64; 2]| [co * p[0] - s * p[1], s * p[0] + co * p[1]];
        wall(&mut c, &mut d, rot([6.0, 6.0]), rot([6.0, 19.0]), 10.0, 25.0);
        wall(&mut c, &mut d, rot([6.0, 6.0]), rot([19.0, 6.0]), 10.0, 25.0);
    }
    cloud(c)
}

/// A motion of a few degrees yaw, under 1° tilt and metres of shift.
pub fn truth() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(3.2, -1.7, 0.4),
        UnitQuaternion::from_euler_angles(0.5f64.to_radians(), -0.8f64.to_radians(), 4.0f64.to_radians()),
    )
}

/// `target` moved into the source frame (`p_source = target_from_source⁻¹ p_target`) with
/// isotropic Gaussian noise of `sigma_m` per axis.
pub fn source_of(target: &Cloud, target_from_source: &Isometry3<f64>, sigma_m: f64, seed: u64) -> Cloud {
    let mut d = Draw::new(seed);
    let inv = target_from_source.inverse();
    let mut s = target.clone();
    for p in &mut s.xyz {
        let q = inv * nalgebra::Point3::from(*p);
        *p = [q.x + sigma_m * d.normal(), q.y + sigma_m * d.normal(), q.z + sigma_m * d.normal()];
    }
    s
}
