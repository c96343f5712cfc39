//! The pictures and charts of `tjy report`, all made here and all deterministic (the same
//! inputs give the same bytes): top views of a cloud, a small software rasteriser for the
//! reconstructed meshes (z-buffer, flat Lambert shading, orthographic oblique view, 2×2
//! supersampling), OBJ and GLB mesh readers, inline SVG charts, PNG + base64 encoding.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{bail, Context, Result};
use image::RgbImage;

/// Linear [0, 1] → 8-bit sRGB.
pub fn srgb8(c: f32) -> u8 {
    let c = c.clamp(0.0, 1.0);
    let s = if c <= 0.003_130_8 { 12.92 * c } else { 1.055 * c.powf(1.0 / 2.4) - 0.055 };
    (s * 255.0).round().clamp(0.0, 255.0) as u8
}

/// A linear RGB colour as 8-bit sRGB.
pub fn srgb(c: [f32; 3]) -> [u8; 3] {
    [srgb8(c[0]), srgb8(c[1]), srgb8(c[2])]
}

/// `#rrggbb` of an 8-bit colour.
pub fn hex(c: [u8; 3]) -> String {
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

/// The sRGB colour of a class label (the reconstructor's class colours); grey otherwise.
pub fn class_colour(label: u8) -> [u8; 3] {
    match tjy_reconstructor::reconstruct::CLASS_COLOURS.get(label as usize) {
        Some((_, c)) => srgb([c[0], c[1], c[2]]),
        None => [150, 150, 150],
    }
}

/// Colours of the two sources of a fused cloud (`fused_from` 0 laser, 1 UAV).
pub const SOURCE_COLOURS: [[u8; 3]; 2] = [[31, 119, 180], [255, 127, 14]];

/// Background of the pictures.
const BACKGROUND: [u8; 3] = [244, 245, 247];

// ---- encoding ---------------------------------------------------------------------------

/// PNG bytes of an image.
pub fn png_bytes(img: &RgbImage) -> Result<Vec<u8>> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png).context("encoding PNG")?;
    Ok(buf.into_inner())
}

/// Standard base64 (RFC 4648, with padding).
pub fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let b = [c[0], c.get(1).copied().unwrap_or(0), c.get(2).copied().unwrap_or(0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for (k, keep) in [true, true, c.len() > 1, c.len() > 2].into_iter().enumerate() {
            out.push(if keep { A[((n >> (18 - 6 * k)) & 63) as usize] as char } else { '=' });
        }
    }
    out
}

// ---- top views --------------------------------------------------------------------------

/// A top view (north up) of `points`, `colour(i)` per point, the longer side `max_px`
/// pixels: each pixel shows its highest point; empty pixels with at least three filled
/// neighbours take the highest of them (closes the gaps of sparse scan lines). `None`
/// without a finite point.
pub fn top_view(points: &[[f64; 3]], colour: impl Fn(usize) -> [u8; 3], max_px: u32) -> Option<RgbImage> {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in points.iter().filter(|p| p.iter().all(|c| c.is_finite())) {
        for d in 0..2 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    if lo[0] > hi[0] {
        return None;
    }
    let ext = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1e-6);
    let s = f64::from(max_px.max(16) - 1) / ext;
    let w = (((hi[0] - lo[0]) * s).floor() as u32 + 1).max(1);
    let h = (((hi[1] - lo[1]) * s).floor() as u32 + 1).max(1);
    let (wu, hu) = (w as usize, h as usize);
    let mut z = vec![f64::NEG_INFINITY; wu * hu];
    let mut who = vec![u32::MAX; wu * hu];
    for (i, p) in points.iter().enumerate() {
        if !p.iter().all(|c| c.is_finite()) {
            continue;
        }
        let x = (((p[0] - lo[0]) * s) as usize).min(wu - 1);
        let y = (((hi[1] - p[1]) * s) as usize).min(hu - 1);
        let k = y * wu + x;
        if p[2] > z[k] {
            z[k] = p[2];
            who[k] = i as u32;
        }
    }
    let mut img = RgbImage::from_pixel(w, h, image::Rgb(BACKGROUND));
    for y in 0..hu {
        for x in 0..wu {
            let k = y * wu + x;
            let mut pick = who[k];
            if pick == u32::MAX {
                let (mut n, mut best) = (0, f64::NEG_INFINITY);
                for (dx, dy) in [(-1i64, -1i64), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)] {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    if nx < 0 || ny < 0 || nx >= wu as i64 || ny >= hu as i64 {
                        continue;
                    }
                    let j = ny as usize * wu + nx as usize;
                    if who[j] != u32::MAX {
                        n += 1;
                        if z[j] > best {
                            best = z[j];
                            pick = who[j];
                        }
                    }
                }
                if n < 3 {
                    pick = u32::MAX;
                }
            }
            if pick != u32::MAX {
                img.put_pixel(x as u32, y as u32, image::Rgb(colour(pick as usize)));
            }
        }
    }
    Some(img)
}

