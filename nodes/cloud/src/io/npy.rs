//! NumPy `.npy` arrays, format versions 1.0, 2.0 and 3.0.
//!
//! Supported: numeric `descr` (`b1`, `i1 u1 i2 u2 i4 u4 i8 u8 f4 f8`, either byte order,
//! `|` `<` `>` `=`), shapes `(N,)`, `(N, C)`, and both C and Fortran order (a Fortran
//! array is read column-major; no copy of the file is made either way). Structured
//! dtypes, `f2`, complex and object arrays are [`IoError::Unsupported`].
//!
//! As a cloud ([`read_cloud`]): `N×3` is x y z, `N×4` adds intensity, further columns
//! become extras `c5`, `c6`, .... A one-column array is a label file, not points:
//! [`attach_labels`] reads it (SemanticKITTI learning ids 0..=19, as the Open3D-ML demo
//! data stores them, mapped to project labels; the raw id is kept as extra `learning_id`).

use crate::cloud::{label, Cloud, Scalar};
use crate::io::{At, IoError};
use std::path::Path;

/// A decoded 1-D or 2-D numeric array, values as f64 in row-major order.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    pub rows: usize,
    pub cols: usize,
    pub datatype: Scalar,
    pub values: Vec<f64>,
}

impl Array {
    pub fn get(&self, row: usize, col: usize) -> f64 {
        self.values[row * self.cols + col]
    }
}

/// The header dict's three entries.
#[derive(Debug)]
struct Dict {
    descr: String,
    fortran: bool,
    shape: Vec<u64>,
}

