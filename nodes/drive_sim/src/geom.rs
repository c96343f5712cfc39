//! Ray-casting geometry: rays, boxes, the scene's primitives (oriented boxes, buildings
//! with recessed windows, vertical cylinders, porous crowns made of leaf clusters) and a
//! bounding-volume hierarchy over them.

use nalgebra::{Vector2, Vector3};

pub type V3 = Vector3<f64>;
pub type V2 = Vector2<f64>;

/// What a surface is: its class (0–6), instance id and material.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Surface {
    pub class: u8,
    pub instance: u32,
    pub material: Material,
}

/// Materials: reflectivity for LiDAR intensity, colour and texture for the camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Material {
    Asphalt,
    Paint,
    YellowPaint,
    Grass,
    Concrete,
    CarPaint(u8),
    Glass,
    Metal,
    SignFace,
    Bark,
    Leaves(u8),
    Facade(u8),
    Roof,
}

impl Material {
    /// Diffuse reflectivity at the scanner's wavelength (0–1).
    pub fn reflectivity(self) -> f64 {
        match self {
            Self::Asphalt => 0.12,
            Self::Paint => 0.75,
            Self::YellowPaint => 0.6,
            Self::Grass => 0.45,
            Self::Concrete => 0.35,
            Self::CarPaint(_) => 0.3,
            Self::Glass => 0.05,
            Self::Metal => 0.5,
            Self::SignFace => 0.95,
            Self::Bark => 0.25,
            Self::Leaves(_) => 0.5,
            Self::Facade(_) => 0.4,
            Self::Roof => 0.2,
        }
    }
}

#[derive(Debug, Clone, Copy)]
pub struct Ray {
    pub o: V3,
    /// Unit direction.
    pub d: V3,
}

impl Ray {
    pub fn at(&self, t: f64) -> V3 {
        self.o + self.d * t
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    pub min: V3,
    pub max: V3,
}

impl Aabb {
    pub fn empty() -> Self {
        Self { min: V3::repeat(f64::INFINITY), max: V3::repeat(f64::NEG_INFINITY) }
    }

    pub fn union(&self, o: &Aabb) -> Aabb {
        Aabb { min: self.min.inf(&o.min), max: self.max.sup(&o.max) }
    }

    pub fn center(&self) -> V3 {
        (self.min + self.max) * 0.5
    }

    /// Entry and exit distances of the ray through the box, if it passes within (0, tmax).
    pub fn hit(&self, r: &Ray, inv: &V3, tmax: f64) -> Option<(f64, f64)> {
        let mut t0 = 0.0f64;
        let mut t1 = tmax;
        for a in 0..3 {
            let mut ta = (self.min[a] - r.o[a]) * inv[a];
            let mut tb = (self.max[a] - r.o[a]) * inv[a];
            if ta > tb {
                std::mem::swap(&mut ta, &mut tb);
            }
            // NaN (0 * inf: ray in the slab plane) keeps the other bound.
            if ta > t0 {
                t0 = ta;
            }
            if tb < t1 {
                t1 = tb;
            }
            if t0 > t1 {
                return None;
            }
        }
        Some((t0, t1))
    }

    pub fn overlaps(&self, o: &Aabb) -> bool {
        (0..3).all(|a| self.min[a] <= o.max[a] && o.min[a] <= self.max[a])
    }
}

/// A hit: distance along the ray, outward normal, surface.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f64,
    pub n: V3,
    pub surface: Surface,
}

/// A box standing upright, turned by `yaw` about z.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Obb {
    pub center: [f64; 3],
    pub half: [f64; 3],
    pub yaw: f64,
}

impl Obb {
    pub fn new(center: V3, half: V3, yaw: f64) -> Self {
        Self { center: center.into(), half: half.into(), yaw }
    }

    fn c(&self) -> V3 {
        V3::from(self.center)
    }

    fn h(&self) -> V3 {
        V3::from(self.half)
    }

    /// World → box frame.
    pub fn to_local(&self, p: &V3) -> V3 {
        let (s, c) = self.yaw.sin_cos();
        let q = p - self.c();
        V3::new(c * q.x + s * q.y, -s * q.x + c * q.y, q.z)
    }

