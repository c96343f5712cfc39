//! glTF 2.0 binary (`.glb`) writer: one mesh per part, one material per class.
//!
//! Axes: glTF is y-up and right-handed; the map frame is ENU (z-up), so a point
//! `(x, y, z)` of the map is written as `(x, z, −y)`. Positions are `float32` relative to
//! an origin (the scene's rounded centre), which goes in the root node's `translation`
//! (float64 in the JSON): a georeferenced scene keeps millimetres. Every accessor carries
//! its `min`/`max`, every buffer view its target, and the binary chunk is 4-byte aligned,
//! as the Khronos validator requires.

use std::path::Path;

use serde_json::{json, Value};

use crate::error::{ReconError, Result};
use crate::mesh::{write_atomic, Mesh};

/// One part of the scene.
#[derive(Debug, Clone)]
pub struct GlbPart<'a> {
    pub name: &'a str,
    /// The material's name and base colour (linear RGBA).
    pub material: &'a str,
    pub colour: [f32; 4],
    pub mesh: &'a Mesh,
}

/// The map-frame point where the scene's float32 positions are anchored: the centre of
/// every part's bounds, rounded to the metre.
fn origin(parts: &[GlbPart<'_>]) -> [f64; 3] {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in parts {
        if let Some((a, b)) = p.mesh.bounds() {
            for k in 0..3 {
                lo[k] = lo[k].min(a[k]);
                hi[k] = hi[k].max(b[k]);
            }
        }
    }
    if !lo[0].is_finite() {
        return [0.0; 3];
    }
    [0, 1, 2].map(|k| ((lo[k] + hi[k]) * 0.5).round())
}

