//! `tjy report --dir OUT [--truth DIR] [--html FILE] [--json]`: the demo's output folder
//! as one self-contained HTML page (inline CSS, PNG pictures as base64, SVG charts; no
//! script, no network).
//!
//! What it reads in OUT, each optional (a missing one is named in the page, never an
//! error; only a missing OUT is):
//! - `fused.ply` (or `.las`/`.laz`/`.pcd`): points per class, mean `confidence` per class,
//!   the share from laser and UAV (`fused_from`), top views by class and by source; with
//!   `--truth`, the labels scored against the test world's truth labels (every labelled
//!   cloud in DIR, `uav_cloud.ply` moved into the map frame by
//!   `uav_cloud_transform.json`), each point matched to the nearest truth point within
//!   5 cm: OA, per-class IoU, mIoU, the confusion matrix;
//! - `fuser_report.json` (else the last `/fuser/report` message of the bag): the
//!   registration's transform and its RMSE-per-iteration curves (SVG);
//! - `report.json` (else the bag's last `/recon/report`): the reconstruction's counts,
//!   triangles, bytes, error figures, timings; `assets.json`, `centerlines.json`;
//! - the meshes (`*.obj`, else `scene.glb`): an oblique render (see [`crate::render`]);
//! - `bag/`: messages per topic, and per node the lag from input to output, computed
//!   from log times as the page explains;
//! - `launch.json`: the launch report (nodes, starts, exits).
//!
//! The page depends only on the inputs (no clock, no random): the same folder gives the
//! same bytes.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use rayon::prelude::*;
use serde::Serialize;
use serde_json::{json, Value};
use tjy_cloud::{label, Cloud, KdTree};
use tjy_msgs::RosMessage;

use crate::render::{self, esc};

#[derive(Args, Debug)]
pub struct ReportArgs {
    /// The demo's output folder (fused.ply, fuser_report.json, the reconstruction, bag/).
    #[arg(long)]
    pub dir: PathBuf,
    /// A test-world truth folder (`bags/demo_truth`, `tjy world generate`'s `truth/`):
    /// score the fused labels against it.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// The HTML file to write (default: DIR/report.html).
    #[arg(long)]
    pub html: Option<PathBuf>,
    /// Print everything the page shows (less the pictures) as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Truth points farther than this from a fused point do not label it.
const MATCH_RADIUS_M: f64 = 0.05;

/// A part of the report: there, or missing with the reason.
#[derive(Debug, Serialize)]
#[serde(rename_all = "snake_case")]
enum Section<T> {
    Ok(T),
    Missing(String),
}

impl<T> Section<T> {
    fn from_result(r: std::result::Result<T, String>) -> Self {
        match r {
            Ok(v) => Section::Ok(v),
            Err(e) => Section::Missing(e),
        }
    }
}

#[derive(Debug, Serialize)]
struct InputRow {
    name: String,
    found: bool,
    bytes: u64,
    what: &'static str,
}

#[derive(Debug, Serialize)]
struct ClassRow {
    label: u8,
    name: String,
    points: u64,
    share: f64,
    mean_confidence: Option<f64>,
    laser: u64,
    uav: u64,
}

#[derive(Debug, Serialize)]
struct Segmentation {
    file: String,
    points: u64,
    has_label: bool,
    has_confidence: bool,
    has_source: bool,
    laser: u64,
    uav: u64,
    /// The seven classes, then one row `other` for labels outside 0..6 when there are any.
    classes: Vec<ClassRow>,
}

#[derive(Debug, Serialize)]
struct TruthFile {
    name: String,
    points: u64,
    moved_to_map: bool,
}

#[derive(Debug, Serialize)]
struct IouRow {
    name: String,
    truth: u64,
    predicted: u64,
    tp: u64,
    iou: Option<f64>,
}

#[derive(Debug, Serialize)]
struct SourceAccuracy {
    source: &'static str,
    points: u64,
    matched: u64,
    oa: Option<f64>,
}

#[derive(Debug, Serialize)]
struct Accuracy {
    truth_dir: String,
    truth_files: Vec<TruthFile>,
    radius_m: f64,
    points: u64,
    matched: u64,
    oa: Option<f64>,
    miou: Option<f64>,
    classes: Vec<IouRow>,
    /// Rows: truth class, columns: predicted class (labels outside 0..6 in column 7).
    confusion: Vec<Vec<u64>>,
    by_source: Vec<SourceAccuracy>,
}

#[derive(Debug, Serialize)]
struct FineStep {
    class: String,
    method: String,
    iterations: u64,
    converged: bool,
    rmse_m: Option<f64>,
    fitness: Option<f64>,
    source_points: u64,
    target_points: u64,
    curve_m: Vec<f64>,
}

/// `E = T_true⁻¹ · T_est`: how far the estimated transform is from the truth. The
/// translation is taken at the source cloud's centroid (where the data is), not at the
/// `uav_map` origin, which can lie far from it and would add rotation × lever arm.
#[derive(Debug, Serialize)]
struct RegistrationError {
    rotation_deg: f64,
    translation_m: f64,
    /// The source centroid the translation is measured at (the source frame).
    at: [f64; 3],
}

#[derive(Debug, Serialize)]
struct Registration {
    from: String,
    degenerate: bool,
    reason: Option<String>,
    rotation_deg: Option<f64>,
    translation_m: Option<f64>,
    /// The estimate against the test world's true `t_map_uavmap` (with `--truth`).
    error_vs_truth: Option<RegistrationError>,
    transform: Option<Value>,
    coarse: Value,
    steps: Vec<FineStep>,
    timings_s: Value,
    points: Value,
    #[serde(skip)]
    chart: Option<String>,
}

#[derive(Debug, Serialize)]
struct Reconstruction {
    from: String,
    report: Value,
    /// Every number of the report whose path names an error, RMSE or residual.
    errors: Vec<(String, Value)>,
}

#[derive(Debug, Serialize)]
struct AssetRow {
    class: String,
    kind: String,
    count: u64,
}

#[derive(Debug, Serialize)]
struct Assets {
    total: u64,
    rows: Vec<AssetRow>,
    templates: BTreeMap<String, u64>,
    centerlines: Option<String>,
}

/// `centerlines.json` against the truth's lanes ([`tjy_reconstructor::lane_score`]).
#[derive(Debug, Serialize)]
struct LaneAccuracy {
    truth_file: String,
    lanes: u64,
    score: tjy_reconstructor::lane_score::LaneScore,
}

/// `markings.obj` against the truth's marking polygons ([`tjy_reconstructor::marking_score`]).
#[derive(Debug, Serialize)]
struct MarkingAccuracy {
    truth_file: String,
    score: tjy_reconstructor::marking_score::MarkingScore,
}

#[derive(Debug, Serialize)]
struct TopicRow {
    topic: String,
    #[serde(rename = "type")]
    type_name: String,
    messages: u64,
    bytes: u64,
    first_s: f64,
    last_s: f64,
    rate_hz: Option<f64>,
    stamped: u64,
}

#[derive(Debug, Clone, Serialize)]
struct Stats {
    n: u64,
    mean_ms: f64,
    median_ms: f64,
    p95_ms: f64,
    max_ms: f64,
}

#[derive(Debug, Serialize)]
struct NodeTiming {
    node: &'static str,
    method: &'static str,
    inputs: Vec<String>,
    outputs: Vec<String>,
    input_messages: u64,
    output_messages: u64,
    /// Outputs with no input to measure from.
    unmatched_outputs: u64,
    /// 1:1 nodes: inputs whose stamp no output carries.
    unanswered_inputs: Option<u64>,
    lag: Option<Stats>,
    /// Accumulating nodes: from the first input after the previous output to the output.
    window: Option<Stats>,
    note: Option<String>,
}

#[derive(Debug, Serialize)]
struct BagSummary {
    path: String,
    files: u64,
    messages: u64,
    duration_s: f64,
    topics: Vec<TopicRow>,
    nodes: Vec<NodeTiming>,
    damage: Vec<String>,
}

#[derive(Debug, Serialize)]
struct Picture {
    name: &'static str,
    title: String,
    width: u32,
    height: u32,
    png_bytes: u64,
    note: String,
    #[serde(skip)]
    png: Vec<u8>,
}

#[derive(Debug, Serialize)]
struct Report {
    dir: String,
    html: String,
    inputs: Vec<InputRow>,
    segmentation: Section<Segmentation>,
    accuracy: Section<Accuracy>,
    pictures: Vec<Section<Picture>>,
    registration: Section<Registration>,
    reconstruction: Section<Reconstruction>,
    assets: Section<Assets>,
    lanes: Section<LaneAccuracy>,
    markings: Section<MarkingAccuracy>,
    bag: Section<BagSummary>,
    launch: Section<Value>,
}

pub fn run(a: ReportArgs) -> Result<()> {
    if !a.dir.is_dir() {
        bail!("output folder {} not found (tjy report --dir OUT: the demo's output folder)", a.dir.display());
    }
    let html_path = a.html.clone().unwrap_or_else(|| a.dir.join("report.html"));
    let report = gather(&a, &html_path);
    let page = html(&report);
    std::fs::write(&html_path, &page).with_context(|| format!("writing {}", html_path.display()))?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let missing: Vec<String> = report.inputs.iter().filter(|i| !i.found).map(|i| i.name.clone()).collect();
        println!("{}", json!({"html": html_path.display().to_string(), "bytes": page.len(), "missing": missing}));
    }
    Ok(())
}

