//! The ingest core: messages in (any order, any source), georeferenced tiles out. The node
//! and the offline tools both drive this one type, so live and replayed drives take the
//! same code path.
//!
//! Ordering. Filter inputs (IMU, GNSS, odometry) wait in a reorder buffer until every
//! live input stream has delivered past them (a watermark: each stream arrives in order,
//! a stream silent for `reorder_s` stops holding the others), then enter the filter in
//! stamp order; one that arrives after its time was processed is late: counted, logged
//! and dropped. So the result depends on the stamps only, not on how transports
//! interleaved the topics. Scans wait
//! in a pending set keyed by (stamp, scanner) until the smoothed trajectory covers them, so
//! a late scan is used as long as its tile has not been emitted. Duplicates (same topic,
//! same stamp) are dropped. Every buffer is bounded in time (`max_hold_s`), so memory stays
//! bounded on a drive of any length.
//!
//! Emission. Points of time `t` are georeferenced once the filter is `lag_s` past `t` and
//! the smoother has seen GNSS after `t`; during a GNSS outage points are held (so the
//! backward pass bridges the outage with the fixes after it) for at most `max_hold_s`,
//! after which they go out with the dead-reckoned trajectory. Tiles close every
//! `tile_distance_m` of travel or `tile_max_s`, whichever comes first.

use crate::geo::MapOrigin;
use crate::ins::{Ins, InsStats, NavState, NoiseModel, PoseTrack, Uq, GRAVITY, V3};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use tjy_msgs::{Header, Imu, LaserScan, NavSatFix, NavSatStatus, Odometry, PointCloud2, PointField, TFMessage};

/// Tuning of the ingest core (the node's params embed it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    /// WGS-84 origin of the map frame; none: the first GNSS fix.
    pub map_origin: Option<MapOrigin>,
    /// The vehicle frame the tf mounts hang from.
    pub base_frame: String,
    /// Output frame id.
    pub map_frame: String,
    /// Ranges below this are dropped (and below the scan's own `range_min`).
    pub range_min_m: f64,
    /// Ranges above this are dropped (0: the scan's own `range_max`).
    pub range_max_m: f64,
    /// Returns weaker than this are dropped.
    pub min_intensity: f32,
    /// Returns inside this base_link box (min, max corners) hit the vehicle: dropped.
    pub body_box: Option<[[f64; 3]; 2]>,
    /// A filter input stream (IMU, GNSS, odometry) this far behind the newest one (s,
    /// stamp time) no longer holds the others back.
    pub reorder_s: f64,
    /// Smoother lag: points go out once the filter is this far past them (s).
    pub lag_s: f64,
    /// Longest a point is held waiting for GNSS or for the trajectory (s).
    pub max_hold_s: f64,
    /// No fix for this long counts as an outage (s).
    pub gnss_outage_s: f64,
    /// Tile length along the track (m) and longest duration (s).
    pub tile_distance_m: f64,
    pub tile_max_s: f64,
    /// x, y, z as float32 (map coordinates, already relative to the map origin) instead
    /// of float64.
    pub xyz_f32: bool,
    /// Travel between two fixes that fixes the initial heading (m).
    pub init_motion_m: f64,
    pub noise: NoiseModel,
}

impl Default for IngestConfig {
    fn default() -> Self {
        Self {
            map_origin: None,
            base_frame: "base_link".into(),
            map_frame: "map".into(),
            range_min_m: 0.3,
            range_max_m: 0.0,
            min_intensity: 0.0,
            body_box: Some([[-2.4, -0.95, 0.35], [2.4, 0.95, 2.45]]),
            reorder_s: 1.0,
            lag_s: 4.0,
            max_hold_s: 30.0,
            gnss_outage_s: 1.0,
            tile_distance_m: 25.0,
            tile_max_s: 5.0,
            xyz_f32: false,
            init_motion_m: 2.0,
            noise: NoiseModel::default(),
        }
    }
}

impl IngestConfig {
    /// # Errors
    /// The first parameter out of its range, named.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |name: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(format!("{name} = {v} is out of range [{lo}, {hi}]"))
            }
        };
        pos("range_min_m", self.range_min_m, 0.0, 1000.0)?;
        pos("range_max_m", self.range_max_m, 0.0, 10_000.0)?;
        pos("reorder_s", self.reorder_s, 0.0, 10.0)?;
        pos("lag_s", self.lag_s, 0.0, 60.0)?;
        pos("max_hold_s", self.max_hold_s, self.lag_s.max(self.reorder_s), 600.0)?;
        pos("gnss_outage_s", self.gnss_outage_s, 0.05, 60.0)?;
        pos("tile_distance_m", self.tile_distance_m, 0.5, 10_000.0)?;
        pos("tile_max_s", self.tile_max_s, 0.05, 600.0)?;
        pos("init_motion_m", self.init_motion_m, 0.1, 100.0)?;
        if let Some([lo, hi]) = self.body_box {
            #[allow(clippy::neg_cmp_op_on_partial_ord)] // NaN corners are rejected too
            if (0..3).any(|i| !(lo[i] <= hi[i])) {
                return Err(format!("body_box: min {lo:?} is not below max {hi:?}"));
            }
        }
        Ok(())
    }
}

