//! PointCloud2 layout checks, a builder, and typed zero-copy views.
//!
//! A view borrows the cloud's bytes (from a `PointCloud2`, a DDS buffer, or iceoryx2
//! shared memory) and reads fields in place: iterating `x y z`, `intensity`, `rgb`,
//! `label` or normals never copies the point data.

use crate::cdr::{Cdr, CdrError, CdrReader, CdrWriter};
use crate::types::sensor_msgs::{PointCloud2, PointField};
use crate::types::std_msgs::Header;
use std::fmt;

/// Why a PointCloud2 is inconsistent, or why a field cannot be read as asked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PointCloudError {
    /// `data.len()` must equal `row_step * height`.
    DataLength {
        expected: u64,
        actual: usize,
        row_step: u32,
        height: u32,
    },
    /// A row must hold `width` points: `row_step >= point_step * width`.
    RowStepTooSmall {
        row_step: u32,
        point_step: u32,
        width: u32,
    },
    /// A field's bytes (`offset + size * count`) end past `point_step`.
    FieldPastPointStep {
        field: String,
        offset: u32,
        end: u64,
        point_step: u32,
    },
    UnknownDatatype {
        field: String,
        datatype: u8,
    },
    ZeroCount {
        field: String,
    },
    DuplicateField {
        field: String,
    },
    /// `is_bigendian` clouds are valid ROS but no supported producer emits them.
    BigEndianUnsupported,
    /// Points with `point_step == 0` but fields or points present.
    ZeroPointStep,
    FieldMissing {
        field: String,
    },
    /// The field exists but has another type than the accessor reads.
    FieldType {
        field: String,
        datatype: u8,
        expected: &'static str,
    },
}

impl fmt::Display for PointCloudError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::DataLength { expected, actual, row_step, height } => {
                write!(f, "PointCloud2 data length {actual} != row_step {row_step} * height {height} = {expected}")
            }
            Self::RowStepTooSmall { row_step, point_step, width } => {
                write!(f, "PointCloud2 row_step {row_step} < point_step {point_step} * width {width}")
            }
            Self::FieldPastPointStep { field, offset, end, point_step } => write!(
                f,
                "PointCloud2 field '{field}' at offset {offset} ends at byte {end}, past point_step {point_step}"
            ),
            Self::UnknownDatatype { field, datatype } => {
                write!(f, "PointCloud2 field '{field}' has unknown datatype {datatype} (valid: 1..=8)")
            }
            Self::ZeroCount { field } => write!(f, "PointCloud2 field '{field}' has count 0"),
            Self::DuplicateField { field } => write!(f, "PointCloud2 field name '{field}' appears twice"),
            Self::BigEndianUnsupported => write!(f, "PointCloud2 is_bigendian=true is not supported"),
            Self::ZeroPointStep => write!(f, "PointCloud2 point_step is 0 but the cloud has points"),
            Self::FieldMissing { field } => write!(f, "PointCloud2 has no field '{field}'"),
            Self::FieldType { field, datatype, expected } => {
                write!(f, "PointCloud2 field '{field}' has datatype {datatype}, cannot be read as {expected}")
            }
        }
    }
}

impl std::error::Error for PointCloudError {}