fn parse_dict(path: &Path, text: &str, at: u64) -> Result<Dict, IoError> {
    let bad = |what: String| IoError::BadHeader { path: path.to_path_buf(), at: At::Byte(at), what };
    let t = text.trim();
    let inner = t
        .strip_prefix('{')
        .and_then(|s| s.trim_end().strip_suffix('}'))
        .ok_or_else(|| bad(format!("header is not a dict: {t:.60}")))?;
    let find = |key: &str| -> Result<&str, IoError> {
        let k1 = format!("'{key}'");
        let k2 = format!("\"{key}\"");
        let i = inner.find(&k1).or_else(|| inner.find(&k2)).ok_or_else(|| bad(format!("no '{key}' key")))?;
        let after = &inner[i + k1.len()..];
        let after = after.trim_start().strip_prefix(':').ok_or_else(|| bad(format!("no ':' after '{key}'")))?;
        Ok(after.trim_start())
    };
    let d = find("descr")?;
    let q = d
        .chars()
        .next()
        .filter(|c| *c == '\'' || *c == '"')
        .ok_or_else(|| IoError::Unsupported { path: path.to_path_buf(), what: "structured (record) dtype".into() })?;
    let descr = d[1..].split(q).next().unwrap_or_default().to_string();
    let f = find("fortran_order")?;
    let fortran = if f.starts_with("True") {
        true
    } else if f.starts_with("False") {
        false
    } else {
        return Err(bad(format!("fortran_order is neither True nor False: {f:.20}")));
    };
    let s = find("shape")?;
    let s = s.strip_prefix('(').ok_or_else(|| bad("shape is not a tuple".into()))?;
    let s = s.split(')').next().unwrap_or_default();
    let shape = s
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .map(|p| {
            let p = p.trim_end_matches('L');
            p.parse::<u64>().map_err(|_| IoError::BadValue {
                path: path.to_path_buf(),
                at: At::Byte(at),
                what: "shape dimension".into(),
                token: p.to_string(),
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Dict { descr, fortran, shape })
}

fn dtype(descr: &str) -> Option<(Scalar, bool, bool)> {
    // (type, big endian, bool)
    let (order, code) = match descr.as_bytes().first()? {
        b'<' | b'|' | b'=' => (false, &descr[1..]),
        b'>' => (true, &descr[1..]),
        _ => (false, descr),
    };
    Some(match code {
        "b1" | "?" => (Scalar::U8, order, true),
        "i1" => (Scalar::I8, order, false),
        "u1" => (Scalar::U8, order, false),
        "i2" => (Scalar::I16, order, false),
        "u2" => (Scalar::U16, order, false),
        "i4" => (Scalar::I32, order, false),
        "u4" => (Scalar::U32, order, false),
        "i8" => (Scalar::I64, order, false),
        "u8" => (Scalar::U64, order, false),
        "f4" => (Scalar::F32, order, false),
        "f8" => (Scalar::F64, order, false),
        _ => return None,
    })
}

/// Decode an `.npy` file into an [`Array`].
///
/// # Errors
/// [`IoError`] for a bad magic or version, a malformed header dict, an unsupported
/// dtype or rank, or a body shorter than the shape says.
pub fn read_array(path: &Path, data: &[u8]) -> Result<Array, IoError> {
    let bad = |at: u64, what: String| IoError::BadHeader { path: path.to_path_buf(), at: At::Byte(at), what };
    let trunc = |at: u64, what: &str, needed: u64| IoError::Truncated {
        path: path.to_path_buf(),
        at: At::Byte(at),
        what: what.into(),
        needed,
        available: data.len().saturating_sub(at as usize) as u64,
    };
    if !data.starts_with(b"\x93NUMPY") {
        return Err(bad(0, "no \\x93NUMPY magic".into()));
    }
    let major = *data.get(6).ok_or_else(|| trunc(6, "version", 2))?;
    let (hlen, hstart): (usize, usize) = match major {
        1 => {
            let b = data.get(8..10).ok_or_else(|| trunc(8, "header length", 2))?;
            (u16::from_le_bytes([b[0], b[1]]) as usize, 10)
        }
        2 | 3 => {
            let b = data.get(8..12).ok_or_else(|| trunc(8, "header length", 4))?;
            (u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize, 12)
        }
        v => return Err(IoError::Unsupported { path: path.to_path_buf(), what: format!("npy format version {v}") }),
    };
    let hbytes =
        data.get(hstart..hstart.saturating_add(hlen)).ok_or_else(|| trunc(hstart as u64, "header", hlen as u64))?;
    // v1/v2 headers are latin-1, v3 UTF-8; the keys and values we read are ASCII.
    let text = String::from_utf8_lossy(hbytes);
    let d = parse_dict(path, &text, hstart as u64)?;
    let (datatype, be, _is_bool) = dtype(&d.descr).ok_or_else(|| IoError::Unsupported {
        path: path.to_path_buf(),
        what: format!("dtype '{}' (numeric b1/i1..i8/u1..u8/f4/f8 only)", d.descr),
    })?;
    let (rows, cols) = match d.shape.as_slice() {
        [n] => (*n, 1),
        [n, c] => (*n, *c),
        other => {
            return Err(IoError::Unsupported {
                path: path.to_path_buf(),
                what: format!("array of rank {} (1 or 2 only)", other.len()),
            })
        }
    };
    let body_at = (hstart + hlen) as u64;
    let body = &data[hstart + hlen..];
    let size = datatype.size() as u64;
    let need = rows.checked_mul(cols).and_then(|v| v.checked_mul(size));
    let Some(need) = need.filter(|n| *n <= body.len() as u64) else {
        return Err(IoError::Truncated {
            path: path.to_path_buf(),
            at: At::Byte(body_at),
            what: format!("array of shape ({rows}, {cols}) {}", d.descr),
            needed: need.unwrap_or(u64::MAX),
            available: body.len() as u64,
        });
    };
    let _ = need;
    let (rows, cols, size) = (rows as usize, cols as usize, size as usize);
    let at = |r: usize, c: usize| if d.fortran { c * rows + r } else { r * cols + c } * size;
    let mut values = Vec::with_capacity(rows * cols);
    for r in 0..rows {
        for c in 0..cols {
            let o = at(r, c);
            values.push(datatype.decode(&body[o..o + size], be));
        }
    }
    Ok(Array { rows, cols, datatype, values })
}

/// Read an `.npy` of points (`N×3` or more columns) as a cloud.
///
/// # Errors
/// As [`read_array`], and [`IoError::NoPositions`] for fewer than 3 columns.
pub fn read_cloud(path: &Path, data: &[u8]) -> Result<Cloud, IoError> {
    let a = read_array(path, data)?;
    if a.cols < 3 {
        return Err(IoError::NoPositions {
            path: path.to_path_buf(),
            what: format!(
                "array of {} column(s) (points need 3: x y z); a 1-column array is a label file, read beside its points",
                a.cols
            ),
        });
    }
    let mut cloud = Cloud::from_xyz((0..a.rows).map(|r| [a.get(r, 0), a.get(r, 1), a.get(r, 2)]).collect());
    if a.cols >= 4 {
        cloud.intensity = Some((0..a.rows).map(|r| a.get(r, 3) as f32).collect());
    }
    for c in 4..a.cols {
        cloud.set_extra(&format!("c{}", c + 1), a.datatype, (0..a.rows).map(|r| a.get(r, c)).collect());
    }
    Ok(cloud)
}

/// Attach a one-column `.npy` of SemanticKITTI learning ids to `cloud`.
///
/// # Errors
/// As [`read_array`]; [`IoError::CountMismatch`] when the array is not `N×1` (or `(N,)`)
/// with one row per point.
pub fn attach_labels(path: &Path, data: &[u8], cloud: &mut Cloud) -> Result<(), IoError> {
    let a = read_array(path, data)?;
    if a.cols != 1 || a.rows != cloud.len() {
        return Err(IoError::CountMismatch {
            path: path.to_path_buf(),
            at: At::Byte(0),
            what: format!("label rows (1 column; this array has {})", a.cols),
            expected: cloud.len() as u64,
            actual: a.rows as u64,
        });
    }
    cloud.label = Some(a.values.iter().map(|v| label::from_semantickitti(*v as i64)).collect());
    cloud.set_extra("learning_id", a.datatype, a.values);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(major: u8, dict: &str, body: &[u8]) -> Vec<u8> {
        let mut v = b"\x93NUMPY".to_vec();
        v.push(major);
        v.push(0);
        let d = dict.as_bytes();
        if major == 1 {
            v.extend_from_slice(&(d.len() as u16).to_le_bytes());
        } else {
            v.extend_from_slice(&(d.len() as u32).to_le_bytes());
        }
        v.extend_from_slice(d);
        v.extend_from_slice(body);
        v
    }

    #[test]
    fn versions_orders_and_types() {
        let body: Vec<u8> = [1.0f64, 2.0, 3.0, 4.0, 5.0, 6.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let c = npy(1, "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3), }\n", &body);
        assert_eq!(read_cloud(Path::new("a.npy"), &c).unwrap().xyz, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        let f = npy(2, "{'descr': '<f8', 'fortran_order': True, 'shape': (2, 3), }\n", &body);
        assert_eq!(read_cloud(Path::new("a.npy"), &f).unwrap().xyz, vec![[1.0, 3.0, 5.0], [2.0, 4.0, 6.0]]);
        let be: Vec<u8> = [7i32, -8].iter().flat_map(|v| v.to_be_bytes()).collect();
        let a =
            read_array(Path::new("a.npy"), &npy(3, "{'descr': '>i4', 'fortran_order': False, 'shape': (2,), }", &be))
                .unwrap();
        assert_eq!(a.values, vec![7.0, -8.0]);
    }

    #[test]
    fn bad_files_are_named_errors() {
        let p = Path::new("a.npy");
        let huge = npy(1, "{'descr': '<f4', 'fortran_order': False, 'shape': (1000000000000, 3), }", &[]);
        assert!(matches!(read_array(p, &huge), Err(IoError::Truncated { .. })));
        let rec = npy(1, "{'descr': [('x', '<f4')], 'fortran_order': False, 'shape': (1,), }", &[0; 4]);
        assert!(matches!(read_array(p, &rec), Err(IoError::Unsupported { .. })));
        let half = npy(1, "{'descr': '<f2', 'fortran_order': False, 'shape': (1,), }", &[0; 2]);
        assert!(matches!(read_array(p, &half), Err(IoError::Unsupported { .. })));
        let overflow = npy(1, "{'descr': '<f8', 'fortran_order': False, 'shape': (18446744073709551615, 3), }", &[]);
        assert!(matches!(read_array(p, &overflow), Err(IoError::Truncated { .. })));
    }
}