fn file_size(p: &Path) -> u64 {
    std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)
}

fn gather(a: &ReportArgs, html_path: &Path) -> Report {
    let dir = &a.dir;
    let mut inputs = Vec::new();
    let mut input = |name: &str, what: &'static str| {
        let p = dir.join(name);
        inputs.push(InputRow { name: name.to_string(), found: p.exists(), bytes: file_size(&p), what });
    };
    input("fused.ply", "fused labelled cloud");
    input("fused.las", "fused labelled cloud (LAS)");
    input("fuser_report.json", "registration report");
    input("report.json", "reconstruction report");
    input("assets.json", "asset table");
    input("centerlines.json", "lane centre lines");
    for m in ["road", "markings", "buildings", "vegetation", "poles"] {
        input(&format!("{m}.obj"), "mesh (OBJ)");
    }
    input("scene.glb", "scene (glTF binary)");
    input("bag", "rosbag2 recording (MCAP)");
    input("launch.json", "launch report");

    let bag = bag_summary(dir);
    let (bag, bag_reports) = match bag {
        Ok((b, r)) => (Section::Ok(b), r),
        Err(e) => (Section::Missing(e), BTreeMap::new()),
    };
    let fused = read_fused(dir);
    let segmentation = Section::from_result(fused.as_ref().map_err(Clone::clone).map(|(f, c)| segmentation(f, c)));
    let accuracy = match (&a.truth, &fused) {
        (None, _) => Section::Missing("no truth folder given (--truth DIR)".into()),
        (Some(_), Err(e)) => Section::Missing(e.clone()),
        (Some(t), Ok((_, c))) => Section::from_result(accuracy(c, t)),
    };
    let mut pictures = Vec::new();
    match &fused {
        Ok((_, c)) => {
            pictures.push(Section::from_result(top_class(c)));
            pictures.push(Section::from_result(top_source(c)));
        }
        Err(e) => {
            pictures.push(Section::Missing(format!("top view by class: {e}")));
            pictures.push(Section::Missing(format!("top view by source: {e}")));
        }
    }
    pictures.push(Section::from_result(scene_picture(dir)));
    let registration = Section::from_result(registration(dir, bag_reports.get("/fuser/report"), a.truth.as_deref()));
    let reconstruction = Section::from_result(reconstruction(dir, bag_reports.get("/recon/report")));
    let assets = Section::from_result(assets(dir));
    // Lanes and markings are scored over the road the laser saw (one pass over the cloud).
    let (lanes, markings) = match (&a.truth, fused.as_ref().map_err(Clone::clone).and_then(|(_, c)| laser_ground(c))) {
        (None, _) => {
            let why = "no truth folder given (--truth DIR)";
            (Section::Missing(why.into()), Section::Missing(why.into()))
        }
        (Some(_), Err(e)) => (Section::Missing(e.clone()), Section::Missing(e)),
        (Some(t), Ok(ground)) => (
            Section::from_result(lane_accuracy(dir, &ground, t)),
            Section::from_result(marking_accuracy(dir, &ground, t)),
        ),
    };
    let launch = Section::from_result(read_json(&dir.join("launch.json")).map_err(|e| {
        if dir.join("launch.json").exists() {
            e
        } else {
            "no launch.json found (the graph's launch report)".into()
        }
    }));
    Report {
        dir: dir.display().to_string(),
        html: html_path.display().to_string(),
        inputs,
        segmentation,
        accuracy,
        pictures,
        registration,
        reconstruction,
        assets,
        lanes,
        markings,
        bag,
        launch,
    }
}

/// The centre lines of `dir/centerlines.json` scored against `truth/roads.json` over the
/// road the laser saw (`ground`, [`laser_ground`]).
fn lane_accuracy(dir: &Path, ground: &[[f64; 3]], truth: &Path) -> std::result::Result<LaneAccuracy, String> {
    let roads = truth.join("roads.json");
    if !roads.is_file() {
        return Err(format!("no true lanes: {} not found", roads.display()));
    }
    let true_lanes = tjy_reconstructor::lane_score::true_lanes(&read_json(&roads)?)?;
    let path = dir.join("centerlines.json");
    let Value::Array(list) = read_json(&path)? else {
        return Err(format!("{}: not a JSON array of lanes", path.display()));
    };
    let rec = list
        .iter()
        .enumerate()
        .map(|(i, l)| {
            tjy_reconstructor::lane_score::polyline(&l["points"])
                .ok_or(format!("{}: lane {i}'s 'points' is not an array of [x, y, z] points", path.display()))
        })
        .collect::<std::result::Result<Vec<_>, _>>()?;
    Ok(LaneAccuracy {
        truth_file: roads.display().to_string(),
        lanes: rec.len() as u64,
        score: tjy_reconstructor::lane_score::score(&rec, &true_lanes, ground),
    })
}

/// The road the laser saw: the fused cloud's laser points labelled road surface or
/// marking (every such point when the cloud does not say where its points came from).
fn laser_ground(c: &Cloud) -> std::result::Result<Vec<[f64; 3]>, String> {
    let labels = c.label.as_ref().ok_or("the fused cloud has no 'label' column")?;
    let from = column(c, "fused_from");
    Ok(c.xyz
        .iter()
        .zip(labels)
        .enumerate()
        .filter(|(i, (_, &l))| {
            (l == label::ROAD_SURFACE || l == label::ROAD_MARKING) && from.is_none_or(|f| f[*i] == 0.0)
        })
        .map(|(_, (p, _))| *p)
        .collect())
}

/// The marking meshes of `dir/markings.obj` scored against `truth/markings.json` over the
/// road the laser saw.
fn marking_accuracy(dir: &Path, ground: &[[f64; 3]], truth: &Path) -> std::result::Result<MarkingAccuracy, String> {
    use tjy_reconstructor::marking_score::{mesh_cells, score, true_markings, TruthRaster};
    let file = truth.join("markings.json");
    if !file.is_file() {
        return Err(format!("no true markings: {} not found", file.display()));
    }
    let truth_markings = true_markings(&read_json(&file)?).map_err(|e| format!("{}: {e}", file.display()))?;
    let obj = dir.join("markings.obj");
    let mesh = render::read_obj(&obj).map_err(|e| format!("{e:#}"))?;
    let mesh = tjy_reconstructor::Mesh { vertices: mesh.vertices, triangles: mesh.triangles };
    let raster = TruthRaster::new(&truth_markings, ground);
    Ok(MarkingAccuracy { truth_file: file.display().to_string(), score: score(&mesh_cells(&mesh), &raster) })
}

fn read_json(p: &Path) -> std::result::Result<Value, String> {
    let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("{}: not JSON: {e}", p.display()))
}

// ---- the fused cloud ---------------------------------------------------------------------

fn read_fused(dir: &Path) -> std::result::Result<(String, Cloud), String> {
    for name in ["fused.ply", "fused.las", "fused.laz", "fused.pcd"] {
        let p = dir.join(name);
        if p.is_file() {
            return tjy_cloud::read(&p).map(|c| (name.to_string(), c)).map_err(|e| format!("{name}: {e}"));
        }
    }
    Err("no fused cloud found (fused.ply / fused.las)".into())
}

fn column<'a>(c: &'a Cloud, name: &str) -> Option<&'a [f64]> {
    c.extra(name).map(|e| e.values.as_slice()).filter(|v| v.len() == c.len())
}

fn segmentation(file: &str, c: &Cloud) -> Segmentation {
    let conf = column(c, "confidence");
    let from = column(c, "fused_from");
    let labels = c.label.as_ref().filter(|l| l.len() == c.len());
    let mut n = [0u64; 8];
    let mut laser = [0u64; 8];
    let mut uav = [0u64; 8];
    let mut conf_sum = [0f64; 8];
    let mut conf_n = [0u64; 8];
    for i in 0..c.len() {
        let k = labels.map(|l| (l[i] as usize).min(7)).unwrap_or(7);
        n[k] += 1;
        if let Some(v) = from.map(|f| f[i]) {
            if v == 0.0 {
                laser[k] += 1;
            } else if v == 1.0 {
                uav[k] += 1;
            }
        }
        if let Some(v) = conf.map(|cf| cf[i]).filter(|v| v.is_finite()) {
            conf_sum[k] += v;
            conf_n[k] += 1;
        }
    }
    let total = c.len().max(1) as f64;
    let mut classes = Vec::new();
    for k in 0..8 {
        if k == 7 && n[7] == 0 {
            continue;
        }
        let name = if k < 7 { label::NAMES[k].to_string() } else { "other".to_string() };
        classes.push(ClassRow {
            label: if k < 7 { k as u8 } else { 255 },
            name,
            points: n[k],
            share: n[k] as f64 / total,
            mean_confidence: (conf_n[k] > 0).then(|| conf_sum[k] / conf_n[k] as f64),
            laser: laser[k],
            uav: uav[k],
        });
    }
    Segmentation {
        file: file.to_string(),
        points: c.len() as u64,
        has_label: labels.is_some(),
        has_confidence: conf.is_some(),
        has_source: from.is_some(),
        laser: laser.iter().sum(),
        uav: uav.iter().sum(),
        classes,
    }
}

/// `t_map_uavmap` of a test world's `uav_cloud_transform.json`.
fn uav_transform(truth: &Path) -> Option<[[f64; 4]; 4]> {
    let v = read_json(&truth.join("uav_cloud_transform.json")).ok()?;
    let rows = v["t_map_uavmap"].as_array()?;
    let mut m = [[0.0; 4]; 4];
    for (i, r) in rows.iter().take(4).enumerate() {
        for (j, x) in r.as_array()?.iter().take(4).enumerate() {
            m[i][j] = x.as_f64()?;
        }
    }
    Some(m)
}

