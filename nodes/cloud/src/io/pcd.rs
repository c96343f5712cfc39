//! PCL's PCD format, versions .5 to 0.7: `DATA ascii`, `binary` and `binary_compressed`.
//!
//! Header keys (one per line, `#` comments): `VERSION`, `FIELDS` (or `COLUMNS`), `SIZE`,
//! `TYPE` (`F` 4/8, `I` and `U` 1/2/4/8), `COUNT` (default 1 each), `WIDTH`, `HEIGHT`
//! (default 1), `VIEWPOINT` (read, not applied), `POINTS` (default `WIDTH*HEIGHT`, must
//! equal it), `DATA`. Any other key is an [`IoError::UnknownKey`].
//!
//! Layouts: `ascii` and `binary` are point-major (one record of every field after the
//! other); `binary_compressed` is two little-endian u32 (compressed, uncompressed size)
//! and an LZF stream that expands to a field-major layout (all points' values of the
//! first field, then the second, ...).
//!
//! Fields: see [`crate::io::columns`] for which become typed columns. A field with
//! `COUNT` k > 1 becomes k extras `name_0 .. name_{k-1}` (e.g. FPFH histograms). `HEIGHT > 1`
//! makes the cloud [`Organised`]. NaN points are kept (see [`crate::io`]).
//!
//! The writer stores x y z as `F 8` (exact), intensity and normals as `F 4`, colour as
//! PCL's packed `rgb` (`F 4`), labels as `U 1`, extras in their own type.

use crate::cloud::{Cloud, Organised, Scalar};
use crate::io::columns::{assemble, write_columns, Column};
use crate::io::text::{line_at, parse_number, Tokens};
use crate::io::{lzf, At, Encoding, IoError};
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Data {
    Ascii,
    Binary,
    Compressed,
}

#[derive(Debug, Clone)]
struct Field {
    name: String,
    datatype: Scalar,
    count: usize,
}

/// Parsed header and where the data starts.
#[derive(Debug)]
struct Header {
    fields: Vec<Field>,
    width: u64,
    height: u64,
    points: u64,
    data: Data,
    data_start: usize,
    data_line: usize,
}

fn scalar(kind: &str, size: usize) -> Option<Scalar> {
    Some(match (kind, size) {
        ("F", 4) => Scalar::F32,
        ("F", 8) => Scalar::F64,
        ("I", 1) => Scalar::I8,
        ("I", 2) => Scalar::I16,
        ("I", 4) => Scalar::I32,
        ("I", 8) => Scalar::I64,
        ("U", 1) => Scalar::U8,
        ("U", 2) => Scalar::U16,
        ("U", 4) => Scalar::U32,
        ("U", 8) => Scalar::U64,
        _ => return None,
    })
}