/// Encodes `parts` as a GLB byte buffer (parts without triangles are skipped).
pub fn encode_glb(parts: &[GlbPart<'_>]) -> Result<Vec<u8>> {
    let o = origin(parts);
    let mut bin: Vec<u8> = Vec::new();
    let mut views = Vec::new();
    let mut accessors = Vec::new();
    let mut meshes = Vec::new();
    let mut nodes = Vec::new();
    let mut materials: Vec<Value> = Vec::new();
    let mut material_index = std::collections::BTreeMap::new();
    for part in parts.iter().filter(|p| !p.mesh.is_empty()) {
        let m = part.mesh;
        if m.vertices.len() > u32::MAX as usize {
            return Err(ReconError::input(part.name, "more than 2^32 vertices"));
        }
        let mat = *material_index.entry(part.material).or_insert_with(|| {
            materials.push(json!({
                "name": part.material,
                "pbrMetallicRoughness": {
                    "baseColorFactor": part.colour,
                    "metallicFactor": 0.0,
                    "roughnessFactor": 0.9
                },
                "doubleSided": true
            }));
            materials.len() - 1
        });
        // Positions (glTF axes, relative to the origin).
        let pos: Vec<[f32; 3]> =
            m.vertices.iter().map(|v| [(v[0] - o[0]) as f32, (v[2] - o[2]) as f32, -(v[1] - o[1]) as f32]).collect();
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in &pos {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let pos_view = push_view(&mut bin, &mut views, bytes_f32(&pos), 34962);
        // 16-bit indices where they fit (half the bytes); no normals: glTF viewers must
        // compute flat normals, which suits these faceted low-poly meshes.
        let (mut imin, mut imax) = (u32::MAX, 0u32);
        for &i in m.triangles.iter().flatten() {
            imin = imin.min(i);
            imax = imax.max(i);
        }
        let short = imax < u32::from(u16::MAX);
        let idx: Vec<u8> = if short {
            m.triangles.iter().flat_map(|t| t.iter().flat_map(|&i| (i as u16).to_le_bytes())).collect()
        } else {
            m.triangles.iter().flat_map(|t| t.iter().flat_map(|i| i.to_le_bytes())).collect()
        };
        let idx_view = push_view(&mut bin, &mut views, idx, 34963);
        accessors.push(json!({"bufferView": pos_view, "componentType": 5126, "count": pos.len(), "type": "VEC3", "min": lo, "max": hi}));
        let pos_acc = accessors.len() - 1;
        accessors.push(json!({"bufferView": idx_view, "componentType": if short { 5123 } else { 5125 }, "count": m.triangles.len() * 3, "type": "SCALAR", "min": [imin], "max": [imax]}));
        let idx_acc = accessors.len() - 1;
        meshes.push(json!({
            "name": part.name,
            "primitives": [{"attributes": {"POSITION": pos_acc}, "indices": idx_acc, "material": mat, "mode": 4}]
        }));
        nodes.push(json!({"name": part.name, "mesh": meshes.len() - 1}));
    }
    let children: Vec<usize> = (1..=nodes.len()).collect();
    let mut all_nodes = vec![json!({"name": "tjyroad_map", "translation": [o[0], o[2], -o[1]], "children": children})];
    all_nodes.extend(nodes);
    let mut doc = json!({
        "asset": {"version": "2.0", "generator": concat!("tjyroad reconstructor ", env!("CARGO_PKG_VERSION"))},
        "scene": 0,
        "scenes": [{"name": "road", "nodes": [0]}],
        "nodes": all_nodes,
        "extras": {"map_origin_enu": o, "axes": "glTF y-up: (x, y, z)_gltf = (x, z, -y)_map"}
    });
    if !meshes.is_empty() {
        doc["meshes"] = Value::Array(meshes);
        doc["materials"] = Value::Array(materials);
        doc["accessors"] = Value::Array(accessors);
        doc["bufferViews"] = Value::Array(views);
        doc["buffers"] = json!([{"byteLength": bin.len()}]);
    }
    let mut js = serde_json::to_vec(&doc).map_err(|e| ReconError::input("glTF JSON", e.to_string()))?;
    while js.len() % 4 != 0 {
        js.push(b' ');
    }
    let with_bin = !bin.is_empty();
    let total = 12 + 8 + js.len() + if with_bin { 8 + bin.len() } else { 0 };
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(js.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&js);
    if with_bin {
        out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&bin);
    }
    Ok(out)
}

/// Writes `parts` to `path` as GLB (atomically); returns the bytes written.
pub fn write_glb(path: &Path, parts: &[GlbPart<'_>]) -> Result<u64> {
    let bytes = encode_glb(parts)?;
    write_atomic(path, &bytes).map_err(|source| ReconError::Write { path: path.to_path_buf(), source })?;
    Ok(bytes.len() as u64)
}

fn bytes_f32(v: &[[f32; 3]]) -> Vec<u8> {
    v.iter().flat_map(|p| p.iter().flat_map(|c| c.to_le_bytes())).collect()
}

/// Appends `data` (padded to 4 bytes) as a buffer view; returns its index.
fn push_view(bin: &mut Vec<u8>, views: &mut Vec<Value>, data: Vec<u8>, target: u32) -> usize {
    let offset = bin.len();
    let len = data.len();
    bin.extend_from_slice(&data);
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    views.push(json!({"buffer": 0, "byteOffset": offset, "byteLength": len, "target": target}));
    views.len() - 1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn glb_layout_is_consistent() {
        let mut m = Mesh::default();
        let a = m.push_vertex([1000.0, 2000.0, 10.0]);
        let b = m.push_vertex([1001.0, 2000.0, 10.0]);
        let c = m.push_vertex([1001.0, 2001.0, 10.5]);
        m.triangles.push([a, b, c]);
        let g =
            encode_glb(&[GlbPart { name: "road", material: "road_surface", colour: [0.3, 0.3, 0.3, 1.0], mesh: &m }])
                .unwrap();
        assert_eq!(&g[0..4], b"glTF");
        assert_eq!(u32::from_le_bytes(g[8..12].try_into().unwrap()) as usize, g.len());
        let jl = u32::from_le_bytes(g[12..16].try_into().unwrap()) as usize;
        let doc: Value = serde_json::from_slice(&g[20..20 + jl]).unwrap();
        assert_eq!(doc["nodes"][0]["translation"], json!([1001.0, 10.0, -2001.0]));
        let bl = u32::from_le_bytes(g[20 + jl..24 + jl].try_into().unwrap()) as usize;
        assert_eq!(doc["buffers"][0]["byteLength"], json!(bl));
        assert_eq!(g.len(), 28 + jl + bl);
        // Empty scenes are still valid GLB (no buffers).
        let e = encode_glb(&[]).unwrap();
        assert_eq!(u32::from_le_bytes(e[8..12].try_into().unwrap()) as usize, e.len());
    }
}