fn accuracy(c: &Cloud, truth: &Path) -> std::result::Result<Accuracy, String> {
    let labels = c.label.as_ref().filter(|l| l.len() == c.len()).ok_or("the fused cloud has no label column")?;
    let entries = std::fs::read_dir(truth).map_err(|e| format!("truth folder {}: {e}", truth.display()))?;
    let mut names: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let ext = p.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
            p.is_file() && matches!(ext.as_str(), "ply" | "las" | "laz" | "pcd")
        })
        .collect();
    names.sort();
    let mut pts: Vec<[f64; 3]> = Vec::new();
    let mut tl: Vec<u8> = Vec::new();
    let mut files = Vec::new();
    for p in &names {
        let Ok(t) = tjy_cloud::read(p) else { continue };
        let Some(l) = t.label.as_ref().filter(|l| l.len() == t.len()) else { continue };
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let m = if name == "uav_cloud.ply" { uav_transform(truth) } else { None };
        let before = pts.len();
        for (q, &lab) in t.xyz.iter().zip(l) {
            if lab > 6 || !q.iter().all(|v| v.is_finite()) {
                continue;
            }
            let q = match &m {
                Some(m) => std::array::from_fn(|r| m[r][0] * q[0] + m[r][1] * q[1] + m[r][2] * q[2] + m[r][3]),
                None => *q,
            };
            pts.push(q);
            tl.push(lab);
        }
        files.push(TruthFile { name, points: (pts.len() - before) as u64, moved_to_map: m.is_some() });
    }
    if pts.is_empty() {
        return Err(format!("no labelled cloud in the truth folder {}", truth.display()));
    }
    let tree = KdTree::from_f64(&pts);
    let truth_of: Vec<Option<u8>> = c
        .xyz
        .par_iter()
        .map(|p| tree.nearest_within(tree.to_local(*p), MATCH_RADIUS_M as f32).map(|n| tl[n.index as usize]))
        .collect();
    let from = column(c, "fused_from");
    let mut confusion = vec![vec![0u64; 8]; 7];
    let mut src = [(0u64, 0u64, 0u64); 2];
    for (i, t) in truth_of.iter().enumerate() {
        let s = from.map(|f| f[i]).filter(|v| *v == 0.0 || *v == 1.0).map(|v| v as usize);
        if let Some(s) = s {
            src[s].0 += 1;
        }
        let Some(t) = *t else { continue };
        let p = (labels[i] as usize).min(7);
        confusion[t as usize][p] += 1;
        if let Some(s) = s {
            src[s].1 += 1;
            src[s].2 += u64::from(p == t as usize);
        }
    }
    let matched: u64 = confusion.iter().flatten().sum();
    let correct: u64 = (0..7).map(|k| confusion[k][k]).sum();
    let mut classes = Vec::new();
    let mut ious = Vec::new();
    for (k, row) in confusion.iter().enumerate() {
        let truth_n: u64 = row.iter().sum();
        let pred_n: u64 = confusion.iter().map(|r| r[k]).sum();
        let tp = row[k];
        let union = truth_n + pred_n - tp;
        let iou = (union > 0).then(|| tp as f64 / union as f64);
        if let Some(v) = iou {
            ious.push(v);
        }
        classes.push(IouRow { name: label::NAMES[k].to_string(), truth: truth_n, predicted: pred_n, tp, iou });
    }
    let ratio = |a: u64, b: u64| (b > 0).then(|| a as f64 / b as f64);
    Ok(Accuracy {
        truth_dir: truth.display().to_string(),
        truth_files: files,
        radius_m: MATCH_RADIUS_M,
        points: c.len() as u64,
        matched,
        oa: ratio(correct, matched),
        miou: (!ious.is_empty()).then(|| ious.iter().sum::<f64>() / ious.len() as f64),
        classes,
        confusion,
        by_source: if from.is_some() {
            vec![
                SourceAccuracy { source: "laser", points: src[0].0, matched: src[0].1, oa: ratio(src[0].2, src[0].1) },
                SourceAccuracy { source: "UAV", points: src[1].0, matched: src[1].1, oa: ratio(src[1].2, src[1].1) },
            ]
        } else {
            Vec::new()
        },
    })
}

// ---- pictures -----------------------------------------------------------------------------

fn picture(
    name: &'static str,
    title: &str,
    img: &image::RgbImage,
    note: String,
) -> std::result::Result<Picture, String> {
    let png = render::png_bytes(img).map_err(|e| format!("{title}: {e:#}"))?;
    Ok(Picture {
        name,
        title: title.to_string(),
        width: img.width(),
        height: img.height(),
        png_bytes: png.len() as u64,
        note,
        png,
    })
}

const TOP_PX: u32 = 1100;

fn top_class(c: &Cloud) -> std::result::Result<Picture, String> {
    let l = c.label.as_ref().filter(|l| l.len() == c.len()).ok_or("top view by class: no label column")?;
    let img =
        render::top_view(&c.xyz, |i| render::class_colour(l[i]), TOP_PX).ok_or("top view by class: no finite point")?;
    picture("top_class", "Top view by class", &img, "the highest point per pixel, north up, class colours".into())
}

fn top_source(c: &Cloud) -> std::result::Result<Picture, String> {
    let f = column(c, "fused_from").ok_or("top view by source: no fused_from column")?;
    let img = render::top_view(
        &c.xyz,
        |i| if f[i] == 1.0 { render::SOURCE_COLOURS[1] } else { render::SOURCE_COLOURS[0] },
        TOP_PX,
    )
    .ok_or("top view by source: no finite point")?;
    picture("top_source", "Top view by source", &img, "the highest point per pixel: laser blue, UAV orange".into())
}

fn scene_picture(dir: &Path) -> std::result::Result<Picture, String> {
    let mut meshes = Vec::new();
    let mut used = Vec::new();
    let mut errors = Vec::new();
    for m in ["road", "buildings", "vegetation", "poles", "markings"] {
        let p = dir.join(format!("{m}.obj"));
        if !p.is_file() {
            continue;
        }
        match render::read_obj(&p) {
            Ok(mesh) => {
                used.push(format!("{m}.obj ({} triangles)", mesh.triangles.len()));
                meshes.push(mesh);
            }
            Err(e) => errors.push(format!("{m}.obj: {e:#}")),
        }
    }
    if meshes.is_empty() && dir.join("scene.glb").is_file() {
        match render::read_glb(&dir.join("scene.glb")) {
            Ok(ms) => {
                let n: usize = ms.iter().map(|m| m.triangles.len()).sum();
                let names: Vec<&str> = ms.iter().map(|m| m.name.as_str()).collect();
                used.push(format!("scene.glb (meshes {}; {n} triangles)", names.join(", ")));
                meshes = ms;
            }
            Err(e) => errors.push(format!("scene.glb: {e:#}")),
        }
    }
    if meshes.is_empty() {
        let why = if errors.is_empty() { "no meshes found (*.obj, scene.glb)".to_string() } else { errors.join("; ") };
        return Err(format!("rendered scene: {why}"));
    }
    let view = render::View::default();
    let img = render::render_scene(&meshes, view).ok_or("rendered scene: the meshes have no finite triangle")?;
    let mut note = format!(
        "software rasteriser: orthographic view from azimuth {}° (from +x, counter-clockwise), {}° above the horizon; z-buffer, flat Lambert shading, 2×2 supersampling; from {}",
        view.azimuth_deg,
        view.elevation_deg,
        used.join(", ")
    );
    if !errors.is_empty() {
        let _ = write!(note, "; unreadable: {}", errors.join("; "));
    }
    picture("scene", "Rendered scene", &img, note)
}

// ---- registration ------------------------------------------------------------------------

type Rigid = (nalgebra::Matrix3<f64>, nalgebra::Vector3<f64>);

/// Rotation and translation of a transform given as rows (3×4 or 4×4); `None` for fewer.
fn rigid(rows: &[Vec<f64>]) -> Option<Rigid> {
    if rows.len() < 3 || rows.iter().take(3).any(|r| r.len() < 4) {
        return None;
    }
    let rot = nalgebra::Matrix3::from_fn(|i, j| rows[i][j]);
    Some((rot, nalgebra::Vector3::new(rows[0][3], rows[1][3], rows[2][3])))
}

