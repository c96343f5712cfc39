//! Shared by the simulators: errors, the geodetic origin of the `map` frame, binary PLY
//! output, and seeded noise.

use crate::geom::V3;
use rand::Rng;
use std::io::Write;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("bag {path}: {why}")]
    Bag { path: String, why: String },
    #[error("{0}")]
    Config(String),
    #[error("image {path}: {why}")]
    Image { path: String, why: String },
}

pub fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SimError + '_ {
    move |source| SimError::Io { path: path.display().to_string(), source }
}

/// `Ok` when `v` is finite and in [lo, hi]; else an error naming the knob and its range.
pub fn check_range(name: &str, v: f64, lo: f64, hi: f64) -> Result<(), String> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(format!("{name} = {v} is out of range [{lo}, {hi}]"))
    }
}

/// The `map` frame is local ENU (x east, y north, z up) at this WGS-84 origin.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize, schemars::JsonSchema, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GeoOrigin {
    pub latitude_deg: f64,
    pub longitude_deg: f64,
    pub altitude_m: f64,
}

impl Default for GeoOrigin {
    /// Near Tongji University's Jiading campus, Shanghai.
    fn default() -> Self {
        Self { latitude_deg: 31.2865, longitude_deg: 121.2150, altitude_m: 4.0 }
    }
}

const WGS84_A: f64 = 6_378_137.0;
const WGS84_E2: f64 = 6.694_379_990_14e-3;

impl GeoOrigin {
    /// Radii of curvature (meridian, prime vertical) at the origin.
    fn radii(&self) -> (f64, f64) {
        let lat = self.latitude_deg.to_radians();
        let s2 = lat.sin().powi(2);
        let n = WGS84_A / (1.0 - WGS84_E2 * s2).sqrt();
        let m = WGS84_A * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s2).powf(1.5);
        (m, n)
    }

    /// Local ENU → (lat°, lon°, alt m): the tangent-plane approximation, exact to well
    /// under a millimetre over the few hundred metres of a scene.
    pub fn to_llh(&self, p: &V3) -> (f64, f64, f64) {
        let (m, n) = self.radii();
        let lat = self.latitude_deg + (p.y / m).to_degrees();
        let lon = self.longitude_deg + (p.x / (n * self.latitude_deg.to_radians().cos())).to_degrees();
        (lat, lon, self.altitude_m + p.z)
    }

    /// Inverse of [`to_llh`](Self::to_llh).
    pub fn to_enu(&self, lat: f64, lon: f64, alt: f64) -> V3 {
        let (m, n) = self.radii();
        let y = (lat - self.latitude_deg).to_radians() * m;
        let x = (lon - self.longitude_deg).to_radians() * n * self.latitude_deg.to_radians().cos();
        V3::new(x, y, alt - self.altitude_m)
    }
}

/// A PLY property type.
#[derive(Debug, Clone, Copy)]
pub enum PlyType {
    F32,
    F64,
    U8,
    U16,
    U32,
}

impl PlyType {
    fn name(self) -> &'static str {
        match self {
            Self::F32 => "float",
            Self::F64 => "double",
            Self::U8 => "uchar",
            Self::U16 => "ushort",
            Self::U32 => "uint",
        }
    }
}

/// Binary little-endian PLY writer: declare the fields, then push rows of f64 values
/// (converted to each field's type).
pub struct PlyWriter {
    fields: Vec<(String, PlyType)>,
    body: Vec<u8>,
    rows: usize,
}

impl PlyWriter {
    pub fn new(fields: &[(&str, PlyType)]) -> Self {
        Self { fields: fields.iter().map(|(n, t)| (n.to_string(), *t)).collect(), body: Vec::new(), rows: 0 }
    }

    pub fn push(&mut self, values: &[f64]) {
        debug_assert_eq!(values.len(), self.fields.len());
        for ((_, t), v) in self.fields.iter().zip(values) {
            match t {
                PlyType::F32 => self.body.extend_from_slice(&(*v as f32).to_le_bytes()),
                PlyType::F64 => self.body.extend_from_slice(&v.to_le_bytes()),
                PlyType::U8 => self.body.push(*v as u8),
                PlyType::U16 => self.body.extend_from_slice(&(*v as u16).to_le_bytes()),
                PlyType::U32 => self.body.extend_from_slice(&(*v as u32).to_le_bytes()),
            }
        }
        self.rows += 1;
    }

    pub fn len(&self) -> usize {
        self.rows
    }

    pub fn is_empty(&self) -> bool {
        self.rows == 0
    }

    pub fn write(&self, path: &Path, comment: &str) -> Result<(), SimError> {
        let mut f = std::io::BufWriter::new(std::fs::File::create(path).map_err(io_err(path))?);
        let mut head =
            format!("ply\nformat binary_little_endian 1.0\ncomment {comment}\nelement vertex {}\n", self.rows);
        for (n, t) in &self.fields {
            head += &format!("property {} {n}\n", t.name());
        }
        head += "end_header\n";
        f.write_all(head.as_bytes()).map_err(io_err(path))?;
        f.write_all(&self.body).map_err(io_err(path))?;
        f.flush().map_err(io_err(path))
    }
}

