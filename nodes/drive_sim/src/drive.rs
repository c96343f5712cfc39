//! The IP-S2 drive: a vehicle drives lane centres through the scene at ~40 km/h (slowing
//! for turns), with three SICK-class line scanners (true ray casting: cars, poles and
//! trees occlude), GNSS, IMU and wheel odometry. Messages come out in time order, in
//! slices, so the same code writes a bag or publishes live.

use crate::common::{gauss, GeoOrigin};
use crate::geom::{hash64, unit, Ray, V2, V3};
use crate::scene::{along, length, Scene};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use tjy_msgs::{
    Header, Imu, LaserScan, NavSatFix, NavSatStatus, Odometry, Point, Pose, PoseWithCovariance, Quaternion, TFMessage,
    Transform, TransformStamped, Twist, TwistWithCovariance, Vector3,
};

/// One line scanner: mount in `base_link` (x forward, y left, z up) and profile settings.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ScannerConfig {
    /// left | right | rear: topic `/ips2/scan/<name>`, frame `ips2_scanner_<name>`.
    pub name: String,
    pub position_m: [f64; 3],
    /// Roll, pitch, yaw (rad, ZYX) of the scanner frame; rays lie in its x-y plane.
    pub rpy_rad: [f64; 3],
    pub rate_hz: f64,
    pub step_deg: f64,
    pub fov_deg: f64,
    pub range_max_m: f64,
    /// Gaussian range noise, truncated at 4 sigma.
    pub range_noise_m: f64,
}

/// A GNSS outage: no fixes from `start_s` for `duration_s`.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, JsonSchema, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Outage {
    pub start_s: f64,
    pub duration_s: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DriveConfig {
    pub speed_kmh: f64,
    /// Lateral acceleration limit that sets the speed in turns (m/s²).
    pub max_lateral_accel: f64,
    pub scanners: Vec<ScannerConfig>,
    pub gnss_rate_hz: f64,
    pub gnss_noise_m: f64,
    pub gnss_antenna_m: [f64; 3],
    pub gnss_outages: Vec<Outage>,
    pub imu_rate_hz: f64,
    pub imu_position_m: [f64; 3],
    pub gyro_noise_rad_s: f64,
    pub gyro_bias_rad_s: f64,
    pub accel_noise_m_s2: f64,
    pub accel_bias_m_s2: f64,
    pub odom_rate_hz: f64,
    /// Wheel odometry: speed scale error and noise.
    pub odom_scale_error: f64,
    pub odom_noise_m_s: f64,
    /// Stop after this many seconds (0: drive the whole route).
    pub max_duration_s: f64,
    /// 0: the one-way route (out along the main road, back, out along the cross road and
    /// back past the intersection). N ≥ 1: a closed circuit driven N times (the one-way
    /// route, then the cross road's first lane back to the intersection and the main
    /// road's second lane home), for long live runs.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub laps: u32,
    /// Time of the first message (ns since the epoch); fixed, so bags are reproducible.
    pub start_time_ns: i64,
}

fn is_zero(v: &u32) -> bool {
    *v == 0
}

fn mount(forward: V3, left: V3) -> [f64; 3] {
    // Scanner x = `forward` (angle 0), y = `left` (angle +90°), z = x × y.
    let x = forward.normalize();
    let y = (left - x * left.dot(&x)).normalize();
    let z = x.cross(&y);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    let (roll, pitch, yaw) = r.euler_angles();
    [roll, pitch, yaw]
}

