//! The procedural low-poly template library: plants (four species, three sizes each) and
//! poles (lamp, sign, signal), built from prisms, cones, ellipsoids and boxes.
//!
//! A plant template is authored at its nominal size (metres; [`PlantTemplate::size_m`]) and
//! handed out normalised to the unit box `[-0.5, 0.5]² × [0, 1]` (its bounds are exactly
//! that box: every round part has vertices on its extreme axes), so scaling it by a plant's
//! box size and moving it to the box's bottom centre fills the box exactly. A plant is
//! matched to the template of closest dimensions ([`closest_plant`]): the smallest sum of
//! squared log ratios of (wider xy side, narrower xy side, height), so a box is compared by
//! shape and size, not by which of x or y is wider.
//!
//! The nominal sizes are typical street plants: conifers tall and narrow (height ≈ 2.7 ×
//! width), broadleaf trees wide (≈ 1.3 ×), small ornamental trees with round crowns
//! (≈ 1.5 ×, under 5 m), shrubs low and wide (under 1.5 m). They cover the test world's
//! generator ranges (nodes/drive_sim/src/scene.rs `tree`, `shrub`).

use std::f64::consts::TAU;

use crate::mesh::Mesh;

/// Plant species of the library.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Species {
    /// Stacked cones on a short trunk.
    Conifer,
    /// An ellipsoid crown on a tall trunk.
    Broadleaf,
    /// A small round crown on a thin trunk.
    Ornamental,
    /// A flattened ellipsoid on the ground, no trunk.
    Shrub,
}

impl Species {
    /// The asset type of the species.
    pub fn kind(self) -> &'static str {
        match self {
            Species::Conifer => "tree/conifer",
            Species::Broadleaf => "tree/broadleaf",
            Species::Ornamental => "tree/ornamental",
            Species::Shrub => "shrub",
        }
    }
}

/// One plant template: a species at a nominal size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantTemplate {
    /// Template name (`"conifer_s"`, …): the asset's `template`.
    pub name: &'static str,
    pub species: Species,
    /// Nominal (wider xy side, narrower xy side, height), metres.
    pub size_m: [f64; 3],
}

const fn plant(name: &'static str, species: Species, w: f64, d: f64, h: f64) -> PlantTemplate {
    PlantTemplate { name, species, size_m: [w, d, h] }
}

/// The plant library, in a fixed order (ties in matching go to the earlier entry).
pub const PLANT_LIBRARY: [PlantTemplate; 12] = [
    plant("conifer_s", Species::Conifer, 2.7, 2.6, 7.4),
    plant("conifer_m", Species::Conifer, 3.3, 3.2, 9.0),
    plant("conifer_l", Species::Conifer, 3.9, 3.8, 10.7),
    plant("broadleaf_s", Species::Broadleaf, 4.7, 4.6, 6.2),
    plant("broadleaf_m", Species::Broadleaf, 5.7, 5.6, 7.4),
    plant("broadleaf_l", Species::Broadleaf, 6.7, 6.6, 8.6),
    plant("ornamental_s", Species::Ornamental, 2.3, 2.2, 3.5),
    plant("ornamental_m", Species::Ornamental, 2.8, 2.7, 4.2),
    plant("ornamental_l", Species::Ornamental, 3.2, 3.1, 4.8),
    plant("shrub_s", Species::Shrub, 1.7, 1.2, 0.8),
    plant("shrub_m", Species::Shrub, 2.2, 1.6, 1.0),
    plant("shrub_l", Species::Shrub, 2.8, 2.0, 1.3),
];

/// The template of closest dimensions to a box of size `size` (x, y, z; metres): see the
/// module docs. Non-finite or non-positive sides count as 5 cm.
pub fn closest_plant(size: [f64; 3]) -> &'static PlantTemplate {
    let s = size.map(|v| if v.is_finite() { v.max(0.05) } else { 0.05 });
    let obs = [s[0].max(s[1]), s[0].min(s[1]), s[2]];
    let score = |t: &PlantTemplate| (0..3).map(|k| (obs[k] / t.size_m[k]).ln().powi(2)).sum::<f64>();
    let mut best = &PLANT_LIBRARY[0];
    let mut best_score = score(best);
    for t in &PLANT_LIBRARY[1..] {
        let sc = score(t);
        if sc < best_score {
            best = t;
            best_score = sc;
        }
    }
    best
}