    pub fn dir_to_local(&self, d: &V3) -> V3 {
        let (s, c) = self.yaw.sin_cos();
        V3::new(c * d.x + s * d.y, -s * d.x + c * d.y, d.z)
    }

    pub fn dir_to_world(&self, d: &V3) -> V3 {
        let (s, c) = self.yaw.sin_cos();
        V3::new(c * d.x - s * d.y, s * d.x + c * d.y, d.z)
    }

    pub fn aabb(&self) -> Aabb {
        let h = self.h();
        let (s, c) = self.yaw.sin_cos();
        let ex = (c * h.x).abs() + (s * h.y).abs();
        let ey = (s * h.x).abs() + (c * h.y).abs();
        let e = V3::new(ex, ey, h.z);
        Aabb { min: self.c() - e, max: self.c() + e }
    }

    /// Ray in local frame → (t, local normal) of the first hit from outside.
    fn local_hit(o: &V3, d: &V3, h: &V3, tmax: f64) -> Option<(f64, V3)> {
        let mut t0 = f64::NEG_INFINITY;
        let mut t1 = f64::INFINITY;
        let mut axis = 0;
        let mut sign = 1.0;
        for a in 0..3 {
            if d[a].abs() < 1e-15 {
                if o[a].abs() > h[a] {
                    return None;
                }
                continue;
            }
            let inv = 1.0 / d[a];
            let (mut ta, mut tb) = ((-h[a] - o[a]) * inv, (h[a] - o[a]) * inv);
            let mut s = -1.0;
            if ta > tb {
                std::mem::swap(&mut ta, &mut tb);
                s = 1.0;
            }
            if ta > t0 {
                t0 = ta;
                axis = a;
                sign = s;
            }
            t1 = t1.min(tb);
        }
        if t0 > t1 || t0 <= 1e-9 || t0 >= tmax {
            return None;
        }
        let mut n = V3::zeros();
        n[axis] = sign;
        Some((t0, n))
    }

    pub fn hit(&self, r: &Ray, tmax: f64) -> Option<(f64, V3)> {
        let o = self.to_local(&r.o);
        let d = self.dir_to_local(&r.d);
        Self::local_hit(&o, &d, &self.h(), tmax).map(|(t, n)| (t, self.dir_to_world(&n)))
    }

    /// Distance from a point to the box surface (0 on it).
    pub fn surface_distance(&self, p: &V3) -> f64 {
        let q = self.to_local(p);
        let h = self.h();
        let d = q.abs() - h;
        let outside = d.sup(&V3::zeros()).norm();
        let inside = d.max().min(0.0);
        (outside + inside).abs()
    }
}

/// Windows on the long façades of a building: a grid of rectangles recessed into the wall.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Windows {
    pub width: f64,
    pub height: f64,
    /// Horizontal spacing (centre to centre) and storey height.
    pub spacing: f64,
    pub storey: f64,
    pub sill: f64,
    pub depth: f64,
}

/// Where on a façade of length `len` (centred on 0) and height `2*hz` (centred on 0) the
/// window containing (u, v) is, if any: its rectangle (u0, u1, v0, v1).
fn window_at(w: &Windows, len: f64, hz: f64, u: f64, v: f64) -> Option<(f64, f64, f64, f64)> {
    let n = ((len - 2.0) / w.spacing).floor();
    if n < 1.0 {
        return None;
    }
    let first = -(n - 1.0) * 0.5 * w.spacing;
    let k = ((u - first) / w.spacing).round();
    if k < 0.0 || k > n - 1.0 {
        return None;
    }
    let uc = first + k * w.spacing;
    let z = v + hz; // height above the base
    let storey = (z / w.storey).floor();
    if storey < 0.0 || (storey + 1.0) * w.storey > 2.0 * hz + 1e-9 {
        return None;
    }
    let v0 = storey * w.storey + w.sill - hz;
    let (u0, u1, v1) = (uc - w.width * 0.5, uc + w.width * 0.5, v0 + w.height);
    (u >= u0 && u <= u1 && v >= v0 && v <= v1).then_some((u0, u1, v0, v1))
}

/// A building: a box with recessed windows on its four walls.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Building {
    pub body: Obb,
    pub windows: Windows,
}

