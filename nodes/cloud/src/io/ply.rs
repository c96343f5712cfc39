//! PLY (Stanford polygon format): `ascii`, `binary_little_endian`, `binary_big_endian`.
//!
//! Written here rather than taken from a crate: the parser is small, and owning it lets
//! every count be checked against the bytes before anything is allocated.
//!
//! Only the `vertex` element is read. Elements before it (any name, with scalar or list
//! properties) are skipped record by record; elements after it (faces, edges) are not
//! looked at. List properties inside `vertex` are skipped. Vertex properties map to
//! typed columns as [`crate::io::columns`] says (`x y z`, `nx ny nz`, `red green blue`,
//! `intensity` or CloudCompare's `scalar_intensity`, uint8 `label`); the rest are extras.
//!
//! The writer stores `double x y z` (exact), `float intensity`, `uchar red green blue`,
//! `uchar label`, `float nx ny nz` and extras in their own type (64-bit integers as
//! `double`: PLY has no 64-bit integer type).

use crate::cloud::{Cloud, Scalar};
use crate::io::columns::{assemble, write_columns, Column};
use crate::io::text::{line_at, parse_number, Tokens};
use crate::io::{At, Encoding, IoError};
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Body {
    Ascii,
    Le,
    Be,
}

#[derive(Debug, Clone)]
enum Property {
    Scalar { name: String, datatype: Scalar },
    List { count: Scalar, item: Scalar },
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Property>,
}

fn ply_type(name: &str) -> Option<Scalar> {
    Some(match name {
        "char" | "int8" => Scalar::I8,
        "uchar" | "uint8" => Scalar::U8,
        "short" | "int16" => Scalar::I16,
        "ushort" | "uint16" => Scalar::U16,
        "int" | "int32" => Scalar::I32,
        "uint" | "uint32" => Scalar::U32,
        "float" | "float32" => Scalar::F32,
        "double" | "float64" => Scalar::F64,
        _ => return None,
    })
}

fn type_name(s: Scalar) -> &'static str {
    match s {
        Scalar::I8 => "char",
        Scalar::U8 => "uchar",
        Scalar::I16 => "short",
        Scalar::U16 => "ushort",
        Scalar::I32 => "int",
        Scalar::U32 => "uint",
        Scalar::F32 => "float",
        Scalar::F64 | Scalar::I64 | Scalar::U64 => "double",
    }
}

fn parse_header(path: &Path, data: &[u8]) -> Result<(Body, Vec<Element>, usize, usize), IoError> {
    let bad = |line: usize, what: String| IoError::BadHeader { path: path.to_path_buf(), at: At::Line(line), what };
    let first = line_at(data, 0, 1).ok_or_else(|| bad(1, "empty file".into()))?;
    if first.text != "ply" {
        return Err(bad(1, "first line is not 'ply'".into()));
    }
    let (mut pos, mut number) = (first.next, 2);
    let mut body = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let line = line_at(data, pos, number).ok_or_else(|| IoError::Truncated {
            path: path.to_path_buf(),
            at: At::Line(number),
            what: "PLY header (no end_header)".into(),
            needed: 1,
            available: 0,
        })?;
        pos = line.next;
        number += 1;
        let n = line.number;
        let w: Vec<&str> = line.text.split_ascii_whitespace().collect();
        match w.as_slice() {
            [] => {}
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _version] => {
                body = Some(match *f {
                    "ascii" => Body::Ascii,
                    "binary_little_endian" => Body::Le,
                    "binary_big_endian" => Body::Be,
                    other => return Err(bad(n, format!("format '{other}'"))),
                })
            }
            ["element", name, count] => {
                let count = count.parse::<u64>().map_err(|_| IoError::BadValue {
                    path: path.to_path_buf(),
                    at: At::Line(n),
                    what: format!("element '{name}' count"),
                    token: count.to_string(),
                })?;
                elements.push(Element { name: name.to_string(), count, props: Vec::new() });
            }
            ["property", "list", ct, it, _name] => {
                let unknown =
                    |t: &str| IoError::UnknownType { path: path.to_path_buf(), at: At::Line(n), name: t.into() };
                let count = ply_type(ct).ok_or_else(|| unknown(ct))?;
                let item = ply_type(it).ok_or_else(|| unknown(it))?;
                if count.is_float() {
                    return Err(bad(n, format!("list count type '{ct}' is not an integer")));
                }
                let el = elements.last_mut().ok_or_else(|| bad(n, "property before any element".into()))?;
                el.props.push(Property::List { count, item });
            }
            ["property", t, name] => {
                let datatype = ply_type(t).ok_or_else(|| IoError::UnknownType {
                    path: path.to_path_buf(),
                    at: At::Line(n),
                    name: t.to_string(),
                })?;
                let el = elements.last_mut().ok_or_else(|| bad(n, "property before any element".into()))?;
                el.props.push(Property::Scalar { name: name.to_string(), datatype });
            }
            ["end_header"] => {
                let body = body.ok_or_else(|| bad(n, "no format line".into()))?;
                return Ok((body, elements, pos, number));
            }
            [key, ..] => {
                return Err(IoError::UnknownKey { path: path.to_path_buf(), at: At::Line(n), key: key.to_string() })
            }
        }
    }
}