// ---- meshes -----------------------------------------------------------------------------

/// A triangle mesh to draw: map-frame vertices (z up), triangles with a colour index each.
#[derive(Debug, Clone, Default)]
pub struct SceneMesh {
    pub name: String,
    pub vertices: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
    /// Index into `colours` per triangle.
    pub tri_colour: Vec<u16>,
    /// Linear RGB.
    pub colours: Vec<[f32; 3]>,
    /// Metres towards the camera added in the depth test (markings lie on the road).
    pub depth_bias: f64,
}

/// The class colour (linear) a mesh file's stem stands for (`road.obj` → road_surface).
fn stem_colour(stem: &str) -> [f32; 3] {
    let class = match stem {
        "road" => "road_surface",
        "markings" => "road_marking",
        "buildings" => "building",
        "vegetation" => "tree",
        "poles" => "traffic_pole",
        other => other,
    };
    tjy_reconstructor::reconstruct::CLASS_COLOURS
        .iter()
        .find(|(n, _)| *n == class)
        .map(|(_, c)| [c[0], c[1], c[2]])
        .unwrap_or([0.5, 0.5, 0.5])
}

/// `newmtl` → `Kd` of an MTL text.
fn parse_mtl(text: &str) -> BTreeMap<String, [f32; 3]> {
    let mut out = BTreeMap::new();
    let mut current: Option<String> = None;
    for line in text.lines() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("newmtl") => current = it.next().map(str::to_string),
            Some("Kd") => {
                let v: Vec<f32> = it.filter_map(|t| t.parse().ok()).collect();
                if let (Some(name), [r, g, b, ..]) = (&current, v.as_slice()) {
                    out.insert(name.clone(), [*r, *g, *b]);
                }
            }
            _ => {}
        }
    }
    out
}

/// Reads a Wavefront OBJ (`v`, `f` with any `v/vt/vn` form, negative indices, polygons
/// as fans; `usemtl` colours from the `mtllib` beside it, else the class colour of the
/// file's name).
pub fn read_obj(path: &Path) -> Result<SceneMesh> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let fallback = stem_colour(&stem);
    let mut mesh = SceneMesh { name: stem.clone(), colours: vec![fallback], ..SceneMesh::default() };
    let mut materials: BTreeMap<String, [f32; 3]> = BTreeMap::new();
    let mut colour_index: BTreeMap<String, u16> = BTreeMap::new();
    let mut current = 0u16;
    for (n, line) in text.lines().enumerate() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("v") => {
                let v: Vec<f64> = it.take(3).filter_map(|t| t.parse().ok()).collect();
                match v[..] {
                    [x, y, z] => mesh.vertices.push([x, y, z]),
                    _ => bail!("{}:{}: bad vertex", path.display(), n + 1),
                }
            }
            Some("f") => {
                let nv = mesh.vertices.len() as i64;
                let idx: Vec<u32> = it
                    .filter_map(|t| t.split('/').next()?.parse::<i64>().ok())
                    .filter_map(|i| {
                        let k = if i < 0 { nv + i } else { i - 1 };
                        (0..nv).contains(&k).then_some(k as u32)
                    })
                    .collect();
                for k in 1..idx.len().saturating_sub(1) {
                    mesh.triangles.push([idx[0], idx[k], idx[k + 1]]);
                    mesh.tri_colour.push(current);
                }
            }
            Some("mtllib") => {
                if let (Some(name), Some(dir)) = (it.next(), path.parent()) {
                    if let Ok(t) = std::fs::read_to_string(dir.join(name)) {
                        materials.extend(parse_mtl(&t));
                    }
                }
            }
            Some("usemtl") => {
                let name = it.next().unwrap_or_default().to_string();
                let next = mesh.colours.len() as u16;
                current = *colour_index.entry(name.clone()).or_insert_with(|| {
                    mesh.colours.push(materials.get(&name).copied().unwrap_or(fallback));
                    next
                });
            }
            _ => {}
        }
    }
    if stem == "markings" {
        mesh.depth_bias = 0.05;
    }
    Ok(mesh)
}