impl Building {
    /// (t, world normal, hit is glass).
    pub fn hit(&self, r: &Ray, tmax: f64) -> Option<(f64, V3, bool)> {
        let o = self.body.to_local(&r.o);
        let d = self.body.dir_to_local(&r.d);
        let h = self.body.h();
        let (t, n) = Obb::local_hit(&o, &d, &h, tmax)?;
        if n.z != 0.0 {
            return Some((t, self.body.dir_to_world(&n), false));
        }
        let p = o + d * t;
        // Face frame: u along the wall, v up, w into the building.
        let (axis_u, len) = if n.x != 0.0 { (1, 2.0 * h.y) } else { (0, 2.0 * h.x) };
        let u = p[axis_u];
        let Some((u0, u1, v0, v1)) = window_at(&self.windows, len, h.z, u, p.z) else {
            return Some((t, self.body.dir_to_world(&n), false));
        };
        // Inside the recess: a box open toward the outside; the ray leaves it through the
        // glass at the back or one of the four reveals.
        let wall = if n.x != 0.0 { 0 } else { 1 };
        let face = p[wall];
        let back = face - n[wall] * self.windows.depth;
        let mut lo = V3::zeros();
        let mut hi = V3::zeros();
        lo[axis_u] = u0;
        hi[axis_u] = u1;
        lo.z = v0;
        hi.z = v1;
        lo[wall] = face.min(back);
        hi[wall] = face.max(back);
        let mut t_exit = f64::INFINITY;
        let mut exit_n = V3::zeros();
        for a in 0..3 {
            if d[a].abs() < 1e-15 {
                continue;
            }
            let bound = if d[a] > 0.0 { hi[a] } else { lo[a] };
            let ta = (bound - o[a]) / d[a];
            if ta > t - 1e-9 && ta < t_exit {
                t_exit = ta;
                exit_n = V3::zeros();
                exit_n[a] = -d[a].signum();
            }
        }
        if !t_exit.is_finite() || t_exit >= tmax {
            return None;
        }
        let glass = exit_n[wall] != 0.0;
        Some((t_exit, self.body.dir_to_world(&exit_n), glass))
    }

    /// Distance from a point to the building's surface: each face of the box (a wall's
    /// window openings are holes in it), and the glass and reveals of nearby recesses.
    pub fn surface_distance(&self, p: &V3) -> f64 {
        let q = self.body.to_local(p);
        let h = self.body.h();
        let w = &self.windows;
        let out = |x: f64, lo: f64, hi: f64| (lo - x).max(0.0).max(x - hi);
        let mut best = f64::INFINITY;
        for a in 0..3 {
            let (b, c) = ((a + 1) % 3, (a + 2) % 3);
            for s in [-1.0, 1.0] {
                let dn = q[a] - s * h[a];
                let (ob, oc) = (out(q[b], -h[b], h[b]), out(q[c], -h[c], h[c]));
                let mut d = (dn * dn + ob * ob + oc * oc).sqrt();
                if a != 2 {
                    let axis_u = if a == 0 { 1 } else { 0 };
                    let len = 2.0 * h[axis_u];
                    let (u, v) = (q[axis_u], q.z);
                    let depth_in = -dn * s;
                    if ob == 0.0 && oc == 0.0 {
                        if let Some((u0, u1, v0, v1)) = window_at(w, len, h.z, u, v) {
                            let border = (u - u0).abs().min((u - u1).abs()).min((v - v0).abs()).min((v - v1).abs());
                            d = (dn * dn + border * border).sqrt();
                        }
                    }
                    let mut cands: Vec<(f64, f64, f64, f64)> = Vec::new();
                    for du in [-0.3, 0.0, 0.3] {
                        for dv in [-0.3, 0.0, 0.3] {
                            if let Some(r) = window_at(w, len, h.z, u + du, v + dv) {
                                if !cands.contains(&r) {
                                    cands.push(r);
                                }
                            }
                        }
                    }
                    for (u0, u1, v0, v1) in cands {
                        let (ou, ov, ow) = (out(u, u0, u1), out(v, v0, v1), out(depth_in, 0.0, w.depth));
                        let back = ((depth_in - w.depth).powi(2) + ou * ou + ov * ov).sqrt();
                        let reveal_u = ((u - u0).abs().min((u - u1).abs()).powi(2) + ov * ov + ow * ow).sqrt();
                        let reveal_v = ((v - v0).abs().min((v - v1).abs()).powi(2) + ou * ou + ow * ow).sqrt();
                        d = d.min(back).min(reveal_u).min(reveal_v);
                    }
                }
                best = best.min(d);
            }
        }
        best
    }
}

