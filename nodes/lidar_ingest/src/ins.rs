//! The trajectory estimator: a 16-state error-state Kalman filter driven by the IMU, with
//! GNSS position, wheel speed and non-holonomic (no side-slip, no vertical speed) updates,
//! and a Rauch–Tung–Striebel backward pass over the window of states still needed.
//!
//! Nominal state: position `p` (base_link origin in map), velocity `v` (map), attitude `q`
//! (base_link → map), accelerometer bias `ba`, gyro bias `bg` (both in base_link), wheel
//! speed scale error `s` (odometry reads `(1 + s)` times the true forward speed). Error
//! state `[δp δv δθ δba δbg δs]` with the attitude error local: `R_true = R·Exp(δθ)`.
//!
//! The accelerometer is taken to sense at base_link: rotational lever-arm terms
//! (`ω×(ω×r)`, `ω̇×r`, under 0.05 m/s² in the turns of a road vehicle) are not modelled.

use nalgebra::{Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};

pub type V3 = Vector3<f64>;
pub type Uq = UnitQuaternion<f64>;
pub const N: usize = 16;
pub type Mat = SMatrix<f64, N, N>;
pub type Vn = SVector<f64, N>;

const IP: usize = 0;
const IV: usize = 3;
const ITH: usize = 6;
const IBA: usize = 9;
const IBG: usize = 12;
const IS: usize = 15;

/// Standard gravity (m/s²), pointing −z in the map frame.
pub const GRAVITY: f64 = 9.80665;

fn skew(v: &V3) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// One nominal state of the filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavState {
    pub t_ns: i64,
    pub p: V3,
    pub v: V3,
    pub q: Uq,
    pub ba: V3,
    pub bg: V3,
    pub scale: f64,
}

impl NavState {
    /// `self ⊕ d`.
    pub fn plus(&self, d: &Vn) -> Self {
        let g = |i: usize| V3::new(d[i], d[i + 1], d[i + 2]);
        Self {
            t_ns: self.t_ns,
            p: self.p + g(IP),
            v: self.v + g(IV),
            q: self.q * Uq::from_scaled_axis(g(ITH)),
            ba: self.ba + g(IBA),
            bg: self.bg + g(IBG),
            scale: self.scale + d[IS],
        }
    }

    /// `self ⊖ o`, the error state that takes `o` to `self`.
    pub fn minus(&self, o: &Self) -> Vn {
        let mut d = Vn::zeros();
        let mut put = |i: usize, v: V3| d.fixed_rows_mut::<3>(i).copy_from(&v);
        put(IP, self.p - o.p);
        put(IV, self.v - o.v);
        put(ITH, (o.q.inverse() * self.q).scaled_axis());
        put(IBA, self.ba - o.ba);
        put(IBG, self.bg - o.bg);
        d[IS] = self.scale - o.scale;
        d
    }
}

/// Noise model. IMU noise is per sample (what `sensor_msgs/Imu` covariances state).
///
/// The defaults are an IP-S2-class vehicle's sensor figures (a tactical-grade IMU: 0.02
/// m/s² and 2 mrad/s per 200 Hz sample, biases to 0.01 m/s² and 0.5 mrad/s), with the
/// non-holonomic constraint at 1 cm/s, as for a rigidly mounted sensor head on a car that
/// neither slips nor bounces. On a vehicle with soft suspension raise `nhc_sigma` to
/// 0.05–0.1 m/s; on a consumer-grade IMU raise the noise and bias figures to its data
/// sheet's. Set to the sensor figures, the smoother beats looser "safety" floors on the
/// test world (`BENCHMARKS.md`, lidar_ingest): the looser constraint let pitch trade
/// against the accelerometer bias on straight road.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseModel {
    /// Accelerometer noise per sample (m/s²): a floor under the message's covariance that
    /// also stands for what the model leaves out (vibration, lever-arm terms, jolts).
    pub accel_sigma: f64,
    /// Gyro noise per sample (rad/s), the same kind of floor.
    pub gyro_sigma: f64,
    /// Accelerometer bias random walk (m/s² per √s).
    pub accel_bias_walk: f64,
    /// Gyro bias random walk (rad/s per √s).
    pub gyro_bias_walk: f64,
    /// Wheel-speed scale random walk (per √s).
    pub scale_walk: f64,
    /// Wheel speed noise (m/s), when the message gives no covariance.
    pub odom_speed_sigma: f64,
    /// Side-slip and vertical speed allowed by the non-holonomic constraint (m/s).
    pub nhc_sigma: f64,
    /// GNSS position noise (m), when the fix gives no covariance.
    pub gnss_sigma: f64,
    /// A fix further than this many sigma from the prediction is rejected (multipath).
    pub gnss_gate_sigma: f64,
    /// Initial attitude uncertainty: roll/pitch, yaw (degrees).
    pub init_tilt_deg: f64,
    pub init_yaw_deg: f64,
    /// Initial bias uncertainty.
    pub init_accel_bias: f64,
    pub init_gyro_bias: f64,
    pub init_scale: f64,
}