/// Read a PLY file's bytes (the vertices).
///
/// # Errors
/// [`IoError`] for a malformed header (naming the line), a body shorter than its element
/// counts, a value that does not parse, or a vertex element without x, y, z.
pub fn read_bytes(path: &Path, data: &[u8]) -> Result<Cloud, IoError> {
    let (body, elements, start, first_line) = parse_header(path, data)?;
    let Some(vi) = elements.iter().position(|e| e.name == "vertex") else {
        return Err(IoError::NoPositions { path: path.to_path_buf(), what: "no 'vertex' element".into() });
    };
    let rest = data.get(start..).unwrap_or_default();
    let mut r = match body {
        Body::Ascii => Reader::Ascii(Tokens::new(rest, first_line)),
        Body::Le | Body::Be => Reader::Binary { data: rest, pos: 0, base: start as u64, be: body == Body::Be },
    };
    for e in &elements[..vi] {
        skip_element(path, &mut r, e)?;
    }
    let v = &elements[vi];
    // Bound the count before allocating: each vertex takes at least one byte per scalar
    // and per list count in binary, two characters per value in ASCII.
    let min_size: u64 = v
        .props
        .iter()
        .map(|p| match p {
            Property::Scalar { datatype, .. } => datatype.size() as u64,
            Property::List { count, .. } => count.size() as u64,
        })
        .sum();
    let (available, per) = match &r {
        Reader::Ascii(_) => (rest.len() as u64, v.props.len() as u64 * 2),
        Reader::Binary { data, pos, .. } => (data.len().saturating_sub(*pos) as u64, min_size),
    };
    if per == 0 || v.count.checked_mul(per).is_none_or(|b| b > available + 1) {
        return Err(IoError::ImplausibleCount {
            path: path.to_path_buf(),
            at: r.at(),
            what: "vertices".into(),
            claimed: v.count,
            available,
            max: available / per.max(1),
        });
    }
    let n = v.count as usize;
    let mut cols: Vec<Column> = v
        .props
        .iter()
        .filter_map(|p| match p {
            Property::Scalar { name, datatype } => Some(Column {
                name: name.clone(),
                datatype: *datatype,
                values: Vec::with_capacity(n),
                packed_rgb: false,
            }),
            Property::List { .. } => None,
        })
        .collect();
    for i in 0..n {
        r.begin_record();
        let mut c = 0;
        for p in &v.props {
            match p {
                Property::Scalar { datatype, name } => {
                    let val = r.value(path, *datatype, || format!("vertex {i} property '{name}'"))?;
                    cols[c].values.push(val);
                    c += 1;
                }
                Property::List { count, item } => r.skip_list(path, *count, *item, || format!("vertex {i} list"))?,
            }
        }
    }
    assemble(path, cols, n)
}