fn parse_header(path: &Path, data: &[u8]) -> Result<Header, IoError> {
    let bad = |line: usize, what: String| IoError::BadHeader { path: path.to_path_buf(), at: At::Line(line), what };
    let (mut names, mut sizes, mut types, mut counts): (Vec<String>, Vec<usize>, Vec<String>, Option<Vec<usize>>) =
        (Vec::new(), Vec::new(), Vec::new(), None);
    let (mut width, mut height, mut points) = (None, None, None);
    let mut pos = 0;
    let mut number = 1;
    let mut fields_line = 1;
    loop {
        let Some(line) = line_at(data, pos, number) else {
            return Err(IoError::Truncated {
                path: path.to_path_buf(),
                at: At::Line(number),
                what: "PCD header (no DATA line)".into(),
                needed: 1,
                available: 0,
            });
        };
        pos = line.next;
        number += 1;
        let text = line.text.trim();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let mut words = text.split_ascii_whitespace();
        let key = words.next().unwrap_or_default();
        let rest: Vec<&str> = words.collect();
        let n = line.number;
        let num = |w: &str, what: &str| -> Result<u64, IoError> {
            w.parse::<u64>().map_err(|_| IoError::BadValue {
                path: path.to_path_buf(),
                at: At::Line(n),
                what: what.to_string(),
                token: w.to_string(),
            })
        };
        let one = |what: &str| -> Result<u64, IoError> {
            match rest.as_slice() {
                [w] => num(w, what),
                _ => Err(bad(n, format!("{what} needs exactly one value, got {}", rest.len()))),
            }
        };
        match key {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" | "COLUMNS" => {
                names = rest.iter().map(|s| s.to_string()).collect();
                fields_line = n;
            }
            "SIZE" => {
                sizes = rest.iter().map(|w| num(w, "SIZE").map(|v| v as usize)).collect::<Result<_, _>>()?;
            }
            "TYPE" => types = rest.iter().map(|s| s.to_string()).collect(),
            "COUNT" => {
                counts = Some(rest.iter().map(|w| num(w, "COUNT").map(|v| v as usize)).collect::<Result<_, _>>()?);
            }
            "WIDTH" => width = Some(one("WIDTH")?),
            "HEIGHT" => height = Some(one("HEIGHT")?),
            "POINTS" => points = Some(one("POINTS")?),
            "DATA" => {
                let kind = match rest.first().copied() {
                    Some("ascii") => Data::Ascii,
                    Some("binary") => Data::Binary,
                    Some("binary_compressed") => Data::Compressed,
                    other => {
                        return Err(bad(
                            n,
                            format!(
                                "DATA '{}' (expected ascii, binary or binary_compressed)",
                                other.unwrap_or_default()
                            ),
                        ))
                    }
                };
                let nf = names.len();
                if nf == 0 {
                    return Err(bad(n, "no FIELDS before DATA".into()));
                }
                let counts = counts.unwrap_or_else(|| vec![1; nf]);
                for (what, len) in [("SIZE", sizes.len()), ("TYPE", types.len()), ("COUNT", counts.len())] {
                    if len != nf {
                        return Err(IoError::CountMismatch {
                            path: path.to_path_buf(),
                            at: At::Line(fields_line),
                            what: format!("{what} entries for the FIELDS"),
                            expected: nf as u64,
                            actual: len as u64,
                        });
                    }
                }
                let mut fields = Vec::with_capacity(nf);
                for i in 0..nf {
                    let datatype = scalar(&types[i], sizes[i]).ok_or_else(|| IoError::UnknownType {
                        path: path.to_path_buf(),
                        at: At::Line(fields_line),
                        name: format!("{} with SIZE {} (field '{}')", types[i], sizes[i], names[i]),
                    })?;
                    if counts[i] == 0 {
                        return Err(bad(fields_line, format!("field '{}' has COUNT 0", names[i])));
                    }
                    if names[..i].contains(&names[i]) && names[i] != "_" {
                        return Err(bad(fields_line, format!("field '{}' appears twice", names[i])));
                    }
                    fields.push(Field { name: names[i].clone(), datatype, count: counts[i] });
                }
                let width = width.ok_or_else(|| bad(n, "no WIDTH before DATA".into()))?;
                let height = height.unwrap_or(1);
                let wh = width.checked_mul(height).ok_or_else(|| bad(n, "WIDTH * HEIGHT overflows".into()))?;
                let points = points.unwrap_or(wh);
                if points != wh {
                    return Err(IoError::CountMismatch {
                        path: path.to_path_buf(),
                        at: At::Line(n),
                        what: "POINTS vs WIDTH * HEIGHT".into(),
                        expected: wh,
                        actual: points,
                    });
                }
                return Ok(Header { fields, width, height, points, data: kind, data_start: pos, data_line: number });
            }
            other => {
                return Err(IoError::UnknownKey { path: path.to_path_buf(), at: At::Line(n), key: other.to_string() })
            }
        }
    }
}