impl Default for NoiseModel {
    fn default() -> Self {
        Self {
            accel_sigma: 0.02,
            gyro_sigma: 0.002,
            accel_bias_walk: 1e-4,
            gyro_bias_walk: 1e-6,
            scale_walk: 1e-6,
            odom_speed_sigma: 0.02,
            nhc_sigma: 0.01,
            gnss_sigma: 0.02,
            gnss_gate_sigma: 6.0,
            init_tilt_deg: 1.0,
            init_yaw_deg: 2.0,
            init_accel_bias: 0.01,
            init_gyro_bias: 0.0005,
            init_scale: 0.01,
        }
    }
}

/// What a step stores for the backward pass: the filtered state at `t_k`, its
/// covariance, the transition to `t_{k+1}` and the prediction there.
#[derive(Debug, Clone)]
struct Step {
    x: NavState,
    p: Mat,
    phi: Mat,
    x_pred: NavState,
    p_pred: Mat,
}

/// A smoothed pose of base_link in map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub t_ns: i64,
    pub p: V3,
    pub q: Uq,
}

/// The filter and its window of past steps.
#[derive(Debug, Clone)]
pub struct Ins {
    pub noise: NoiseModel,
    x: NavState,
    p: Mat,
    history: std::collections::VecDeque<Step>,
    pub stats: InsStats,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct InsStats {
    pub imu: u64,
    pub gnss: u64,
    pub gnss_rejected: u64,
    pub odom: u64,
    pub imu_gaps: u64,
}

/// Measurement update with linearisation `h`, innovation `y`, noise diagonal `r`.
fn update<const M: usize>(
    x: &mut NavState,
    p: &mut Mat,
    h: &SMatrix<f64, M, N>,
    y: &SVector<f64, M>,
    r: &SVector<f64, M>,
    gate: Option<f64>,
) -> bool {
    let s = h * *p * h.transpose() + SMatrix::<f64, M, M>::from_diagonal(r);
    let Some(chol) = s.cholesky() else {
        return false;
    };
    if let Some(g) = gate {
        let m2 = y.dot(&chol.solve(y));
        if m2 > g * g * M as f64 {
            return false;
        }
    }
    // K = P Hᵀ S⁻¹
    let k = chol.solve(&(h * *p)).transpose();
    let d = k * y;
    *x = x.plus(&d);
    // Joseph form keeps P symmetric and positive.
    let ikh = Mat::identity() - k * h;
    *p = ikh * *p * ikh.transpose() + k * SMatrix::<f64, M, M>::from_diagonal(r) * k.transpose();
    // The reset of the attitude error (Jacobian ≈ I for small corrections) is omitted.
    true
}

impl Ins {
    /// Start from a state and its standard deviations (position m, velocity m/s).
    pub fn new(x: NavState, pos_sigma: f64, vel_sigma: f64, noise: NoiseModel) -> Self {
        let mut d = Vn::zeros();
        let tilt = noise.init_tilt_deg.to_radians();
        let yaw = noise.init_yaw_deg.to_radians();
        let sig = [
            pos_sigma,
            pos_sigma,
            pos_sigma,
            vel_sigma,
            vel_sigma,
            vel_sigma,
            tilt,
            tilt,
            yaw,
            noise.init_accel_bias,
            noise.init_accel_bias,
            noise.init_accel_bias,
            noise.init_gyro_bias,
            noise.init_gyro_bias,
            noise.init_gyro_bias,
            noise.init_scale,
        ];
        for (i, s) in sig.iter().enumerate() {
            d[i] = s * s;
        }
        // The yaw uncertainty is about the map's z; in the local attitude error it is
        // spread over the body axes: P_θ = Rᵀ diag(tilt², tilt², yaw²) R.
        let mut p = Mat::from_diagonal(&d);
        let r = x.q.to_rotation_matrix().into_inner();
        let pth = r.transpose() * Matrix3::from_diagonal(&V3::new(d[6], d[7], d[8])) * r;
        p.fixed_view_mut::<3, 3>(ITH, ITH).copy_from(&pth);
        Self { noise, x, p, history: Default::default(), stats: InsStats::default() }
    }