/// The angle of a rotation matrix (°).
fn angle_deg(r: &nalgebra::Matrix3<f64>) -> f64 {
    ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

/// The estimated `target_from_source` against the truth (4×4 rows), at `at`.
fn registration_error((re, te): &Rigid, truth: &[[f64; 4]; 4], at: [f64; 3]) -> RegistrationError {
    let rt = nalgebra::Matrix3::from_fn(|i, j| truth[i][j]);
    let tt = nalgebra::Vector3::new(truth[0][3], truth[1][3], truth[2][3]);
    let p = nalgebra::Vector3::from(at);
    // Where each transform puts the centroid, and the rotation between them.
    let moved = (re * p + te) - (rt * p + tt);
    RegistrationError { rotation_deg: angle_deg(&(rt.transpose() * re)), translation_m: moved.norm(), at }
}

/// The centroid of the test world's source cloud (`uav_cloud.ply`, in the source frame).
fn source_centroid(truth: &Path) -> Option<[f64; 3]> {
    let c = tjy_cloud::read(&truth.join("uav_cloud.ply")).ok()?;
    if c.xyz.is_empty() {
        return None;
    }
    let mut sum = [0.0f64; 3];
    for p in &c.xyz {
        for k in 0..3 {
            sum[k] += p[k];
        }
    }
    Some(sum.map(|x| x / c.xyz.len() as f64))
}

fn registration(
    dir: &Path,
    from_bag: Option<&String>,
    truth: Option<&Path>,
) -> std::result::Result<Registration, String> {
    let p = dir.join("fuser_report.json");
    let (from, v) = if p.is_file() {
        ("fuser_report.json".to_string(), read_json(&p)?)
    } else if let Some(text) = from_bag {
        let v = serde_json::from_str(text).map_err(|e| format!("bag /fuser/report: not JSON: {e}"))?;
        ("the bag's last /fuser/report".to_string(), v)
    } else {
        return Err("no fuser_report.json found (nor a /fuser/report message in a bag)".into());
    };
    let transform = v.get("transform_target_from_source").cloned().filter(|t| t.is_array());
    let m: Option<Vec<Vec<f64>>> = transform.as_ref().and_then(|t| {
        t.as_array()?.iter().map(|r| r.as_array().map(|r| r.iter().filter_map(Value::as_f64).collect())).collect()
    });
    let est = m.as_deref().and_then(rigid);
    let (rotation_deg, translation_m) = est.as_ref().map(|(r, t)| (angle_deg(r), t.norm())).unzip();
    let error_vs_truth = match (&est, truth.and_then(|t| Some((uav_transform(t)?, source_centroid(t)?)))) {
        (Some(e), Some((t, at))) => Some(registration_error(e, &t, at)),
        _ => None,
    };
    let steps: Vec<FineStep> = v["fine"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|s| FineStep {
            class: s["class"].as_str().unwrap_or("?").to_string(),
            method: s["method"].as_str().unwrap_or("?").to_string(),
            iterations: s["iterations"].as_u64().unwrap_or(0),
            converged: s["converged"].as_bool().unwrap_or(false),
            rmse_m: s["rmse_m"].as_f64(),
            fitness: s["fitness"].as_f64(),
            source_points: s["source_points"].as_u64().unwrap_or(0),
            target_points: s["target_points"].as_u64().unwrap_or(0),
            curve_m: s["curve_m"]
                .as_array()
                .map(|c| c.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect())
                .unwrap_or_default(),
        })
        .collect();
    let series: Vec<(String, Vec<f64>)> =
        steps.iter().map(|s| (format!("{} ({})", s.class, s.method), s.curve_m.clone())).collect();
    let chart = render::line_chart(&series, "iteration", "RMSE (m)");
    Ok(Registration {
        from,
        degenerate: v["degenerate"].as_bool().unwrap_or(false),
        reason: v["reason"].as_str().map(str::to_string),
        rotation_deg,
        translation_m,
        error_vs_truth,
        transform,
        coarse: v.get("coarse").cloned().unwrap_or(Value::Null),
        steps,
        timings_s: v.get("timings_s").cloned().unwrap_or(Value::Null),
        points: v.get("points").cloned().unwrap_or(Value::Null),
        chart,
    })
}

// ---- reconstruction and assets -------------------------------------------------------------

/// Every leaf of `v` as (`a.b[2].c`, value).
fn flatten(v: &Value, prefix: &str, out: &mut Vec<(String, Value)>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                let p = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(x, &p, out);
            }
        }
        Value::Array(a) if a.iter().any(|x| x.is_object() || x.is_array()) => {
            for (i, x) in a.iter().enumerate() {
                flatten(x, &format!("{prefix}[{i}]"), out);
            }
        }
        other => out.push((prefix.to_string(), other.clone())),
    }
}

fn reconstruction(dir: &Path, from_bag: Option<&String>) -> std::result::Result<Reconstruction, String> {
    let p = dir.join("report.json");
    let (from, report) = if p.is_file() {
        ("report.json".to_string(), read_json(&p)?)
    } else if let Some(text) = from_bag {
        let v = serde_json::from_str(text).map_err(|e| format!("bag /recon/report: not JSON: {e}"))?;
        ("the bag's last /recon/report".to_string(), v)
    } else {
        return Err("no report.json found (nor a /recon/report message in a bag)".into());
    };
    let mut leaves = Vec::new();
    flatten(&report, "", &mut leaves);
    let errors = leaves
        .into_iter()
        .filter(|(k, _)| {
            let k = k.to_ascii_lowercase();
            k.contains("error") || k.contains("rmse") || k.contains("residual")
        })
        .collect();
    Ok(Reconstruction { from, report, errors })
}

fn assets(dir: &Path) -> std::result::Result<Assets, String> {
    let p = dir.join("assets.json");
    if !p.is_file() {
        return Err("no assets.json found".into());
    }
    let v = read_json(&p)?;
    let list = v.as_array().ok_or("assets.json: not an array")?;
    let mut rows: BTreeMap<(String, String), u64> = BTreeMap::new();
    let mut templates: BTreeMap<String, u64> = BTreeMap::new();
    for a in list {
        let class = match &a["class"] {
            Value::String(c) => c.clone(),
            Value::Number(n) => n
                .as_u64()
                .and_then(|k| label::NAMES.get(k as usize))
                .map(|c| c.to_string())
                .unwrap_or_else(|| n.to_string()),
            _ => "?".to_string(),
        };
        let kind = a["type"].as_str().unwrap_or("?").to_string();
        *rows.entry((class, kind)).or_default() += 1;
        if let Some(t) = a["template"].as_str() {
            *templates.entry(t.to_string()).or_default() += 1;
        }
    }
    let cl = dir.join("centerlines.json");
    let centerlines = if cl.is_file() {
        Some(match read_json(&cl) {
            Ok(Value::Array(a)) => format!("{} lanes", a.len()),
            Ok(Value::Object(o)) => match o.get("lanes").and_then(Value::as_array) {
                Some(l) => format!("{} lanes", l.len()),
                None => format!("{} keys", o.len()),
            },
            Ok(_) => "present".to_string(),
            Err(e) => e,
        })
    } else {
        None
    };
    Ok(Assets {
        total: list.len() as u64,
        rows: rows.into_iter().map(|((class, kind), count)| AssetRow { class, kind, count }).collect(),
        templates,
        centerlines,
    })
}

// ---- the bag -----------------------------------------------------------------------------

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// One output per input, the output carrying the input's header stamp.
    Stamp,
    /// Inputs gathered, then one output.
    Accumulate,
}

struct NodeSpec {
    node: &'static str,
    inputs: &'static [&'static str],
    /// Tried in order: the first pattern with messages gives the outputs measured.
    outputs: &'static [&'static str],
    mode: Mode,
}

/// The demo graph's nodes and their topics (a pattern ending in `/` is a prefix).
const NODES: &[NodeSpec] = &[
    NodeSpec { node: "lidar_ingest", inputs: &["/ips2/"], outputs: &["/lidar/cloud"], mode: Mode::Accumulate },
    NodeSpec {
        node: "segmenter (laser)",
        inputs: &["/lidar/cloud"],
        outputs: &["/lidar/cloud_labeled"],
        mode: Mode::Stamp,
    },
    NodeSpec { node: "segmenter (UAV)", inputs: &["/uav/cloud"], outputs: &["/uav/cloud_labeled"], mode: Mode::Stamp },
    NodeSpec {
        node: "fuser",
        inputs: &["/lidar/cloud_labeled", "/uav/cloud_labeled"],
        outputs: &["/fused/cloud_labeled", "/fuser/report"],
        mode: Mode::Accumulate,
    },
    NodeSpec {
        node: "reconstructor",
        inputs: &["/fused/cloud_labeled"],
        outputs: &["/recon/report", "/recon/"],
        mode: Mode::Accumulate,
    },
];

fn topic_matches(pattern: &str, topic: &str) -> bool {
    if topic.ends_with("/_chunks") {
        return false;
    }
    if pattern.ends_with('/') {
        topic.starts_with(pattern)
    } else {
        topic == pattern
    }
}

struct Msg {
    topic: usize,
    log_ns: u64,
    stamp_ns: Option<i64>,
}

fn stats(mut ms: Vec<f64>) -> Option<Stats> {
    if ms.is_empty() {
        return None;
    }
    ms.sort_by(f64::total_cmp);
    let n = ms.len();
    let rank = |q: f64| ms[((q * n as f64).ceil() as usize).clamp(1, n) - 1];
    Some(Stats {
        n: n as u64,
        mean_ms: ms.iter().sum::<f64>() / n as f64,
        median_ms: rank(0.5),
        p95_ms: rank(0.95),
        max_ms: ms[n - 1],
    })
}

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