/// Read a PCD file's bytes.
///
/// # Errors
/// [`IoError`] for a malformed header (naming the line), a body shorter than the header
/// says, a corrupt LZF stream, or a value that does not parse.
pub fn read_bytes(path: &Path, data: &[u8]) -> Result<Cloud, IoError> {
    let h = parse_header(path, data)?;
    let body = data.get(h.data_start..).unwrap_or_default();
    let body_at = h.data_start as u64;
    // Values and bytes per point; overflow-checked because both come from the header.
    let values_per_point: u64 = h.fields.iter().map(|f| f.count as u64).sum();
    let point_size: u64 = h.fields.iter().map(|f| f.count as u64 * f.datatype.size() as u64).sum();
    let implausible = |max: u64| IoError::ImplausibleCount {
        path: path.to_path_buf(),
        at: At::Byte(body_at),
        what: "points".into(),
        claimed: h.points,
        available: body.len() as u64,
        max,
    };
    let total = h.points.checked_mul(point_size).ok_or_else(|| implausible(0))?;
    let n = h.points as usize;
    // `raw` is the body in the binary layout; `soa` says which layout it is in.
    let (raw, soa): (std::borrow::Cow<'_, [u8]>, bool) = match h.data {
        Data::Binary => {
            let need = total;
            if (body.len() as u64) < need {
                return Err(IoError::Truncated {
                    path: path.to_path_buf(),
                    at: At::Byte(body_at),
                    what: format!("{} binary points of {point_size} bytes", h.points),
                    needed: need,
                    available: body.len() as u64,
                });
            }
            (std::borrow::Cow::Borrowed(&body[..need as usize]), false)
        }
        Data::Compressed => {
            if h.points == 0 {
                (std::borrow::Cow::Borrowed(&[][..]), true)
            } else {
                let head = body.get(..8).ok_or_else(|| IoError::Truncated {
                    path: path.to_path_buf(),
                    at: At::Byte(body_at),
                    what: "binary_compressed sizes".into(),
                    needed: 8,
                    available: body.len() as u64,
                })?;
                let csize = u32::from_le_bytes([head[0], head[1], head[2], head[3]]) as u64;
                let usize_ = u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as u64;
                if usize_ != total {
                    return Err(IoError::CountMismatch {
                        path: path.to_path_buf(),
                        at: At::Byte(body_at + 4),
                        what: "uncompressed size vs POINTS * point size".into(),
                        expected: total,
                        actual: usize_,
                    });
                }
                let stream = body.get(8..8 + csize as usize).ok_or_else(|| IoError::Truncated {
                    path: path.to_path_buf(),
                    at: At::Byte(body_at + 8),
                    what: "LZF stream".into(),
                    needed: csize,
                    available: body.len().saturating_sub(8) as u64,
                })?;
                if usize_ > csize * lzf::MAX_RATIO {
                    return Err(implausible(csize * lzf::MAX_RATIO / point_size.max(1)));
                }
                let out = lzf::decompress(stream, usize_ as usize).map_err(|e| IoError::Corrupt {
                    path: path.to_path_buf(),
                    at: At::Byte(body_at + 8 + e.at as u64),
                    what: e.what.to_string(),
                })?;
                (std::borrow::Cow::Owned(out), true)
            }
        }
        Data::Ascii => {
            // Every value needs at least one character and a separator.
            let max = (body.len() as u64).div_ceil(2);
            if h.points.checked_mul(values_per_point).is_none_or(|v| v > max) {
                return Err(implausible(max / values_per_point.max(1)));
            }
            (std::borrow::Cow::Owned(ascii_to_binary(path, &h, body)?), false)
        }
    };
    // Decode every field component into a column.
    let mut cols = Vec::new();
    let mut field_offset = 0usize; // point-major: offset in a record
    let mut field_base = 0usize; // field-major: where this field's block starts
    for f in &h.fields {
        let size = f.datatype.size();
        let packed = f.count == 1 && size == 4 && matches!(f.name.to_ascii_lowercase().as_str(), "rgb" | "rgba");
        for k in 0..f.count {
            let name = if f.count == 1 { f.name.clone() } else { format!("{}_{k}", f.name) };
            let at = |i: usize| {
                if soa {
                    field_base + (i * f.count + k) * size
                } else {
                    i * point_size as usize + field_offset + k * size
                }
            };
            let values: Vec<f64> = if packed {
                (0..n).map(|i| Scalar::U32.decode(&raw[at(i)..at(i) + 4], false)).collect()
            } else {
                (0..n).map(|i| f.datatype.decode(&raw[at(i)..at(i) + size], false)).collect()
            };
            if f.name != "_" {
                cols.push(Column {
                    name,
                    datatype: if packed { Scalar::U32 } else { f.datatype },
                    values,
                    packed_rgb: packed,
                });
            }
        }
        field_offset += size * f.count;
        field_base += size * f.count * n;
    }
    let mut cloud = assemble(path, cols, n)?;
    if h.height > 1 {
        cloud.organised = Some(Organised { width: h.width as u32, height: h.height as u32 });
    }
    Ok(cloud)
}