    pub fn state(&self) -> &NavState {
        &self.x
    }

    pub fn time_ns(&self) -> i64 {
        self.x.t_ns
    }

    /// Propagate to the IMU sample at `t_ns` (body rate `w`, specific force `f`, base_link
    /// frame; per-sample variances `wv`, `fv` or `None` for the model's).
    pub fn imu(&mut self, t_ns: i64, w: V3, f: V3, wv: Option<f64>, fv: Option<f64>) {
        if t_ns <= self.x.t_ns {
            return;
        }
        let dt = (t_ns - self.x.t_ns) as f64 * 1e-9;
        // A sample is the mean rate and specific force over the interval ending at its
        // stamp (an IMU's delta-angle and delta-velocity over its period).
        let (wm, fm) = (w, f);
        self.stats.imu += 1;
        let n = &self.noise;
        let x = self.x;
        let r = x.q.to_rotation_matrix().into_inner();
        let omega = wm - x.bg;
        let fb = fm - x.ba;
        let dq = Uq::from_scaled_axis(omega * dt);
        // Specific force rotated with the attitude at mid-interval.
        let rm = (x.q * Uq::from_scaled_axis(omega * (0.5 * dt))).to_rotation_matrix().into_inner();
        let acc = rm * fb - V3::new(0.0, 0.0, GRAVITY);
        let mut xn = x;
        xn.t_ns = t_ns;
        xn.p = x.p + x.v * dt + acc * (0.5 * dt * dt);
        xn.v = x.v + acc * dt;
        xn.q = x.q * dq;
        // Error-state transition, first order.
        let mut phi = Mat::identity();
        let i3 = Matrix3::identity();
        phi.fixed_view_mut::<3, 3>(IP, IV).copy_from(&(i3 * dt));
        phi.fixed_view_mut::<3, 3>(IV, ITH).copy_from(&(-r * skew(&fb) * dt));
        phi.fixed_view_mut::<3, 3>(IV, IBA).copy_from(&(-r * dt));
        phi.fixed_view_mut::<3, 3>(ITH, ITH).copy_from(&dq.to_rotation_matrix().into_inner().transpose());
        phi.fixed_view_mut::<3, 3>(ITH, IBG).copy_from(&(-i3 * dt));
        // The message's variance, floored by the model's (which also stands for what the
        // model leaves out: vibration, lever-arm terms, timing jitter).
        let sf = fv.unwrap_or(0.0).max(n.accel_sigma * n.accel_sigma);
        let sw = wv.unwrap_or(0.0).max(n.gyro_sigma * n.gyro_sigma);
        // Per-sample white noise σ integrates to σ·dt per step (velocity, angle); a long
        // gap between samples counts as that many nominal samples.
        let mut q = Vn::zeros();
        for i in 0..3 {
            q[IV + i] = sf * dt * dt;
            q[ITH + i] = sw * dt * dt;
            q[IBA + i] = n.accel_bias_walk.powi(2) * dt;
            q[IBG + i] = n.gyro_bias_walk.powi(2) * dt;
        }
        q[IS] = n.scale_walk.powi(2) * dt;
        let pn = phi * self.p * phi.transpose() + Mat::from_diagonal(&q);
        self.history.push_back(Step { x, p: self.p, phi, x_pred: xn, p_pred: pn });
        self.x = xn;
        self.p = pn;
    }

