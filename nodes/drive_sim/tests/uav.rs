//! UAV survey simulator: geometry truth, determinism, knobs, texture; and ignored
//! benchmarks (`cargo test --release -p tjy_drive_sim --test uav -- --ignored --nocapture`).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::time::Instant;
use tjy_drive_sim::common::read_ply;
use tjy_drive_sim::common::GeoOrigin;
use tjy_drive_sim::geom::{Material, Ray, V3};
use tjy_drive_sim::scene::class;
use tjy_drive_sim::uav::{self, Accel, Camera, Caster, FlightConfig, RenderOptions};
use tjy_drive_sim::uav_cloud::{self, UavCloudConfig};
use tjy_drive_sim::{Scene, SceneConfig};
use tjy_msgs::{PointCloud2, RosMessage};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tjy_uav_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn opts(noise: f64) -> RenderOptions {
    let cfg = FlightConfig::small();
    RenderOptions { sun: cfg.sun_dir(), shadows: true, supersample: 1, noise_sigma: noise, seed: 7 }
}

/// The accelerated caster answers what `Scene::cast` answers (oracle test).
#[test]
fn accel_matches_scene_cast() {
    let scene = Scene::generate(3, &SceneConfig::small()).expect("scene");
    let accel = Accel::new(&scene);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (mut n, mut bad) = (0, 0);
    for time in [0.0, 17.0] {
        let caster = Caster::new(&accel, time);
        for _ in 0..6000 {
            let o = V3::new(rng.random_range(-70.0..70.0), rng.random_range(-70.0..70.0), rng.random_range(1.0..80.0));
            let d = V3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..0.3));
            if d.norm() < 1e-3 {
                continue;
            }
            let r = Ray { o, d: d.normalize() };
            let a = caster.cast(&r, 500.0);
            let b = scene.cast(&r, 500.0, time);
            n += 1;
            match (a, b) {
                (None, None) => {}
                (Some(a), Some(b)) => {
                    let same = a.surface == b.surface && (a.t - b.t).abs() < 2e-3;
                    if !same {
                        bad += 1;
                        assert!((a.t - b.t).abs() < 0.05, "ray {r:?}: {a:?} vs {b:?}");
                    }
                }
                (a, b) => panic!("ray {r:?}: {a:?} vs {b:?}"),
            }
        }
    }
    assert!(bad * 1000 <= n, "{bad} of {n} rays differ (only grazing ties may)");
}