/// An upright cylinder from `base` up `height`.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Cylinder {
    pub base: [f64; 3],
    pub radius: f64,
    pub height: f64,
}

impl Cylinder {
    pub fn aabb(&self) -> Aabb {
        let b = V3::from(self.base);
        let r = V3::new(self.radius, self.radius, 0.0);
        Aabb { min: b - r, max: b + r + V3::new(0.0, 0.0, self.height) }
    }

    pub fn hit(&self, r: &Ray, tmax: f64) -> Option<(f64, V3)> {
        let b = V3::from(self.base);
        let (ox, oy) = (r.o.x - b.x, r.o.y - b.y);
        let a = r.d.x * r.d.x + r.d.y * r.d.y;
        let mut best: Option<(f64, V3)> = None;
        if a > 1e-15 {
            let hb = ox * r.d.x + oy * r.d.y;
            let c = ox * ox + oy * oy - self.radius * self.radius;
            let disc = hb * hb - a * c;
            if disc >= 0.0 {
                let t = (-hb - disc.sqrt()) / a;
                if t > 1e-9 && t < tmax {
                    let z = r.o.z + r.d.z * t;
                    if z >= b.z && z <= b.z + self.height {
                        let n = V3::new(ox + r.d.x * t, oy + r.d.y * t, 0.0) / self.radius;
                        best = Some((t, n));
                    }
                }
            }
        }
        // Caps.
        if r.d.z.abs() > 1e-15 {
            for (z, nz) in [(b.z + self.height, 1.0), (b.z, -1.0)] {
                let t = (z - r.o.z) / r.d.z;
                if t > 1e-9 && t < best.map_or(tmax, |b| b.0) {
                    let (x, y) = (ox + r.d.x * t, oy + r.d.y * t);
                    if x * x + y * y <= self.radius * self.radius {
                        best = Some((t, V3::new(0.0, 0.0, nz)));
                    }
                }
            }
        }
        best
    }

    pub fn surface_distance(&self, p: &V3) -> f64 {
        let b = V3::from(self.base);
        let rho = ((p.x - b.x).powi(2) + (p.y - b.y).powi(2)).sqrt();
        let dz_lo = b.z - p.z;
        let dz_hi = p.z - (b.z + self.height);
        let dr = rho - self.radius;
        let dz = dz_lo.max(dz_hi);
        if dr <= 0.0 && dz <= 0.0 {
            dr.abs().min(dz.abs())
        } else {
            (dr.max(0.0).powi(2) + dz.max(0.0).powi(2)).sqrt()
        }
    }
}

/// splitmix64: the scene's deterministic hash.
pub fn hash64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

pub fn hash3(seed: u64, i: i64, j: i64, k: i64) -> u64 {
    hash64(seed ^ hash64((i as u64).wrapping_mul(0x1F1F_1F1F) ^ hash64((j as u64) ^ hash64(k as u64).rotate_left(17))))
}

/// Uniform in [0, 1) from a hash.
pub fn unit(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// A porous crown: an ellipsoid filled with leaf clusters (small spheres) on a hashed
/// grid, so every view sees the same foliage and rays pass through the gaps.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Crown {
    pub center: [f64; 3],
    pub radii: [f64; 3],
    /// Grid cell of the leaf clusters (m).
    pub cell: f64,
    /// Fraction of cells inside the ellipsoid holding a cluster.
    pub density: f64,
    pub seed: u64,
}

impl Crown {
    pub fn aabb(&self) -> Aabb {
        let c = V3::from(self.center);
        let r = V3::from(self.radii) + V3::repeat(self.cell);
        Aabb { min: c - r, max: c + r }
    }