/// Check the layout numbers and field table of a cloud (shared by owned clouds and views).
pub fn validate_layout(
    height: u32,
    width: u32,
    fields: &[PointField],
    is_bigendian: bool,
    point_step: u32,
    row_step: u32,
    data_len: usize,
) -> Result<(), PointCloudError> {
    if is_bigendian {
        return Err(PointCloudError::BigEndianUnsupported);
    }
    for (i, fd) in fields.iter().enumerate() {
        let Some(size) = PointField::datatype_size(fd.datatype) else {
            return Err(PointCloudError::UnknownDatatype { field: fd.name.clone(), datatype: fd.datatype });
        };
        if fd.count == 0 {
            return Err(PointCloudError::ZeroCount { field: fd.name.clone() });
        }
        let end = u64::from(fd.offset) + u64::from(size) * u64::from(fd.count);
        if end > u64::from(point_step) {
            return Err(PointCloudError::FieldPastPointStep {
                field: fd.name.clone(),
                offset: fd.offset,
                end,
                point_step,
            });
        }
        if fields[..i].iter().any(|o| o.name == fd.name) {
            return Err(PointCloudError::DuplicateField { field: fd.name.clone() });
        }
    }
    if point_step == 0 && u64::from(width) * u64::from(height) > 0 {
        return Err(PointCloudError::ZeroPointStep);
    }
    if u64::from(row_step) < u64::from(point_step) * u64::from(width) {
        return Err(PointCloudError::RowStepTooSmall { row_step, point_step, width });
    }
    let expected = u64::from(row_step) * u64::from(height);
    if expected != data_len as u64 {
        return Err(PointCloudError::DataLength { expected, actual: data_len, row_step, height });
    }
    Ok(())
}

/// The point layout of a cloud: fields with offsets and the point size.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CloudLayout {
    pub fields: Vec<PointField>,
    pub point_step: u32,
}

impl CloudLayout {
    pub fn new() -> Self {
        Self::default()
    }

    /// Append a field after the previous ones, aligned to its element size.
    #[must_use]
    pub fn with(mut self, name: &str, datatype: u8, count: u32) -> Self {
        let size = PointField::datatype_size(datatype).unwrap_or(1);
        let offset = self.point_step.div_ceil(size) * size;
        self.fields.push(PointField::new(name, offset, datatype, count));
        self.point_step = offset + size * count;
        self
    }

    /// Round `point_step` up (PCL pads XYZ to 16 bytes, for instance).
    #[must_use]
    pub fn padded_to(mut self, multiple: u32) -> Self {
        self.point_step = self.point_step.div_ceil(multiple) * multiple;
        self
    }

    /// `x y z intensity` as float32: 16 bytes per point.
    pub fn xyzi() -> Self {
        Self::new()
            .with("x", PointField::FLOAT32, 1)
            .with("y", PointField::FLOAT32, 1)
            .with("z", PointField::FLOAT32, 1)
            .with("intensity", PointField::FLOAT32, 1)
    }

    pub fn offset_of(&self, name: &str) -> Option<u32> {
        self.fields.iter().find(|f| f.name == name).map(|f| f.offset)
    }

    /// An unorganised cloud (`height` 1) of `n` zeroed points with this layout.
    pub fn zeroed_cloud(&self, header: Header, n: usize) -> PointCloud2 {
        PointCloud2 {
            header,
            height: 1,
            width: n as u32,
            fields: self.fields.clone(),
            is_bigendian: false,
            point_step: self.point_step,
            row_step: self.point_step * n as u32,
            data: vec![0; self.point_step as usize * n],
            is_dense: true,
        }
    }
}

impl PointCloud2 {
    /// Check every layout invariant; see [`PointCloudError`] for what is rejected.
    pub fn validate(&self) -> Result<(), PointCloudError> {
        validate_layout(
            self.height,
            self.width,
            &self.fields,
            self.is_bigendian,
            self.point_step,
            self.row_step,
            self.data.len(),
        )
    }

    pub fn num_points(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// A borrowed view of this cloud (validated).
    pub fn view(&self) -> Result<PointCloud2View<'_>, PointCloudError> {
        PointCloud2View::new(self, &self.data)
    }

    /// `x y z intensity` float32 points.
    pub fn from_xyzi(header: Header, points: &[[f32; 4]]) -> Self {
        let mut c = CloudLayout::xyzi().zeroed_cloud(header, points.len());
        write_xyzi(&mut c.data, points.iter().copied());
        c
    }
}