/// Parse the ASCII body into the point-major binary layout (little-endian).
fn ascii_to_binary(path: &Path, h: &Header, body: &[u8]) -> Result<Vec<u8>, IoError> {
    let point_size: usize = h.fields.iter().map(|f| f.count * f.datatype.size()).sum();
    let mut out = Vec::with_capacity(h.points as usize * point_size);
    let mut t = Tokens::new(body, h.data_line);
    let values_per_point: usize = h.fields.iter().map(|f| f.count).sum();
    for p in 0..h.points {
        t.skip_blank();
        if t.at_end() {
            return Err(IoError::CountMismatch {
                path: path.to_path_buf(),
                at: At::Line(t.line),
                what: "ascii points".into(),
                expected: h.points,
                actual: p,
            });
        }
        let line = t.line;
        let mut got = 0usize;
        for f in &h.fields {
            let packed = f.datatype.size() == 4 && matches!(f.name.to_ascii_lowercase().as_str(), "rgb" | "rgba");
            for _ in 0..f.count {
                let tok = t.next_on_line().ok_or(IoError::CountMismatch {
                    path: path.to_path_buf(),
                    at: At::Line(line),
                    what: "values on the line".into(),
                    expected: values_per_point as u64,
                    actual: got as u64,
                })?;
                got += 1;
                let bad = || IoError::BadValue {
                    path: path.to_path_buf(),
                    at: At::Line(line),
                    what: format!("field '{}' ({})", f.name, f.datatype),
                    token: String::from_utf8_lossy(tok).into_owned(),
                };
                if packed && f.datatype == Scalar::F32 {
                    // Packed colour: the float's bit pattern is the colour; parse as f32
                    // directly so no double rounding can change a bit.
                    let v: f32 = std::str::from_utf8(tok).ok().and_then(|s| s.parse().ok()).ok_or_else(bad)?;
                    out.extend_from_slice(&v.to_bits().to_le_bytes());
                } else {
                    let v = parse_number(tok, f.datatype.is_float()).ok_or_else(bad)?;
                    f.datatype.encode_le(v, &mut out);
                }
            }
        }
        if t.next_on_line().is_some() {
            return Err(IoError::CountMismatch {
                path: path.to_path_buf(),
                at: At::Line(line),
                what: "values on the line".into(),
                expected: values_per_point as u64,
                actual: values_per_point as u64 + 1,
            });
        }
        t.end_line();
    }
    Ok(out)
}

fn type_size(s: Scalar) -> (&'static str, usize) {
    let k = match s {
        Scalar::F32 | Scalar::F64 => "F",
        Scalar::I8 | Scalar::I16 | Scalar::I32 | Scalar::I64 => "I",
        _ => "U",
    };
    (k, s.size())
}

