//! `tjy world generate`: scene → drive bag (+ truth), flight bag (+ truth), UAV cloud
//! (+ truth), all from one seed and one config.

use crate::common::{io_err, write_json, GeoOrigin, PlyType, PlyWriter, SimError};
use crate::drive::{DriveConfig, DriveMsg, DriveSim, RayTruth};
use crate::geom::{Ray, V3};
use crate::scene::{class, Scene, SceneConfig};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;
use tjy_graph::bag::write::{BagCompression, BagOptions, BagWriter};
use tjy_msgs::{Imu, LaserScan, NavSatFix, Odometry, RosMessage, TFMessage};

/// Everything `tjy world generate` needs.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct WorldConfig {
    pub seed: u64,
    pub scene: SceneConfig,
    pub drive: DriveConfig,
    pub geo: GeoOrigin,
    pub flight: crate::uav::FlightConfig,
    pub uav_cloud: crate::uav_cloud::UavCloudConfig,
    /// Spacing of the top-down labelled reference cloud (m).
    pub reference_spacing_m: f64,
}

impl WorldConfig {
    pub fn preset(name: &str, seed: u64) -> Result<Self, String> {
        match name {
            "small" => Ok(Self {
                seed,
                scene: SceneConfig::small(),
                drive: DriveConfig { max_duration_s: 15.0, ..DriveConfig::small() },
                geo: GeoOrigin::default(),
                flight: crate::uav::FlightConfig::small(),
                uav_cloud: crate::uav_cloud::UavCloudConfig::small(),
                reference_spacing_m: 0.5,
            }),
            "default" => Ok(Self {
                seed,
                scene: SceneConfig::default_preset(),
                drive: DriveConfig::default_preset(),
                geo: GeoOrigin::default(),
                flight: crate::uav::FlightConfig::default_preset(),
                uav_cloud: crate::uav_cloud::UavCloudConfig::default_preset(),
                reference_spacing_m: 0.25,
            }),
            other => Err(format!("unknown preset '{other}' (small, default)")),
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        self.scene.validate().map_err(|e| format!("scene.{e}"))?;
        self.drive.validate().map_err(|e| format!("drive.{e}"))?;
        self.flight.validate().map_err(|e| format!("flight.{e}"))?;
        self.uav_cloud.validate().map_err(|e| format!("uav_cloud.{e}"))?;
        let s = self.reference_spacing_m;
        if !(s.is_finite() && (0.05..=5.0).contains(&s)) {
            return Err(format!("reference_spacing_m = {s} is out of range [0.05, 5]"));
        }
        if !(-80.0..=80.0).contains(&self.geo.latitude_deg) || !(-180.0..=180.0).contains(&self.geo.longitude_deg) {
            return Err("geo: latitude must be within ±80°, longitude within ±180°".into());
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct DriveSummary {
    pub duration_s: f64,
    pub length_m: f64,
    pub scans: u64,
    pub rays: u64,
    pub points: u64,
    pub seconds: f64,
    pub rays_per_s: f64,
}

fn bag_err(path: &Path) -> impl Fn(tjy_graph::bag::write::BagWriteError) -> SimError + '_ {
    move |e| SimError::Bag { path: path.display().to_string(), why: e.to_string() }
}

fn write<T: RosMessage>(w: &mut BagWriter, dir: &Path, topic: &str, stamp: i64, m: &T) -> Result<(), SimError> {
    w.write(topic, &T::DESCRIPTOR, stamp as u64, &m.to_cdr()).map_err(bag_err(dir))
}

/// Simulate the drive into the bag folder `bag_dir`, and its truth into `truth_dir`.
pub fn simulate_drive(
    scene: &Scene,
    cfg: &DriveConfig,
    geo: &GeoOrigin,
    bag_dir: &Path,
    truth_dir: &Path,
    progress: &mut dyn FnMut(f64),
) -> Result<DriveSummary, SimError> {
    let started = Instant::now();
    let mut sim = DriveSim::new(scene, cfg.clone(), *geo).map_err(SimError::Config)?;
    let opts = BagOptions { compression: BagCompression::Zstd, ..Default::default() };
    let mut w = BagWriter::create(bag_dir, opts).map_err(bag_err(bag_dir))?;
    let t0 = cfg.start_time_ns;
    write::<TFMessage>(&mut w, bag_dir, "/tf_static", t0, &sim.tf_static())?;
    let mut rays_ply = PlyWriter::new(&[
        ("x", PlyType::F32),
        ("y", PlyType::F32),
        ("z", PlyType::F32),
        ("label", PlyType::U8),
        ("instance", PlyType::U32),
        ("scanner", PlyType::U8),
        ("scan", PlyType::U32),
        ("ray", PlyType::U16),
    ]);
    let mut traj = String::from("# t_s x y z qx qy qz qw (base_link in map, true)\n");
    let (mut scans, mut rays) = (0u64, 0u64);
    let dur = sim.duration();
    let slice = 0.5;
    let mut t = 0.0;
    let names: Vec<String> = cfg.scanners.iter().map(|s| format!("/ips2/scan/{}", s.name)).collect();
    while t < dur {
        let (msgs, truth) = sim.slice(t, t + slice);
        for m in &msgs {
            let stamp = m.stamp_ns();
            match m {
                DriveMsg::Scan(k, s) => {
                    scans += 1;
                    rays += s.ranges.len() as u64;
                    write::<LaserScan>(&mut w, bag_dir, &names[*k], stamp, s)?;
                }
                DriveMsg::Fix(f) => write::<NavSatFix>(&mut w, bag_dir, "/ips2/gnss/fix", stamp, f)?,
                DriveMsg::Imu(i) => write::<Imu>(&mut w, bag_dir, "/ips2/imu", stamp, i)?,
                DriveMsg::Odom(o) => write::<Odometry>(&mut w, bag_dir, "/ips2/odom", stamp, o)?,
                DriveMsg::Truth(o) => {
                    let (p, q) = (&o.pose.pose.position, &o.pose.pose.orientation);
                    traj += &format!(
                        "{:.6} {:.6} {:.6} {:.6} {:.9} {:.9} {:.9} {:.9}\n",
                        (stamp - t0) as f64 / 1e9,
                        p.x,
                        p.y,
                        p.z,
                        q.x,
                        q.y,
                        q.z,
                        q.w
                    );
                    write::<Odometry>(&mut w, bag_dir, "/ips2/truth/odom", stamp, o)?;
                }
            }
        }
        for r in &truth {
            push_ray(&mut rays_ply, r);
        }
        t += slice;
        progress((t / dur).min(1.0));
    }
    w.finish().map_err(bag_err(bag_dir))?;
    let points = rays_ply.len() as u64;
    rays_ply.write(&truth_dir.join("drive_rays.ply"), "per-ray truth of every scanner ray that hit: true hit point in map, label, instance; ray time = scan/rate + ray*time_increment of that LaserScan")?;
    let tpath = truth_dir.join("drive_trajectory.txt");
    std::fs::write(&tpath, traj).map_err(io_err(&tpath))?;
    let seconds = started.elapsed().as_secs_f64();
    Ok(DriveSummary {
        duration_s: dur,
        length_m: sim.traj.length_m(),
        scans,
        rays,
        points,
        seconds,
        rays_per_s: rays as f64 / seconds.max(1e-9),
    })
}

fn push_ray(ply: &mut PlyWriter, r: &RayTruth) {
    ply.push(&[
        r.hit.x,
        r.hit.y,
        r.hit.z,
        r.class as f64,
        r.instance as f64,
        r.scanner as f64,
        r.scan as f64,
        r.ray as f64,
    ]);
}

/// Scene truth: config, roads and lanes with topology, markings, assets, the height
/// function and a sampled grid of it, and a top-down labelled reference cloud.
pub fn write_scene_truth(scene: &Scene, cfg: &WorldConfig, truth_dir: &Path) -> Result<(), SimError> {
    write_json(&truth_dir.join("world.json"), cfg)?;
    write_json(
        &truth_dir.join("roads.json"),
        &serde_json::json!({"roads": scene.roads, "lanes": scene.lanes, "classes": class::NAMES}),
    )?;
    let marks: Vec<_> = scene
        .markings
        .iter()
        .map(|m| serde_json::json!({"kind": m.kind, "instance": m.instance, "polygon": m.corners()}))
        .collect();
    write_json(&truth_dir.join("markings.json"), &serde_json::json!({"markings": marks}))?;
    write_json(
        &truth_dir.join("assets.json"),
        &serde_json::json!({"assets": scene.assets, "moving_cars": scene.moving}),
    )?;
    let c = &scene.config;
    write_json(
        &truth_dir.join("height.json"),
        &serde_json::json!({
            "function": "h(x, y) = slope_x*x + slope_y*y + crown * max(0, w - d), maximised over roads, where d is the distance to a road's centreline (roads.json) and w its half width",
            "slope_x": c.slope_x, "slope_y": c.slope_y, "crown": c.crown,
            "grid": "height_grid.ply"
        }),
    )?;
    let h = c.half_extent_m;
    let step = 1.0;
    let mut grid = PlyWriter::new(&[("x", PlyType::F32), ("y", PlyType::F32), ("z", PlyType::F32)]);
    let n = (2.0 * h / step) as i64;
    for j in 0..=n {
        for i in 0..=n {
            let (x, y) = (-h + i as f64 * step, -h + j as f64 * step);
            grid.push(&[x, y, scene.height(x, y)]);
        }
    }
    grid.write(&truth_dir.join("height_grid.ply"), "ground height h(x, y) sampled every 1 m")?;
    let s = cfg.reference_spacing_m;
    let n = (2.0 * h / s) as i64;
    let rows: Vec<Vec<[f64; 5]>> = {
        use rayon::prelude::*;
        (0..=n)
            .into_par_iter()
            .map(|j| {
                let mut row = Vec::new();
                for i in 0..=n {
                    let (x, y) = (-h + i as f64 * s, -h + j as f64 * s);
                    let r = Ray { o: V3::new(x, y, 200.0), d: V3::new(0.0, 0.0, -1.0) };
                    if let Some(hit) = scene.cast(&r, 400.0, 0.0) {
                        let p = r.at(hit.t);
                        row.push([p.x, p.y, p.z, hit.surface.class as f64, hit.surface.instance as f64]);
                    }
                }
                row
            })
            .collect()
    };
    let mut reference = PlyWriter::new(&[
        ("x", PlyType::F32),
        ("y", PlyType::F32),
        ("z", PlyType::F32),
        ("label", PlyType::U8),
        ("instance", PlyType::U32),
    ]);
    for r in rows.iter().flatten() {
        reference.push(r);
    }
    reference.write(
        &truth_dir.join("reference_top.ply"),
        "top-down labelled reference cloud (first surface seen from above)",
    )
}

#[derive(Debug, Clone, Serialize)]
pub struct WorldSummary {
    pub seed: u64,
    pub drive: DriveSummary,
    pub flight: crate::uav::FlightSummary,
    pub uav_cloud: crate::uav_cloud::CloudSummary,
    pub seconds: f64,
}

/// Generate everything under `out`: `drive/`, `flight/`, `uav_cloud/` (bags) and `truth/`.
pub fn generate(cfg: &WorldConfig, out: &Path) -> Result<WorldSummary, SimError> {
    generate_with_progress(cfg, out, &mut |_, _| {})
}

/// [`generate`], reporting (stage, fraction done) as it goes.
pub fn generate_with_progress(
    cfg: &WorldConfig,
    out: &Path,
    progress: &mut dyn FnMut(&str, f64),
) -> Result<WorldSummary, SimError> {
    let started = Instant::now();
    cfg.validate().map_err(SimError::Config)?;
    if out.join("drive").exists() || out.join("truth").exists() {
        return Err(SimError::Config(format!(
            "{}: drive/ or truth/ already exists (choose an empty folder)",
            out.display()
        )));
    }
    let scene = Scene::generate(cfg.seed, &cfg.scene).map_err(SimError::Config)?;
    let truth = out.join("truth");
    std::fs::create_dir_all(&truth).map_err(io_err(&truth))?;
    write_scene_truth(&scene, cfg, &truth)?;
    progress("scene truth", 1.0);
    let drive =
        simulate_drive(&scene, &cfg.drive, &cfg.geo, &out.join("drive"), &truth, &mut |f| progress("drive", f))?;
    progress("flight", 0.0);
    let flight = crate::uav::simulate_flight(&scene, &cfg.flight, &cfg.geo, &out.join("flight"), &truth)?;
    progress("uav cloud", 0.0);
    let uav_cloud = crate::uav_cloud::photogrammetry_cloud(&scene, &cfg.uav_cloud, &out.join("uav_cloud"), &truth)?;
    progress("uav cloud", 1.0);
    Ok(WorldSummary { seed: cfg.seed, drive, flight, uav_cloud, seconds: started.elapsed().as_secs_f64() })
}