enum Reader<'a> {
    Ascii(Tokens<'a>),
    Binary { data: &'a [u8], pos: usize, base: u64, be: bool },
}

impl Reader<'_> {
    fn at(&self) -> At {
        match self {
            Reader::Ascii(t) => At::Line(t.line),
            Reader::Binary { pos, base, .. } => At::Byte(base + *pos as u64),
        }
    }

    fn begin_record(&mut self) {
        if let Reader::Ascii(t) = self {
            t.skip_blank();
        }
    }

    fn value(&mut self, path: &Path, t: Scalar, what: impl Fn() -> String) -> Result<f64, IoError> {
        let at = self.at();
        match self {
            Reader::Ascii(tokens) => {
                let tok = tokens.next_any().ok_or_else(|| IoError::Truncated {
                    path: path.to_path_buf(),
                    at,
                    what: what(),
                    needed: 1,
                    available: 0,
                })?;
                parse_number(tok, t.is_float()).ok_or_else(|| IoError::BadValue {
                    path: path.to_path_buf(),
                    at,
                    what: format!("{} ({t})", what()),
                    token: String::from_utf8_lossy(tok).into_owned(),
                })
            }
            Reader::Binary { data, pos, be, .. } => {
                let size = t.size();
                let b = data.get(*pos..*pos + size).ok_or_else(|| IoError::Truncated {
                    path: path.to_path_buf(),
                    at,
                    what: what(),
                    needed: size as u64,
                    available: data.len().saturating_sub(*pos) as u64,
                })?;
                *pos += size;
                Ok(t.decode(b, *be))
            }
        }
    }

    fn skip_list(
        &mut self,
        path: &Path,
        count: Scalar,
        item: Scalar,
        what: impl Fn() -> String,
    ) -> Result<(), IoError> {
        let at = self.at();
        let k = self.value(path, count, &what)?;
        if !(0.0..=u32::MAX as f64).contains(&k) {
            return Err(IoError::BadValue {
                path: path.to_path_buf(),
                at,
                what: format!("{} length", what()),
                token: k.to_string(),
            });
        }
        match self {
            Reader::Binary { data, pos, .. } => {
                let len = k as usize * item.size();
                if data.len().saturating_sub(*pos) < len {
                    return Err(IoError::Truncated {
                        path: path.to_path_buf(),
                        at,
                        what: what(),
                        needed: len as u64,
                        available: data.len().saturating_sub(*pos) as u64,
                    });
                }
                *pos += len;
            }
            Reader::Ascii(_) => {
                for _ in 0..k as usize {
                    self.value(path, item, &what)?;
                }
            }
        }
        Ok(())
    }
}

fn skip_element(path: &Path, r: &mut Reader<'_>, e: &Element) -> Result<(), IoError> {
    if e.props.is_empty() {
        return Ok(());
    }
    // Every record consumes at least one byte, so this loop ends when the data does.
    for i in 0..e.count {
        r.begin_record();
        for p in &e.props {
            let what = || format!("element '{}' record {i}", e.name);
            match p {
                Property::Scalar { datatype, .. } => {
                    r.value(path, *datatype, what)?;
                }
                Property::List { count, item } => r.skip_list(path, *count, *item, what)?,
            }
        }
    }
    Ok(())
}