type Mat4 = [[f64; 4]; 4];

fn mat_mul(a: &Mat4, b: &Mat4) -> Mat4 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..4).map(|k| a[i][k] * b[k][j]).sum()))
}

const IDENTITY: Mat4 = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];

/// A glTF node's local matrix (`matrix`, else T·R·S).
fn node_matrix(node: &serde_json::Value) -> Mat4 {
    let nums = |k: &str| -> Option<Vec<f64>> {
        node.get(k)?.as_array().map(|a| a.iter().filter_map(serde_json::Value::as_f64).collect())
    };
    if let Some(m) = nums("matrix").filter(|m| m.len() == 16) {
        // Column-major.
        return std::array::from_fn(|i| std::array::from_fn(|j| m[j * 4 + i]));
    }
    let t = nums("translation").filter(|v| v.len() == 3).unwrap_or_else(|| vec![0.0; 3]);
    let q = nums("rotation").filter(|v| v.len() == 4).unwrap_or_else(|| vec![0.0, 0.0, 0.0, 1.0]);
    let s = nums("scale").filter(|v| v.len() == 3).unwrap_or_else(|| vec![1.0; 3]);
    let (x, y, z, w) = (q[0], q[1], q[2], q[3]);
    let r = [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ];
    let mut m = IDENTITY;
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = r[i][j] * s[j];
        }
        m[i][3] = t[i];
    }
    m
}

/// The bytes of a glTF accessor's elements: (data, count, stride, element size).
fn accessor<'a>(doc: &serde_json::Value, bin: &'a [u8], index: u64, elem: usize) -> Result<(&'a [u8], usize, usize)> {
    let acc = doc["accessors"].get(index as usize).context("glTF accessor out of range")?;
    let count = acc["count"].as_u64().context("glTF accessor without count")? as usize;
    let view = doc["bufferViews"].get(acc["bufferView"].as_u64().context("sparse glTF accessor")? as usize);
    let view = view.context("glTF buffer view out of range")?;
    if view["buffer"].as_u64().unwrap_or(0) != 0 {
        bail!("glTF buffer other than the GLB's own");
    }
    let start = view["byteOffset"].as_u64().unwrap_or(0) as usize + acc["byteOffset"].as_u64().unwrap_or(0) as usize;
    let stride = view["byteStride"].as_u64().map(|s| s as usize).unwrap_or(elem).max(elem);
    let need = if count == 0 { 0 } else { (count - 1).saturating_mul(stride).saturating_add(elem) };
    let end = start.checked_add(need).context("glTF accessor overflows")?;
    let data = bin.get(start..end).context("glTF accessor beyond the binary chunk")?;
    Ok((data, count, stride))
}