impl DriveConfig {
    /// Three scanners as on the IP-S2: two at the front corners sweeping planes that lean
    /// out to the sides (façades, poles, trees, curbs), one at the back sweeping the road.
    pub fn default_preset() -> Self {
        let up = V3::z();
        let deg = |d: f64| d.to_radians();
        // Side planes: vertical, turned 30° back from the lateral plane; angle 0 points
        // 30° above the horizontal, outward.
        let side = |s: f64| {
            let out = V3::new(-deg(30.0).sin(), s * deg(30.0).cos(), 0.0);
            let a0 = out * deg(30.0).cos() + up * deg(30.0).sin();
            let a90 = up * deg(30.0).cos() - out * deg(30.0).sin();
            mount(a0, if s > 0.0 { a90 } else { -a90 })
        };
        // Rear: plane perpendicular to travel, leaning 15° back; angle 0 straight down.
        let down = V3::new(-deg(15.0).sin(), 0.0, -deg(15.0).cos());
        let rear = mount(down, V3::y());
        let scanner = |name: &str, position_m: [f64; 3], rpy_rad: [f64; 3]| ScannerConfig {
            name: name.into(),
            position_m,
            rpy_rad,
            rate_hz: 75.0,
            step_deg: 0.25,
            fov_deg: 180.0,
            range_max_m: 30.0,
            range_noise_m: 0.01,
        };
        Self {
            speed_kmh: 40.0,
            max_lateral_accel: 2.0,
            scanners: vec![
                scanner("left", [0.4, 0.65, 2.35], side(1.0)),
                scanner("right", [0.4, -0.65, 2.35], side(-1.0)),
                scanner("rear", [-1.2, 0.0, 2.3], rear),
            ],
            gnss_rate_hz: 10.0,
            gnss_noise_m: 0.012,
            gnss_antenna_m: [0.0, 0.0, 2.6],
            gnss_outages: vec![],
            imu_rate_hz: 200.0,
            imu_position_m: [0.0, 0.0, 1.2],
            gyro_noise_rad_s: 0.002,
            gyro_bias_rad_s: 0.0005,
            accel_noise_m_s2: 0.02,
            accel_bias_m_s2: 0.01,
            odom_rate_hz: 50.0,
            odom_scale_error: 0.003,
            odom_noise_m_s: 0.02,
            max_duration_s: 0.0,
            laps: 0,
            start_time_ns: 1_700_000_000_000_000_000,
        }
    }

    /// Coarser profiles (1°) so the shipped demo drive stays small.
    pub fn small() -> Self {
        let mut c = Self::default_preset();
        for s in &mut c.scanners {
            s.step_deg = 1.0;
        }
        c
    }

    pub fn validate(&self) -> Result<(), String> {
        let check = crate::common::check_range;
        check("speed_kmh", self.speed_kmh, 5.0, 80.0)?;
        check("max_lateral_accel", self.max_lateral_accel, 0.5, 6.0)?;
        if self.scanners.is_empty() || self.scanners.len() > 8 {
            return Err(format!("scanners: {} given, 1 to 8 expected", self.scanners.len()));
        }
        for (i, s) in self.scanners.iter().enumerate() {
            let n = |f: &str| format!("scanners[{i}].{f}");
            if s.name.is_empty() || !s.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
                return Err(format!("{}: '{}' is not a topic name token", n("name"), s.name));
            }
            check(&n("rate_hz"), s.rate_hz, 75.0, 100.0)?;
            check(&n("step_deg"), s.step_deg, 0.25, 1.0)?;
            check(&n("fov_deg"), s.fov_deg, 10.0, 360.0)?;
            check(&n("range_max_m"), s.range_max_m, 1.0, 80.0)?;
            check(&n("range_noise_m"), s.range_noise_m, 0.0, 0.1)?;
        }
        let mut names: Vec<&str> = self.scanners.iter().map(|s| s.name.as_str()).collect();
        names.sort();
        names.dedup();
        if names.len() != self.scanners.len() {
            return Err("scanners: names must be unique".into());
        }
        check("gnss_rate_hz", self.gnss_rate_hz, 1.0, 20.0)?;
        check("gnss_noise_m", self.gnss_noise_m, 0.0, 1.0)?;
        check("imu_rate_hz", self.imu_rate_hz, 50.0, 1000.0)?;
        check("odom_rate_hz", self.odom_rate_hz, 1.0, 200.0)?;
        check("max_duration_s", self.max_duration_s, 0.0, 3600.0)?;
        if self.laps > 1000 {
            return Err(format!("laps: {} given, at most 1000", self.laps));
        }
        check("gyro_noise_rad_s", self.gyro_noise_rad_s, 0.0, 0.1)?;
        check("accel_noise_m_s2", self.accel_noise_m_s2, 0.0, 1.0)?;
        check("odom_scale_error", self.odom_scale_error, -0.1, 0.1)?;
        for (i, o) in self.gnss_outages.iter().enumerate() {
            check(&format!("gnss_outages[{i}].duration_s"), o.duration_s, 0.0, 600.0)?;
            check(&format!("gnss_outages[{i}].start_s"), o.start_s, 0.0, 3600.0)?;
        }
        Ok(())
    }
}

/// The vehicle's path: lane centres joined and smoothed, with a speed profile.
#[derive(Debug, Clone)]
pub struct Trajectory {
    pts: Vec<[f64; 2]>,
    /// Time at each point (s).
    times: Vec<f64>,
    step: f64,
}