    /// GNSS antenna position `z` (map) at `t_ns`, antenna at `lever` in base_link,
    /// per-axis variances `var`. Returns whether the fix was used (not gated out).
    pub fn gnss(&mut self, t_ns: i64, z: V3, lever: V3, var: V3) -> bool {
        let dt = (t_ns - self.x.t_ns) as f64 * 1e-9;
        let r = self.x.q.to_rotation_matrix().into_inner();
        let pred = self.x.p + self.x.v * dt + r * lever;
        let mut h = SMatrix::<f64, 3, N>::zeros();
        h.fixed_view_mut::<3, 3>(0, IP).copy_from(&Matrix3::identity());
        h.fixed_view_mut::<3, 3>(0, IV).copy_from(&(Matrix3::identity() * dt));
        h.fixed_view_mut::<3, 3>(0, ITH).copy_from(&(-r * skew(&lever)));
        let y = z - pred;
        let ok = update(&mut self.x, &mut self.p, &h, &y, &var, Some(self.noise.gnss_gate_sigma));
        if ok {
            self.stats.gnss += 1;
        } else {
            self.stats.gnss_rejected += 1;
        }
        ok
    }

    /// Wheel speed (forward, m/s) and the non-holonomic constraint: base_link velocity
    /// `(speed / (1 + s), 0, 0)`.
    pub fn odom(&mut self, speed: f64, speed_var: Option<f64>) {
        let n = self.noise;
        let r = self.x.q.to_rotation_matrix().into_inner();
        let vb = r.transpose() * self.x.v;
        let s1 = 1.0 + self.x.scale;
        // Measured: [speed, 0, 0] = [(1+s)·vb.x, vb.y, vb.z]
        let pred = V3::new(s1 * vb.x, vb.y, vb.z);
        let mut h = SMatrix::<f64, 3, N>::zeros();
        let dv = r.transpose(); // ∂vb/∂δv
        let dth = skew(&vb); // ∂vb/∂δθ for R·Exp(δθ): vb' ≈ vb + [vb]× δθ
        let scale_rows = Matrix3::from_diagonal(&V3::new(s1, 1.0, 1.0));
        h.fixed_view_mut::<3, 3>(0, IV).copy_from(&(scale_rows * dv));
        h.fixed_view_mut::<3, 3>(0, ITH).copy_from(&(scale_rows * dth));
        h[(0, IS)] = vb.x;
        let y = V3::new(speed, 0.0, 0.0) - pred;
        let sv = speed_var.filter(|v| *v > 0.0).unwrap_or(n.odom_speed_sigma * n.odom_speed_sigma);
        let var = V3::new(sv, n.nhc_sigma * n.nhc_sigma, n.nhc_sigma * n.nhc_sigma);
        if update(&mut self.x, &mut self.p, &h, &y, &var, None) {
            self.stats.odom += 1;
        }
    }

    /// Forget steps before `t_ns` (they are no longer needed by anything pending).
    pub fn trim_before(&mut self, t_ns: i64) {
        while self.history.len() > 1 && self.history[1].x.t_ns <= t_ns {
            self.history.pop_front();
        }
    }

    /// Steps held (a measure of the window's memory).
    pub fn window_len(&self) -> usize {
        self.history.len()
    }

    /// The smoothed poses of the whole window, oldest first (RTS backward pass ending in
    /// the current filtered state).
    pub fn smoothed(&self) -> Vec<Pose> {
        let mut out = Vec::with_capacity(self.history.len() + 1);
        let mut xs = self.x;
        out.push(Pose { t_ns: xs.t_ns, p: xs.p, q: xs.q });
        for s in self.history.iter().rev() {
            let d = xs.minus(&s.x_pred);
            let corr = match s.p_pred.cholesky() {
                Some(c) => s.p * (s.phi.transpose() * c.solve(&d)),
                None => Vn::zeros(),
            };
            xs = s.x.plus(&corr);
            out.push(Pose { t_ns: xs.t_ns, p: xs.p, q: xs.q });
        }
        out.reverse();
        out
    }
}

/// Poses sampled in time; interpolated linearly in position and by normalised lerp in
/// attitude (exact to well under a micro-radian between 5 ms samples of a car).
#[derive(Debug, Clone, Default)]
pub struct PoseTrack {
    pub poses: Vec<Pose>,
}

impl PoseTrack {
    pub fn first_ns(&self) -> Option<i64> {
        self.poses.first().map(|p| p.t_ns)
    }