/// Reads a GLB (glTF 2.0 binary): every triangle primitive of the default scene, node
/// transforms applied, glTF's y-up axes turned back into the map's z-up
/// (`(x, y, z)_gltf = (x, z, −y)_map`), base colours as the triangles' colours.
pub fn read_glb(path: &Path) -> Result<Vec<SceneMesh>> {
    let b = std::fs::read(path).with_context(|| format!("{}", path.display()))?;
    let u32_at = |at: usize| -> Option<usize> {
        b.get(at..at + 4).map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]) as usize)
    };
    if b.get(0..4) != Some(b"glTF") {
        bail!("{}: not a GLB file", path.display());
    }
    let js_len = u32_at(12).context("GLB header cut short")?;
    if b.get(16..20) != Some(b"JSON") {
        bail!("{}: first GLB chunk is not JSON", path.display());
    }
    let js = b.get(20..20 + js_len).context("GLB JSON chunk cut short")?;
    let doc: serde_json::Value = serde_json::from_slice(js).context("GLB JSON chunk")?;
    let bin_at = 20 + js_len;
    let bin: &[u8] = match u32_at(bin_at) {
        Some(n) if b.get(bin_at + 4..bin_at + 8) == Some(b"BIN\0") => {
            b.get(bin_at + 8..bin_at + 8 + n).context("GLB binary chunk cut short")?
        }
        _ => &[],
    };
    let scene = doc["scene"].as_u64().unwrap_or(0) as usize;
    let roots: Vec<u64> = doc["scenes"][scene]["nodes"]
        .as_array()
        .map(|a| a.iter().filter_map(serde_json::Value::as_u64).collect())
        .unwrap_or_default();
    let mut out = Vec::new();
    let mut stack: Vec<(u64, Mat4, usize)> = roots.iter().rev().map(|&n| (n, IDENTITY, 0)).collect();
    while let Some((n, parent, depth)) = stack.pop() {
        if depth > 64 {
            bail!("{}: glTF node tree deeper than 64 (a cycle?)", path.display());
        }
        let node = &doc["nodes"][n as usize];
        let m = mat_mul(&parent, &node_matrix(node));
        if let Some(children) = node["children"].as_array() {
            for c in children.iter().rev().filter_map(serde_json::Value::as_u64) {
                stack.push((c, m, depth + 1));
            }
        }
        let Some(mesh_index) = node["mesh"].as_u64() else { continue };
        let mesh = &doc["meshes"][mesh_index as usize];
        let name = mesh["name"].as_str().unwrap_or("mesh").to_string();
        for prim in mesh["primitives"].as_array().into_iter().flatten() {
            if prim["mode"].as_u64().unwrap_or(4) != 4 {
                continue;
            }
            let Some(pos) = prim["attributes"]["POSITION"].as_u64() else { continue };
            if doc["accessors"][pos as usize]["componentType"].as_u64() != Some(5126) {
                continue;
            }
            let (data, count, stride) = accessor(&doc, bin, pos, 12)?;
            let f = |i: usize, k: usize| {
                let at = i * stride + 4 * k;
                f64::from(f32::from_le_bytes([data[at], data[at + 1], data[at + 2], data[at + 3]]))
            };
            let vertices: Vec<[f64; 3]> = (0..count)
                .map(|i| {
                    let p = [f(i, 0), f(i, 1), f(i, 2)];
                    let g: [f64; 3] = std::array::from_fn(|r| (0..3).map(|c| m[r][c] * p[c]).sum::<f64>() + m[r][3]);
                    [g[0], -g[2], g[1]]
                })
                .collect();
            let indices: Vec<u32> = match prim["indices"].as_u64() {
                Some(ix) => {
                    let ct = doc["accessors"][ix as usize]["componentType"].as_u64().unwrap_or(0);
                    let size = match ct {
                        5121 => 1,
                        5123 => 2,
                        5125 => 4,
                        _ => bail!("{}: glTF index type {ct}", path.display()),
                    };
                    let (d, n, st) = accessor(&doc, bin, ix, size)?;
                    (0..n)
                        .map(|i| {
                            let a = i * st;
                            match size {
                                1 => u32::from(d[a]),
                                2 => u32::from(u16::from_le_bytes([d[a], d[a + 1]])),
                                _ => u32::from_le_bytes([d[a], d[a + 1], d[a + 2], d[a + 3]]),
                            }
                        })
                        .collect()
                }
                None => (0..count as u32).collect(),
            };
            let triangles: Vec<[u32; 3]> = indices
                .chunks_exact(3)
                .filter(|t| t.iter().all(|&i| (i as usize) < count))
                .map(|t| [t[0], t[1], t[2]])
                .collect();
            let colour = prim["material"]
                .as_u64()
                .and_then(|mi| doc["materials"][mi as usize]["pbrMetallicRoughness"]["baseColorFactor"].as_array())
                .map(|c| std::array::from_fn(|k| c.get(k).and_then(serde_json::Value::as_f64).unwrap_or(0.5) as f32))
                .unwrap_or_else(|| stem_colour(&name));
            let tri_colour = vec![0; triangles.len()];
            let depth_bias = if name == "markings" { 0.05 } else { 0.0 };
            out.push(SceneMesh {
                name: name.clone(),
                vertices,
                triangles,
                tri_colour,
                colours: vec![colour],
                depth_bias,
            });
        }
    }
    Ok(out)
}