/// Encode a cloud as PLY (`binary_little_endian` or `ascii`), vertices only.
pub fn write_bytes(cloud: &Cloud, encoding: Encoding) -> Vec<u8> {
    let cols = write_columns(cloud, ["nx", "ny", "nz"], true);
    let mut h = String::from("ply\n");
    h += match encoding {
        Encoding::Binary => "format binary_little_endian 1.0\n",
        Encoding::Ascii => "format ascii 1.0\n",
    };
    h += "comment written by tjyroad\n";
    h += &format!("element vertex {}\n", cloud.len());
    let types: Vec<Scalar> =
        cols.iter().map(|c| if matches!(c.1, Scalar::I64 | Scalar::U64) { Scalar::F64 } else { c.1 }).collect();
    for (c, t) in cols.iter().zip(&types) {
        h += &format!("property {} {}\n", type_name(*t), c.0.replace(char::is_whitespace, "_"));
    }
    h += "end_header\n";
    let mut out = h.into_bytes();
    let mut line = String::new();
    for i in 0..cloud.len() {
        match encoding {
            Encoding::Binary => {
                for (c, t) in cols.iter().zip(&types) {
                    t.encode_le((c.2)(i), &mut out);
                }
            }
            Encoding::Ascii => {
                line.clear();
                for (k, (c, t)) in cols.iter().zip(&types).enumerate() {
                    if k > 0 {
                        line.push(' ');
                    }
                    let v = (c.2)(i);
                    line += &if *t == Scalar::F32 { (v as f32).to_string() } else { v.to_string() };
                }
                line.push('\n');
                out.extend_from_slice(line.as_bytes());
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("t.ply")
    }

    #[test]
    fn big_endian_with_faces_first_and_lists() {
        let mut f = b"ply\nformat binary_big_endian 1.0\nelement face 1\nproperty list uchar int vertex_indices\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty list uchar uchar junk\nproperty ushort quality\nend_header\n".to_vec();
        f.push(3);
        for i in [0i32, 1, 2] {
            f.extend_from_slice(&i.to_be_bytes());
        }
        for v in 0..2u16 {
            for c in [1.0f32, 2.0, 3.0] {
                f.extend_from_slice(&(c + f32::from(v)).to_be_bytes());
            }
            f.extend_from_slice(&[2, 9, 9]);
            f.extend_from_slice(&(v + 10).to_be_bytes());
        }
        let c = read_bytes(p(), &f).unwrap();
        assert_eq!(c.xyz, vec![[1.0, 2.0, 3.0], [2.0, 3.0, 4.0]]);
        assert_eq!(c.extra("quality").unwrap().values, vec![10.0, 11.0]);
    }

    #[test]
    fn ascii_vertices_and_errors() {
        let f = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n1 2 3 255 0 0\n4 5 6 0 255 0\n3 0 1 1\n";
        let c = read_bytes(p(), f).unwrap();
        assert_eq!(c.rgb, Some(vec![[255, 0, 0], [0, 255, 0]]));
        let cut = &f[..f.len() - 10];
        let e = read_bytes(p(), cut).unwrap_err();
        assert!(matches!(e, IoError::Truncated { .. }), "{e}");
        let huge = b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
        assert!(matches!(read_bytes(p(), huge), Err(IoError::ImplausibleCount { .. })));
        let bad = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty half x\nend_header\n";
        assert!(matches!(read_bytes(p(), bad), Err(IoError::UnknownType { at: At::Line(4), .. })));
    }

    #[test]
    fn round_trip_binary_and_ascii() {
        let mut c = Cloud::from_xyz(vec![[1.5, -2.25, 5e5 + 0.0001], [0.0, 1.0, 2.0]]);
        c.rgb = Some(vec![[1, 2, 3], [255, 128, 0]]);
        c.label = Some(vec![3, 255]);
        c.intensity = Some(vec![0.25, 1000.0]);
        c.normals = Some(vec![[0.0, 0.0, 1.0], [0.6, 0.8, 0.0]]);
        c.set_extra("gps_time", Scalar::F64, vec![1.0e9 + 0.123456, 2.0]);
        c.set_extra("return_number", Scalar::U8, vec![1.0, 2.0]);
        for enc in [Encoding::Binary, Encoding::Ascii] {
            let back = read_bytes(p(), &write_bytes(&c, enc)).unwrap();
            assert_eq!(back, c, "{enc:?}");
        }
    }
}