    fn inside(&self, p: &V3) -> bool {
        let c = V3::from(self.center);
        let r = V3::from(self.radii);
        let q = (p - c).component_div(&r);
        q.norm_squared() <= 1.0
    }

    /// The cluster of cell (i, j, k), if the cell has one: (centre, radius).
    pub fn cluster(&self, i: i64, j: i64, k: i64) -> Option<(V3, f64)> {
        let h = hash3(self.seed, i, j, k);
        if unit(h) >= self.density {
            return None;
        }
        let jit = |s: u32| (unit(hash64(h.rotate_left(s))) - 0.5) * 0.4 * self.cell;
        let c = V3::new(
            (i as f64 + 0.5) * self.cell + jit(7),
            (j as f64 + 0.5) * self.cell + jit(19),
            (k as f64 + 0.5) * self.cell + jit(31),
        );
        self.inside(&c).then_some((c, 0.42 * self.cell))
    }

    /// March the grid cells along the ray (3-D DDA) within the crown's box.
    pub fn hit(&self, r: &Ray, tmax: f64) -> Option<(f64, V3)> {
        let bb = self.aabb();
        let inv = V3::new(1.0 / r.d.x, 1.0 / r.d.y, 1.0 / r.d.z);
        let (t0, t1) = bb.hit(r, &inv, tmax)?;
        let s = self.cell;
        let p = r.at(t0 + 1e-9);
        let mut cell = [(p.x / s).floor() as i64, (p.y / s).floor() as i64, (p.z / s).floor() as i64];
        let mut step = [0i64; 3];
        let mut t_next = [f64::INFINITY; 3];
        let mut t_delta = [f64::INFINITY; 3];
        for a in 0..3 {
            if r.d[a] > 0.0 {
                step[a] = 1;
                t_next[a] = ((cell[a] + 1) as f64 * s - r.o[a]) / r.d[a];
                t_delta[a] = s / r.d[a];
            } else if r.d[a] < 0.0 {
                step[a] = -1;
                t_next[a] = (cell[a] as f64 * s - r.o[a]) / r.d[a];
                t_delta[a] = -s / r.d[a];
            }
        }
        let mut t_cell = t0;
        let mut best: Option<(f64, V3)> = None;
        for _ in 0..4096 {
            // A cluster may reach into the neighbouring cells: test the 3x3x3 block.
            for di in -1..=1 {
                for dj in -1..=1 {
                    for dk in -1..=1 {
                        if let Some((c, rad)) = self.cluster(cell[0] + di, cell[1] + dj, cell[2] + dk) {
                            let oc = r.o - c;
                            let b = oc.dot(&r.d);
                            let cc = oc.norm_squared() - rad * rad;
                            let disc = b * b - cc;
                            if disc >= 0.0 {
                                let t = -b - disc.sqrt();
                                if t > 1e-9 && t < tmax && best.is_none_or(|(bt, _)| t < bt) {
                                    best = Some((t, (r.at(t) - c) / rad));
                                }
                            }
                        }
                    }
                }
            }
            if let Some((bt, _)) = best {
                // No later cell can hold a nearer hit once we are a cell past it.
                if bt <= t_cell {
                    return best;
                }
            }
            let a = if t_next[0] < t_next[1] {
                if t_next[0] < t_next[2] {
                    0
                } else {
                    2
                }
            } else if t_next[1] < t_next[2] {
                1
            } else {
                2
            };
            t_cell = t_next[a];
            if t_cell > t1 + s {
                break;
            }
            cell[a] += step[a];
            t_next[a] += t_delta[a];
        }
        best
    }

    /// Distance from a point to the nearest leaf-cluster surface.
    pub fn surface_distance(&self, p: &V3) -> f64 {
        let s = self.cell;
        let (ci, cj, ck) = ((p.x / s).floor() as i64, (p.y / s).floor() as i64, (p.z / s).floor() as i64);
        let mut best = f64::INFINITY;
        for di in -1..=1 {
            for dj in -1..=1 {
                for dk in -1..=1 {
                    if let Some((c, rad)) = self.cluster(ci + di, cj + dj, ck + dk) {
                        best = best.min(((p - c).norm() - rad).abs());
                    }
                }
            }
        }
        best
    }
}