// ---- rasteriser -------------------------------------------------------------------------

type V3 = nalgebra::Vector3<f64>;

/// The camera of [`render_scene`].
#[derive(Debug, Clone, Copy)]
pub struct View {
    /// Direction the camera looks from, degrees counter-clockwise from +x (east).
    pub azimuth_deg: f64,
    /// Degrees above the horizon.
    pub elevation_deg: f64,
    pub width: u32,
    pub height: u32,
}

impl Default for View {
    fn default() -> Self {
        Self { azimuth_deg: 235.0, elevation_deg: 35.0, width: 1200, height: 720 }
    }
}

/// Draws `meshes` from an oblique viewpoint (orthographic, framed to their bounds):
/// z-buffer, flat Lambert shading (two-sided, one directional light plus ambient),
/// rendered at twice the size and box-filtered. `None` without a finite triangle.
pub fn render_scene(meshes: &[SceneMesh], view: View) -> Option<RgbImage> {
    let (az, el) = (view.azimuth_deg.to_radians(), view.elevation_deg.to_radians());
    let eye = V3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
    let fwd = -eye;
    // Looking straight down, east is right.
    let right = fwd.cross(&V3::z()).try_normalize(1e-12).unwrap_or_else(V3::x);
    let up = right.cross(&fwd);
    let mut light = eye * 0.5 - right * 0.4;
    light.z = 1.0;
    let light = light.normalize();
    let finite = |v: &[f64; 3]| v.iter().all(|c| c.is_finite());
    // Frame: the extent of every vertex used by a triangle, in view coordinates.
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for m in meshes {
        for t in &m.triangles {
            for &i in t {
                let Some(v) = m.vertices.get(i as usize).filter(|v| finite(v)) else { continue };
                let v = V3::from(*v);
                let uv = [v.dot(&right), v.dot(&up)];
                for d in 0..2 {
                    lo[d] = lo[d].min(uv[d]);
                    hi[d] = hi[d].max(uv[d]);
                }
            }
        }
    }
    if lo[0] > hi[0] {
        return None;
    }
    let (w, h) = (view.width.max(8) as usize * 2, view.height.max(8) as usize * 2);
    let s = 0.94 * (w as f64 / (hi[0] - lo[0]).max(1e-9)).min(h as f64 / (hi[1] - lo[1]).max(1e-9));
    let (cu, cv) = (0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]));
    let project = |v: &V3| -> [f64; 3] {
        [(v.dot(&right) - cu) * s + w as f64 * 0.5, h as f64 * 0.5 - (v.dot(&up) - cv) * s, v.dot(&fwd)]
    };
    let mut zbuf = vec![f64::INFINITY; w * h];
    let mut rgb = vec![BACKGROUND; w * h];
    for m in meshes {
        for (ti, t) in m.triangles.iter().enumerate() {
            let Some(p) = t
                .iter()
                .map(|&i| m.vertices.get(i as usize).filter(|v| finite(v)).map(|v| V3::from(*v)))
                .collect::<Option<Vec<_>>>()
            else {
                continue;
            };
            let Some(mut n) = (p[1] - p[0]).cross(&(p[2] - p[0])).try_normalize(0.0) else {
                continue;
            };
            if n.dot(&fwd) > 0.0 {
                n = -n;
            }
            let k = (0.32 + 0.68 * n.dot(&light).max(0.0)) as f32;
            let base = m.colours.get(m.tri_colour.get(ti).copied().unwrap_or(0) as usize).copied().unwrap_or([0.5; 3]);
            let c = srgb([base[0] * k, base[1] * k, base[2] * k]);
            let q = [project(&p[0]), project(&p[1]), project(&p[2])];
            let area = (q[1][0] - q[0][0]) * (q[2][1] - q[0][1]) - (q[1][1] - q[0][1]) * (q[2][0] - q[0][0]);
            if area.abs() < 1e-12 {
                continue;
            }
            let x0 = q.iter().map(|v| v[0]).fold(f64::INFINITY, f64::min).floor().max(0.0) as usize;
            let x1 = (q.iter().map(|v| v[0]).fold(f64::NEG_INFINITY, f64::max).ceil() as usize).min(w - 1);
            let y0 = q.iter().map(|v| v[1]).fold(f64::INFINITY, f64::min).floor().max(0.0) as usize;
            let y1 = (q.iter().map(|v| v[1]).fold(f64::NEG_INFINITY, f64::max).ceil() as usize).min(h - 1);
            for y in y0..=y1 {
                let py = y as f64 + 0.5;
                for x in x0..=x1 {
                    let px = x as f64 + 0.5;
                    let e = |a: [f64; 3], b: [f64; 3]| (b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0]);
                    let (w0, w1, w2) = (e(q[1], q[2]) / area, e(q[2], q[0]) / area, e(q[0], q[1]) / area);
                    if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                        continue;
                    }
                    let z = w0 * q[0][2] + w1 * q[1][2] + w2 * q[2][2] - m.depth_bias;
                    let at = y * w + x;
                    if z < zbuf[at] {
                        zbuf[at] = z;
                        rgb[at] = c;
                    }
                }
            }
        }
    }
    let (ow, oh) = (w / 2, h / 2);
    let mut img = RgbImage::new(ow as u32, oh as u32);
    for y in 0..oh {
        for x in 0..ow {
            let px = [
                rgb[2 * y * w + 2 * x],
                rgb[2 * y * w + 2 * x + 1],
                rgb[(2 * y + 1) * w + 2 * x],
                rgb[(2 * y + 1) * w + 2 * x + 1],
            ];
            let c: [u8; 3] = std::array::from_fn(|k| ((px.iter().map(|p| u32::from(p[k])).sum::<u32>() + 2) / 4) as u8);
            img.put_pixel(x as u32, y as u32, image::Rgb(c));
        }
    }
    Some(img)
}