/// What is wrong with an input, for counting and logging.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Drop {
    /// Arrived after its time was processed.
    Late,
    Duplicate,
    /// A field is NaN/inf, a covariance negative, a scan's angles inconsistent…
    Invalid,
    /// A GNSS fix with status NO_FIX.
    NoFix,
    /// A scan before the trajectory started, or after it ended.
    OutsideTrajectory,
    /// A scan whose frame has no transform to the base frame.
    NoMount,
    /// Held longer than `max_hold_s` without a trajectory (e.g. no GNSS yet).
    Expired,
}

/// Counts of what went in, what went out and what was dropped (and why).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct IngestStats {
    pub scans: u64,
    pub rays: u64,
    pub points: u64,
    pub tiles: u64,
    pub filtered_range: u64,
    pub filtered_intensity: u64,
    pub filtered_body: u64,
    pub dropped: BTreeMap<String, u64>,
    pub ins: InsStats,
    /// Largest number of filter steps the smoother window held.
    pub max_window_steps: usize,
    /// Largest number of scans held pending.
    pub max_pending_scans: usize,
}

/// One georeferenced return.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeoPoint {
    pub xyz: [f64; 3],
    pub intensity: f32,
    pub t_ns: i64,
    /// Stamp of the scan the ray belongs to.
    pub scan_ns: i64,
    pub scanner: u8,
    pub ray: u16,
}

/// A tile of world-frame points.
#[derive(Debug, Clone)]
pub struct Tile {
    pub start_ns: i64,
    pub end_ns: i64,
    pub points: Vec<GeoPoint>,
}

impl Tile {
    /// The tile as a PointCloud2: x, y, z (float64 or float32), intensity (float32), t
    /// (float32 seconds after the header stamp), ring (uint16, the ray's index in its
    /// profile), scanner (uint8, index in the node's scan topic list).
    pub fn to_cloud(&self, frame: &str, xyz_f32: bool) -> PointCloud2 {
        let xt = if xyz_f32 { PointField::FLOAT32 } else { PointField::FLOAT64 };
        let layout = tjy_msgs::CloudLayout::new()
            .with("x", xt, 1)
            .with("y", xt, 1)
            .with("z", xt, 1)
            .with("intensity", PointField::FLOAT32, 1)
            .with("t", PointField::FLOAT32, 1)
            .with("ring", PointField::UINT16, 1)
            .with("scanner", PointField::UINT8, 1)
            .padded_to(if xyz_f32 { 4 } else { 8 });
        let mut c = layout.zeroed_cloud(Header::new(self.start_ns, frame), self.points.len());
        let step = layout.point_step as usize;
        for (p, out) in self.points.iter().zip(c.data.chunks_exact_mut(step)) {
            let mut o = 0;
            for v in p.xyz {
                if xyz_f32 {
                    out[o..o + 4].copy_from_slice(&(v as f32).to_le_bytes());
                    o += 4;
                } else {
                    out[o..o + 8].copy_from_slice(&v.to_le_bytes());
                    o += 8;
                }
            }
            out[o..o + 4].copy_from_slice(&p.intensity.to_le_bytes());
            let t = ((p.t_ns - self.start_ns) as f64 * 1e-9) as f32;
            out[o + 4..o + 8].copy_from_slice(&t.to_le_bytes());
            out[o + 8..o + 10].copy_from_slice(&p.ray.to_le_bytes());
            out[o + 10] = p.scanner;
        }
        c
    }
}

/// A scan kept until the trajectory covers it: the valid rays in the scanner frame.
#[derive(Debug, Clone)]
pub struct PendingScan {
    pub stamp_ns: i64,
    pub scanner: u8,
    pub frame: String,
    /// (ray index, time offset ns, unit direction (cos a, sin a), range, intensity)
    rays: Vec<(u16, i64, [f64; 2], f64, f32)>,
    pub end_ns: i64,
}

#[derive(Debug, Clone)]
enum FilterMsg {
    Imu { w: V3, f: V3, wv: Option<f64>, fv: Option<f64> },
    Fix { lat: f64, lon: f64, alt: f64, var: V3, frame: String },
    Odom { speed: f64, var: Option<f64> },
}

impl FilterMsg {
    fn kind(&self) -> u8 {
        match self {
            FilterMsg::Imu { .. } => 0,
            FilterMsg::Fix { .. } => 1,
            FilterMsg::Odom { .. } => 2,
        }
    }
}