/// The shape of a primitive.
#[derive(Debug, Clone, Copy, serde::Serialize)]
#[serde(tag = "shape", rename_all = "snake_case")]
pub enum Shape {
    Box(Obb),
    Building(Building),
    Cylinder(Cylinder),
    Crown(Crown),
}

#[derive(Debug, Clone, Copy)]
pub struct Prim {
    pub shape: Shape,
    pub surface: Surface,
}

impl Prim {
    pub fn aabb(&self) -> Aabb {
        match &self.shape {
            Shape::Box(b) => b.aabb(),
            Shape::Building(b) => b.body.aabb(),
            Shape::Cylinder(c) => c.aabb(),
            Shape::Crown(c) => c.aabb(),
        }
    }

    pub fn hit(&self, r: &Ray, tmax: f64) -> Option<Hit> {
        let (t, n, surface) = match &self.shape {
            Shape::Box(b) => b.hit(r, tmax).map(|(t, n)| (t, n, self.surface))?,
            Shape::Building(b) => {
                let (t, n, glass) = b.hit(r, tmax)?;
                let mut s = self.surface;
                if glass {
                    s.material = Material::Glass;
                } else if n.z > 0.5 {
                    s.material = Material::Roof;
                }
                (t, n, s)
            }
            Shape::Cylinder(c) => c.hit(r, tmax).map(|(t, n)| (t, n, self.surface))?,
            Shape::Crown(c) => c.hit(r, tmax).map(|(t, n)| (t, n, self.surface))?,
        };
        Some(Hit { t, n, surface })
    }

    pub fn surface_distance(&self, p: &V3) -> f64 {
        match &self.shape {
            Shape::Box(b) => b.surface_distance(p),
            Shape::Building(b) => b.surface_distance(p),
            Shape::Cylinder(c) => c.surface_distance(p),
            Shape::Crown(c) => c.surface_distance(p),
        }
    }
}

/// Bounding-volume hierarchy over primitives (median split on the longest axis).
#[derive(Debug, Default)]
pub struct Bvh {
    nodes: Vec<BvhNode>,
    order: Vec<u32>,
}

#[derive(Debug, Clone, Copy)]
struct BvhNode {
    bb: Aabb,
    /// Leaf: first index into `order` and count; inner: left child (right = left + 1... no:
    /// children stored explicitly).
    start: u32,
    count: u32,
    left: u32,
    right: u32,
}

const LEAF: usize = 4;

impl Bvh {
    pub fn build(prims: &[Prim]) -> Self {
        let boxes: Vec<Aabb> = prims.iter().map(Prim::aabb).collect();
        let mut order: Vec<u32> = (0..prims.len() as u32).collect();
        let mut nodes = Vec::new();
        if !prims.is_empty() {
            Self::split(&boxes, &mut order, 0, prims.len(), &mut nodes);
        }
        Self { nodes, order }
    }