fn node_timing(spec: &NodeSpec, topics: &[String], msgs: &[Msg]) -> NodeTiming {
    let in_set: Vec<usize> =
        (0..topics.len()).filter(|&t| spec.inputs.iter().any(|p| topic_matches(p, &topics[t]))).collect();
    let has = |t: usize| msgs.iter().any(|m| m.topic == t);
    let out_set: Vec<usize> = spec
        .outputs
        .iter()
        .map(|p| (0..topics.len()).filter(|&t| topic_matches(p, &topics[t]) && has(t)).collect::<Vec<_>>())
        .find(|s| !s.is_empty())
        .unwrap_or_default();
    let ins: Vec<&Msg> = msgs.iter().filter(|m| in_set.contains(&m.topic)).collect();
    let outs: Vec<&Msg> = msgs.iter().filter(|m| out_set.contains(&m.topic)).collect();
    let mut t = NodeTiming {
        node: spec.node,
        method: match spec.mode {
            Mode::Stamp => "1:1 by header stamp",
            Mode::Accumulate => "accumulate, then publish",
        },
        inputs: in_set.iter().map(|&i| topics[i].clone()).collect(),
        outputs: out_set.iter().map(|&i| topics[i].clone()).collect(),
        input_messages: ins.len() as u64,
        output_messages: outs.len() as u64,
        unmatched_outputs: 0,
        unanswered_inputs: None,
        lag: None,
        window: None,
        note: None,
    };
    if outs.is_empty() || ins.is_empty() {
        let missing = |pats: &[&str]| pats.join(", ");
        t.note = Some(match (ins.is_empty(), outs.is_empty()) {
            (true, true) => format!("neither {} nor {} in the bag", missing(spec.inputs), missing(spec.outputs)),
            (true, false) => format!("no input ({}) in the bag", missing(spec.inputs)),
            _ => format!("no output ({}) in the bag", missing(spec.outputs)),
        });
        return t;
    }
    match spec.mode {
        Mode::Stamp => {
            let mut by_stamp: BTreeMap<i64, Vec<u64>> = BTreeMap::new();
            for m in &ins {
                if let Some(s) = m.stamp_ns {
                    by_stamp.entry(s).or_default().push(m.log_ns);
                }
            }
            for v in by_stamp.values_mut() {
                v.sort_unstable();
            }
            let mut lags = Vec::new();
            let mut answered = std::collections::BTreeSet::new();
            for o in &outs {
                let found = o.stamp_ns.and_then(|s| {
                    let v = by_stamp.get(&s)?;
                    let k = v.partition_point(|&l| l <= o.log_ns);
                    (k > 0).then(|| (s, v[k - 1]))
                });
                match found {
                    Some((s, l)) => {
                        answered.insert(s);
                        lags.push(ms(o.log_ns - l));
                    }
                    None => t.unmatched_outputs += 1,
                }
            }
            t.unanswered_inputs =
                Some(ins.iter().filter(|m| m.stamp_ns.is_none_or(|s| !answered.contains(&s))).count() as u64);
            t.lag = stats(lags);
            if t.lag.is_none() {
                t.note = Some("no output carries the header stamp of an earlier input".into());
            }
        }
        Mode::Accumulate => {
            let mut in_log: Vec<u64> = ins.iter().map(|m| m.log_ns).collect();
            in_log.sort_unstable();
            let mut out_log: Vec<u64> = outs.iter().map(|m| m.log_ns).collect();
            out_log.sort_unstable();
            let (mut lags, mut windows) = (Vec::new(), Vec::new());
            let mut prev: Option<u64> = None;
            for &o in &out_log {
                let k = in_log.partition_point(|&l| l <= o);
                if k == 0 {
                    t.unmatched_outputs += 1;
                } else {
                    lags.push(ms(o - in_log[k - 1]));
                    let j = prev.map(|p| in_log.partition_point(|&l| l <= p)).unwrap_or(0);
                    if j < k {
                        windows.push(ms(o - in_log[j]));
                    }
                }
                prev = Some(o);
            }
            t.lag = stats(lags);
            t.window = stats(windows);
        }
    }
    t
}

/// Whether a schema's root message starts with a `std_msgs/Header`.
fn starts_with_header(type_name: &str, text: &str) -> bool {
    use tjy_msgs::dynamic::{BaseType, Schema};
    let Ok(s) = Schema::parse(type_name, text) else { return false };
    match s.root().fields.first() {
        Some(f) => match f.ty.base {
            BaseType::Message(i) => s.types().get(i).is_some_and(|t| t.name == "std_msgs/Header"),
            BaseType::Primitive(_) => false,
        },
        None => false,
    }
}

fn stamp_of(cdr: &[u8]) -> Option<i64> {
    use tjy_msgs::cdr::CdrReader;
    use tjy_msgs::Cdr;
    let mut r = CdrReader::with_header(cdr).ok()?;
    tjy_msgs::Header::decode(&mut r).ok().map(|h| h.stamp.as_nanos())
}

/// The topics whose last message (a `std_msgs/String` of JSON) stands in for a missing
/// report file.
const REPORT_TOPICS: [&str; 2] = ["/fuser/report", "/recon/report"];

type BagOut = (BagSummary, BTreeMap<String, String>);

fn bag_summary(dir: &Path) -> std::result::Result<BagOut, String> {
    let path = ["bag", "bag.mcap"].iter().map(|n| dir.join(n)).find(|p| p.exists()).ok_or("no bag found (bag/)")?;
    let reader = tjy_graph::bag::BagReader::open(&path).map_err(|e| format!("bag unreadable: {e}"))?;
    let mut topics: Vec<String> = Vec::new();
    let mut topic_index: BTreeMap<String, usize> = BTreeMap::new();
    let mut header_of: BTreeMap<(usize, u16), (bool, String)> = BTreeMap::new();
    let mut msgs = Vec::new();
    let mut bytes: BTreeMap<usize, u64> = BTreeMap::new();
    let mut types: BTreeMap<usize, String> = BTreeMap::new();
    let mut reports: BTreeMap<String, (u64, String)> = BTreeMap::new();
    let mut stream = reader.messages();
    for m in stream.by_ref() {
        let key = (m.file_index, m.channel_id);
        let (stamped, ty) = header_of
            .entry(key)
            .or_insert_with(|| {
                let f = reader.files.get(m.file_index);
                let schema = f.and_then(|f| f.channels.get(&m.channel_id)).and_then(|c| f?.schemas.get(&c.schema_id));
                match schema {
                    Some(s) => (starts_with_header(&s.name, &s.text), s.name.clone()),
                    None => (false, String::new()),
                }
            })
            .clone();
        let topic = m.topic.to_string();
        let next = topics.len();
        let ti = *topic_index.entry(topic.clone()).or_insert_with(|| {
            topics.push(topic.clone());
            next
        });
        types.entry(ti).or_insert(ty);
        *bytes.entry(ti).or_default() += m.data.len() as u64;
        let stamp_ns = if stamped { stamp_of(&m.data) } else { None };
        if REPORT_TOPICS.contains(&topic.as_str()) && reports.get(&topic).is_none_or(|(t, _)| m.log_time_ns >= *t) {
            if let Ok(s) = tjy_msgs::StringMsg::from_cdr(&m.data) {
                reports.insert(topic.clone(), (m.log_time_ns, s.data));
            }
        }
        msgs.push(Msg { topic: ti, log_ns: m.log_time_ns, stamp_ns });
    }
    let mut damage = stream.damage().regions;
    damage.extend(reader.damage().regions);
    damage.sort();
    damage.dedup();
    let start = msgs.iter().map(|m| m.log_ns).min().unwrap_or(0);
    let end = msgs.iter().map(|m| m.log_ns).max().unwrap_or(0);
    let mut rows = Vec::new();
    for (name, &ti) in &topic_index {
        let mine: Vec<&Msg> = msgs.iter().filter(|m| m.topic == ti).collect();
        let first = mine.iter().map(|m| m.log_ns).min().unwrap_or(start);
        let last = mine.iter().map(|m| m.log_ns).max().unwrap_or(start);
        let span = (last - first) as f64 / 1e9;
        rows.push(TopicRow {
            topic: name.clone(),
            type_name: types.get(&ti).cloned().unwrap_or_default(),
            messages: mine.len() as u64,
            bytes: bytes.get(&ti).copied().unwrap_or(0),
            first_s: (first - start) as f64 / 1e9,
            last_s: (last - start) as f64 / 1e9,
            rate_hz: (mine.len() > 1 && span > 0.0).then(|| (mine.len() - 1) as f64 / span),
            stamped: mine.iter().filter(|m| m.stamp_ns.is_some()).count() as u64,
        });
    }
    let nodes = NODES.iter().map(|s| node_timing(s, &topics, &msgs)).collect();
    let summary = BagSummary {
        path: path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        files: reader.files.len() as u64,
        messages: msgs.len() as u64,
        duration_s: (end - start) as f64 / 1e9,
        topics: rows,
        nodes,
        damage,
    };
    Ok((summary, reports.into_iter().map(|(k, (_, v))| (k, v)).collect()))
}

// ---- HTML ----------------------------------------------------------------------------------

const CSS: &str = "body{font-family:-apple-system,'Segoe UI',Helvetica,Arial,sans-serif;margin:24px auto;max-width:1180px;color:#222;background:#fff;padding:0 16px}\
h1{font-size:26px;border-bottom:3px solid #1f77b4;padding-bottom:6px}\
h2{font-size:20px;margin-top:34px;border-bottom:1px solid #ccc;padding-bottom:4px}\
h3{font-size:16px;margin:18px 0 6px}\
table{border-collapse:collapse;margin:8px 0 12px;font-size:13px}\
th,td{border:1px solid #d0d0d0;padding:3px 8px;text-align:right}\
th{background:#eef2f7}td.l,th.l{text-align:left}\
.missing{color:#a33;background:#fdf0f0;border-left:4px solid #c44;padding:6px 10px}\
.note{color:#555;font-size:13px}\
.sw{display:inline-block;width:12px;height:12px;border:1px solid #555;vertical-align:middle;margin-right:4px}\
.ok{color:#2a7a2a}.bad{color:#b22}\
figure{margin:10px 0 18px}figure img{max-width:100%;border:1px solid #bbb}figcaption{font-size:13px;color:#444}\
pre{background:#f6f6f6;padding:8px;font-size:12px;overflow:auto}\
nav a{margin-right:12px}";