fn v3(v: &tjy_msgs::Vector3) -> V3 {
    V3::new(v.x, v.y, v.z)
}

fn finite3(v: &V3) -> bool {
    v.iter().all(|x| x.is_finite())
}

thread_local! {
    /// Unit ray directions per scan geometry: a scanner's profiles all share one.
    static DIRECTIONS: std::cell::RefCell<HashMap<(u32, u32, usize), std::rc::Rc<Vec<[f64; 2]>>>> =
        std::cell::RefCell::new(HashMap::new());
}

fn ray_directions(angle_min: f32, increment: f32, n: usize) -> std::rc::Rc<Vec<[f64; 2]>> {
    DIRECTIONS.with(|c| {
        let mut c = c.borrow_mut();
        if c.len() > 64 {
            c.clear(); // geometries that change every scan: do not grow without bound
        }
        c.entry((angle_min.to_bits(), increment.to_bits(), n))
            .or_insert_with(|| {
                std::rc::Rc::new(
                    (0..n)
                        .map(|i| {
                            let a = f64::from(angle_min) + i as f64 * f64::from(increment);
                            [a.cos(), a.sin()]
                        })
                        .collect(),
                )
            })
            .clone()
    })
}

impl PendingScan {
    /// The valid rays of `m` (finite, inside the range limits, strong enough); what was
    /// filtered out is counted in `stats`.
    pub fn new(scanner: u8, m: &LaserScan, cfg: &IngestConfig, stats: &mut IngestStats) -> Self {
        let stamp = m.header.stamp.as_nanos();
        let rmin = cfg.range_min_m.max(f64::from(m.range_min));
        let rmax = if cfg.range_max_m > 0.0 { cfg.range_max_m } else { f64::INFINITY }.min(if m.range_max > 0.0 {
            f64::from(m.range_max)
        } else {
            f64::INFINITY
        });
        let dt = f64::from(m.time_increment) * 1e9;
        let mut rays = Vec::with_capacity(m.ranges.len());
        let n = m.ranges.len().min(usize::from(u16::MAX));
        let dirs = ray_directions(m.angle_min, m.angle_increment, n);
        for i in 0..n {
            let r = f64::from(m.ranges[i]);
            if !r.is_finite() {
                continue; // no return
            }
            stats.rays += 1;
            if r < rmin || r > rmax {
                stats.filtered_range += 1;
                continue;
            }
            let inten = m.intensities.get(i).copied().unwrap_or(0.0);
            if inten < cfg.min_intensity {
                stats.filtered_intensity += 1;
                continue;
            }
            rays.push((i as u16, (i as f64 * dt).round() as i64, dirs[i], r, inten));
        }
        let end_ns = stamp + (n.saturating_sub(1) as f64 * dt).round() as i64;
        Self { stamp_ns: stamp, scanner, frame: m.header.frame_id.clone(), rays, end_ns }
    }

    pub fn len(&self) -> usize {
        self.rays.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rays.is_empty()
    }
}

/// Messages in, tiles out.
#[derive(Debug)]
pub struct Ingest {
    pub cfg: IngestConfig,
    origin: Option<MapOrigin>,
    /// frame → (parent, translation, rotation)
    tf: HashMap<String, (String, V3, Uq)>,
    queue: BTreeMap<(i64, u8, u64), FilterMsg>,
    queued_keys: BTreeSet<(u8, i64)>,
    seq: u64,
    newest_ns: i64,
    processed_ns: [i64; 3],
    /// Newest stamp received per filter stream (IMU, GNSS, odometry).
    last_in_ns: [i64; 3],
    first_in_ns: i64,
    /// Before the filter starts: messages from the first fix on, in order.
    pre: Vec<(i64, FilterMsg)>,
    ins: Option<Ins>,
    last_fix_ns: i64,
    pending: BTreeMap<(i64, u8), PendingScan>,
    tile_start_ns: Option<i64>,
    tile_ends: std::collections::VecDeque<i64>,
    tile_dist: f64,
    last_pos: Option<V3>,
    out: Vec<Tile>,
    emitted_until_ns: i64,
    pub stats: IngestStats,
    imu_period_ns: Option<i64>,
    last_imu_ns: i64,
}

impl Ingest {
    /// # Errors
    /// An out-of-range parameter.
    pub fn new(cfg: IngestConfig) -> Result<Self, String> {
        cfg.validate()?;
        Ok(Self {
            origin: cfg.map_origin,
            cfg,
            tf: HashMap::new(),
            queue: BTreeMap::new(),
            queued_keys: BTreeSet::new(),
            seq: 0,
            newest_ns: i64::MIN,
            processed_ns: [i64::MIN; 3],
            last_in_ns: [i64::MIN; 3],
            first_in_ns: i64::MAX,
            pre: Vec::new(),
            ins: None,
            last_fix_ns: i64::MIN,
            pending: BTreeMap::new(),
            tile_start_ns: None,
            tile_ends: Default::default(),
            tile_dist: 0.0,
            last_pos: None,
            out: Vec::new(),
            emitted_until_ns: i64::MIN,
            stats: IngestStats::default(),
            imu_period_ns: None,
            last_imu_ns: i64::MIN,
        })
    }