impl PlantTemplate {
    /// The template mesh normalised to the unit box `[-0.5, 0.5]² × [0, 1]` (wider side
    /// along x).
    pub fn unit_mesh(&self) -> Mesh {
        let [w, d, h] = self.size_m;
        let mut m = Mesh::default();
        match self.species {
            Species::Conifer => {
                prism(&mut m, [0.0, 0.0], 0.05 * d, 0.0, 0.3 * h, 6);
                cone(&mut m, [0.5 * w, 0.5 * d], 0.18 * h, 0.62 * h, 8);
                cone(&mut m, [0.38 * w, 0.38 * d], 0.42 * h, 0.84 * h, 8);
                cone(&mut m, [0.25 * w, 0.25 * d], 0.64 * h, h, 8);
            }
            Species::Broadleaf => {
                prism(&mut m, [0.0, 0.0], 0.04 * d, 0.0, 0.5 * h, 6);
                ellipsoid(&mut m, [0.0, 0.0, 0.66 * h], [0.5 * w, 0.5 * d, 0.34 * h], 8, 6);
            }
            Species::Ornamental => {
                prism(&mut m, [0.0, 0.0], 0.03 * d, 0.0, 0.45 * h, 6);
                ellipsoid(&mut m, [0.0, 0.0, 0.69 * h], [0.5 * w, 0.5 * d, 0.31 * h], 8, 6);
            }
            Species::Shrub => {
                ellipsoid(&mut m, [0.0, 0.0, 0.5 * h], [0.5 * w, 0.5 * d, 0.5 * h], 8, 4);
            }
        }
        normalise(&mut m);
        m
    }

    /// The template filling the box `[min, max]` (wider side of the template along the
    /// wider side of the box).
    pub fn fit(&self, min: [f64; 3], max: [f64; 3]) -> Mesh {
        let mut m = self.unit_mesh();
        let size: [f64; 3] = std::array::from_fn(|k| (max[k] - min[k]).max(0.0));
        if size[1] > size[0] {
            m.rotate_z(std::f64::consts::FRAC_PI_2);
        }
        m.scale_translate(size, [0.5 * (min[0] + max[0]), 0.5 * (min[1] + max[1]), min[2]]);
        m
    }
}

/// Maps a mesh's bounds onto `[-0.5, 0.5]² × [0, 1]`.
fn normalise(m: &mut Mesh) {
    let Some((lo, hi)) = m.bounds() else { return };
    let s: [f64; 3] = std::array::from_fn(|k| if hi[k] > lo[k] { 1.0 / (hi[k] - lo[k]) } else { 1.0 });
    let c = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]];
    m.scale_translate([1.0; 3], [-c[0], -c[1], -c[2]]);
    m.scale_translate(s, [0.0; 3]);
}

/// Pole types.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoleKind {
    Lamp,
    Sign,
    Signal,
}

impl PoleKind {
    /// The asset type.
    pub fn kind(self) -> &'static str {
        match self {
            PoleKind::Lamp => "pole/lamp",
            PoleKind::Sign => "pole/sign",
            PoleKind::Signal => "pole/signal",
        }
    }

    /// The template name.
    pub fn template(self) -> &'static str {
        match self {
            PoleKind::Lamp => "pole_lamp",
            PoleKind::Sign => "pole_sign",
            PoleKind::Signal => "pole_signal",
        }
    }
}

/// A pole template standing at the origin with its arm (or plate) toward +x: shaft of
/// `height_m`, arm of `arm_m` (lamp, signal), plate of width `plate_m` (sign). Sizes that
/// are not measured (shaft radius, head and plate shapes) are the usual ones.
pub fn pole_mesh(kind: PoleKind, height_m: f64, arm_m: f64, plate_m: f64) -> Mesh {
    let h = height_m.max(0.5);
    let mut m = Mesh::default();
    match kind {
        PoleKind::Lamp => {
            let arm = arm_m.clamp(0.5, 4.0);
            prism(&mut m, [0.0, 0.0], 0.1, 0.0, h, 6);
            cuboid(&mut m, [0.0, -0.05, h - 0.15], [arm, 0.05, h - 0.05]);
            cuboid(&mut m, [arm - 0.35, -0.15, h - 0.28], [arm + 0.35, 0.15, h - 0.12]);
        }
        PoleKind::Sign => {
            let w = plate_m.clamp(0.3, 1.5);
            prism(&mut m, [0.0, 0.0], 0.04, 0.0, h, 6);
            cuboid(&mut m, [0.04, -0.5 * w, h - w], [0.08, 0.5 * w, h]);
        }
        PoleKind::Signal => {
            let arm = arm_m.clamp(1.0, 10.0);
            prism(&mut m, [0.0, 0.0], 0.15, 0.0, h, 6);
            cuboid(&mut m, [0.0, -0.08, h - 0.23], [arm, 0.08, h - 0.07]);
            for k in [0.6, 0.95] {
                let x = arm * k;
                cuboid(&mut m, [x - 0.15, -0.2, h - 1.25], [x + 0.15, 0.2, h - 0.25]);
            }
        }
    }
    m
}