/// Known 3-D points, projected with the truth pose, land where the depth map says the
/// surface is.
#[test]
fn projections_agree_with_depth() {
    let scene = Scene::generate(3, &SceneConfig::small()).expect("scene");
    let accel = Accel::new(&scene);
    let cfg = FlightConfig { image_width: 400, image_height: 267, ..FlightConfig::small() };
    let shots = uav::plan(&scene, &cfg).expect("plan");
    // Ground points: marking corners; roof points: the middle of each building's roof.
    let mut points: Vec<(V3, bool)> = Vec::new();
    for m in scene.markings.iter().step_by(7) {
        for c in m.corners() {
            points.push((V3::new(c[0], c[1], scene.height(c[0], c[1])), true));
        }
    }
    for a in scene.assets.iter().filter(|a| a.class == class::BUILDING) {
        let c = (V3::from(a.aabb_min) + V3::from(a.aabb_max)) * 0.5;
        points.push((V3::new(c.x, c.y, a.aabb_max[2]), false));
    }
    let mut checked = 0;
    for route in 0..5 {
        let shot = shots.iter().filter(|s| s.route == route).nth(2).expect("shot");
        let cam = &shot.camera;
        let img = uav::render(&accel, cam, &opts(0.0));
        let caster = Caster::new(&accel, cam.time_s);
        for (p, on_ground) in &points {
            let Some((u, v, z)) = cam.project(p) else { continue };
            let (ui, vi) = (u.round(), v.round());
            if ui < 0.0 || vi < 0.0 || ui >= cam.width as f64 || vi >= cam.height as f64 {
                continue;
            }
            // Skip points hidden from this camera.
            let to = p - cam.center;
            let ray = Ray { o: cam.center, d: to.normalize() };
            let Some(h) = caster.cast(&ray, 1e4) else { continue };
            if (h.t - to.norm()).abs() > 0.01 {
                continue;
            }
            // What the pixel centre sees must be the same surface as p, nearly the same point.
            let d = img.depth_m[vi as usize * cam.width as usize + ui as usize] as f64;
            let pix = cam.ray(ui, vi);
            let Some(hp) = caster.cast(&pix, 1e4) else { continue };
            let ground = |m: Material| {
                matches!(m, Material::Asphalt | Material::Paint | Material::YellowPaint | Material::Grass)
            };
            let same = hp.surface == h.surface || (ground(hp.surface.material) && ground(h.surface.material));
            if !same || (hp.t - h.t).abs() > 0.5 {
                continue;
            }
            let x = cam.unproject(ui, vi, d);
            let gsd = z / cam.fx;
            assert!((x - p).norm() < 1.5 * gsd + 0.03, "route {route}: {p} seen at {x} (gsd {gsd})");
            // The slope of the surface across half a pixel bounds the depth difference.
            assert!((d - z).abs() < gsd * 1.5 + 0.02, "route {route}: depth {d} vs {z}");
            if *on_ground {
                assert!((x.z - scene.height(x.x, x.y)).abs() < 0.01, "{x} is on the ground");
            }
            checked += 1;
        }
    }
    assert!(checked > 40, "only {checked} points checked");
}

fn tiny() -> FlightConfig {
    FlightConfig { image_width: 96, image_height: 64, ..FlightConfig::small() }
}

fn read_all(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).expect("dir") {
            let p = e.expect("entry").path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).expect("prefix").display().to_string();
                out.push((rel, std::fs::read(&p).expect("read")));
            }
        }
    }
    out.sort();
    out
}

/// Same seed, same config: byte-identical bag and truth; and the written truth files are
/// what they say (depth PNG × unit, unprojected with the JSON pose, lies on the surface).
#[test]
fn flight_is_deterministic_and_truth_files_agree() {
    let scene = Scene::generate(3, &SceneConfig::small()).expect("scene");
    let (a, b) = (tmp("det_a"), tmp("det_b"));
    let s1 = uav::simulate_flight(&scene, &tiny(), &GeoOrigin::default(), &a.join("bag"), &a.join("truth")).expect("1");
    let s2 = uav::simulate_flight(&scene, &tiny(), &GeoOrigin::default(), &b.join("bag"), &b.join("truth")).expect("2");
    assert_eq!(s1.images, s2.images);
    assert!(s1.images >= 20, "{} images", s1.images);
    let (fa, fb) = (read_all(&a), read_all(&b));
    assert_eq!(fa.len(), fb.len());
    for (x, y) in fa.iter().zip(&fb) {
        assert_eq!(x.0, y.0);
        assert!(x.1 == y.1, "{} differs", x.0);
    }
    assert!(fa.iter().any(|f| f.0.ends_with(".mcap")) && fa.iter().any(|f| f.0.ends_with("metadata.yaml")));
    // The truth files.
    let doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("truth/flight_poses.json")).expect("json")).expect("parse");
    let unit = doc["depth_unit_m"].as_f64().expect("unit");
    let images = doc["images"].as_array().expect("images");
    assert_eq!(images.len(), s1.images);
    let accel = Accel::new(&scene);
    let mut checked = 0;
    for im in images.iter().step_by(5) {
        let f = |k: &str| -> Vec<f64> { im[k].as_array().expect(k).iter().map(|v| v.as_f64().expect("num")).collect() };
        let (c, r, k) = (f("center"), f("r_world_from_cam"), f("k"));
        let png = image::open(a.join("truth").join(im["depth_png"].as_str().expect("png"))).expect("png").into_luma16();
        let (w, h) = png.dimensions();
        let t = im["stamp_ns"].as_u64().expect("stamp") - FlightConfig::small().stamp_epoch_ns;
        let caster = Caster::new(&accel, t as f64 * 1e-9);
        for (u, v) in [(w / 2, h / 2), (5, 7), (w - 3, h - 9), (w / 3, 2 * h / 3)] {
            let q = png.get_pixel(u, v)[0];
            assert!(q > 0);
            let z = q as f64 * unit;
            let xc = V3::new((u as f64 - k[2]) / k[0] * z, (v as f64 - k[5]) / k[4] * z, z);
            let rot = nalgebra::Matrix3::from_row_slice(&r);
            let x = V3::new(c[0], c[1], c[2]) + rot * xc;
            // Cast the same pixel: the surface is there.
            let o = V3::new(c[0], c[1], c[2]);
            let hit = caster.cast(&Ray { o, d: (x - o).normalize() }, 1e4).expect("hit");
            assert!((hit.t - (x - o).norm()).abs() < 0.02, "depth {z} at ({u},{v}): hit at {}", hit.t);
            checked += 1;
        }
    }
    assert!(checked >= 16);
    let _ = std::fs::remove_dir_all(&a);
    let _ = std::fs::remove_dir_all(&b);
}