impl PointCloud2 {
    /// Encode the CDR body of a cloud with the layout of `meta` (its own `data` is
    /// ignored) whose `data_len` point bytes `fill` writes in place in the encode
    /// buffer: the producer's points are never copied into the message.
    pub fn encode_filled(meta: &PointCloud2, data_len: usize, w: &mut CdrWriter, fill: impl FnOnce(&mut [u8])) {
        meta.header.encode(w);
        meta.height.encode(w);
        meta.width.encode(w);
        meta.fields.encode(w);
        meta.is_bigendian.encode(w);
        meta.point_step.encode(w);
        meta.row_step.encode(w);
        w.write_u32(data_len as u32);
        fill(w.zeroed(data_len));
        meta.is_dense.encode(w);
    }

    /// Decode a CDR body (no encapsulation header) that this call owns, turning the
    /// buffer itself into `data` (one in-place move of the point bytes instead of a new
    /// allocation and copy).
    pub fn from_cdr_body_vec(body: Vec<u8>) -> Result<Self, CdrError> {
        let named = |e: CdrError| e.in_field("PointCloud2");
        let mut r = CdrReader::body_only(&body);
        let field = |e: CdrError, f: &str| named(e.in_field(f));
        let header = Header::decode(&mut r).map_err(|e| field(e, "header"))?;
        let height = u32::decode(&mut r).map_err(|e| field(e, "height"))?;
        let width = u32::decode(&mut r).map_err(|e| field(e, "width"))?;
        let fields = Vec::<PointField>::decode(&mut r).map_err(|e| field(e, "fields"))?;
        let is_bigendian = bool::decode(&mut r).map_err(|e| field(e, "is_bigendian"))?;
        let point_step = u32::decode(&mut r).map_err(|e| field(e, "point_step"))?;
        let row_step = u32::decode(&mut r).map_err(|e| field(e, "row_step"))?;
        let n = r.read_seq_len(1).map_err(|e| field(e, "data"))?;
        let off = r.position();
        r.take(n).map_err(|e| field(e, "data"))?;
        let is_dense = bool::decode(&mut r).map_err(|e| field(e, "is_dense"))?;
        r.finish().map_err(named)?;
        let mut data = body;
        data.truncate(off + n);
        data.drain(..off);
        Ok(Self { header, height, width, fields, is_bigendian, point_step, row_step, data, is_dense })
    }
}

/// Write `x y z intensity` float32 points into a 16-byte-per-point buffer (for example an
/// iceoryx2 loan). Stops at whichever of the two runs out first.
pub fn write_xyzi(buf: &mut [u8], points: impl Iterator<Item = [f32; 4]>) {
    for (chunk, p) in buf.chunks_exact_mut(16).zip(points) {
        for (k, v) in p.iter().enumerate() {
            chunk[k * 4..k * 4 + 4].copy_from_slice(&v.to_le_bytes());
        }
    }
}

/// A numeric type a field can be read as.
pub trait FieldValue: Copy + 'static {
    const DATATYPE: u8;
    const NAME: &'static str;
    fn read_le(b: &[u8]) -> Self;
}

macro_rules! field_value {
    ($($t:ty => $dt:ident),*) => {$(
        impl FieldValue for $t {
            const DATATYPE: u8 = PointField::$dt;
            const NAME: &'static str = stringify!($t);
            #[inline(always)]
            fn read_le(b: &[u8]) -> Self {
                let mut a = [0u8; std::mem::size_of::<$t>()];
                a.copy_from_slice(&b[..std::mem::size_of::<$t>()]);
                <$t>::from_le_bytes(a)
            }
        }
    )*};
}
field_value!(i8 => INT8, u8 => UINT8, i16 => INT16, u16 => UINT16, i32 => INT32, u32 => UINT32,
    f32 => FLOAT32, f64 => FLOAT64);