/// The true pose of `base_link` in `map` at one instant, with its derivatives.
#[derive(Debug, Clone, Copy)]
pub struct State {
    pub t: f64,
    pub position: V3,
    pub rotation: UnitQuaternion<f64>,
    /// World-frame velocity and acceleration.
    pub velocity: V3,
    pub accel: V3,
    /// Body-frame angular velocity.
    pub omega: V3,
}

fn resample(pts: &[V2], step: f64) -> Vec<V2> {
    let line: Vec<[f64; 2]> = pts.iter().map(|p| (*p).into()).collect();
    let len = length(&line);
    let n = (len / step).floor() as usize;
    (0..=n).map(|i| along(&line, i as f64 * step).0).collect()
}

impl Trajectory {
    /// Route through the scene: the main road's outer lane one way, back the other way to
    /// the 4-way intersection, a right turn onto the cross road, and its other lane back.
    pub fn route(scene: &Scene, cfg: &DriveConfig) -> Result<Trajectory, String> {
        let lane = |road: u32, index: i32| {
            scene
                .lanes
                .iter()
                .find(|l| l.road == road && l.index == index)
                .ok_or_else(|| format!("scene has no lane {index} on road {road}"))
        };
        let outer = scene.roads.first().map(|r| r.lanes_per_direction as i32).unwrap_or(1);
        let to_v2 = |l: &[[f64; 2]]| l.iter().map(|p| V2::from(*p)).collect::<Vec<V2>>();
        let nearest = |l: &[V2], p: V2| {
            l.iter()
                .enumerate()
                .min_by(|a, b| (a.1 - p).norm().total_cmp(&(b.1 - p).norm()))
                .map(|(i, _)| i)
                .unwrap_or(0)
        };
        let origin = V2::zeros();
        let a = to_v2(&lane(0, outer)?.centerline);
        let b = to_v2(&lane(0, -outer)?.centerline);
        let c = to_v2(&lane(1, 1)?.centerline);
        let d = to_v2(&lane(1, -1)?.centerline);
        let (ob, oc) = (nearest(&b, origin), nearest(&c, origin));
        let mut route: Vec<V2> = a.clone();
        route.extend_from_slice(&b[..=ob]);
        route.extend_from_slice(&c[oc..]);
        route.extend_from_slice(&d);
        let pts = if cfg.laps == 0 {
            route
        } else {
            // Close the route: U-turn onto the cross road's first lane, back to the
            // intersection, turn onto the main road's second lane, home to where the
            // first lane starts (the next lap's U-turn).
            route.extend_from_slice(&c[..=oc]);
            route.extend_from_slice(&b[ob..]);
            route.repeat(cfg.laps as usize)
        };
        // Smooth the joins (a U-turn, a right turn): resample, then moving averages.
        let mut p = resample(&pts, 1.0);
        for _ in 0..6 {
            let q = p.clone();
            for i in 1..p.len().saturating_sub(1) {
                let lo = i.saturating_sub(4);
                let hi = (i + 4).min(q.len() - 1);
                p[i] = q[lo..=hi].iter().sum::<V2>() / (hi - lo + 1) as f64;
            }
        }
        let step = 0.25;
        let p = resample(&p, step);
        if p.len() < 8 {
            return Err("route too short".into());
        }
        // Speed: cruise, limited by curvature, with 1.5 m/s² of acceleration and braking.
        let vmax = cfg.speed_kmh / 3.6;
        let n = p.len();
        let mut v = vec![vmax; n];
        for i in 4..n - 4 {
            let (t0, t1) = ((p[i] - p[i - 4]).normalize(), (p[i + 4] - p[i]).normalize());
            let ang = (t0.x * t1.y - t0.y * t1.x).atan2(t0.dot(&t1)).abs();
            let k = ang / (8.0 * step);
            if k > 1e-6 {
                v[i] = v[i].min((cfg.max_lateral_accel / k).sqrt()).max(1.5);
            }
        }
        v[0] = 2.0;
        let acc = 1.5;
        for i in 1..n {
            v[i] = v[i].min((v[i - 1] * v[i - 1] + 2.0 * acc * step).sqrt());
        }
        for i in (0..n - 1).rev() {
            v[i] = v[i].min((v[i + 1] * v[i + 1] + 2.0 * acc * step).sqrt());
        }
        let mut times = vec![0.0; n];
        for i in 1..n {
            times[i] = times[i - 1] + step / (0.5 * (v[i - 1] + v[i]));
        }
        Ok(Trajectory { pts: p.into_iter().map(Into::into).collect(), times, step })
    }

