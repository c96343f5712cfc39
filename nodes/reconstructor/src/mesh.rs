//! Triangle meshes: the one mesh type every reconstruction step produces, and its
//! Wavefront OBJ (+ MTL) writer.

use std::io::Write;
use std::path::Path;

use crate::error::{ReconError, Result};

/// An indexed triangle mesh (counter-clockwise seen from outside / above).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    pub fn is_empty(&self) -> bool {
        self.triangles.is_empty()
    }

    /// Appends `other`, re-indexing its triangles.
    pub fn append(&mut self, other: &Mesh) {
        let base = self.vertices.len() as u32;
        self.vertices.extend_from_slice(&other.vertices);
        self.triangles.extend(other.triangles.iter().map(|t| [t[0] + base, t[1] + base, t[2] + base]));
    }

    /// Adds a vertex, returning its index.
    pub fn push_vertex(&mut self, v: [f64; 3]) -> u32 {
        self.vertices.push(v);
        (self.vertices.len() - 1) as u32
    }

    /// Adds a quad `a b c d` (counter-clockwise) as two triangles.
    pub fn push_quad(&mut self, a: u32, b: u32, c: u32, d: u32) {
        self.triangles.push([a, b, c]);
        self.triangles.push([a, c, d]);
    }

    /// `p ↦ s ⊙ p + t` per vertex (non-uniform scale, then translation).
    pub fn scale_translate(&mut self, s: [f64; 3], t: [f64; 3]) {
        for v in &mut self.vertices {
            for k in 0..3 {
                v[k] = v[k] * s[k] + t[k];
            }
        }
    }

    /// Rotates about the z axis through the origin by `yaw` radians.
    pub fn rotate_z(&mut self, yaw: f64) {
        let (s, c) = yaw.sin_cos();
        for v in &mut self.vertices {
            let (x, y) = (v[0], v[1]);
            v[0] = c * x - s * y;
            v[1] = s * x + c * y;
        }
    }

    /// Axis-aligned bounds; `None` for a mesh without vertices.
    pub fn bounds(&self) -> Option<([f64; 3], [f64; 3])> {
        let first = *self.vertices.first()?;
        let (mut lo, mut hi) = (first, first);
        for v in &self.vertices {
            for k in 0..3 {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
        }
        Some((lo, hi))
    }

    /// Total surface area (m²).
    pub fn area(&self) -> f64 {
        self.triangles.iter().map(|t| tri_area(self.tri(t))).sum()
    }

    /// The three corners of a triangle.
    pub fn tri(&self, t: &[u32; 3]) -> [[f64; 3]; 3] {
        [self.vertices[t[0] as usize], self.vertices[t[1] as usize], self.vertices[t[2] as usize]]
    }

    /// Area-weighted vertex normals (unit; +z for isolated vertices).
    pub fn vertex_normals(&self) -> Vec<[f32; 3]> {
        let mut acc = vec![[0.0f64; 3]; self.vertices.len()];
        for t in &self.triangles {
            let n = cross_raw(self.tri(t));
            for &i in t {
                for k in 0..3 {
                    acc[i as usize][k] += n[k];
                }
            }
        }
        acc.iter()
            .map(|n| {
                let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                if l > 0.0 {
                    [(n[0] / l) as f32, (n[1] / l) as f32, (n[2] / l) as f32]
                } else {
                    [0.0, 0.0, 1.0]
                }
            })
            .collect()
    }

    /// Drops triangles with a repeated or zero-area corner and vertices no triangle uses.
    pub fn compact(&mut self) {
        self.triangles
            .retain(|t| t[0] != t[1] && t[1] != t[2] && t[0] != t[2] && tri_area(self_tri(&self.vertices, t)) > 0.0);
        let mut remap = vec![u32::MAX; self.vertices.len()];
        let mut verts = Vec::new();
        for t in &mut self.triangles {
            for i in t.iter_mut() {
                let r = &mut remap[*i as usize];
                if *r == u32::MAX {
                    *r = verts.len() as u32;
                    verts.push(self.vertices[*i as usize]);
                }
                *i = *r;
            }
        }
        self.vertices = verts;
    }
}

fn self_tri(v: &[[f64; 3]], t: &[u32; 3]) -> [[f64; 3]; 3] {
    [v[t[0] as usize], v[t[1] as usize], v[t[2] as usize]]
}

fn cross_raw(t: [[f64; 3]; 3]) -> [f64; 3] {
    let u = [t[1][0] - t[0][0], t[1][1] - t[0][1], t[1][2] - t[0][2]];
    let v = [t[2][0] - t[0][0], t[2][1] - t[0][1], t[2][2] - t[0][2]];
    [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]
}

/// Area of one triangle.
pub fn tri_area(t: [[f64; 3]; 3]) -> f64 {
    let n = cross_raw(t);
    0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt()
}

/// A named part of an OBJ file with its material colour (linear RGB 0..1).
#[derive(Debug, Clone)]
pub struct ObjPart<'a> {
    pub name: &'a str,
    pub material: &'a str,
    pub colour: [f32; 3],
    pub mesh: &'a Mesh,
}

/// Writes `parts` as one OBJ file (`o` + `usemtl` per part, shared `v`/`vn` numbering)
/// and its `.mtl` beside it. Vertices are written relative to nothing: the caller's
/// frame, with 4 decimals (0.1 mm). Returns the bytes written (OBJ + MTL).
pub fn write_obj(path: &Path, parts: &[ObjPart<'_>]) -> Result<u64> {
    let err = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ReconError::Write { path, source }
    };
    let mtl_path = path.with_extension("mtl");
    let mtl_name = mtl_path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut obj = Vec::new();
    let mut mtl = Vec::new();
    let _ = writeln!(obj, "# tjyroad reconstructor\nmtllib {mtl_name}");
    let mut seen = std::collections::BTreeSet::new();
    let mut base = 1u64;
    for part in parts {
        if seen.insert(part.material) {
            let c = part.colour;
            let _ = writeln!(
                mtl,
                "newmtl {}\nKd {:.4} {:.4} {:.4}\nKa 0 0 0\nd 1\nillum 1\n",
                part.material, c[0], c[1], c[2]
            );
        }
        let m = part.mesh;
        let _ = writeln!(obj, "o {}\nusemtl {}", part.name, part.material);
        for v in &m.vertices {
            let _ = writeln!(obj, "v {:.4} {:.4} {:.4}", v[0], v[1], v[2]);
        }
        for n in m.vertex_normals() {
            let _ = writeln!(obj, "vn {:.4} {:.4} {:.4}", n[0], n[1], n[2]);
        }
        for t in &m.triangles {
            let (a, b, c) = (t[0] as u64 + base, t[1] as u64 + base, t[2] as u64 + base);
            let _ = writeln!(obj, "f {a}//{a} {b}//{b} {c}//{c}");
        }
        base += m.vertices.len() as u64;
    }
    write_atomic(path, &obj).map_err(err(path))?;
    write_atomic(&mtl_path, &mtl).map_err(err(&mtl_path))?;
    Ok((obj.len() + mtl.len()) as u64)
}

pub use tjy_cloud::io::write_atomic;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compact_drops_degenerate_and_unused() {
        let mut m = Mesh {
            vertices: vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [5.0; 3], [2.0, 0.0, 0.0]],
            triangles: vec![[0, 1, 2], [0, 0, 1], [0, 1, 4]],
        };
        m.compact();
        assert_eq!(m.triangles, vec![[0, 1, 2]]);
        assert_eq!(m.vertices.len(), 3);
        assert!((m.area() - 0.5).abs() < 1e-12);
    }
}