/// Sections of the page: (id, title).
pub const SECTIONS: [(&str, &str); 10] = [
    ("inputs", "Inputs"),
    ("segmentation", "Segmentation"),
    ("pictures", "Pictures"),
    ("accuracy", "Label accuracy"),
    ("registration", "Registration"),
    ("reconstruction", "Reconstruction"),
    ("assets", "Assets"),
    ("timings", "Node timings"),
    ("topics", "Topics"),
    ("launch", "Launch"),
];

fn f(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        "–".into()
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map(|v| f(v, digits)).unwrap_or_else(|| "–".into())
}

fn pct(v: Option<f64>) -> String {
    v.map(|v| format!("{:.2} %", 100.0 * v)).unwrap_or_else(|| "–".into())
}

/// Thousands separated with thin spaces.
fn int(v: u64) -> String {
    let s = v.to_string();
    let mut out = String::new();
    for (i, ch) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push('\u{2009}');
        }
        out.push(ch);
    }
    out
}

fn json_cell(v: &Value) -> String {
    match v {
        Value::Number(n) => match (n.as_u64(), n.as_f64()) {
            (Some(u), _) => int(u),
            (None, Some(x)) if x.fract() != 0.0 => {
                let a = x.abs();
                if a != 0.0 && !(1e-3..1e6).contains(&a) {
                    format!("{x:.4e}")
                } else {
                    format!("{x:.4}")
                }
            }
            _ => n.to_string(),
        },
        Value::String(s) => esc(s),
        Value::Null => "–".into(),
        other => esc(&other.to_string()),
    }
}