    /// The map origin in use (set from the first fix when not configured).
    pub fn origin(&self) -> Option<MapOrigin> {
        self.origin
    }

    fn drop(&mut self, why: Drop, what: &str) {
        let key = serde_json::to_value(why).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default();
        let n = self.stats.dropped.entry(key.clone()).or_insert(0);
        *n += 1;
        // Log the first few of each kind, then every 1000th, so a storm does not flood.
        if *n <= 5 || *n % 1000 == 0 {
            tracing::warn!(reason = %key, count = *n, "lidar_ingest dropped {what}");
        }
    }

    /// Static transforms (`/tf_static`).
    pub fn push_tf(&mut self, m: &TFMessage) {
        for t in &m.transforms {
            let (tr, r) = (&t.transform.translation, &t.transform.rotation);
            let p = V3::new(tr.x, tr.y, tr.z);
            let q = nalgebra::Quaternion::new(r.w, r.x, r.y, r.z);
            if !finite3(&p) || !q.coords.iter().all(|x| x.is_finite()) || q.norm() < 1e-9 {
                self.drop(Drop::Invalid, &format!("transform {} → {}", t.header.frame_id, t.child_frame_id));
                continue;
            }
            self.tf.insert(t.child_frame_id.clone(), (t.header.frame_id.clone(), p, Uq::new_normalize(q)));
        }
    }

    /// `frame` in the base frame, through the tf tree.
    pub fn mount(&self, frame: &str) -> Option<(V3, Uq)> {
        let (mut p, mut q) = (V3::zeros(), Uq::identity());
        let mut f = frame.to_string();
        for _ in 0..16 {
            if f == self.cfg.base_frame {
                return Some((p, q));
            }
            let (parent, tp, tq) = self.tf.get(&f)?;
            p = tp + tq * p;
            q = tq * q;
            f = parent.clone();
        }
        None
    }

    fn see(&mut self, stamp: i64) {
        self.newest_ns = self.newest_ns.max(stamp);
    }

    fn enqueue(&mut self, stamp: i64, m: FilterMsg, what: &str) {
        let k = m.kind();
        // The stream is alive even when this message is late or a duplicate.
        self.last_in_ns[k as usize] = self.last_in_ns[k as usize].max(stamp);
        self.first_in_ns = self.first_in_ns.min(stamp);
        let processed = self.processed_ns.iter().copied().max().unwrap_or(i64::MIN);
        if stamp <= self.processed_ns[k as usize] || stamp < processed {
            let why = if stamp == self.processed_ns[k as usize] { Drop::Duplicate } else { Drop::Late };
            self.drop(why, what);
            return;
        }
        if !self.queued_keys.insert((k, stamp)) {
            self.drop(Drop::Duplicate, what);
            return;
        }
        self.seq += 1;
        self.queue.insert((stamp, k, self.seq), m);
        self.see(stamp);
    }

    pub fn push_imu(&mut self, m: &Imu) {
        let stamp = m.header.stamp.as_nanos();
        let (w, f) = (v3(&m.angular_velocity), v3(&m.linear_acceleration));
        if !finite3(&w) || !finite3(&f) {
            return self.drop(Drop::Invalid, "an IMU sample with a non-finite value");
        }
        // Into the base frame by the IMU's mount rotation (its lever arm is not used: see
        // the ins module).
        let rot = self.mount(&m.header.frame_id).map_or(Uq::identity(), |(_, q)| q);
        let var = |c: &[f64; 9]| if c[0] > 0.0 { Some((c[0] + c[4] + c[8]) / 3.0) } else { None };
        let msg = FilterMsg::Imu {
            w: rot * w,
            f: rot * f,
            wv: var(&m.angular_velocity_covariance),
            fv: var(&m.linear_acceleration_covariance),
        };
        self.enqueue(stamp, msg, "an IMU sample");
    }