    pub fn duration(&self) -> f64 {
        self.times.last().copied().unwrap_or(0.0)
    }

    pub fn length_m(&self) -> f64 {
        self.step * (self.pts.len().saturating_sub(1)) as f64
    }

    /// Position and heading in the plane at time t. Arc length is linear in time between
    /// samples; the path through the 0.25 m samples is the corner-cutting quadratic
    /// B-spline (a quadratic Bézier from mid-segment to mid-segment with the sample as
    /// control point), so position and heading are continuous and the heading is the
    /// direction of motion (no side-slip), as for a car.
    fn plane(&self, t: f64) -> (V2, f64) {
        let t = t.clamp(0.0, self.duration());
        let i = match self.times.binary_search_by(|x| x.total_cmp(&t)) {
            Ok(i) => i.min(self.times.len() - 2),
            Err(i) => i.saturating_sub(1).min(self.times.len() - 2),
        };
        let (t0, t1) = (self.times[i], self.times[i + 1]);
        let u = if t1 > t0 { (t - t0) / (t1 - t0) } else { 0.0 };
        let x = i as f64 + u + 0.5;
        let n = self.pts.len();
        let v = (x.floor() as usize).clamp(1, n - 2);
        let w = (x - v as f64).clamp(0.0, 1.0);
        let p = |k: usize| V2::from(self.pts[k]);
        let (a, c, b) = ((p(v - 1) + p(v)) * 0.5, p(v), (p(v) + p(v + 1)) * 0.5);
        let pos = a * (1.0 - w).powi(2) + c * (2.0 * w * (1.0 - w)) + b * (w * w);
        let d = (c - a) * (2.0 * (1.0 - w)) + (b - c) * (2.0 * w);
        (pos, d.y.atan2(d.x))
    }

    fn pose(&self, scene: &Scene, t: f64) -> (V3, UnitQuaternion<f64>) {
        let (p, yaw) = self.plane(t);
        // The vehicle sits on the ground: pitch and roll from the ground's slope.
        let e = 1.2;
        let (c, s) = (yaw.cos(), yaw.sin());
        let f = V2::new(c, s);
        let l = V2::new(-s, c);
        let hz = |q: V2| scene.height(q.x, q.y);
        let pitch = -((hz(p + f * e) - hz(p - f * e)) / (2.0 * e)).atan();
        let roll = ((hz(p + l * 0.8) - hz(p - l * 0.8)) / 1.6).atan();
        let q = UnitQuaternion::from_euler_angles(roll, pitch, yaw);
        (V3::new(p.x, p.y, hz(p)), q)
    }

    /// Pose and derivatives at t (central differences of the pose).
    pub fn state(&self, scene: &Scene, t: f64) -> State {
        let h = 0.005;
        // Derivatives from inside the route (at its ends, from the nearest full window).
        let tc = t.clamp(h, (self.duration() - h).max(h));
        let (p0, q0) = self.pose(scene, tc - h);
        let (p1, q1) = self.pose(scene, t);
        let (pc, _) = self.pose(scene, tc);
        let (p2, q2) = self.pose(scene, tc + h);
        let velocity = (p2 - p0) / (2.0 * h);
        let accel = (p2 - 2.0 * pc + p0) / (h * h);
        let dq = q0.inverse() * q2;
        let omega = dq.scaled_axis() / (2.0 * h);
        State { t, position: p1, rotation: q1, velocity, accel, omega }
    }
}

/// One ray's ground truth (only rays that hit something).
#[derive(Debug, Clone, Copy)]
pub struct RayTruth {
    pub scanner: u8,
    pub scan: u32,
    pub ray: u16,
    pub hit: V3,
    pub class: u8,
    pub instance: u32,
}

/// A message of the drive, stamped.
#[derive(Debug, Clone)]
pub enum DriveMsg {
    Scan(usize, LaserScan),
    Fix(NavSatFix),
    Imu(Imu),
    Odom(Odometry),
    Truth(Odometry),
}

