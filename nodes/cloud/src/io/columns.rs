//! Named columns → [`Cloud`]: the one place that decides which file field becomes which
//! typed column, shared by the PCD and PLY readers (and the PointCloud2 conversion).
//!
//! Matching is case-insensitive and ignores CloudCompare's `scalar_` prefix:
//! - `x y z` → positions (required);
//! - `normal_x normal_y normal_z` or `nx ny nz` → normals;
//! - `intensity` (also `reflectance`, `remission`) → intensity;
//! - PCL's packed `rgb`/`rgba` (4 bytes, `0x00RRGGBB`) or `red green blue` (`r g b`,
//!   `diffuse_red ...`) → rgb; 16-bit channels are shifted down by 8 when any value
//!   exceeds 255 (LAS convention), float channels in `[0, 1]` are scaled by 255;
//! - `label` of type uint8 → project labels;
//! - `alpha` and PCL's `_` padding fields are dropped; everything else is an extra
//!   (a repeated name gets a `_2`, `_3`, ... suffix).

use crate::cloud::{Cloud, Extra, Scalar};
use crate::io::IoError;
use std::path::Path;

/// One decoded file field.
#[derive(Debug, Clone)]
pub(crate) struct Column {
    pub name: String,
    pub datatype: Scalar,
    pub values: Vec<f64>,
    /// PCL packed colour: `values` hold the 32-bit pattern as an integer.
    pub packed_rgb: bool,
}

fn key(name: &str) -> String {
    let l = name.to_ascii_lowercase();
    l.strip_prefix("scalar_").map(str::to_string).unwrap_or(l)
}

fn take(cols: &mut Vec<Column>, names: &[&str]) -> Option<Column> {
    let i = cols.iter().position(|c| names.contains(&key(&c.name).as_str()))?;
    Some(cols.remove(i))
}

fn channel_to_u8(c: &Column) -> Vec<u8> {
    let max = c.values.iter().copied().filter(|v| v.is_finite()).fold(0.0f64, f64::max);
    let scale = match c.datatype {
        Scalar::U16 | Scalar::I16 | Scalar::U32 | Scalar::I32 if max > 255.0 => 1.0 / 256.0,
        Scalar::F32 | Scalar::F64 if max <= 1.0 => 255.0,
        _ => 1.0,
    };
    c.values.iter().map(|v| (v * scale).round().clamp(0.0, 255.0) as u8).collect()
}

/// Build a cloud from decoded columns of `n` values each.
///
/// # Errors
/// [`IoError::NoPositions`] when x, y or z is missing.
pub(crate) fn assemble(path: &Path, mut cols: Vec<Column>, n: usize) -> Result<Cloud, IoError> {
    let missing = |what: &str| IoError::NoPositions { path: path.to_path_buf(), what: what.to_string() };
    let x = take(&mut cols, &["x"]).ok_or_else(|| missing("no field 'x'"))?;
    let y = take(&mut cols, &["y"]).ok_or_else(|| missing("no field 'y'"))?;
    let z = take(&mut cols, &["z"]).ok_or_else(|| missing("no field 'z'"))?;
    let mut cloud =
        Cloud { xyz: (0..n).map(|i| [x.values[i], y.values[i], z.values[i]]).collect(), ..Cloud::default() };
    let has = |cols: &[Column], names: &[&str]| names.iter().all(|n| cols.iter().any(|c| key(&c.name) == *n));
    for names in [["normal_x", "normal_y", "normal_z"], ["nx", "ny", "nz"]] {
        if cloud.normals.is_none() && has(&cols, &names) {
            let (Some(a), Some(b), Some(c)) =
                (take(&mut cols, &names[..1]), take(&mut cols, &names[1..2]), take(&mut cols, &names[2..]))
            else {
                continue;
            };
            cloud.normals =
                Some((0..n).map(|i| [a.values[i] as f32, b.values[i] as f32, c.values[i] as f32]).collect());
        }
    }
    if let Some(c) = take(&mut cols, &["intensity", "reflectance", "remission"]) {
        cloud.intensity = Some(c.values.iter().map(|v| *v as f32).collect());
    }
    if let Some(i) = cols.iter().position(|c| c.packed_rgb) {
        let c = cols.remove(i);
        cloud.rgb = Some(
            c.values
                .iter()
                .map(|v| {
                    let p = *v as u32;
                    [(p >> 16) as u8, (p >> 8) as u8, p as u8]
                })
                .collect(),
        );
    }
    for names in [["red", "green", "blue"], ["r", "g", "b"], ["diffuse_red", "diffuse_green", "diffuse_blue"]] {
        if cloud.rgb.is_none() && has(&cols, &names) {
            let (Some(r), Some(g), Some(b)) =
                (take(&mut cols, &names[..1]), take(&mut cols, &names[1..2]), take(&mut cols, &names[2..]))
            else {
                continue;
            };
            let (r, g, b) = (channel_to_u8(&r), channel_to_u8(&g), channel_to_u8(&b));
            cloud.rgb = Some((0..n).map(|i| [r[i], g[i], b[i]]).collect());
        }
    }
    if let Some(i) = cols.iter().position(|c| c.name == "label" && c.datatype == Scalar::U8) {
        let c = cols.remove(i);
        cloud.label = Some(c.values.iter().map(|v| *v as u8).collect());
    }
    for c in cols {
        let k = key(&c.name);
        if k == "alpha" || k == "_" || k.is_empty() {
            continue;
        }
        let mut name = c.name.clone();
        let mut k = 2;
        while cloud.extra.iter().any(|e| e.name == name) {
            name = format!("{}_{k}", c.name);
            k += 1;
        }
        cloud.extra.push(Extra { name, datatype: c.datatype, values: c.values });
    }
    Ok(cloud)
}

/// The columns a writer stores for a cloud, in order: `(name, type, value of point i)`.
/// Positions are float64 so they round-trip exactly; normals and intensity float32.
pub(crate) type WriteColumn<'a> = (String, Scalar, Box<dyn Fn(usize) -> f64 + 'a>);

pub(crate) fn write_columns<'a>(cloud: &'a Cloud, normal_names: [&str; 3], rgb_split: bool) -> Vec<WriteColumn<'a>> {
    let mut cols: Vec<WriteColumn<'_>> = Vec::new();
    for (k, n) in ["x", "y", "z"].into_iter().enumerate() {
        cols.push((n.into(), Scalar::F64, Box::new(move |i| cloud.xyz[i][k])));
    }
    if let Some(v) = &cloud.intensity {
        cols.push(("intensity".into(), Scalar::F32, Box::new(move |i| f64::from(v[i]))));
    }
    if let Some(v) = &cloud.rgb {
        if rgb_split {
            for (k, n) in ["red", "green", "blue"].into_iter().enumerate() {
                cols.push((n.into(), Scalar::U8, Box::new(move |i| f64::from(v[i][k]))));
            }
        } else {
            cols.push((
                "rgb".into(),
                Scalar::U32,
                Box::new(move |i| f64::from(u32::from_be_bytes([0, v[i][0], v[i][1], v[i][2]]))),
            ));
        }
    }
    if let Some(v) = &cloud.label {
        cols.push(("label".into(), Scalar::U8, Box::new(move |i| f64::from(v[i]))));
    }
    if let Some(v) = &cloud.normals {
        for (k, n) in normal_names.into_iter().enumerate() {
            cols.push((n.into(), Scalar::F32, Box::new(move |i| f64::from(v[i][k]))));
        }
    }
    for e in &cloud.extra {
        cols.push((e.name.clone(), e.datatype, Box::new(move |i| e.values[i])));
    }
    cols
}