    pub fn push_fix(&mut self, m: &NavSatFix) {
        let stamp = m.header.stamp.as_nanos();
        if m.status.status == NavSatStatus::STATUS_NO_FIX {
            return self.drop(Drop::NoFix, "a GNSS fix with status NO_FIX");
        }
        if !(m.latitude.is_finite() && m.longitude.is_finite() && m.altitude.is_finite())
            || m.latitude.abs() > 90.0
            || m.longitude.abs() > 180.0
        {
            return self.drop(Drop::Invalid, "a GNSS fix with an impossible position");
        }
        let c = &m.position_covariance;
        let sig = self.cfg.noise.gnss_sigma.powi(2);
        let var = if m.position_covariance_type != NavSatFix::COVARIANCE_TYPE_UNKNOWN && c[0] > 0.0 && c[4] > 0.0 {
            V3::new(c[0], c[4], c[8].max(c[0]))
        } else {
            V3::repeat(sig)
        };
        let msg = FilterMsg::Fix {
            lat: m.latitude,
            lon: m.longitude,
            alt: m.altitude,
            var,
            frame: m.header.frame_id.clone(),
        };
        self.enqueue(stamp, msg, "a GNSS fix");
    }

    pub fn push_odom(&mut self, m: &Odometry) {
        let stamp = m.header.stamp.as_nanos();
        let speed = m.twist.twist.linear.x;
        if !speed.is_finite() {
            return self.drop(Drop::Invalid, "an odometry message with a non-finite speed");
        }
        let c = m.twist.covariance[0];
        let var = if c > 0.0 { Some(c) } else { None };
        self.enqueue(stamp, FilterMsg::Odom { speed, var }, "an odometry message");
    }

    /// A LaserScan of scanner `scanner` (index in the node's scan topic list).
    pub fn push_scan(&mut self, scanner: u8, m: &LaserScan) {
        let stamp = m.header.stamp.as_nanos();
        let what = "a LaserScan";
        if !(m.angle_increment.is_finite()
            && m.angle_min.is_finite()
            && m.time_increment.is_finite()
            && m.time_increment >= 0.0
            && m.time_increment < 1.0)
        {
            return self.drop(Drop::Invalid, "a LaserScan with a bad angle or time increment");
        }
        if stamp < self.emitted_until_ns {
            return self.drop(Drop::Late, what);
        }
        if self.pending.contains_key(&(stamp, scanner)) {
            return self.drop(Drop::Duplicate, what);
        }
        let scan = PendingScan::new(scanner, m, &self.cfg, &mut self.stats);
        self.stats.scans += 1;
        self.pending.insert((stamp, scanner), scan);
        self.stats.max_pending_scans = self.stats.max_pending_scans.max(self.pending.len());
        self.see(stamp);
    }

    /// Process what is due and return the tiles that are complete.
    /// Filter inputs are processed up to the oldest of the streams' newest stamps (each
    /// stream arrives in order, so nothing older can still come from it); a stream silent
    /// for `reorder_s` (a GNSS outage, an unplugged odometer) stops holding the others.
    fn watermark(&self) -> i64 {
        let newest = self.last_in_ns.iter().copied().max().unwrap_or(i64::MIN);
        if newest == i64::MIN {
            return i64::MIN;
        }
        let stale = (self.cfg.reorder_s * 1e9) as i64;
        // A stream not heard from yet holds the others for `reorder_s` from the first
        // input (it may just be slower to start), then is ignored until it speaks.
        if self.last_in_ns.contains(&i64::MIN) && newest - self.first_in_ns < stale {
            return i64::MIN;
        }
        self.last_in_ns.iter().copied().filter(|t| *t != i64::MIN && *t >= newest - stale).min().unwrap_or(newest)
    }

    pub fn poll(&mut self) -> Vec<Tile> {
        let horizon = self.watermark();
        self.process_until(horizon);
        self.emit(false)
    }

    /// End of input: process everything and return the remaining tiles.
    pub fn flush(&mut self) -> Vec<Tile> {
        self.process_until(i64::MAX);
        self.emit(true)
    }

    fn process_until(&mut self, horizon: i64) {
        while let Some(entry) = self.queue.first_entry() {
            let (stamp, k, _) = *entry.key();
            if stamp > horizon {
                break;
            }
            let m = entry.remove();
            self.queued_keys.remove(&(k, stamp));
            self.processed_ns[k as usize] = stamp;
            self.apply(stamp, m);
            if k == 0 {
                self.emit_due();
            }
        }
    }

    fn fix_to_map(&mut self, lat: f64, lon: f64, alt: f64) -> V3 {
        let o = *self.origin.get_or_insert(MapOrigin { latitude_deg: lat, longitude_deg: lon, altitude_m: alt });
        V3::from(o.to_map(lat, lon, alt))
    }

    fn apply(&mut self, stamp: i64, m: FilterMsg) {
        if let FilterMsg::Imu { .. } = m {
            if let Some(p) = self.imu_period_ns {
                if self.last_imu_ns > i64::MIN && stamp - self.last_imu_ns > 5 * p {
                    self.stats.ins.imu_gaps += 1;
                    tracing::warn!(gap_ms = (stamp - self.last_imu_ns) as f64 / 1e6, "lidar_ingest: IMU gap");
                }
            } else if self.last_imu_ns > i64::MIN {
                self.imu_period_ns = Some((stamp - self.last_imu_ns).max(1));
            }
            self.last_imu_ns = stamp;
        }
        if self.ins.is_none() {
            self.pre.push((stamp, m));
            self.try_init();
            return;
        }
        self.filter(stamp, m);
    }