// ---- SVG charts -------------------------------------------------------------------------

/// XML-escaped text.
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

/// About `n` round tick values covering [lo, hi].
fn ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let span = (hi - lo).max(1e-12);
    let raw = span / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0].iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    let mut out = Vec::new();
    let mut v = (lo / step).ceil() * step;
    while v <= hi + step * 1e-9 && out.len() < 50 {
        out.push(if v.abs() < step * 1e-9 { 0.0 } else { v });
        v += step;
    }
    out
}

fn fmt_tick(v: f64) -> String {
    let s = format!("{v:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.to_string()
    }
}

/// Distinct line colours for chart series.
pub const SERIES_COLOURS: [&str; 6] = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"];

/// A line chart (inline SVG) of `series` (name, y per x = 0, 1, 2, …) with axes, ticks
/// and a legend; `None` when no series has a finite value.
pub fn line_chart(series: &[(String, Vec<f64>)], x_label: &str, y_label: &str) -> Option<String> {
    let finite = || series.iter().flat_map(|(_, v)| v.iter().copied()).filter(|v| v.is_finite());
    let ymax = finite().fold(f64::NEG_INFINITY, f64::max);
    let ymin = finite().fold(f64::INFINITY, f64::min);
    if !ymax.is_finite() {
        return None;
    }
    // The y range hugs the data (RMSE curves change by little against their size).
    let span = if ymax > ymin { ymax - ymin } else { ymax.abs().max(1.0) * 0.1 };
    let ylo = if ymin >= 0.0 { (ymin - 0.08 * span).max(0.0) } else { ymin - 0.08 * span };
    let yhi = ymax + 0.08 * span;
    let xmax = series.iter().map(|(_, v)| v.len()).max().unwrap_or(1).saturating_sub(1).max(1) as f64;
    // The legend goes below the axes, one row per series.
    let legend_h = 18.0 * series.len() as f64;
    let (w, l, r, t, b) = (760.0, 70.0, 20.0, 20.0, 50.0);
    let h = 340.0 + legend_h;
    let b = b + legend_h;
    let px = |x: f64| l + x / xmax * (w - l - r);
    let py = |y: f64| t + (1.0 - (y - ylo) / (yhi - ylo)) * (h - t - b);
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" class="chart" font-family="sans-serif" font-size="12">"#
    );
    let _ = write!(
        s,
        r##"<rect x="{l}" y="{t}" width="{}" height="{}" fill="#fff" stroke="#999"/>"##,
        w - l - r,
        h - t - b
    );
    for v in ticks(ylo, yhi, 6) {
        let y = py(v);
        let _ = write!(
            s,
            r##"<line x1="{l}" x2="{}" y1="{y:.1}" y2="{y:.1}" stroke="#e3e3e3"/><text x="{}" y="{:.1}" text-anchor="end">{}</text>"##,
            w - r,
            l - 6.0,
            y + 4.0,
            fmt_tick(v)
        );
    }
    // Whole iterations only.
    for v in ticks(0.0, xmax, 8).into_iter().filter(|v| v.fract() == 0.0) {
        let x = px(v);
        let _ = write!(
            s,
            r##"<line x1="{x:.1}" x2="{x:.1}" y1="{}" y2="{}" stroke="#999"/><text x="{x:.1}" y="{}" text-anchor="middle">{}</text>"##,
            h - b,
            h - b + 5.0,
            h - b + 18.0,
            fmt_tick(v)
        );
    }
    let _ = write!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">{}</text><text x="16" y="{}" text-anchor="middle" transform="rotate(-90 16 {})">{}</text>"#,
        (l + w - r) / 2.0,
        h - legend_h - 12.0,
        esc(x_label),
        (t + h - b) / 2.0,
        (t + h - b) / 2.0,
        esc(y_label)
    );
    for (k, (name, v)) in series.iter().enumerate() {
        let colour = SERIES_COLOURS[k % SERIES_COLOURS.len()];
        let pts: Vec<String> = v
            .iter()
            .enumerate()
            .filter(|(_, y)| y.is_finite())
            .map(|(x, y)| format!("{:.1},{:.1}", px(x as f64), py(*y)))
            .collect();
        let _ = write!(s, r#"<polyline fill="none" stroke="{colour}" stroke-width="2" points="{}"/>"#, pts.join(" "));
        if pts.len() == 1 {
            let _ = write!(s, r#"<circle cx="{}" cy="{}" r="3" fill="{colour}"/>"#, px(0.0), py(v[0]));
        }
        let ly = h - legend_h + 4.0 + 18.0 * k as f64;
        let _ = write!(
            s,
            r#"<line x1="{l}" x2="{}" y1="{ly}" y2="{ly}" stroke="{colour}" stroke-width="3"/><text x="{}" y="{}">{}</text>"#,
            l + 24.0,
            l + 30.0,
            ly + 4.0,
            esc(name)
        );
    }
    s.push_str("</svg>");
    Some(s)
}

/// A horizontal bar chart (inline SVG): one bar per (name, value, colour, the value as
/// written beside the bar).
pub fn bar_chart(bars: &[(String, f64, [u8; 3], String)]) -> String {
    let max = bars.iter().map(|b| b.1).filter(|v| v.is_finite()).fold(0.0, f64::max).max(1e-12);
    let (w, row, l) = (760.0, 22.0, 130.0);
    let h = 10.0 + row * bars.len() as f64;
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" class="chart" font-family="sans-serif" font-size="12">"#
    );
    for (k, (name, v, c, text)) in bars.iter().enumerate() {
        let y = 5.0 + row * k as f64;
        let bw = if v.is_finite() { (v / max * (w - l - 120.0)).max(0.0) } else { 0.0 };
        let _ = write!(
            s,
            r##"<text x="{}" y="{}" text-anchor="end">{}</text><rect x="{l}" y="{y}" width="{bw:.1}" height="{}" fill="{}" stroke="#555" stroke-width="0.5"/><text x="{}" y="{}">{}</text>"##,
            l - 6.0,
            y + 15.0,
            esc(name),
            row - 6.0,
            hex(*c),
            l + bw + 6.0,
            y + 15.0,
            esc(text)
        );
    }
    s.push_str("</svg>");
    s
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn base64_matches_the_rfc_vectors() {
        for (i, o) in
            [("", ""), ("f", "Zg=="), ("fo", "Zm8="), ("foo", "Zm9v"), ("foob", "Zm9vYg=="), ("fooba", "Zm9vYmE=")]
        {
            assert_eq!(base64(i.as_bytes()), o);
        }
    }

    #[test]
    fn a_cube_renders_deterministically_with_shading() {
        let v: Vec<[f64; 3]> = (0..8).map(|i| [(i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64]).collect();
        let f = [
            [0, 2, 1],
            [1, 2, 3],
            [4, 5, 6],
            [5, 7, 6],
            [0, 1, 4],
            [1, 5, 4],
            [2, 6, 3],
            [3, 6, 7],
            [0, 4, 2],
            [2, 4, 6],
            [1, 3, 5],
            [3, 7, 5],
        ];
        let m = SceneMesh {
            name: "buildings".into(),
            vertices: v,
            triangles: f.to_vec(),
            tri_colour: vec![0; 12],
            colours: vec![[0.7, 0.6, 0.5]],
            depth_bias: 0.0,
        };
        let view = View { width: 64, height: 48, ..View::default() };
        let a = render_scene(std::slice::from_ref(&m), view).unwrap();
        let b = render_scene(std::slice::from_ref(&m), view).unwrap();
        assert_eq!(a.as_raw(), b.as_raw());
        let distinct: std::collections::BTreeSet<[u8; 3]> = a.pixels().map(|p| p.0).collect();
        // Background, three visible faces of different shade, and their blends.
        assert!(distinct.len() >= 4, "{distinct:?}");
        assert!(render_scene(&[], view).is_none());
    }

    #[test]
    fn top_view_keeps_the_highest_point() {
        let pts = [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [10.0, 5.0, 0.0]];
        let img = top_view(&pts, |i| [i as u8 * 100, 0, 0], 100).unwrap();
        assert_eq!(img.width(), 100);
        assert_eq!(img.get_pixel(0, img.height() - 1).0, [100, 0, 0]);
        assert!(top_view(&[[f64::NAN; 3]], |_| [0; 3], 100).is_none());
    }

    #[test]
    fn charts_are_svg() {
        let c = line_chart(&[("a".into(), vec![0.3, 0.2, 0.21])], "iteration", "RMSE (m)").unwrap();
        assert!(c.starts_with("<svg") && c.ends_with("</svg>") && c.contains("polyline"));
        assert!(line_chart(&[("a".into(), vec![f64::NAN])], "x", "y").is_none());
        assert!(bar_chart(&[("road".into(), 3.0, [1, 2, 3], "3 points".into())]).contains("#010203"));
    }
}