impl DriveMsg {
    pub fn stamp_ns(&self) -> i64 {
        match self {
            Self::Scan(_, m) => m.header.stamp.as_nanos(),
            Self::Fix(m) => m.header.stamp.as_nanos(),
            Self::Imu(m) => m.header.stamp.as_nanos(),
            Self::Odom(m) | Self::Truth(m) => m.header.stamp.as_nanos(),
        }
    }
}

fn quat(q: &UnitQuaternion<f64>) -> Quaternion {
    Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }
}

fn v3(v: &V3) -> Vector3 {
    Vector3 { x: v.x, y: v.y, z: v.z }
}

/// Truncated (±4σ) normal from a hash: the same ray always gets the same noise,
/// whatever thread computes it.
fn hashed_noise(key: u64) -> f64 {
    let u1 = unit(hash64(key)).max(1e-300);
    let u2 = unit(hash64(key ^ 0x5DEE_CE66_D1CE_4E5B));
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()).clamp(-4.0, 4.0)
}

/// The drive simulator.
pub struct DriveSim<'a> {
    pub scene: &'a Scene,
    pub cfg: DriveConfig,
    pub geo: GeoOrigin,
    pub traj: Trajectory,
    mounts: Vec<(V3, UnitQuaternion<f64>)>,
    rng: ChaCha8Rng,
    gyro_bias: V3,
    accel_bias: V3,
    odom_pose: (V2, f64),
    odom_last_t: f64,
}

impl<'a> DriveSim<'a> {
    pub fn new(scene: &'a Scene, cfg: DriveConfig, geo: GeoOrigin) -> Result<Self, String> {
        cfg.validate()?;
        let traj = Trajectory::route(scene, &cfg)?;
        let mounts = cfg
            .scanners
            .iter()
            .map(|s| {
                (V3::from(s.position_m), UnitQuaternion::from_euler_angles(s.rpy_rad[0], s.rpy_rad[1], s.rpy_rad[2]))
            })
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(scene.seed ^ 0xD217E);
        let mut bias = |s: f64| V3::new(gauss(&mut rng) * s, gauss(&mut rng) * s, gauss(&mut rng) * s);
        let gyro_bias = bias(cfg.gyro_bias_rad_s);
        let accel_bias = bias(cfg.accel_bias_m_s2);
        let st = traj.state(scene, 0.0);
        let yaw0 = st.rotation.euler_angles().2;
        Ok(Self {
            scene,
            geo,
            traj,
            mounts,
            rng,
            gyro_bias,
            accel_bias,
            odom_pose: (st.position.xy(), yaw0),
            odom_last_t: 0.0,
            cfg,
        })
    }

    pub fn duration(&self) -> f64 {
        let d = self.traj.duration();
        if self.cfg.max_duration_s > 0.0 {
            d.min(self.cfg.max_duration_s)
        } else {
            d
        }
    }

    fn stamp(&self, t: f64) -> i64 {
        self.cfg.start_time_ns + (t * 1e9).round() as i64
    }

    /// `/tf_static`: base_link → scanners, GNSS antenna, IMU.
    pub fn tf_static(&self) -> TFMessage {
        let stamp = self.stamp(0.0);
        let tf = |child: String, p: V3, q: UnitQuaternion<f64>| TransformStamped {
            header: Header::new(stamp, "base_link"),
            child_frame_id: child,
            transform: Transform { translation: v3(&p), rotation: quat(&q) },
        };
        let mut transforms: Vec<TransformStamped> = self
            .cfg
            .scanners
            .iter()
            .zip(&self.mounts)
            .map(|(s, (p, q))| tf(format!("ips2_scanner_{}", s.name), *p, *q))
            .collect();
        transforms.push(tf("gnss".into(), V3::from(self.cfg.gnss_antenna_m), UnitQuaternion::identity()));
        transforms.push(tf("imu".into(), V3::from(self.cfg.imu_position_m), UnitQuaternion::identity()));
        TFMessage { transforms }
    }