/// Read any numeric field as f64 (used where a cloud may carry f32 or f64 coordinates).
#[inline]
fn read_as_f64(datatype: u8, b: &[u8]) -> f64 {
    match datatype {
        PointField::INT8 => f64::from(i8::read_le(b)),
        PointField::UINT8 => f64::from(b[0]),
        PointField::INT16 => f64::from(i16::read_le(b)),
        PointField::UINT16 => f64::from(u16::read_le(b)),
        PointField::INT32 => f64::from(i32::read_le(b)),
        PointField::UINT32 => f64::from(u32::read_le(b)),
        PointField::FLOAT32 => f64::from(f32::read_le(b)),
        _ => f64::read_le(b),
    }
}

/// A validated cloud whose point bytes are borrowed, not owned.
#[derive(Debug, Clone, Copy)]
pub struct PointCloud2View<'a> {
    /// Header and layout; its own `data` is ignored (it may be empty).
    pub meta: &'a PointCloud2,
    pub data: &'a [u8],
}

impl<'a> PointCloud2View<'a> {
    /// View `data` with the layout of `meta` (whose own `data` is not used).
    pub fn new(meta: &'a PointCloud2, data: &'a [u8]) -> Result<Self, PointCloudError> {
        validate_layout(
            meta.height,
            meta.width,
            &meta.fields,
            meta.is_bigendian,
            meta.point_step,
            meta.row_step,
            data.len(),
        )?;
        Ok(Self { meta, data })
    }

    /// A view of `data` that the caller has already validated against `meta` (transports
    /// validate every cloud on receipt). An inconsistent pair makes iterators panic on a
    /// bounds check, never read out of bounds.
    pub fn trusted(meta: &'a PointCloud2, data: &'a [u8]) -> Self {
        Self { meta, data }
    }

