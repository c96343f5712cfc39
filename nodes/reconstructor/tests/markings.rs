//! Marking meshes against the test world's true marking polygons (`markings.json`), on the
//! demo drive's marking points, scored by [`tjy_reconstructor::marking_score`] (IoU on a
//! 5 cm raster within the road the drive scanned).

mod common;

use std::collections::HashSet;

use tjy_reconstructor::lanes::{lanes, LaneConfig};
use tjy_reconstructor::marking_score::{mesh_cells, score, true_markings, Cell, TruthRaster, RES};
use tjy_reconstructor::markings::{markings_with_lines, LineGuides, MarkingConfig, MarkingMethod};
use tjy_reconstructor::surface::{reconstruct_surface, SurfaceConfig};

#[test]
fn marking_meshes_overlap_the_true_polygons() {
    let d = common::demo_drive();
    let marks = common::of_class(&d.estimated, &[0]);
    let ground = common::of_class(&d.estimated, &[0, 1]);
    let surface = reconstruct_surface(&ground, &SurfaceConfig::default()).expect("surface");
    let js: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.truth_dir.join("markings.json")).expect("markings.json"))
            .expect("json");
    let raster = TruthRaster::new(&true_markings(&js).expect("true markings"), &ground);
    let kind_of = &raster.kind_of;
    // The solid lines the lane fit follows (what `tjy reconstruct` sweeps).
    let road = common::of_class(&d.estimated, &[1]);
    let guides = lanes(&road, &marks, Some(&surface.grid), &LaneConfig::default()).expect("lanes").guides();
    let alone = LaneConfig { layout_fit: false, ..LaneConfig::default() };
    let guides_alone = lanes(&road, &marks, Some(&surface.grid), &alone).expect("lanes").guides();
    let solid_only = LineGuides { dashed: Vec::new(), ..guides.clone() };
    let no_continuation = LaneConfig { continue_through_junctions: false, ..LaneConfig::default() };
    let guides_own = lanes(&road, &marks, Some(&surface.grid), &no_continuation).expect("lanes").guides();
    let mut iou_of = Vec::new();
    let runs = [
        ("template + swept lines", MarkingMethod::Template, true),
        ("template, points only", MarkingMethod::Template, false),
        ("template + swept lines, no zebra template", MarkingMethod::Template, true),
        ("raster", MarkingMethod::Raster, false),
        ("template + swept lines, each line placed alone", MarkingMethod::Template, true),
        ("template + swept lines, dashes where their points are", MarkingMethod::Template, true),
        ("template + swept lines, no line continued through a junction", MarkingMethod::Template, true),
    ];
    for (k, (name, method, sweep_lines)) in runs.into_iter().enumerate() {
        let mc = MarkingConfig { method, sweep_lines, zebra_template: k != 2, ..MarkingConfig::default() };
        let lines = match k {
            4 => &guides_alone,
            5 => &solid_only,
            6 => &guides_own,
            _ => &guides,
        };
        let m = markings_with_lines(&marks, Some(&surface.grid), lines, &mc).expect("markings");
        let cells = mesh_cells(&m.mesh);
        let sc = score(&cells, &raster);
        let (iou, precision, recall) = (sc.iou, sc.precision, sc.recall);
        let pred: HashSet<Cell> = cells.into_iter().filter(|k| raster.near.contains(k)).collect();
        eprintln!(
            "markings ({name}): {} points -> {} pieces, {} strips ({} swept, {} dashes centred, {} zebras), {} triangles; IoU {iou:.3} (precision {precision:.3}, recall {recall:.3}) over {:.1} m² of true marking in the scanned road",
            marks.len(),
            m.stats.pieces,
            m.stats.strips,
            m.stats.swept_strips,
            m.stats.snapped_dashes,
            m.stats.zebras,
            m.mesh.triangles.len(),
            sc.true_m2
        );
        let kinds: Vec<String> =
            sc.recall_by_kind.iter().map(|(k, (share, m2))| format!("{k} {share:.2} of {m2:.1} m²")).collect();
        eprintln!("  recall by kind: {}", kinds.join(", "));
        // Where the false cells are: the kind of the nearest true cell within 0.5 m.
        let mut false_by: std::collections::BTreeMap<&str, usize> = Default::default();
        for &(i, j) in pred.iter().filter(|c| !kind_of.contains_key(c)) {
            let mut best: Option<(i64, &str)> = None;
            for dj in -10i64..=10 {
                for di in -10i64..=10 {
                    if let Some(k) = kind_of.get(&(i + di, j + dj)) {
                        let d2 = di * di + dj * dj;
                        if d2 <= 100 && best.is_none_or(|b| d2 < b.0) {
                            best = Some((d2, k.as_str()));
                        }
                    }
                }
            }
            *false_by.entry(best.map_or("none within 0.5 m", |b| b.1)).or_default() += 1;
        }
        let falses: Vec<String> =
            false_by.iter().map(|(k, n)| format!("{k} {:.1} m²", *n as f64 * RES * RES)).collect();
        eprintln!("  false cells by nearest kind: {}", falses.join(", "));
        iou_of.push((iou, precision));
    }
    // The issue asks for IoU ≥ 0.8. 86 % of the true paint is within 30 cm of a marking
    // point but only ~10 % of its 5 cm cells hold one: far lines are hit by one ray per
    // profile, every 15 cm, or for metres by none. The strips restore a line's width and
    // length where it was hit, the swept lines bridge the solid lines the lane fit follows,
    // both halves of the double centre line where the rays hit one, and the far edge lines
    // the layout places, and the zebra template gives each crossing its lattice of equal
    // bars. A line hit by a single ray track is placed by the road's layout (the lane fit's
    // `layout_fit`: its neighbours hit by two or three tracks pin where in its paint the
    // one track lies), edge lines run as far as the centre line, the dashes are centred on
    // their fitted lines, and the lane fit leaves the crossings' bars out (they run along
    // the road they cross and had been taken for the side road's lines); the far crossing
    // is found from the rows of short runs its ray tracks leave across its bars. The far
    // side road, hit a few times per line over its length, continues the near one through
    // the junction: its hits are matched to the near road's layout run on straight
    // (`continue_through_junctions`). Stop lines and zebra bars take the template's
    // standard widths, and a crossing's outer bars far across the road, hit by one ray
    // track each, join its lattice. IoU 0.803; without the continuation 0.790, dashes
    // where their points are 0.793, each line placed alone 0.727, without the zebra
    // template 0.727, points only 0.622, raster 0.482. What is left: the centre line into
    // the junction, the far stop lines, the far road's crossing and one-cell errors of
    // 15 cm lines on the 5 cm raster.
    let (iou, precision) = iou_of[0];
    assert!(iou >= 0.8, "template + swept lines IoU {iou:.3}");
    assert!(precision >= 0.87, "template + swept lines precision {precision:.3}");
    let (placed_alone, _) = iou_of[4];
    assert!(placed_alone + 0.03 < iou, "the layout fit pays: {placed_alone:.3} without, {iou:.3} with");
    let (own, _) = iou_of[6];
    assert!(own + 0.005 < iou, "continuing lines through junctions pays: {own:.3} without, {iou:.3} with");
    let (dashes_alone, _) = iou_of[5];
    assert!(dashes_alone + 0.005 < iou, "centring the dashes pays: {dashes_alone:.3} without, {iou:.3} with");
    let (iou, precision) = iou_of[1];
    assert!(iou >= 0.57, "template IoU {iou:.3}");
    assert!(precision >= 0.80, "template precision {precision:.3}");
    let (plain, _) = iou_of[2];
    assert!(plain + 0.02 < iou_of[0].0, "the zebra template pays: {plain:.3} without, {:.3} with", iou_of[0].0);
    let (iou, precision) = iou_of[3];
    assert!(iou >= 0.42, "raster IoU {iou:.3}");
    assert!(precision >= 0.75, "raster precision {precision:.3}");
}