fn missing(h: &mut String, why: &str) {
    let _ = write!(h, r#"<p class="missing">{}</p>"#, esc(why));
}

fn section(h: &mut String, id: &str) {
    let title = SECTIONS.iter().find(|s| s.0 == id).map(|s| s.1).unwrap_or(id);
    let _ = write!(h, r#"<h2 id="{id}">{}</h2>"#, esc(title));
}

/// A two-column table of (key, value) rows.
fn kv_table(h: &mut String, head: (&str, &str), rows: &[(String, String)]) {
    let _ = write!(h, r#"<table><tr><th class="l">{}</th><th>{}</th></tr>"#, esc(head.0), esc(head.1));
    for (k, v) in rows {
        let _ = write!(h, r#"<tr><td class="l">{}</td><td>{v}</td></tr>"#, esc(k));
    }
    h.push_str("</table>");
}

fn json_kv(v: &Value) -> Vec<(String, String)> {
    let mut leaves = Vec::new();
    flatten(v, "", &mut leaves);
    leaves.into_iter().map(|(k, v)| (k, json_cell(&v))).collect()
}

fn html(r: &Report) -> String {
    let mut h = String::with_capacity(1 << 20);
    let _ = write!(
        h,
        r#"<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>tjyroad report: {}</title><style>{CSS}</style></head><body><h1>tjyroad demo report</h1><p class="note">Output folder <code>{}</code>; written by <code>tjy report</code> {} (no script, no network: everything is in this file).</p><nav>"#,
        esc(&r.dir),
        esc(&r.dir),
        env!("CARGO_PKG_VERSION")
    );
    for (id, title) in SECTIONS {
        let _ = write!(h, r##"<a href="#{id}">{}</a>"##, esc(title));
    }
    h.push_str("</nav>");

    section(&mut h, "inputs");
    h.push_str(r#"<table><tr><th class="l">file</th><th class="l">what</th><th>found</th><th>bytes</th></tr>"#);
    for i in &r.inputs {
        let found = if i.found { r#"<span class="ok">yes</span>"# } else { r#"<span class="bad">no</span>"# };
        let _ = write!(
            h,
            r#"<tr><td class="l">{}</td><td class="l">{}</td><td>{found}</td><td>{}</td></tr>"#,
            esc(&i.name),
            i.what,
            int(i.bytes)
        );
    }
    h.push_str("</table>");

    section(&mut h, "segmentation");
    match &r.segmentation {
        Section::Missing(why) => missing(&mut h, why),
        Section::Ok(s) => html_segmentation(&mut h, s),
    }

    section(&mut h, "pictures");
    for p in &r.pictures {
        match p {
            Section::Missing(why) => missing(&mut h, why),
            Section::Ok(p) => {
                let _ = write!(
                    h,
                    r#"<figure id="pic-{}"><h3>{}</h3><img alt="{}" width="{}" height="{}" src="data:image/png;base64,{}"><figcaption>{}</figcaption></figure>"#,
                    p.name,
                    esc(&p.title),
                    esc(&p.title),
                    p.width,
                    p.height,
                    render::base64(&p.png),
                    esc(&p.note)
                );
                if p.name == "top_class" {
                    h.push_str("<p>");
                    for k in 0..7u8 {
                        let _ = write!(
                            h,
                            r#"<span class="sw" style="background:{}"></span>{} &nbsp; "#,
                            render::hex(render::class_colour(k)),
                            label::NAMES[k as usize]
                        );
                    }
                    h.push_str("</p>");
                }
            }
        }
    }

    section(&mut h, "accuracy");
    match &r.accuracy {
        Section::Missing(why) => missing(&mut h, why),
        Section::Ok(a) => html_accuracy(&mut h, a),
    }

    section(&mut h, "registration");
    match &r.registration {
        Section::Missing(why) => missing(&mut h, why),
        Section::Ok(g) => html_registration(&mut h, g),
    }

    section(&mut h, "reconstruction");
    match &r.reconstruction {
        Section::Missing(why) => missing(&mut h, why),
        Section::Ok(x) => html_reconstruction(&mut h, x),
    }

    section(&mut h, "assets");
    match &r.assets {
        Section::Missing(why) => missing(&mut h, why),
        Section::Ok(a) => {
            let _ = write!(h, "<p>{} assets in <code>assets.json</code>.</p>", int(a.total));
            h.push_str(r#"<table><tr><th class="l">class</th><th class="l">type</th><th>count</th></tr>"#);
            for row in &a.rows {
                let _ = write!(
                    h,
                    r#"<tr><td class="l">{}</td><td class="l">{}</td><td>{}</td></tr>"#,
                    esc(&row.class),
                    esc(&row.kind),
                    int(row.count)
                );
            }
            h.push_str("</table>");
            if !a.templates.is_empty() {
                h.push_str("<h3>Templates</h3>");
                let rows: Vec<(String, String)> = a.templates.iter().map(|(k, v)| (k.clone(), int(*v))).collect();
                kv_table(&mut h, ("template", "uses"), &rows);
            }
            match &a.centerlines {
                Some(c) => {
                    let _ = write!(h, "<p>Lane centre lines (<code>centerlines.json</code>): {}.</p>", esc(c));
                }
                None => missing(&mut h, "no centerlines.json found"),
            }
        }
    }
    h.push_str("<h3>Lane centre lines against the truth</h3>");
    match &r.lanes {
        Section::Missing(why) => missing(&mut h, why),
        Section::Ok(l) => {
            let _ = write!(
                h,
                "<p class=\"note\">Each true lane of <code>{}</code> sampled every 0.5 m where the laser saw road; each \
                 reconstructed lane matched to the nearest true lane of its direction (median distance ≤ 1 m); a sample \
                 is covered when it projects inside a lane matched to it.</p>",
                esc(&l.truth_file)
            );
            let s = &l.score;
            let rows = vec![
                ("reconstructed lanes".to_string(), int(l.lanes)),
                ("matched / unmatched".to_string(), format!("{} / {}", int(s.matched as u64), int(s.unmatched as u64))),
                (
                    "true lanes found".to_string(),
                    format!("{} of {}", int(s.true_lanes_found as u64), int(s.true_lanes as u64)),
                ),
                ("true-lane samples in the scanned road".to_string(), int(s.samples as u64)),
                ("coverage".to_string(), pct(Some(s.coverage))),
                (
                    "centre-line RMS over covered samples (m)".to_string(),
                    opt(s.rms_m.is_finite().then_some(s.rms_m), 3),
                ),
            ];
            kv_table(&mut h, ("metric", "value"), &rows);
        }
    }
    h.push_str("<h3>Road markings against the truth</h3>");
    match &r.markings {
        Section::Missing(why) => missing(&mut h, why),
        Section::Ok(m) => {
            let _ = write!(
                h,
                "<p class=\"note\"><code>markings.obj</code> and the polygons of <code>{}</code> on a 5 cm raster seen \
                 from above, where the laser saw road (within 25 cm of its road or marking points).</p>",
                esc(&m.truth_file)
            );
            let s = &m.score;
            let mut rows = vec![
                ("IoU".to_string(), opt(Some(s.iou), 3)),
                (
                    "precision / recall".to_string(),
                    format!("{} / {}", opt(Some(s.precision), 3), opt(Some(s.recall), 3)),
                ),
                (
                    "true / modelled area (m²)".to_string(),
                    format!("{} / {}", opt(Some(s.true_m2), 1), opt(Some(s.predicted_m2), 1)),
                ),
            ];
            for (kind, (share, m2)) in &s.recall_by_kind {
                rows.push((format!("recall: {kind} ({} m²)", opt(Some(*m2), 1)), pct(Some(*share))));
            }
            kv_table(&mut h, ("metric", "value"), &rows);
        }
    }

    section(&mut h, "timings");
    match &r.bag {
        Section::Missing(why) => missing(&mut h, why),
        Section::Ok(b) => html_timings(&mut h, b),
    }

    section(&mut h, "topics");
    match &r.bag {
        Section::Missing(why) => missing(&mut h, why),
        Section::Ok(b) => html_topics(&mut h, b),
    }

    section(&mut h, "launch");
    match &r.launch {
        Section::Missing(why) => missing(&mut h, why),
        Section::Ok(v) => html_launch(&mut h, v),
    }
    h.push_str("</body></html>\n");
    h
}

fn html_segmentation(h: &mut String, s: &Segmentation) {
    let _ = write!(h, "<p>{} points in <code>{}</code>", int(s.points), esc(&s.file));
    if s.has_source {
        let total = (s.laser + s.uav).max(1) as f64;
        let _ = write!(
            h,
            ": {} from the laser ({:.1} %), {} from the UAV ({:.1} %)",
            int(s.laser),
            100.0 * s.laser as f64 / total,
            int(s.uav),
            100.0 * s.uav as f64 / total
        );
    }
    h.push_str(".</p>");
    if !s.has_label {
        missing(h, "the fused cloud has no label column");
        return;
    }
    if !s.has_confidence {
        h.push_str(r#"<p class="note">No <code>confidence</code> column: mean confidence not available.</p>"#);
    }
    if !s.has_source {
        h.push_str(r#"<p class="note">No <code>fused_from</code> column: shares by source not available.</p>"#);
    }
    h.push_str(r#"<table><tr><th class="l">class</th><th>points</th><th>share</th><th>mean confidence</th><th>laser</th><th>UAV</th><th>UAV share</th></tr>"#);
    for c in &s.classes {
        let colour = if c.label < 7 { render::class_colour(c.label) } else { [150, 150, 150] };
        let uav_share = (c.laser + c.uav > 0).then(|| c.uav as f64 / (c.laser + c.uav) as f64);
        let _ = write!(
            h,
            r#"<tr><td class="l"><span class="sw" style="background:{}"></span>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>"#,
            render::hex(colour),
            esc(&c.name),
            int(c.points),
            pct(Some(c.share)),
            opt(c.mean_confidence, 3),
            int(c.laser),
            int(c.uav),
            if s.has_source { pct(uav_share) } else { "–".into() }
        );
    }
    h.push_str("</table>");
    let bars: Vec<(String, f64, [u8; 3], String)> = s
        .classes
        .iter()
        .map(|c| {
            let colour = if c.label < 7 { render::class_colour(c.label) } else { [150, 150, 150] };
            (c.name.clone(), c.points as f64, colour, format!("{} points ({})", int(c.points), pct(Some(c.share))))
        })
        .collect();
    h.push_str("<h3>Points per class</h3>");
    h.push_str(&render::bar_chart(&bars));
}

fn html_accuracy(h: &mut String, a: &Accuracy) {
    let _ = write!(
        h,
        "<p>Each fused point takes the label of the nearest truth point within {:.0} cm (truth from <code>{}</code>: {}). {} of {} points matched ({}).</p>",
        a.radius_m * 100.0,
        esc(&a.truth_dir),
        a.truth_files
            .iter()
            .map(|t| format!(
                "{} ({} points{})",
                esc(&t.name),
                int(t.points),
                if t.moved_to_map { ", moved into the map frame by uav_cloud_transform.json" } else { "" }
            ))
            .collect::<Vec<_>>()
            .join(", "),
        int(a.matched),
        int(a.points),
        pct(Some(a.matched as f64 / a.points.max(1) as f64))
    );
    let rows = vec![("OA".to_string(), pct(a.oa)), ("mIoU".to_string(), pct(a.miou))];
    kv_table(h, ("metric", "value"), &rows);
    h.push_str(r#"<table><tr><th class="l">class</th><th>truth points</th><th>predicted</th><th>true positives</th><th>IoU</th></tr>"#);
    for c in &a.classes {
        let _ = write!(
            h,
            r#"<tr><td class="l">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>"#,
            esc(&c.name),
            int(c.truth),
            int(c.predicted),
            int(c.tp),
            pct(c.iou)
        );
    }
    h.push_str("</table>");
    if !a.by_source.is_empty() {
        h.push_str(r#"<table><tr><th class="l">source</th><th>points</th><th>matched</th><th>OA</th></tr>"#);
        for s in &a.by_source {
            let _ = write!(
                h,
                r#"<tr><td class="l">{}</td><td>{}</td><td>{}</td><td>{}</td></tr>"#,
                s.source,
                int(s.points),
                int(s.matched),
                pct(s.oa)
            );
        }
        h.push_str("</table>");
    }
    h.push_str(r#"<h3>Confusion matrix</h3><p class="note">Rows: truth class; columns: predicted class.</p><table><tr><th class="l">truth \ predicted</th>"#);
    for n in label::NAMES {
        let _ = write!(h, "<th>{n}</th>");
    }
    h.push_str("<th>other</th></tr>");
    for (k, row) in a.confusion.iter().enumerate() {
        let _ = write!(h, r#"<tr><td class="l">{}</td>"#, label::NAMES[k]);
        for (j, v) in row.iter().enumerate() {
            let style = if j == k { r#" style="background:#e6f4e6""# } else { "" };
            let _ = write!(h, "<td{style}>{}</td>", int(*v));
        }
        h.push_str("</tr>");
    }
    h.push_str("</table>");
}

fn html_registration(h: &mut String, g: &Registration) {
    let _ = write!(h, "<p>From <code>{}</code>.", esc(&g.from));
    if g.degenerate {
        let _ = write!(
            h,
            r#" <span class="bad">Degenerate registration: {}</span>"#,
            esc(g.reason.as_deref().unwrap_or("no reason given"))
        );
    }
    h.push_str("</p>");
    let mut rows = vec![
        ("rotation of target_from_source (°)".to_string(), opt(g.rotation_deg, 4)),
        ("translation of target_from_source (m)".to_string(), opt(g.translation_m, 4)),
    ];
    if let Some(e) = &g.error_vs_truth {
        rows.push(("rotation error against the truth (°)".to_string(), format!("{:.4}", e.rotation_deg)));
        rows.push((
            "translation error against the truth, at the source centroid (m)".to_string(),
            format!("{:.4}", e.translation_m),
        ));
    }
    for k in ["source", "target", "output"] {
        if let Some(v) = g.points.get(k) {
            rows.push((format!("{k} points"), json_cell(v)));
        }
    }
    for k in ["enabled", "inliers", "fitness", "score", "ambiguous"] {
        if let Some(v) = g.coarse.get(k) {
            rows.push((format!("coarse {k}"), json_cell(v)));
        }
    }
    kv_table(h, ("", "value"), &rows);
    if let Some(Value::Array(m)) = &g.transform {
        h.push_str("<h3>target_from_source</h3><table>");
        for r in m {
            h.push_str("<tr>");
            for x in r.as_array().into_iter().flatten() {
                let _ = write!(h, "<td>{}</td>", x.as_f64().map(|v| format!("{v:.6}")).unwrap_or_default());
            }
            h.push_str("</tr>");
        }
        h.push_str("</table>");
    }
    h.push_str("<h3>Fine steps</h3>");
    if g.steps.is_empty() {
        missing(h, "the report has no fine step");
    } else {
        h.push_str(r#"<table><tr><th class="l">class</th><th class="l">method</th><th>source points</th><th>target points</th><th>iterations</th><th>converged</th><th>RMSE (m)</th><th>fitness</th></tr>"#);
        for s in &g.steps {
            let _ = write!(
                h,
                r#"<tr><td class="l">{}</td><td class="l">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>"#,
                esc(&s.class),
                esc(&s.method),
                int(s.source_points),
                int(s.target_points),
                s.iterations,
                if s.converged { "yes" } else { "no" },
                opt(s.rmse_m, 4),
                opt(s.fitness, 4)
            );
        }
        h.push_str("</table><h3>RMSE per iteration</h3>");
        match &g.chart {
            Some(svg) => h.push_str(svg),
            None => missing(h, "no RMSE curve in the report"),
        }
    }
    if let Some(t) = g.timings_s.as_object().filter(|t| !t.is_empty()) {
        h.push_str("<h3>Fuser timings</h3>");
        let rows: Vec<(String, String)> =
            t.iter().map(|(k, v)| (k.clone(), v.as_f64().map(|x| f(x, 3)).unwrap_or_default())).collect();
        kv_table(h, ("stage", "seconds"), &rows);
    }
}

fn html_reconstruction(h: &mut String, x: &Reconstruction) {
    let r = &x.report;
    let _ = write!(h, "<p>From <code>{}</code>.</p>", esc(&x.from));
    let mut counts = Vec::new();
    for k in ["input_points", "non_finite", "unlabelled", "road_lod_triangles"] {
        if let Some(v) = r.get(k) {
            counts.push((k.to_string(), json_cell(v)));
        }
    }
    if let Some(a) = r["class_points"].as_array() {
        for (i, v) in a.iter().enumerate() {
            counts.push((format!("points: {}", label::NAMES.get(i).copied().unwrap_or("?")), json_cell(v)));
        }
    }
    for (k, v) in r["not_modelled"].as_object().into_iter().flatten() {
        counts.push((format!("not modelled: {k}"), json_cell(v)));
    }
    for (k, v) in r["image_road_points"].as_object().into_iter().flatten() {
        counts.push((format!("UAV road points: {k}"), json_cell(v)));
    }
    h.push_str("<h3>Counts</h3>");
    kv_table(h, ("", "value"), &counts);
    h.push_str("<h3>Errors</h3>");
    if x.errors.is_empty() {
        missing(h, "the reconstruction report has no error figures (no key names an error, RMSE or residual)");
    } else {
        let rows: Vec<(String, String)> = x.errors.iter().map(|(k, v)| (k.clone(), json_cell(v))).collect();
        kv_table(h, ("figure", "value"), &rows);
    }
    let tri = r["triangles"].as_object();
    let bytes = r["bytes"].as_object();
    if tri.is_some() || bytes.is_some() {
        h.push_str("<h3>Meshes and files</h3>");
        if let Some(t) = tri {
            let rows: Vec<(String, String)> = t.iter().map(|(k, v)| (k.clone(), json_cell(v))).collect();
            kv_table(h, ("part", "triangles"), &rows);
        }
        if let Some(b) = bytes {
            let rows: Vec<(String, String)> = b.iter().map(|(k, v)| (k.clone(), json_cell(v))).collect();
            kv_table(h, ("file", "bytes (assets.json: entries)"), &rows);
        }
    }
    if let Some(a) = r["assets"].as_object() {
        h.push_str("<h3>Asset counts</h3>");
        let rows: Vec<(String, String)> = a.iter().map(|(k, v)| (k.clone(), json_cell(v))).collect();
        kv_table(h, ("asset", "count"), &rows);
    }
    let mut timings: Vec<(String, String)> = r["timings_s"]
        .as_object()
        .into_iter()
        .flatten()
        .map(|(k, v)| (k.clone(), v.as_f64().map(|x| f(x, 3)).unwrap_or_default()))
        .collect();
    if let Some(t) = r["total_s"].as_f64() {
        timings.push(("total".into(), f(t, 3)));
    }
    if !timings.is_empty() {
        h.push_str("<h3>Reconstructor timings</h3>");
        kv_table(h, ("stage", "seconds"), &timings);
    }
    h.push_str("<h3>Every figure of the report</h3>");
    kv_table(h, ("key", "value"), &json_kv(r));
}

fn stats_cells(s: &Option<Stats>) -> String {
    match s {
        Some(s) => format!(
            "<td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td>",
            s.n,
            f(s.mean_ms, 1),
            f(s.median_ms, 1),
            f(s.p95_ms, 1),
            f(s.max_ms, 1)
        ),
        None => "<td>0</td><td>–</td><td>–</td><td>–</td><td>–</td>".into(),
    }
}

fn html_timings(h: &mut String, b: &BagSummary) {
    h.push_str(
        r#"<p class="note">From the bag's log times (when the recorder received each message). <b>1:1 by header stamp</b> (the segmenters): for each output message, its log time minus the log time of the input message with the same header stamp (the latest such logged before it). <b>Accumulate, then publish</b> (lidar_ingest, the fuser, the reconstructor): <i>lag</i> is each output's log time minus the log time of the node's last input logged before it (the work after the input that completed it); <i>window</i> is from the first input logged after the previous output (or the first input) to the output. The recorder's own delay is in every figure, so these are upper bounds of the node's time; all in milliseconds.</p>"#,
    );
    h.push_str(r#"<table><tr><th class="l">node</th><th class="l">method</th><th class="l">inputs</th><th class="l">outputs measured</th><th>input msgs</th><th>output msgs</th><th>unmatched outputs</th><th>unanswered inputs</th></tr>"#);
    for n in &b.nodes {
        let topics = |t: &[String]| if t.is_empty() { "–".to_string() } else { esc(&t.join(", ")) };
        let _ = write!(
            h,
            r#"<tr><td class="l">{}</td><td class="l">{}</td><td class="l">{}</td><td class="l">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>"#,
            esc(n.node),
            n.method,
            topics(&n.inputs),
            topics(&n.outputs),
            int(n.input_messages),
            int(n.output_messages),
            n.unmatched_outputs,
            n.unanswered_inputs.map(|v| v.to_string()).unwrap_or_else(|| "–".into()),
        );
    }
    h.push_str("</table>");
    h.push_str(r#"<h3>Lag per node (ms)</h3><table><tr><th class="l">node</th><th class="l">measure</th><th>samples</th><th>mean</th><th>median</th><th>p95</th><th>max</th></tr>"#);
    for n in &b.nodes {
        let mut rows = vec![("lag", &n.lag)];
        if n.method.starts_with("accumulate") {
            rows.push(("window", &n.window));
        }
        for (what, st) in rows {
            let _ =
                write!(h, r#"<tr><td class="l">{}</td><td class="l">{what}</td>{}</tr>"#, esc(n.node), stats_cells(st));
        }
    }
    h.push_str("</table>");
    for n in b.nodes.iter().filter(|n| n.note.is_some()) {
        let _ = write!(h, r#"<p class="note">{}: {}</p>"#, esc(n.node), esc(n.note.as_deref().unwrap_or("")));
    }
}

fn html_topics(h: &mut String, b: &BagSummary) {
    let _ = write!(
        h,
        "<p>Bag <code>{}</code>: {} file(s), {} messages over {:.3} s.</p>",
        esc(&b.path),
        b.files,
        int(b.messages),
        b.duration_s
    );
    if !b.damage.is_empty() {
        let _ = write!(h, r#"<p class="missing">Damaged: {}</p>"#, esc(&b.damage.join("; ")));
    }
    h.push_str(r#"<table><tr><th class="l">topic</th><th class="l">type</th><th>messages</th><th>bytes</th><th>first (s)</th><th>last (s)</th><th>rate (Hz)</th><th>stamped</th></tr>"#);
    for t in &b.topics {
        let _ = write!(
            h,
            r#"<tr><td class="l">{}</td><td class="l">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>"#,
            esc(&t.topic),
            esc(&t.type_name),
            int(t.messages),
            int(t.bytes),
            f(t.first_s, 3),
            f(t.last_s, 3),
            opt(t.rate_hz, 2),
            int(t.stamped)
        );
    }
    h.push_str("</table>");
}

fn html_launch(h: &mut String, v: &Value) {
    if let Some(nodes) = v["nodes"].as_array() {
        let _ = write!(
            h,
            "<p>Launch file <code>{}</code>, composition {}, {}; shut down in {} s.</p>",
            json_cell(&v["file"]),
            json_cell(&v["composition"]),
            match v["ok"].as_bool() {
                Some(true) => r#"<span class="ok">every node ended well</span>"#,
                Some(false) => r#"<span class="bad">not every node ended well</span>"#,
                None => "status unknown",
            },
            json_cell(&v["shutdown_s"])
        );
        h.push_str(r#"<table><tr><th class="l">node</th><th class="l">kind</th><th>starts</th><th class="l">last exit</th><th>killed at shutdown</th></tr>"#);
        for n in nodes {
            let _ = write!(
                h,
                r#"<tr><td class="l">{}</td><td class="l">{}</td><td>{}</td><td class="l">{}</td><td>{}</td></tr>"#,
                json_cell(&n["name"]),
                json_cell(&n["kind"]),
                json_cell(&n["starts"]),
                json_cell(&n["last_exit"]),
                json_cell(&n["killed_at_shutdown"])
            );
        }
        h.push_str("</table>");
    } else {
        let _ = write!(h, "<pre>{}</pre>", esc(&serde_json::to_string_pretty(v).unwrap_or_default()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(r: nalgebra::Matrix3<f64>, t: nalgebra::Vector3<f64>) -> Rigid {
        rigid(&(0..3).map(|i| vec![r[(i, 0)], r[(i, 1)], r[(i, 2)], t[i]]).collect::<Vec<_>>()).unwrap()
    }

    #[test]
    fn registration_error_is_measured_at_the_source_centroid() {
        let rot =
            |deg: f64| *nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), deg.to_radians()).matrix();
        let (rt, tt) = (rot(2.0), nalgebra::Vector3::new(5.0, -0.4, -1.4));
        let truth: [[f64; 4]; 4] = std::array::from_fn(|i| {
            if i == 3 {
                [0.0, 0.0, 0.0, 1.0]
            } else {
                [rt[(i, 0)], rt[(i, 1)], rt[(i, 2)], tt[i]]
            }
        });
        let at = [100.0, 50.0, 3.0];
        let e = registration_error(&rows(rt, tt), &truth, at);
        assert!(e.rotation_deg < 1e-6 && e.translation_m < 1e-9, "{e:?}");
        // 0.1° more, turned about the centroid itself: no translation error there.
        let p = nalgebra::Vector3::from(at);
        let (re, te) = (rot(2.1), tt + rt * p - rot(2.1) * p);
        let e = registration_error(&rows(re, te), &truth, at);
        assert!((e.rotation_deg - 0.1).abs() < 1e-9 && e.translation_m < 1e-9, "{e:?}");
        // The same estimate measured at the origin shows the lever arm: 0.1° × 112 m ≈ 0.2 m.
        let e = registration_error(&rows(re, te), &truth, [0.0; 3]);
        assert!((e.translation_m - 0.1f64.to_radians() * p.xy().norm()).abs() < 1e-6, "{e:?}");
        assert!(rigid(&vec![vec![1.0; 4]; 2]).is_none(), "too few rows");
    }
}