    fn filter(&mut self, stamp: i64, m: FilterMsg) {
        match m {
            FilterMsg::Imu { w, f, wv, fv } => {
                if let Some(ins) = self.ins.as_mut() {
                    ins.imu(stamp, w, f, wv, fv);
                    let (t, p) = (ins.time_ns(), ins.state().p);
                    self.advance_tiles(t, p);
                }
            }
            FilterMsg::Fix { lat, lon, alt, var, frame } => {
                let z = self.fix_to_map(lat, lon, alt);
                let lever = self.mount(&frame).map_or(V3::zeros(), |(p, _)| p);
                if let Some(ins) = self.ins.as_mut() {
                    if stamp >= ins.time_ns() && ins.gnss(stamp, z, lever, var) {
                        self.last_fix_ns = stamp;
                    }
                }
            }
            FilterMsg::Odom { speed, var } => {
                if let Some(ins) = self.ins.as_mut() {
                    ins.odom(speed, var);
                }
            }
        }
    }

    /// Start the filter at the first fix once the vehicle has moved `init_motion_m`:
    /// heading from the fixes' displacement, roll and pitch from the mean specific force
    /// corrected by the wheel-speed acceleration and the centripetal term.
    fn try_init(&mut self) {
        let fixes: Vec<(i64, f64, f64, f64, String)> = self
            .pre
            .iter()
            .filter_map(|(t, m)| match m {
                FilterMsg::Fix { lat, lon, alt, frame, .. } => Some((*t, *lat, *lon, *alt, frame.clone())),
                _ => None,
            })
            .collect();
        // Drop everything before the first fix; bound the wait.
        if let Some(first) = fixes.first() {
            let t0 = first.0;
            self.pre.retain(|(t, _)| *t >= t0);
            if let Some(last) = fixes.last() {
                if (last.0 - t0) as f64 * 1e-9 > self.cfg.max_hold_s {
                    // Standing still too long: restart the wait at the newest fix.
                    let tl = last.0;
                    self.pre.retain(|(t, _)| *t >= tl);
                    return;
                }
            }
        } else {
            let keep_after = self.newest_ns - (1e9 as i64);
            self.pre.retain(|(t, _)| *t >= keep_after);
            return;
        }
        let f0 = &fixes[0];
        let z0 = self.fix_to_map(f0.1, f0.2, f0.3);
        let mut moved = None;
        for f in &fixes[1..] {
            let z = self.fix_to_map(f.1, f.2, f.3);
            if (z - z0).xy().norm() >= self.cfg.init_motion_m {
                moved = Some((f.0, z));
                break;
            }
        }
        let Some((t1, z1)) = moved else { return };
        let t0 = f0.0;
        let dt = (t1 - t0) as f64 * 1e-9;
        let d = z1 - z0;
        let yaw = d.y.atan2(d.x);
        // Wheel speeds over [t0, t1]: the speed at t0 and the forward acceleration.
        let odo: Vec<(i64, f64)> = self
            .pre
            .iter()
            .filter_map(|(t, m)| match m {
                FilterMsg::Odom { speed, .. } if *t <= t1 => Some((*t, *speed)),
                _ => None,
            })
            .collect();
        // The speed at each end of the window from the wheel speeds nearest it, and the
        // mean acceleration between them: the IMU's mean specific force over the window is
        // exactly that velocity change over the time, whatever the speed did in between (a
        // line fitted through the speeds is not, when the vehicle pulls away in a jolt).
        let (speed0, accel, mean_speed) = match (odo.first(), odo.last()) {
            (Some(a), Some(b)) if b.0 > a.0 => {
                let mean = odo.iter().map(|o| o.1).sum::<f64>() / odo.len() as f64;
                (a.1, (b.1 - a.1) / ((b.0 - a.0) as f64 * 1e-9), mean)
            }
            (Some(a), _) => (a.1, 0.0, a.1),
            _ => (d.xy().norm() / dt, 0.0, d.xy().norm() / dt),
        };
        // Means over the same window as the wheel-speed acceleration, [t0, t1]: IMU samples
        // are interval means, so their mean is the mean specific force over the window,
        // and one bad sample is diluted by the hundreds around it.
        let imu: Vec<(V3, V3)> = self
            .pre
            .iter()
            .filter_map(|(t, m)| match m {
                FilterMsg::Imu { w, f, .. } if *t > t0 && *t <= t1 => Some((*w, *f)),
                _ => None,
            })
            .collect();
        if imu.is_empty() {
            return;
        }
        let fm = imu.iter().map(|s| s.1).sum::<V3>() / imu.len() as f64;
        let wm = imu.iter().map(|s| s.0).sum::<V3>() / imu.len() as f64;
        let fx = fm.x - accel;
        let fy = fm.y - mean_speed * wm.z;
        let pitch = (-fx / GRAVITY).clamp(-1.0, 1.0).asin();
        let roll = fy.atan2(fm.z);
        let q = Uq::from_euler_angles(roll, pitch, yaw);
        let lever = self.mount(&f0.4).map_or(V3::zeros(), |(p, _)| p);
        let x = NavState {
            t_ns: t0,
            p: z0 - q * lever,
            v: q * V3::new(speed0, 0.0, 0.0),
            q,
            ba: V3::zeros(),
            bg: V3::zeros(),
            scale: 0.0,
        };
        let gnss_sigma = self.cfg.noise.gnss_sigma.max(0.01);
        let mut ins = Ins::new(x, 3.0 * gnss_sigma, 0.3, self.cfg.noise);
        // The IMU sample at t0 (or the first after it) starts the propagation.
        let mut pre = std::mem::take(&mut self.pre).into_iter();
        for (t, m) in pre.by_ref() {
            if let FilterMsg::Imu { w, f, wv, fv } = m {
                ins.imu(t.max(t0), w, f, wv, fv);
                break;
            }
        }
        self.ins = Some(ins);
        self.tile_start_ns = Some(t0);
        for (t, m) in pre {
            self.filter(t, m);
        }
        self.last_fix_ns = t0;
        tracing::info!(
            yaw_deg = yaw.to_degrees(),
            roll_deg = roll.to_degrees(),
            pitch_deg = pitch.to_degrees(),
            "lidar_ingest: trajectory started"
        );
    }