    fn split(boxes: &[Aabb], order: &mut [u32], start: usize, end: usize, nodes: &mut Vec<BvhNode>) -> u32 {
        let bb = order[start..end].iter().fold(Aabb::empty(), |a, &i| a.union(&boxes[i as usize]));
        let id = nodes.len() as u32;
        nodes.push(BvhNode { bb, start: start as u32, count: (end - start) as u32, left: 0, right: 0 });
        if end - start <= LEAF {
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
        order[start..end].select_nth_unstable_by(mid - start, |a, b| {
            boxes[*a as usize].center()[axis].total_cmp(&boxes[*b as usize].center()[axis])
        });
        let l = Self::split(boxes, order, start, mid, nodes);
        let r = Self::split(boxes, order, mid, end, nodes);
        nodes[id as usize].count = 0;
        nodes[id as usize].left = l;
        nodes[id as usize].right = r;
        id
    }

    /// The nearest hit closer than `tmax`.
    pub fn cast(&self, prims: &[Prim], r: &Ray, tmax: f64) -> Option<(Hit, u32)> {
        if self.nodes.is_empty() {
            return None;
        }
        let inv = V3::new(1.0 / r.d.x, 1.0 / r.d.y, 1.0 / r.d.z);
        let mut best: Option<(Hit, u32)> = None;
        let mut limit = tmax;
        let mut stack = [0u32; 64];
        let mut sp = 1usize;
        while sp > 0 {
            sp -= 1;
            let n = &self.nodes[stack[sp] as usize];
            if n.bb.hit(r, &inv, limit).is_none() {
                continue;
            }
            if n.count > 0 {
                for &i in &self.order[n.start as usize..(n.start + n.count) as usize] {
                    if let Some(h) = prims[i as usize].hit(r, limit) {
                        limit = h.t;
                        best = Some((h, i));
                    }
                }
            } else if sp + 2 <= stack.len() {
                stack[sp] = n.left;
                stack[sp + 1] = n.right;
                sp += 2;
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ray(o: [f64; 3], d: [f64; 3]) -> Ray {
        Ray { o: V3::from(o), d: V3::from(d).normalize() }
    }

    #[test]
    fn boxes_cylinders_and_buildings() {
        let b = Obb::new(V3::new(10.0, 0.0, 1.0), V3::new(1.0, 2.0, 1.0), 0.3);
        let (t, n) = b.hit(&ray([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]), 100.0).expect("hit");
        let p = ray([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]).at(t);
        assert!(b.surface_distance(&p) < 1e-9 && n.x < 0.0, "{p} {n}");
        let c = Cylinder { base: [5.0, 0.0, 0.0], radius: 0.5, height: 3.0 };
        let (t, _) = c.hit(&ray([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]), 100.0).expect("hit");
        assert!((t - 4.5).abs() < 1e-9);
        assert!(c.hit(&ray([0.0, 0.0, 4.0], [1.0, 0.0, 0.0]), 100.0).is_none());
        let w = Windows { width: 1.2, height: 1.5, spacing: 3.0, storey: 3.0, sill: 0.9, depth: 0.25 };
        let bld = Building { body: Obb::new(V3::new(20.0, 0.0, 6.0), V3::new(5.0, 10.0, 6.0), 0.0), windows: w };
        let mut glass = 0;
        for k in 0..200 {
            let r = ray([0.0, -8.0 + k as f64 * 0.08, 1.0 + k as f64 * 0.05], [1.0, 0.01, 0.0]);
            let (t, _, g) = bld.hit(&r, 100.0).expect("wall");
            glass += g as i32;
            assert!(bld.surface_distance(&r.at(t)) < 1e-6, "k {k}");
        }
        assert!(glass > 10, "some rays go through windows onto glass: {glass}");
    }

    #[test]
    fn crowns_are_porous_and_view_consistent() {
        let c = Crown { center: [0.0, 0.0, 5.0], radii: [2.0, 2.0, 2.5], cell: 0.3, density: 0.35, seed: 7 };
        let (mut hits, mut n) = (0, 0);
        for i in 0..40 {
            for j in 0..40 {
                let r = ray([-10.0, -2.0 + i as f64 * 0.1, 3.0 + j as f64 * 0.1], [1.0, 0.0, 0.0]);
                if c.inside(&V3::new(0.0, r.o.y, r.o.z)) {
                    n += 1;
                    if let Some((t, _)) = c.hit(&r, 100.0) {
                        hits += 1;
                        assert!(c.surface_distance(&r.at(t)) < 1e-6);
                    }
                }
            }
        }
        assert!(hits > n / 2 && hits < n, "porous: {hits} of {n}");
    }

    #[test]
    fn bvh_finds_the_nearest() {
        let s = Surface { class: 6, instance: 1, material: Material::Concrete };
        let prims: Vec<Prim> = (0..50)
            .map(|i| Prim {
                shape: Shape::Box(Obb::new(V3::new(i as f64 * 3.0, 0.0, 0.0), V3::repeat(0.5), 0.0)),
                surface: s,
            })
            .collect();
        let bvh = Bvh::build(&prims);
        let (h, i) = bvh.cast(&prims, &ray([-5.0, 0.0, 0.0], [1.0, 0.0, 0.0]), 1e9).expect("hit");
        assert_eq!(i, 0);
        assert!((h.t - 4.5).abs() < 1e-9);
        let (_, i) = bvh.cast(&prims, &ray([200.0, 0.0, 0.0], [-1.0, 0.0, 0.0]), 1e9).expect("hit");
        assert_eq!(i, 49);
    }
}