/// Encode a cloud as PCD 0.7 (`binary` or `ascii`).
pub fn write_bytes(cloud: &Cloud, encoding: Encoding) -> Vec<u8> {
    let cols = write_columns(cloud, ["normal_x", "normal_y", "normal_z"], false);
    // Packed rgb is PCL's F 4 with the colour's bit pattern.
    let is_rgb = |name: &str, t: Scalar| name == "rgb" && t == Scalar::U32;
    let names: Vec<String> = cols.iter().map(|c| c.0.replace(char::is_whitespace, "_")).collect();
    let ts: Vec<(&str, usize)> =
        cols.iter().map(|c| if is_rgb(&c.0, c.1) { ("F", 4) } else { type_size(c.1) }).collect();
    let (width, height) = match cloud.organised {
        Some(o) => (o.width as usize, o.height as usize),
        None => (cloud.len(), 1),
    };
    let mut s = String::from("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n");
    s += &format!("FIELDS {}\n", names.join(" "));
    s += &format!("SIZE {}\n", ts.iter().map(|t| t.1.to_string()).collect::<Vec<_>>().join(" "));
    s += &format!("TYPE {}\n", ts.iter().map(|t| t.0).collect::<Vec<_>>().join(" "));
    s += &format!("COUNT {}\n", vec!["1"; cols.len()].join(" "));
    s += &format!("WIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {}\n", cloud.len());
    s += match encoding {
        Encoding::Binary => "DATA binary\n",
        Encoding::Ascii => "DATA ascii\n",
    };
    let mut out = s.into_bytes();
    match encoding {
        Encoding::Binary => {
            for i in 0..cloud.len() {
                for c in &cols {
                    c.1.encode_le((c.2)(i), &mut out);
                }
            }
        }
        Encoding::Ascii => {
            let mut line = String::new();
            for i in 0..cloud.len() {
                line.clear();
                for (k, c) in cols.iter().enumerate() {
                    if k > 0 {
                        line.push(' ');
                    }
                    let v = (c.2)(i);
                    if is_rgb(&c.0, c.1) {
                        line += &f32::from_bits(v as u32).to_string();
                    } else if c.1 == Scalar::F32 {
                        line += &(v as f32).to_string();
                    } else {
                        line += &v.to_string();
                    }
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
        Path::new("t.pcd")
    }

    #[test]
    fn ascii_with_counts_rgb_and_nan() {
        let f = b"# c\nVERSION .7\nFIELDS x y z rgb h\nSIZE 4 4 8 4 2\nTYPE F F F F U\nCOUNT 1 1 1 1 2\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3 2.3418052e-38 4 5\nnan nan nan 0 6 7\n";
        let c = read_bytes(p(), f).unwrap();
        assert_eq!(c.len(), 2);
        assert_eq!(c.xyz[0], [1.0, 2.0, 3.0]);
        assert!(c.xyz[1][0].is_nan());
        assert_eq!(c.rgb.as_ref().unwrap()[0], [0xff, 0, 0]);
        assert_eq!(c.extra("h_1").unwrap().values, vec![5.0, 7.0]);
    }

    #[test]
    fn compressed_is_field_major() {
        let soa: Vec<u8> = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let stream = lzf::encode_literal(&soa);
        let mut f =
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nPOINTS 2\nDATA binary_compressed\n".to_vec();
        f.extend_from_slice(&(stream.len() as u32).to_le_bytes());
        f.extend_from_slice(&(soa.len() as u32).to_le_bytes());
        f.extend_from_slice(&stream);
        let c = read_bytes(p(), &f).unwrap();
        assert_eq!(c.xyz, vec![[1.0, 3.0, 5.0], [2.0, 4.0, 6.0]]);
    }

    #[test]
    fn huge_claims_are_errors_not_allocations() {
        let f = b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1000000000000\nDATA binary\n\0\0\0\0";
        assert!(matches!(read_bytes(p(), f), Err(IoError::Truncated { .. })));
        let f = b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1000000000000\nDATA ascii\n1 2 3\n";
        assert!(matches!(read_bytes(p(), f), Err(IoError::ImplausibleCount { .. })));
        let f = b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 100000000\nDATA binary_compressed\n\x02\0\0\0\x00\x8c\x86\x47\x00\x01";
        assert!(matches!(read_bytes(p(), f), Err(IoError::ImplausibleCount { .. })));
    }

    #[test]
    fn header_errors_name_the_line() {
        let f = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nDATA ascii\n1 2 3\n";
        let e = read_bytes(p(), f).unwrap_err();
        assert!(matches!(e, IoError::CountMismatch { at: At::Line(2), .. }), "{e}");
        let f = b"VERSION 0.7\nFOO 1\n";
        assert!(matches!(read_bytes(p(), f), Err(IoError::UnknownKey { at: At::Line(2), .. })));
        let f = b"FIELDS x y z\nSIZE 4 4 2\nTYPE F F F\nWIDTH 1\nDATA ascii\n1 2 3\n";
        assert!(matches!(read_bytes(p(), f), Err(IoError::UnknownType { .. })));
    }

    #[test]
    fn round_trip_binary_and_ascii() {
        let mut c = Cloud::from_xyz(vec![[1.5, -2.25, 1e6 + 0.001], [f64::NAN, 0.0, 3.0]]);
        c.rgb = Some(vec![[1, 2, 3], [255, 128, 0]]);
        c.label = Some(vec![6, 255]);
        c.intensity = Some(vec![0.5, 7.0]);
        c.normals = Some(vec![[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]);
        c.set_extra("t", Scalar::F64, vec![0.1, 0.2]);
        c.set_extra("ring", Scalar::U16, vec![3.0, 60000.0]);
        for enc in [Encoding::Binary, Encoding::Ascii] {
            let back = read_bytes(p(), &write_bytes(&c, enc)).unwrap();
            assert_eq!(back.xyz[0], c.xyz[0]);
            assert!(back.xyz[1][0].is_nan());
            assert_eq!(back.rgb, c.rgb);
            assert_eq!(back.label, c.label);
            assert_eq!(back.intensity, c.intensity);
            assert_eq!(back.normals, c.normals);
            assert_eq!(back.extra, c.extra);
        }
    }
}