    pub fn last_ns(&self) -> Option<i64> {
        self.poses.last().map(|p| p.t_ns)
    }

    /// Index `i` with `poses[i].t ≤ t < poses[i+1].t`, starting the search at `hint`.
    pub fn locate(&self, t_ns: i64, hint: usize) -> Option<usize> {
        let n = self.poses.len();
        if n < 2 || t_ns < self.poses[0].t_ns || t_ns > self.poses[n - 1].t_ns {
            return None;
        }
        let mut i = hint.min(n - 2);
        if self.poses[i].t_ns > t_ns || self.poses[i + 1].t_ns < t_ns {
            i = self.poses.partition_point(|p| p.t_ns <= t_ns).saturating_sub(1).min(n - 2);
        }
        while i + 1 < n - 1 && self.poses[i + 1].t_ns <= t_ns {
            i += 1;
        }
        Some(i)
    }

    /// Pose at `t_ns` from segment `i`.
    pub fn at(&self, i: usize, t_ns: i64) -> (V3, Uq) {
        let (a, b) = (&self.poses[i], &self.poses[i + 1]);
        let span = (b.t_ns - a.t_ns).max(1) as f64;
        let u = (t_ns - a.t_ns) as f64 / span;
        let p = a.p + (b.p - a.p) * u;
        let (qa, mut qb) = (a.q.into_inner(), b.q.into_inner());
        if qa.dot(&qb) < 0.0 {
            qb = -qb;
        }
        let q = Uq::new_normalize(qa * (1.0 - u) + qb * u);
        (p, q)
    }

    pub fn pose_at(&self, t_ns: i64) -> Option<(V3, Uq)> {
        self.locate(t_ns, 0).map(|i| self.at(i, t_ns))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plus_minus_round_trip() {
        let x = NavState {
            t_ns: 0,
            p: V3::new(1.0, 2.0, 3.0),
            v: V3::new(10.0, 0.0, 0.0),
            q: Uq::from_euler_angles(0.1, -0.2, 1.0),
            ba: V3::zeros(),
            bg: V3::zeros(),
            scale: 0.0,
        };
        let mut d = Vn::zeros();
        for i in 0..N {
            d[i] = 0.01 * (i as f64 - 7.0);
        }
        let y = x.plus(&d);
        let back = y.minus(&x);
        assert!((back - d).norm() < 1e-12, "{back:?}");
    }

    /// A vehicle going round a circle at constant speed with perfect sensors stays on it.
    #[test]
    fn circle_with_perfect_sensors() {
        let (rad, speed) = (50.0, 10.0);
        let wz = speed / rad;
        let truth = |t: f64| {
            let a = wz * t;
            let p = V3::new(rad * a.sin(), rad * (1.0 - a.cos()), 0.0);
            let q = Uq::from_euler_angles(0.0, 0.0, a);
            (p, q, q * V3::new(speed, 0.0, 0.0))
        };
        let (p0, q0, v0) = truth(0.0);
        let x0 = NavState { t_ns: 0, p: p0, v: v0, q: q0, ba: V3::zeros(), bg: V3::zeros(), scale: 0.0 };
        let mut ins = Ins::new(x0, 0.01, 0.01, NoiseModel::default());
        let f = V3::new(0.0, speed * wz, GRAVITY); // centripetal + gravity, body frame
        let w = V3::new(0.0, 0.0, wz);
        for k in 1..=2000 {
            let t_ns = k * 5_000_000;
            ins.imu(t_ns, w, f, None, None);
            if k % 20 == 0 {
                let (p, _, _) = truth(t_ns as f64 * 1e-9);
                ins.gnss(t_ns, p, V3::zeros(), V3::repeat(1e-4));
            }
            if k % 4 == 0 {
                ins.odom(speed, None);
            }
        }
        let (p, q, _) = truth(10.0);
        let err = (ins.state().p - p).norm();
        let aerr = (q.inverse() * ins.state().q).angle();
        assert!(err < 0.01 && aerr < 1e-3, "position error {err} m, attitude error {aerr} rad");
        let sm = ins.smoothed();
        let worst = sm.iter().map(|s| (s.p - truth(s.t_ns as f64 * 1e-9).0).norm()).fold(0.0, f64::max);
        assert!(worst < 0.01, "smoothed position error up to {worst} m");
    }
}