    /// Time up to which points may be georeferenced now.
    fn emit_horizon(&self, flush: bool) -> Option<i64> {
        let ins = self.ins.as_ref()?;
        let tf = ins.time_ns();
        if flush {
            return Some(tf);
        }
        let lag = (self.cfg.lag_s * 1e9) as i64;
        let hold = (self.cfg.max_hold_s * 1e9) as i64;
        let gnss_ok = (tf - self.last_fix_ns) as f64 * 1e-9 <= self.cfg.gnss_outage_s;
        let h = if gnss_ok { tf - lag } else { self.last_fix_ns.min(tf) - lag };
        Some(h.max(tf - hold))
    }

    /// Fix tile ends as the filtered track advances (every `tile_distance_m` of travel
    /// or `tile_max_s`): they depend on the data only, never on when messages arrived.
    fn advance_tiles(&mut self, t: i64, p: V3) {
        let start = *self.tile_start_ns.get_or_insert(t);
        if let Some(last) = self.last_pos {
            self.tile_dist += (p - last).norm();
        }
        self.last_pos = Some(p);
        let open = self.tile_ends.back().copied().unwrap_or(start);
        if self.tile_dist >= self.cfg.tile_distance_m || (t - open) as f64 * 1e-9 >= self.cfg.tile_max_s {
            self.tile_ends.push_back(t);
            self.tile_dist = 0.0;
        }
    }

    /// Emit every tile whose end the horizon has passed, with the smoothed track as it
    /// is at this message (so the output does not depend on how inputs were batched).
    fn emit_due(&mut self) {
        let Some(h) = self.emit_horizon(false) else { return };
        if !self.tile_ends.front().is_some_and(|e| *e <= h) {
            return;
        }
        let track = self.smoothed_track();
        while let Some(&end) = self.tile_ends.front() {
            if end > h {
                break;
            }
            self.tile_ends.pop_front();
            self.emit_tile(&track, end, true);
        }
        self.trim();
    }

    fn smoothed_track(&mut self) -> PoseTrack {
        let Some(ins) = self.ins.as_ref() else { return PoseTrack::default() };
        self.stats.max_window_steps = self.stats.max_window_steps.max(ins.window_len());
        PoseTrack { poses: ins.smoothed() }
    }