    /// One profile of scanner `k` starting at `t0`: the message and the truth of its hits.
    fn profile(&self, k: usize, scan: u32, t0: f64) -> (LaserScan, Vec<RayTruth>) {
        let s = &self.cfg.scanners[k];
        let (mp, mq) = self.mounts[k];
        let n = (s.fov_deg / s.step_deg).round() as usize + 1;
        let period = 1.0 / s.rate_hz;
        // The mirror turns 360° per period: rays are step/360 of a period apart.
        let dt = period * s.step_deg / 360.0;
        let a0 = -s.fov_deg.to_radians() / 2.0;
        let step = s.step_deg.to_radians();
        let mut ranges = Vec::with_capacity(n);
        let mut intensities = Vec::with_capacity(n);
        let mut truth = Vec::new();
        for i in 0..n {
            let t = t0 + i as f64 * dt;
            let (p, q) = self.traj.pose(self.scene, t);
            let a = a0 + i as f64 * step;
            let dir_s = V3::new(a.cos(), a.sin(), 0.0);
            let o = p + q * mp;
            let d = q * (mq * dir_s);
            let ray = Ray { o, d };
            match self.scene.cast(&ray, s.range_max_m, t) {
                Some(h) => {
                    let key = (self.scene.seed << 20) ^ ((k as u64) << 56) ^ ((scan as u64) << 16) ^ i as u64;
                    let r = h.t + s.range_noise_m * hashed_noise(key);
                    let cos = h.n.dot(&-d).abs().max(0.05);
                    let refl = h.surface.material.reflectivity();
                    let inten = 1000.0 * refl * cos / (1.0 + (h.t / 30.0).powi(2));
                    ranges.push(r as f32);
                    intensities.push(inten as f32);
                    truth.push(RayTruth {
                        scanner: k as u8,
                        scan,
                        ray: i as u16,
                        hit: ray.at(h.t),
                        class: h.surface.class,
                        instance: h.surface.instance,
                    });
                }
                None => {
                    ranges.push(f32::INFINITY);
                    intensities.push(0.0);
                }
            }
        }
        let msg = LaserScan {
            header: Header::new(self.stamp(t0), format!("ips2_scanner_{}", s.name)),
            angle_min: a0 as f32,
            angle_max: (a0 + (n - 1) as f64 * step) as f32,
            angle_increment: step as f32,
            time_increment: dt as f32,
            scan_time: period as f32,
            range_min: 0.3,
            range_max: s.range_max_m as f32,
            ranges,
            intensities,
        };
        (msg, truth)
    }