    pub fn header(&self) -> &'a Header {
        &self.meta.header
    }

    pub fn len(&self) -> usize {
        self.meta.num_points()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn field(&self, name: &str) -> Option<&'a PointField> {
        self.meta.fields.iter().find(|f| f.name == name)
    }

    fn offsets(&self) -> PointOffsets {
        PointOffsets {
            point_step: self.meta.point_step as usize,
            row_step: self.meta.row_step as usize,
            width: self.meta.width as usize,
        }
    }

    /// Iterate one field read as exactly `T` (its datatype must match).
    pub fn iter<T: FieldValue>(&self, name: &str) -> Result<FieldIter<'a, T>, PointCloudError> {
        let f = self.field(name).ok_or_else(|| PointCloudError::FieldMissing { field: name.into() })?;
        if f.datatype != T::DATATYPE {
            return Err(PointCloudError::FieldType { field: name.into(), datatype: f.datatype, expected: T::NAME });
        }
        Ok(FieldIter {
            data: self.data,
            offset: f.offset as usize,
            at: self.offsets(),
            i: 0,
            n: self.len(),
            _t: std::marker::PhantomData,
        })
    }

    /// Iterate one field of any numeric type, converted to f64.
    pub fn iter_f64(&self, name: &str) -> Result<impl Iterator<Item = f64> + 'a, PointCloudError> {
        let f = self.field(name).ok_or_else(|| PointCloudError::FieldMissing { field: name.into() })?;
        let (dt, off, at, data) = (f.datatype, f.offset as usize, self.offsets(), self.data);
        Ok((0..self.len()).map(move |i| read_as_f64(dt, &data[at.start(i) + off..])))
    }

    /// `[x, y, z]` of every point, as f64 whatever the stored float type.
    pub fn xyz_f64(&self) -> Result<impl Iterator<Item = [f64; 3]> + 'a, PointCloudError> {
        let (fx, fy, fz) = (self.require("x")?, self.require("y")?, self.require("z")?);
        let (at, data) = (self.offsets(), self.data);
        let (ox, oy, oz) = (fx.offset as usize, fy.offset as usize, fz.offset as usize);
        let (tx, ty, tz) = (fx.datatype, fy.datatype, fz.datatype);
        Ok((0..self.len()).map(move |i| {
            let p = &data[at.start(i)..];
            [read_as_f64(tx, &p[ox..]), read_as_f64(ty, &p[oy..]), read_as_f64(tz, &p[oz..])]
        }))
    }

    /// `[x, y, z]` of every point where x, y, z are float32.
    pub fn xyz(&self) -> Result<impl Iterator<Item = [f32; 3]> + 'a, PointCloudError> {
        self.triple::<f32>(["x", "y", "z"])
    }

    /// Normals from `normal_x/normal_y/normal_z` (PCL) or `nx/ny/nz` (PLY), float32.
    pub fn normals(&self) -> Result<impl Iterator<Item = [f32; 3]> + 'a, PointCloudError> {
        if self.field("normal_x").is_some() {
            self.triple::<f32>(["normal_x", "normal_y", "normal_z"])
        } else {
            self.triple::<f32>(["nx", "ny", "nz"])
        }
    }

    pub fn intensity(&self) -> Result<FieldIter<'a, f32>, PointCloudError> {
        self.iter::<f32>("intensity")
    }

    pub fn labels(&self) -> Result<FieldIter<'a, u8>, PointCloudError> {
        self.iter::<u8>("label")
    }

    /// `[r, g, b]` unpacked from PCL's packed float32 `rgb` (or uint32 `rgba`) field.
    pub fn rgb(&self) -> Result<impl Iterator<Item = [u8; 3]> + 'a, PointCloudError> {
        let f = self
            .field("rgb")
            .or_else(|| self.field("rgba"))
            .ok_or_else(|| PointCloudError::FieldMissing { field: "rgb".into() })?;
        if PointField::datatype_size(f.datatype) != Some(4) {
            return Err(PointCloudError::FieldType {
                field: f.name.clone(),
                datatype: f.datatype,
                expected: "packed rgb (4 bytes)",
            });
        }
        let (off, at, data) = (f.offset as usize, self.offsets(), self.data);
        Ok((0..self.len()).map(move |i| {
            let v = u32::read_le(&data[at.start(i) + off..]);
            [(v >> 16) as u8, (v >> 8) as u8, v as u8]
        }))
    }

    fn require(&self, name: &str) -> Result<&'a PointField, PointCloudError> {
        self.field(name).ok_or_else(|| PointCloudError::FieldMissing { field: name.into() })
    }

    fn triple<T: FieldValue>(&self, names: [&str; 3]) -> Result<impl Iterator<Item = [T; 3]> + 'a, PointCloudError> {
        let a = self.iter::<T>(names[0])?;
        let b = self.iter::<T>(names[1])?;
        let c = self.iter::<T>(names[2])?;
        Ok(a.zip(b).zip(c).map(|((x, y), z)| [x, y, z]))
    }
}

/// Where point `i` starts, honouring row padding (`row_step > point_step * width`).
#[derive(Debug, Clone, Copy)]
struct PointOffsets {
    point_step: usize,
    row_step: usize,
    width: usize,
}

impl PointOffsets {
    #[inline(always)]
    fn start(&self, i: usize) -> usize {
        if self.width == 0 {
            return 0;
        }
        (i / self.width) * self.row_step + (i % self.width) * self.point_step
    }
}

/// Iterator over one field of every point, read in place.
#[derive(Debug, Clone)]
pub struct FieldIter<'a, T> {
    data: &'a [u8],
    offset: usize,
    at: PointOffsets,
    i: usize,
    n: usize,
    _t: std::marker::PhantomData<T>,
}

impl<T: FieldValue> Iterator for FieldIter<'_, T> {
    type Item = T;
    #[inline]
    fn next(&mut self) -> Option<T> {
        if self.i >= self.n {
            return None;
        }
        let s = self.at.start(self.i) + self.offset;
        self.i += 1;
        Some(T::read_le(&self.data[s..]))
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let r = self.n - self.i;
        (r, Some(r))
    }
}