/// Every knob out of range is refused by name; bad plans and folders are errors.
#[test]
fn validate_names_the_knob() {
    let ok = FlightConfig::small();
    assert!(ok.validate().is_ok() && FlightConfig::default_preset().validate().is_ok());
    let cases: Vec<(&str, FlightConfig)> = vec![
        ("altitude_m", FlightConfig { altitude_m: 2.0, ..ok.clone() }),
        ("altitude_m", FlightConfig { altitude_m: f64::NAN, ..ok.clone() }),
        ("forward_overlap", FlightConfig { forward_overlap: 0.99, ..ok.clone() }),
        ("side_overlap", FlightConfig { side_overlap: -0.1, ..ok.clone() }),
        ("image_width", FlightConfig { image_width: 4, ..ok.clone() }),
        ("image_height", FlightConfig { image_height: 100_000, ..ok.clone() }),
        ("hfov_deg", FlightConfig { hfov_deg: 170.0, ..ok.clone() }),
        ("oblique_tilt_deg", FlightConfig { oblique_tilt_deg: 80.0, ..ok.clone() }),
        ("jpeg_quality", FlightConfig { jpeg_quality: 0, ..ok.clone() }),
        ("noise_sigma", FlightConfig { noise_sigma: -1.0, ..ok.clone() }),
        ("rtk_noise_m", FlightConfig { rtk_noise_m: 100.0, ..ok.clone() }),
        ("speed_mps", FlightConfig { speed_mps: 0.0, ..ok.clone() }),
        ("sun_elevation_deg", FlightConfig { sun_elevation_deg: 0.0, ..ok.clone() }),
        ("supersample", FlightConfig { supersample: 0, ..ok.clone() }),
        ("max_images", FlightConfig { max_images: 0, ..ok.clone() }),
    ];
    for (name, c) in cases {
        let e = c.validate().expect_err(name);
        assert!(e.contains(name), "{name}: {e}");
    }
    let e = serde_json::from_str::<FlightConfig>(r#"{"altitude": 50}"#).expect_err("unknown field");
    assert!(e.to_string().contains("altitude"), "{e}");
    let scene = Scene::generate(3, &SceneConfig::small()).expect("scene");
    let d = tmp("bad");
    let geo = GeoOrigin::default();
    let e =
        uav::simulate_flight(&scene, &FlightConfig { area_margin_m: 58.0, ..tiny() }, &geo, &d.join("b"), &d.join("t"));
    assert!(e.expect_err("margin").to_string().contains("area_margin_m"));
    let e = uav::simulate_flight(&scene, &FlightConfig { max_images: 3, ..tiny() }, &geo, &d.join("b"), &d.join("t"));
    assert!(e.expect_err("max").to_string().contains("max_images"));
    std::fs::create_dir_all(d.join("exists")).expect("mkdir");
    assert!(uav::simulate_flight(&scene, &tiny(), &geo, &d.join("exists"), &d.join("t")).is_err());
    let _ = std::fs::remove_dir_all(&d);
}

/// Road, grass, roofs and façades carry texture a feature detector can use: local
/// contrast well above zero with the sensor noise off.
#[test]
fn images_have_texture() {
    let scene = Scene::generate(3, &SceneConfig::small()).expect("scene");
    let accel = Accel::new(&scene);
    let caster = Caster::static_only(&accel);
    let z = scene.height(0.0, 0.0) + 50.0;
    let mut report = Vec::new();
    for (name, forward) in [("nadir", V3::new(0.0, 0.0, -1.0)), ("oblique", V3::new(0.0, 1.0, -1.0))] {
        let cam = Camera::looking(V3::new(0.0, -20.0, z), forward, V3::y(), 320, 214, 73.7);
        let img = uav::render(&accel, &cam, &opts(0.0));
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut cls = vec![255u8; w * h];
        for v in 0..h {
            for u in 0..w {
                if let Some(hit) = caster.cast(&cam.ray(u as f64, v as f64), 1e4) {
                    cls[v * w + u] = hit.surface.class;
                }
            }
        }
        // Standard deviation of the grey level in 7×7 windows entirely of one class.
        let grey = |u: usize, v: usize| {
            let i = (v * w + u) * 3;
            (img.rgb[i] as f64 + img.rgb[i + 1] as f64 + img.rgb[i + 2] as f64) / 3.0
        };
        for want in [class::ROAD, class::GREEN_BELT, class::BUILDING] {
            let mut stds = Vec::new();
            for v in (3..h - 3).step_by(5) {
                for u in (3..w - 3).step_by(5) {
                    if (0..49).any(|k| cls[(v + k / 7 - 3) * w + u + k % 7 - 3] != want) {
                        continue;
                    }
                    let vals: Vec<f64> = (0..49).map(|k| grey(u + k % 7 - 3, v + k / 7 - 3)).collect();
                    let m = vals.iter().sum::<f64>() / 49.0;
                    stds.push((vals.iter().map(|x| (x - m).powi(2)).sum::<f64>() / 49.0).sqrt());
                }
            }
            if stds.len() < 10 {
                continue;
            }
            stds.sort_by(f64::total_cmp);
            let median = stds[stds.len() / 2];
            report.push(format!("{name} class {want}: median local std {median:.1} over {} windows", stds.len()));
            assert!(median > 2.0, "{name} class {want}: median local std {median:.2}");
        }
    }
    assert!(report.len() >= 3, "{report:?}");
    println!("{}", report.join("\n"));
}

#[test]
#[ignore]
fn bench_render() {
    let scene = Scene::generate(1, &SceneConfig::default_preset()).expect("scene");
    let cfg = FlightConfig::default_preset();
    let shots = uav::plan(&scene, &cfg).expect("plan");
    let t = Instant::now();
    let accel = uav::Accel::new(&scene);
    println!("accel: {:.2} s", t.elapsed().as_secs_f64());
    println!("plan: {} images", shots.len());
    for route in 0..5 {
        let s = shots.iter().filter(|s| s.route == route).nth(3).expect("shot");
        for shadows in [false, true] {
            let opts = RenderOptions { sun: cfg.sun_dir(), shadows, supersample: 1, noise_sigma: 1.5, seed: 1 };
            let t = Instant::now();
            let r = uav::render(&accel, &s.camera, &opts);
            let dt = t.elapsed().as_secs_f64();
            let px = (r.width * r.height) as f64;
            println!("route {route} shadows {shadows}: {:.2} s, {:.0} primary rays/s", dt, px / dt);
        }
    }
}

#[test]
#[ignore]
fn dump_views() {
    let scene = Scene::generate(1, &SceneConfig::default_preset()).expect("scene");
    let cfg = FlightConfig::default_preset();
    let shots = uav::plan(&scene, &cfg).expect("plan");
    let accel = uav::Accel::new(&scene);
    let out = std::path::PathBuf::from("/tmp/uav_views");
    std::fs::create_dir_all(&out).expect("dir");
    for route in 0..5 {
        let s = shots.iter().filter(|s| s.route == route).nth(5).expect("shot");
        let opts = RenderOptions { sun: cfg.sun_dir(), shadows: true, supersample: 1, noise_sigma: 1.5, seed: 1 };
        let r = uav::render(&accel, &s.camera, &opts);
        image::save_buffer(out.join(format!("r{route}.png")), &r.rgb, r.width, r.height, image::ColorType::Rgb8)
            .expect("save");
        let img = image::RgbImage::from_raw(r.width, r.height, r.rgb.clone()).expect("img");
        image::imageops::crop_imm(&img, 500, 300, 600, 400)
            .to_image()
            .save(out.join(format!("crop{route}.png")))
            .expect("crop");
    }
}

fn bench_flight(name: &str, scene_cfg: SceneConfig, cfg: FlightConfig) {
    let t = Instant::now();
    let scene = Scene::generate(1, &scene_cfg).expect("scene");
    println!("scene: {:.2} s", t.elapsed().as_secs_f64());
    let d = tmp(name);
    let s =
        uav::simulate_flight(&scene, &cfg, &GeoOrigin::default(), &d.join("bag"), &d.join("truth")).expect("flight");
    println!("{}", serde_json::to_string_pretty(&s).expect("json"));
    let truth: u64 = read_all(&d.join("truth")).iter().map(|f| f.1.len() as u64).sum();
    println!("truth folder: {:.1} MB", truth as f64 / 1e6);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
#[ignore]
fn bench_small_flight() {
    bench_flight("bench_small", SceneConfig::small(), FlightConfig::small());
}

#[test]
#[ignore]
fn bench_default_flight() {
    bench_flight("bench_default", SceneConfig::default_preset(), FlightConfig::default_preset());
}

// ---------------------------------------------------------------------------------------
// The photogrammetry-like cloud

fn cloud_cfg() -> UavCloudConfig {
    UavCloudConfig { density_per_m2: 25.0, exact_ply: true, ..UavCloudConfig::small() }
}

fn cloud(scene: &Scene, cfg: &UavCloudConfig, name: &str) -> (PathBuf, uav_cloud::CloudSummary) {
    let d = tmp(name);
    let s = uav_cloud::photogrammetry_cloud(scene, cfg, &d.join("bag"), &d.join("truth")).expect("cloud");
    (d, s)
}

fn transform(d: &Path) -> uav_cloud::CloudTransform {
    serde_json::from_slice(&std::fs::read(d.join("truth/uav_cloud_transform.json")).expect("json")).expect("parse")
}

/// The truth transform takes the uav_map points back onto the surfaces of their
/// instances: exactly without noise, within the noise with it.
#[test]
fn cloud_transform_round_trip() {
    let scene = Scene::generate(3, &SceneConfig::small()).expect("scene");
    for noise in [0.0, 0.04] {
        let cfg = UavCloudConfig { noise_m: noise, tangential_noise_m: noise * 0.25, ..cloud_cfg() };
        let (d, s) = cloud(&scene, &cfg, &format!("round_{}", noise > 0.0));
        let tf = transform(&d);
        assert!(tf.yaw_deg.abs() >= 1.0 && tf.yaw_deg.abs() <= 4.0, "{}", tf.yaw_deg);
        assert!(tf.roll_deg.abs() < 1.0 && tf.pitch_deg.abs() < 1.0);
        let m = tf.matrix();
        let r = m.fixed_view::<3, 3>(0, 0).into_owned();
        assert!(
            (r.transpose() * r - nalgebra::Matrix3::identity()).norm() < 1e-12 && (r.determinant() - 1.0).abs() < 1e-12
        );
        let ply = read_ply(&d.join("truth/uav_cloud.ply")).expect("ply");
        assert_eq!(ply.len() as u64, s.points);
        let col = |n: &str| ply.get(n).expect(n).to_vec();
        let (x, y, z, label, inst) = (col("x"), col("y"), col("z"), col("label"), col("instance"));
        let mut dists = Vec::new();
        let mut moved = 0.0f64;
        for i in (0..ply.len()).step_by(11) {
            let q = V3::new(x[i], y[i], z[i]);
            let p = tf.to_map(&q);
            moved = moved.max((p - q).norm());
            dists.push(scene.distance_to_instance(&p, label[i] as u8, inst[i] as u32, 0.0));
        }
        dists.sort_by(f64::total_cmp);
        let (med, p99, max) = (dists[dists.len() / 2], dists[dists.len() * 99 / 100], dists[dists.len() - 1]);
        println!("noise {noise}: {} points checked, median {med:.4} p99 {p99:.4} max {max:.4} m", dists.len());
        assert!(moved > 0.5, "the uav_map frame differs from map");
        if noise == 0.0 {
            assert!(max < 2e-3, "max {max}");
        } else {
            assert!(med < noise && p99 < 3.0 * noise && max < 6.0 * noise, "median {med} p99 {p99} max {max}");
        }
        let _ = std::fs::remove_dir_all(&d);
    }
}

/// Same seed, same bytes; knobs out of range are refused by name.
#[test]
fn cloud_is_deterministic_and_validated() {
    let scene = Scene::generate(3, &SceneConfig::small()).expect("scene");
    let cfg = UavCloudConfig { density_per_m2: 8.0, ..cloud_cfg() };
    let (a, sa) = cloud(&scene, &cfg, "cdet_a");
    let (b, sb) = cloud(&scene, &cfg, "cdet_b");
    assert_eq!(sa.points, sb.points);
    let (fa, fb) = (read_all(&a), read_all(&b));
    assert_eq!(fa.len(), fb.len());
    for (x, y) in fa.iter().zip(&fb) {
        assert_eq!(x.0, y.0);
        assert!(x.1 == y.1, "{} differs", x.0);
    }
    let _ = std::fs::remove_dir_all(&a);
    let _ = std::fs::remove_dir_all(&b);
    let ok = UavCloudConfig::small();
    assert!(ok.validate().is_ok() && UavCloudConfig::default_preset().validate().is_ok());
    let cases: Vec<(&str, UavCloudConfig)> = vec![
        ("density_per_m2", UavCloudConfig { density_per_m2: 0.0, ..ok.clone() }),
        ("noise_m", UavCloudConfig { noise_m: -0.1, ..ok.clone() }),
        ("hole_fraction", UavCloudConfig { hole_fraction: 1.5, ..ok.clone() }),
        ("hole_max_radius_m", UavCloudConfig { hole_max_radius_m: 3.0, ..ok.clone() }),
        ("glass_keep", UavCloudConfig { glass_keep: f64::NAN, ..ok.clone() }),
        ("yaw_max_deg", UavCloudConfig { yaw_max_deg: 0.5, ..ok.clone() }),
        ("tilt_max_deg", UavCloudConfig { tilt_max_deg: 10.0, ..ok.clone() }),
        ("tile_m", UavCloudConfig { tile_m: 1.0, ..ok.clone() }),
    ];
    for (name, c) in cases {
        let e = c.validate().expect_err(name);
        assert!(e.contains(name), "{name}: {e}");
    }
    let d = tmp("cbad");
    let e =
        uav_cloud::photogrammetry_cloud(&scene, &UavCloudConfig { max_points: 1000, ..ok }, &d.join("b"), &d.join("t"));
    assert!(e.expect_err("max_points").to_string().contains("max_points"));
    let _ = std::fs::remove_dir_all(&d);
}

/// What a UAV sees: façades yes, nothing under cars, sparse ground under canopy, the
/// target density on open road, and the bag's tiles carry the PLY's points.
#[test]
fn cloud_looks_like_a_uav_survey() {
    let scene = Scene::generate(3, &SceneConfig::small()).expect("scene");
    let cfg = cloud_cfg();
    let (d, s) = cloud(&scene, &cfg, "clook");
    let ply = read_ply(&d.join("truth/uav_cloud_map_exact.ply")).expect("ply");
    let col = |n: &str| ply.get(n).expect(n).to_vec();
    let (x, y, z, nz, label) = (col("x"), col("y"), col("z"), col("nz"), col("label"));
    let n = ply.len();
    assert_eq!(n as u64, s.points);
    // Façades: building points with horizontal normals, a good share of the building's.
    let bld: Vec<usize> = (0..n).filter(|&i| label[i] as u8 == class::BUILDING).collect();
    let facade = bld.iter().filter(|&&i| nz[i].abs() < 0.3).count();
    assert!(facade * 4 > bld.len(), "{facade} façade points of {}", bld.len());
    // Nothing under parked cars but the cars (their footprint, shrunk, below the roof).
    for a in scene.assets.iter().filter(|a| a.class == class::CAR) {
        let (lo, hi) = (V3::from(a.aabb_min), V3::from(a.aabb_max));
        let c = (lo + hi) * 0.5;
        let under = (0..n)
            .filter(|&i| label[i] as u8 != class::CAR && (x[i] - c.x).hypot(y[i] - c.y) < 0.8 && z[i] < hi.z - 0.2)
            .map(|i| (x[i], y[i], z[i], label[i]))
            .collect::<Vec<_>>();
        assert!(under.is_empty(), "points under car {} at {c}: {under:?}", a.instance);
    }
    // Ground under canopy is sparse: within 1 m of a tree's stem, well under the target.
    let mut under_canopy = 0usize;
    let mut trees = 0usize;
    for a in scene.assets.iter().filter(|a| a.kind.starts_with("tree/")) {
        let p = V3::from(a.position);
        trees += 1;
        under_canopy += (0..n)
            .filter(|&i| label[i] as u8 != class::TREE && (x[i] - p.x).hypot(y[i] - p.y) < 1.0 && z[i] < p.z + 0.5)
            .count();
    }
    let per_tree = under_canopy as f64 / trees.max(1) as f64;
    assert!(
        trees > 3 && per_tree < 0.3 * cfg.density_per_m2 * std::f64::consts::PI,
        "{per_tree} ground points per tree"
    );
    // Density on open road away from everything: count in 2 m squares on the lane centres.
    let mut counts = Vec::new();
    for lane in scene.lanes.iter().filter(|l| l.index == 1) {
        for p in lane.centerline.iter().step_by(9) {
            let k = (0..n)
                .filter(|&i| (x[i] - p[0]).abs() < 1.0 && (y[i] - p[1]).abs() < 1.0 && label[i] as u8 <= class::ROAD)
                .count();
            counts.push(k as f64 / 4.0);
        }
    }
    counts.sort_by(f64::total_cmp);
    let median = counts[counts.len() / 2];
    println!(
        "road density {median}/m² (target {}), {facade} façade points of {} building points, {per_tree:.1} ground points within 1 m of a stem",
        cfg.density_per_m2,
        bld.len()
    );
    assert!((median - cfg.density_per_m2).abs() < 0.25 * cfg.density_per_m2, "road density {median} per m²");
    // The bag's tiles hold the same points as the PLY, in uav_map, with their labels.
    let uav = read_ply(&d.join("truth/uav_cloud.ply")).expect("ply");
    let reader = tjy_graph::bag::read::BagReader::open(&d.join("bag")).expect("bag");
    let (mut k, mut tiles) = (0usize, 0usize);
    let (ux, ul) = (uav.get("x").expect("x"), uav.get("label").expect("label"));
    for m in reader.messages() {
        assert_eq!(&*m.topic, uav_cloud::TOPIC_CLOUD);
        let c = PointCloud2::from_cdr(&m.data).expect("cloud");
        assert_eq!(c.header.frame_id, "uav_map");
        let v = c.view().expect("view");
        let labels: Vec<u8> = v.labels().expect("labels").collect();
        let rgb: Vec<[u8; 3]> = v.rgb().expect("rgb").collect();
        assert_eq!(rgb.len(), labels.len());
        for (p, l) in v.xyz().expect("xyz").zip(labels) {
            assert_eq!(p[0] as f64, ux[k]);
            assert_eq!(l as f64, ul[k]);
            k += 1;
        }
        tiles += 1;
    }
    assert_eq!(k, uav.len());
    assert!(tiles > 4);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
#[ignore]
fn bench_small_cloud() {
    let scene = Scene::generate(1, &SceneConfig::small()).expect("scene");
    let (d, s) = cloud(&scene, &UavCloudConfig::small(), "bench_cloud_small");
    println!("{}", serde_json::to_string_pretty(&s).expect("json"));
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
#[ignore]
fn bench_default_cloud() {
    let scene = Scene::generate(1, &SceneConfig::default_preset()).expect("scene");
    let (d, s) = cloud(&scene, &UavCloudConfig::default_preset(), "bench_cloud_default");
    println!("{}", serde_json::to_string_pretty(&s).expect("json"));
    let _ = std::fs::remove_dir_all(&d);
}

/// A splatted view of the small cloud (uav_map points put back in map) from an oblique
/// camera, coloured and by label, for looking at.
#[test]
#[ignore]
fn dump_cloud_view() {
    let scene = Scene::generate(1, &SceneConfig::small()).expect("scene");
    let (d, _) = cloud(&scene, &UavCloudConfig { density_per_m2: 200.0, ..UavCloudConfig::small() }, "cview");
    let tf = transform(&d);
    let ply = read_ply(&d.join("truth/uav_cloud.ply")).expect("ply");
    let col = |n: &str| ply.get(n).expect(n).to_vec();
    let (x, y, z, r, g, b, l) = (col("x"), col("y"), col("z"), col("red"), col("green"), col("blue"), col("label"));
    let out = PathBuf::from("/tmp/uav_views");
    std::fs::create_dir_all(&out).expect("dir");
    for (name, c, f) in [
        ("cloud_oblique", V3::new(-10.0, -75.0, 45.0), V3::new(0.2, 1.0, -0.8)),
        ("cloud_low", V3::new(-30.0, -20.0, 12.0), V3::new(1.0, 1.0, -0.45)),
    ] {
        let cam = Camera::looking(c, f, V3::y(), 1200, 800, 70.0);
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut zb = vec![f64::INFINITY; w * h];
        let mut img = vec![255u8; w * h * 3];
        let mut lab = vec![255u8; w * h * 3];
        for i in 0..ply.len() {
            let p = tf.to_map(&V3::new(x[i], y[i], z[i]));
            let Some((u, v, dz)) = cam.project(&p) else { continue };
            let rad = (0.04 * cam.fx / dz).clamp(0.5, 3.0) as i64;
            for dv in -rad..=rad {
                for du in -rad..=rad {
                    let (uu, vv) = (u.round() as i64 + du, v.round() as i64 + dv);
                    if uu < 0 || vv < 0 || uu >= w as i64 || vv >= h as i64 {
                        continue;
                    }
                    let k = vv as usize * w + uu as usize;
                    if dz < zb[k] {
                        zb[k] = dz;
                        img[k * 3..k * 3 + 3].copy_from_slice(&[r[i] as u8, g[i] as u8, b[i] as u8]);
                        lab[k * 3..k * 3 + 3].copy_from_slice(&tjy_drive_sim::common::CLASS_RGB[l[i] as usize % 7]);
                    }
                }
            }
        }
        image::save_buffer(out.join(format!("{name}.png")), &img, w as u32, h as u32, image::ColorType::Rgb8)
            .expect("png");
        image::save_buffer(out.join(format!("{name}_labels.png")), &lab, w as u32, h as u32, image::ColorType::Rgb8)
            .expect("png");
    }
    let _ = std::fs::remove_dir_all(&d);
}