/// A standard normal sample (Box–Muller), from the caller's seeded generator.
pub fn gauss(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Write a JSON truth file (pretty, deterministic key order from the serde structs).
pub fn write_json(path: &Path, v: &impl serde::Serialize) -> Result<(), SimError> {
    let text = serde_json::to_string_pretty(v).map_err(|e| SimError::Config(format!("{}: {e}", path.display())))?;
    std::fs::write(path, text + "\n").map_err(io_err(path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geodetic_round_trip() {
        let g = GeoOrigin::default();
        let p = V3::new(123.4, -56.7, 8.9);
        let (lat, lon, alt) = g.to_llh(&p);
        let q = g.to_enu(lat, lon, alt);
        assert!((p - q).norm() < 1e-9);
        // 1e-5 degree of latitude is about 1.11 m.
        let d = g.to_enu(g.latitude_deg + 1e-5, g.longitude_deg, g.altitude_m);
        assert!((d.y - 1.109).abs() < 0.01, "{d}");
    }
}

/// A binary little-endian PLY of scalar vertex properties, read back as columns.
#[derive(Debug, Clone, Default)]
pub struct PlyColumns {
    pub names: Vec<String>,
    pub columns: Vec<Vec<f64>>,
}

impl PlyColumns {
    pub fn get(&self, name: &str) -> Option<&[f64]> {
        self.names.iter().position(|n| n == name).map(|i| self.columns[i].as_slice())
    }

    pub fn len(&self) -> usize {
        self.columns.first().map_or(0, Vec::len)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Read what [`PlyWriter`] writes (binary little-endian, scalar properties only).
pub fn read_ply(path: &Path) -> Result<PlyColumns, SimError> {
    let bad = |why: String| SimError::Config(format!("{}: {why}", path.display()));
    let buf = std::fs::read(path).map_err(io_err(path))?;
    let end = buf.windows(11).position(|w| w == b"end_header\n").ok_or_else(|| bad("no end_header".into()))? + 11;
    let head = std::str::from_utf8(&buf[..end]).map_err(|_| bad("header is not text".into()))?;
    if !head.contains("format binary_little_endian 1.0") {
        return Err(bad("only binary_little_endian PLY is read here".into()));
    }
    let mut count = 0usize;
    let mut props: Vec<(String, usize, u8)> = Vec::new();
    for line in head.lines() {
        let w: Vec<&str> = line.split_whitespace().collect();
        match w.as_slice() {
            ["element", "vertex", n] => count = n.parse().map_err(|_| bad(format!("vertex count '{n}'")))?,
            ["property", ty, name] => {
                let (size, kind) = match *ty {
                    "float" | "float32" => (4, b'f'),
                    "double" | "float64" => (8, b'd'),
                    "uchar" | "uint8" => (1, b'B'),
                    "ushort" | "uint16" => (2, b'H'),
                    "uint" | "uint32" => (4, b'I'),
                    "int" | "int32" => (4, b'i'),
                    other => return Err(bad(format!("property type '{other}'"))),
                };
                props.push((name.to_string(), size, kind));
            }
            _ => {}
        }
    }
    let stride: usize = props.iter().map(|p| p.1).sum();
    if buf.len() < end + stride * count {
        return Err(bad(format!("{} vertices of {stride} bytes do not fit in the file", count)));
    }
    let mut columns = vec![Vec::with_capacity(count); props.len()];
    for r in 0..count {
        let mut o = end + r * stride;
        for (c, (_, size, kind)) in props.iter().enumerate() {
            let b = &buf[o..o + size];
            let v = match kind {
                b'f' => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                b'd' => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
                b'B' => b[0] as f64,
                b'H' => u16::from_le_bytes([b[0], b[1]]) as f64,
                b'I' => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                _ => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            };
            columns[c].push(v);
            o += size;
        }
    }
    Ok(PlyColumns { names: props.into_iter().map(|p| p.0).collect(), columns })
}

/// Class colours for previews (0 marking … 6 building).
pub const CLASS_RGB: [[u8; 3]; 7] =
    [[250, 250, 250], [90, 90, 96], [110, 190, 80], [220, 60, 50], [250, 200, 40], [30, 120, 40], [120, 140, 220]];

/// A top view of labelled points as a PNG (`px` metres per pixel), highest point wins.
pub fn top_view_png(x: &[f64], y: &[f64], z: &[f64], label: &[f64], px: f64, path: &Path) -> Result<(), SimError> {
    let n = x.len().min(y.len()).min(z.len()).min(label.len());
    if n == 0 {
        return Err(SimError::Config(format!("{}: no points to draw", path.display())));
    }
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for i in 0..n {
        x0 = x0.min(x[i]);
        x1 = x1.max(x[i]);
        y0 = y0.min(y[i]);
        y1 = y1.max(y[i]);
    }
    let w = (((x1 - x0) / px).ceil() as u32 + 1).min(4096);
    let h = (((y1 - y0) / px).ceil() as u32 + 1).min(4096);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([20, 20, 24]));
    let mut top = vec![f64::NEG_INFINITY; (w * h) as usize];
    for i in 0..n {
        let c = (((x[i] - x0) / px) as u32).min(w - 1);
        let r = (((y1 - y[i]) / px) as u32).min(h - 1);
        let k = (r * w + c) as usize;
        if z[i] > top[k] {
            top[k] = z[i];
            let l = label[i] as usize;
            img.put_pixel(c, r, image::Rgb(*CLASS_RGB.get(l).unwrap_or(&[255, 0, 255])));
        }
    }
    img.save(path).map_err(|e| SimError::Image { path: path.display().to_string(), why: e.to_string() })
}