/// A closed regular prism (`sides` sides, first vertex on +x) from `z0` to `z1`.
pub(crate) fn prism(m: &mut Mesh, c: [f64; 2], r: f64, z0: f64, z1: f64, sides: usize) {
    let ring = |m: &mut Mesh, z: f64| -> Vec<u32> {
        (0..sides)
            .map(|k| {
                let a = TAU * k as f64 / sides as f64;
                m.push_vertex([c[0] + r * a.cos(), c[1] + r * a.sin(), z])
            })
            .collect()
    };
    let (b, t) = (ring(m, z0), ring(m, z1));
    for k in 0..sides {
        let n = (k + 1) % sides;
        m.push_quad(b[k], b[n], t[n], t[k]);
    }
    for k in 1..sides - 1 {
        m.triangles.push([t[0], t[k], t[k + 1]]);
        m.triangles.push([b[0], b[k + 1], b[k]]);
    }
}

/// A cone with an elliptic base of radii `r` at `z0` (8 or more sides, vertices on the
/// axes) and its apex at `z1`.
fn cone(m: &mut Mesh, r: [f64; 2], z0: f64, z1: f64, sides: usize) {
    let base: Vec<u32> = (0..sides)
        .map(|k| {
            let a = TAU * k as f64 / sides as f64;
            m.push_vertex([r[0] * a.cos(), r[1] * a.sin(), z0])
        })
        .collect();
    let apex = m.push_vertex([0.0, 0.0, z1]);
    for k in 0..sides {
        let n = (k + 1) % sides;
        m.triangles.push([base[k], base[n], apex]);
    }
    for k in 1..sides - 1 {
        m.triangles.push([base[0], base[k + 1], base[k]]);
    }
}

/// A UV ellipsoid: `seg` segments (vertices on the axes when `seg` is a multiple of 4),
/// `bands` latitude bands (even: a ring on the equator).
fn ellipsoid(m: &mut Mesh, c: [f64; 3], r: [f64; 3], seg: usize, bands: usize) {
    let south = m.push_vertex([c[0], c[1], c[2] - r[2]]);
    let mut rings: Vec<Vec<u32>> = Vec::new();
    for b in 1..bands {
        let lat = -std::f64::consts::FRAC_PI_2 + std::f64::consts::PI * b as f64 / bands as f64;
        let (sl, cl) = lat.sin_cos();
        rings.push(
            (0..seg)
                .map(|k| {
                    let a = TAU * k as f64 / seg as f64;
                    m.push_vertex([c[0] + r[0] * cl * a.cos(), c[1] + r[1] * cl * a.sin(), c[2] + r[2] * sl])
                })
                .collect(),
        );
    }
    let north = m.push_vertex([c[0], c[1], c[2] + r[2]]);
    for k in 0..seg {
        let n = (k + 1) % seg;
        m.triangles.push([south, rings[0][n], rings[0][k]]);
        let top = &rings[rings.len() - 1];
        m.triangles.push([north, top[k], top[n]]);
    }
    for w in rings.windows(2) {
        for k in 0..seg {
            let n = (k + 1) % seg;
            m.push_quad(w[0][k], w[0][n], w[1][n], w[1][k]);
        }
    }
}

/// An axis-aligned closed box.
pub(crate) fn cuboid(m: &mut Mesh, lo: [f64; 3], hi: [f64; 3]) {
    let v: Vec<u32> = (0..8)
        .map(|i| {
            m.push_vertex([
                if i & 1 == 0 { lo[0] } else { hi[0] },
                if i & 2 == 0 { lo[1] } else { hi[1] },
                if i & 4 == 0 { lo[2] } else { hi[2] },
            ])
        })
        .collect();
    // Faces counter-clockwise seen from outside.
    for [a, b, c, d] in [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]] {
        m.push_quad(v[a], v[b], v[c], v[d]);
    }
}