    /// Every message with stamp in [t0, t1), in time order, and the ray truth.
    pub fn slice(&mut self, t0: f64, t1: f64) -> (Vec<DriveMsg>, Vec<RayTruth>) {
        let end = self.duration();
        let t1 = t1.min(end);
        // Scanner profiles (in parallel: each ray's noise is hashed, not drawn in order).
        let mut jobs = Vec::new();
        for (k, s) in self.cfg.scanners.iter().enumerate() {
            let period = 1.0 / s.rate_hz;
            let first = (t0 / period).ceil() as u64;
            let mut j = first;
            while (j as f64) * period < t1 {
                jobs.push((k, j as u32, j as f64 * period));
                j += 1;
            }
        }
        let scans: Vec<(LaserScan, Vec<RayTruth>, usize)> = jobs
            .par_iter()
            .map(|&(k, j, t)| {
                let (m, tr) = self.profile(k, j, t);
                (m, tr, k)
            })
            .collect();
        let mut msgs = Vec::new();
        let mut truth = Vec::new();
        for (m, tr, k) in scans {
            msgs.push(DriveMsg::Scan(k, m));
            truth.extend(tr);
        }
        let ticks = |rate: f64| {
            let p = 1.0 / rate;
            let first = (t0 / p).ceil() as u64;
            (first..).map(move |j| j as f64 * p).take_while(move |t| *t < t1)
        };
        let g = 9.80665;
        for t in ticks(self.cfg.imu_rate_hz).collect::<Vec<_>>() {
            let st = self.traj.state(self.scene, t);
            let n = |rng: &mut ChaCha8Rng, s: f64| V3::new(gauss(rng) * s, gauss(rng) * s, gauss(rng) * s);
            // As an IMU outputs them (delta-angle and delta-velocity over its sample period,
            // divided by it): the mean rate and specific force over (t - dt, t], so that
            // integrating the samples reproduces the motion even over bumps and kinks.
            let dt = 1.0 / self.cfg.imu_rate_hz;
            let prev = self.traj.state(self.scene, t - dt);
            let mean_omega = (prev.rotation.inverse() * st.rotation).scaled_axis() / dt;
            let mid = prev.rotation.slerp(&st.rotation, 0.5);
            let mean_accel = (st.velocity - prev.velocity) / dt;
            let w = mean_omega + self.gyro_bias + n(&mut self.rng, self.cfg.gyro_noise_rad_s);
            let f = mid.inverse() * (mean_accel + V3::new(0.0, 0.0, g));
            let a = f + self.accel_bias + n(&mut self.rng, self.cfg.accel_noise_m_s2);
            let gv = self.cfg.gyro_noise_rad_s.powi(2);
            let av = self.cfg.accel_noise_m_s2.powi(2);
            msgs.push(DriveMsg::Imu(Imu {
                header: Header::new(self.stamp(t), "imu"),
                orientation: quat(&st.rotation),
                orientation_covariance: [1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-4],
                angular_velocity: v3(&w),
                angular_velocity_covariance: [gv, 0.0, 0.0, 0.0, gv, 0.0, 0.0, 0.0, gv],
                linear_acceleration: v3(&a),
                linear_acceleration_covariance: [av, 0.0, 0.0, 0.0, av, 0.0, 0.0, 0.0, av],
            }));
        }
        for t in ticks(self.cfg.gnss_rate_hz).collect::<Vec<_>>() {
            if self.cfg.gnss_outages.iter().any(|o| t >= o.start_s && t < o.start_s + o.duration_s) {
                continue;
            }
            let st = self.traj.state(self.scene, t);
            let ant = st.position + st.rotation * V3::from(self.cfg.gnss_antenna_m);
            let sd = self.cfg.gnss_noise_m;
            let noisy =
                ant + V3::new(gauss(&mut self.rng) * sd, gauss(&mut self.rng) * sd, gauss(&mut self.rng) * sd * 1.5);
            let (lat, lon, alt) = self.geo.to_llh(&noisy);
            let v = sd * sd;
            msgs.push(DriveMsg::Fix(NavSatFix {
                header: Header::new(self.stamp(t), "gnss"),
                status: NavSatStatus {
                    status: NavSatStatus::STATUS_GBAS_FIX,
                    service: NavSatStatus::SERVICE_GPS | NavSatStatus::SERVICE_GLONASS,
                },
                latitude: lat,
                longitude: lon,
                altitude: alt,
                position_covariance: [v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, 2.25 * v],
                position_covariance_type: NavSatFix::COVARIANCE_TYPE_DIAGONAL_KNOWN,
            }));
        }
        for t in ticks(self.cfg.odom_rate_hz).collect::<Vec<_>>() {
            let st = self.traj.state(self.scene, t);
            let speed = st.velocity.xy().norm() * (1.0 + self.cfg.odom_scale_error)
                + gauss(&mut self.rng) * self.cfg.odom_noise_m_s;
            let yaw_rate = st.omega.z + gauss(&mut self.rng) * self.cfg.gyro_noise_rad_s * 2.0;
            // Dead reckoning from the noisy wheel speed and yaw rate: it drifts, as it does.
            let dt = t - self.odom_last_t;
            self.odom_last_t = t;
            let (mut p, mut yaw) = self.odom_pose;
            yaw += yaw_rate * dt;
            p += V2::new(yaw.cos(), yaw.sin()) * speed * dt;
            self.odom_pose = (p, yaw);
            let q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
            msgs.push(DriveMsg::Odom(Odometry {
                header: Header::new(self.stamp(t), "odom"),
                child_frame_id: "base_link".into(),
                pose: PoseWithCovariance {
                    pose: Pose { position: Point { x: p.x, y: p.y, z: 0.0 }, orientation: quat(&q) },
                    ..Default::default()
                },
                twist: TwistWithCovariance {
                    twist: Twist {
                        linear: Vector3 { x: speed, y: 0.0, z: 0.0 },
                        angular: Vector3 { x: 0.0, y: 0.0, z: yaw_rate },
                    },
                    ..Default::default()
                },
            }));
            // The true trajectory at the same rate (map frame).
            let vb = st.rotation.inverse() * st.velocity;
            msgs.push(DriveMsg::Truth(Odometry {
                header: Header::new(self.stamp(t), "map"),
                child_frame_id: "base_link".into(),
                pose: PoseWithCovariance {
                    pose: Pose {
                        position: Point { x: st.position.x, y: st.position.y, z: st.position.z },
                        orientation: quat(&st.rotation),
                    },
                    ..Default::default()
                },
                twist: TwistWithCovariance {
                    twist: Twist { linear: v3(&vb), angular: v3(&st.omega) },
                    ..Default::default()
                },
            }));
        }
        msgs.sort_by_key(|m| m.stamp_ns());
        (msgs, truth)
    }
}