    /// Georeference the pending scans stamped before `end` into one tile. With
    /// `complete == false` (the end of input) scans that run past the track are dropped.
    fn emit_tile(&mut self, track: &PoseTrack, end: i64, complete: bool) {
        let Some(tile_start) = self.tile_start_ns else { return };
        let keys: Vec<(i64, u8)> = self.pending.range(..(end, 0)).map(|(k, _)| *k).collect();
        let last = track.last_ns().unwrap_or(i64::MIN);
        let mut scans = Vec::with_capacity(keys.len());
        for k in keys {
            if let Some(s) = self.pending.remove(&k) {
                if !complete && s.end_ns > last {
                    self.drop(Drop::OutsideTrajectory, "a LaserScan");
                    continue;
                }
                scans.push(s);
            }
        }
        let mut mounts = HashMap::new();
        for s in &scans {
            if !mounts.contains_key(&s.frame) {
                mounts.insert(s.frame.clone(), self.mount(&s.frame));
            }
        }
        let no_mount = scans.iter().filter(|s| mounts.get(&s.frame).is_none_or(|m| m.is_none())).count();
        for _ in 0..no_mount {
            self.drop(Drop::NoMount, "a LaserScan");
        }
        let (points, body) = georeference(&scans, &mounts, track, self.cfg.body_box);
        self.stats.filtered_body += body;
        self.stats.points += points.len() as u64;
        let end_ns = if complete { end } else { scans.last().map_or(tile_start, |s| s.end_ns).max(tile_start) };
        self.emitted_until_ns = self.emitted_until_ns.max(end_ns);
        self.tile_start_ns = Some(end_ns);
        if !points.is_empty() {
            self.stats.tiles += 1;
            self.out.push(Tile { start_ns: tile_start, end_ns, points });
        }
    }

    /// Drop scans that can never be georeferenced: before the trajectory's window, or
    /// held too long without a trajectory.
    fn expire(&mut self, flush: bool) {
        let expire = self.newest_ns - (self.cfg.max_hold_s * 1e9) as i64;
        let start = self.ins.as_ref().map(|_| self.tile_start_ns.unwrap_or(i64::MIN));
        let mut gone = Vec::new();
        for (k, s) in &self.pending {
            let before_start = start.is_some_and(|w| s.stamp_ns < w);
            if before_start || (self.ins.is_none() && (s.stamp_ns < expire || flush)) {
                gone.push((*k, before_start));
            }
        }
        for (k, before) in gone {
            self.pending.remove(&k);
            self.drop(if before { Drop::OutsideTrajectory } else { Drop::Expired }, "a LaserScan");
        }
    }

    fn emit(&mut self, flush: bool) -> Vec<Tile> {
        self.expire(flush);
        if flush && self.ins.is_some() {
            let track = self.smoothed_track();
            while let Some(end) = self.tile_ends.pop_front() {
                self.emit_tile(&track, end, true);
            }
            self.emit_tile(&track, i64::MAX, false);
            self.trim();
        }
        std::mem::take(&mut self.out)
    }

    fn trim(&mut self) {
        let keep = self.pending.first_key_value().map(|(k, _)| k.0).unwrap_or(self.emitted_until_ns);
        let keep = keep.min(self.tile_start_ns.unwrap_or(keep)).min(self.emitted_until_ns.max(keep));
        if let Some(ins) = self.ins.as_mut() {
            ins.trim_before(keep - 50_000_000);
        }
    }

    pub fn stats(&self) -> IngestStats {
        let mut s = self.stats.clone();
        if let Some(i) = &self.ins {
            s.ins = i.stats;
        }
        s
    }

    /// The current filtered state (none before the trajectory starts).
    pub fn state(&self) -> Option<NavState> {
        self.ins.as_ref().map(|i| *i.state())
    }
}

/// Georeference every ray of `scans` with the pose of base_link at the ray's own time
/// (motion compensation) and the scanner's mount; returns the points and how many fell in
/// the body box. Scans without a mount or outside the track are skipped.
pub fn georeference(
    scans: &[PendingScan],
    mounts: &HashMap<String, Option<(V3, Uq)>>,
    track: &PoseTrack,
    body: Option<[[f64; 3]; 2]>,
) -> (Vec<GeoPoint>, u64) {
    let per: Vec<(Vec<GeoPoint>, u64)> = scans
        .par_iter()
        .map(|s| {
            let mut out = Vec::with_capacity(s.rays.len());
            let mut masked = 0;
            let Some(Some((mp, mq))) = mounts.get(&s.frame) else {
                return (out, 0);
            };
            let mr = mq.to_rotation_matrix().into_inner();
            let mut hint = 0;
            for &(ray, dt, [c, sn], r, inten) in &s.rays {
                let b = mp + mr * V3::new(r * c, r * sn, 0.0);
                if let Some([lo, hi]) = body {
                    if (0..3).all(|i| b[i] >= lo[i] && b[i] <= hi[i]) {
                        masked += 1;
                        continue;
                    }
                }
                let t = s.stamp_ns + dt;
                let Some(i) = track.locate(t, hint) else { continue };
                hint = i;
                let (p, q) = track.at(i, t);
                let w = p + q * b;
                out.push(GeoPoint {
                    xyz: [w.x, w.y, w.z],
                    intensity: inten,
                    t_ns: t,
                    scan_ns: s.stamp_ns,
                    scanner: s.scanner,
                    ray,
                });
            }
            (out, masked)
        })
        .collect();
    let masked = per.iter().map(|p| p.1).sum();
    let mut points = Vec::with_capacity(per.iter().map(|p| p.0.len()).sum());
    for (p, _) in per {
        points.extend(p);
    }
    (points, masked)
}