impl<T: FieldValue> ExactSizeIterator for FieldIter<'_, T> {}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> PointCloud2 {
        PointCloud2::from_xyzi(Header::new(5, "map"), &[[1.0, 2.0, 3.0, 0.5], [4.0, 5.0, 6.0, 0.25]])
    }

    #[test]
    fn views_read_fields_in_place() {
        let c = cloud();
        let v = c.view().unwrap();
        assert_eq!(v.xyz().unwrap().collect::<Vec<_>>(), vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(v.intensity().unwrap().collect::<Vec<_>>(), vec![0.5, 0.25]);
        assert_eq!(v.xyz_f64().unwrap().nth(1), Some([4.0, 5.0, 6.0]));
        assert!(matches!(v.labels(), Err(PointCloudError::FieldMissing { .. })));
        assert!(matches!(v.iter::<f64>("x"), Err(PointCloudError::FieldType { .. })));
    }

    #[test]
    fn row_padding_is_honoured() {
        let mut c = CloudLayout::new().with("x", PointField::FLOAT32, 1).zeroed_cloud(Header::default(), 2);
        c.height = 2;
        c.width = 1;
        c.row_step = 8; // 4 bytes of padding per row
        c.data = [1.0f32, 9.0, 2.0, 9.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let v = c.view().unwrap();
        assert_eq!(v.iter::<f32>("x").unwrap().collect::<Vec<_>>(), vec![1.0, 2.0]);
    }

    #[test]
    fn filled_encoding_and_owned_decoding_match_the_plain_codec() {
        use crate::RosMessage;
        let c = cloud();
        let mut w = CdrWriter::body_only(0);
        PointCloud2::encode_filled(&c, c.data.len(), &mut w, |b| b.copy_from_slice(&c.data));
        let body = w.into_inner();
        assert_eq!(body, c.to_cdr_body());
        assert_eq!(PointCloud2::from_cdr_body_vec(body).unwrap(), c);
        let mut cut = c.to_cdr_body();
        cut.truncate(cut.len() - 9);
        assert!(PointCloud2::from_cdr_body_vec(cut).unwrap_err().to_string().contains("PointCloud2.data"));
    }

    #[test]
    fn rgb_unpacks_pcl_layout() {
        let mut c = CloudLayout::new().with("rgb", PointField::FLOAT32, 1).zeroed_cloud(Header::default(), 1);
        c.data.copy_from_slice(&0x00_11_22_33u32.to_le_bytes());
        assert_eq!(c.view().unwrap().rgb().unwrap().next(), Some([0x11, 0x22, 0x33]));
    }

    #[test]
    fn every_inconsistency_has_a_named_error() {
        let base = cloud();
        let mut c = base.clone();
        c.data.pop();
        assert!(matches!(c.validate(), Err(PointCloudError::DataLength { .. })));
        let mut c = base.clone();
        c.row_step = 16;
        c.data.truncate(16);
        assert!(matches!(c.validate(), Err(PointCloudError::RowStepTooSmall { .. })));
        let mut c = base.clone();
        c.fields[3].offset = 13;
        assert!(matches!(c.validate(), Err(PointCloudError::FieldPastPointStep { .. })));
        let mut c = base.clone();
        c.fields[1].datatype = 9;
        assert!(matches!(c.validate(), Err(PointCloudError::UnknownDatatype { .. })));
        let mut c = base.clone();
        c.fields[1].count = 0;
        assert!(matches!(c.validate(), Err(PointCloudError::ZeroCount { .. })));
        let mut c = base.clone();
        c.fields[1].name = "x".into();
        assert!(matches!(c.validate(), Err(PointCloudError::DuplicateField { .. })));
        let mut c = base.clone();
        c.is_bigendian = true;
        assert!(matches!(c.validate(), Err(PointCloudError::BigEndianUnsupported)));
        let mut c = base.clone();
        c.point_step = 0;
        c.fields.clear();
        assert!(matches!(c.validate(), Err(PointCloudError::ZeroPointStep)));
        assert_eq!(base.validate(), Ok(()));
    }
}
