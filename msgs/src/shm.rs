//! Zero-copy twins of the messages for iceoryx2 shared memory.
//!
//! A sample is a `#[repr(C)]` [`ShmHeader`] (the iceoryx2 user header) followed by a byte
//! slice. For a PointCloud2 the slice *is* the point data, laid out as `fields` say, and
//! the header carries everything else; no serialisation, no copy. Other messages travel
//! as their CDR encoding in the slice.

use crate::types::builtin_interfaces::Time;
use crate::types::sensor_msgs::{PointCloud2, PointField};
use crate::types::std_msgs::Header;
use iceoryx2::prelude::ZeroCopySend;

pub const SHM_MAX_FIELDS: usize = 16;
pub const SHM_MAX_FIELD_NAME: usize = 32;
pub const SHM_MAX_FRAME_ID: usize = 128;

/// What the payload slice holds.
pub mod kind {
    /// The message's CDR encoding, with encapsulation header.
    pub const CDR: u32 = 0;
    /// The `data` of a PointCloud2; the rest is in [`super::ShmCloudMeta`].
    pub const CLOUD: u32 = 1;
}

#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("tjy_msgs::ShmPointField")]
pub struct ShmPointField {
    pub name: [u8; SHM_MAX_FIELD_NAME],
    pub name_len: u32,
    pub offset: u32,
    pub count: u32,
    pub datatype: u8,
    pub _pad: [u8; 3],
}

#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("tjy_msgs::ShmCloudMeta")]
pub struct ShmCloudMeta {
    pub stamp_sec: i32,
    pub stamp_nanosec: u32,
    pub frame_id: [u8; SHM_MAX_FRAME_ID],
    pub frame_id_len: u32,
    pub height: u32,
    pub width: u32,
    pub point_step: u32,
    pub row_step: u32,
    pub num_fields: u32,
    pub is_bigendian: u8,
    pub is_dense: u8,
    pub _pad: [u8; 2],
    pub fields: [ShmPointField; SHM_MAX_FIELDS],
}

#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("tjy_msgs::ShmHeader")]
pub struct ShmHeader {
    /// [`kind::CDR`] or [`kind::CLOUD`].
    pub kind: u32,
    pub _pad: u32,
    /// Identifies the publisher (process and port), so subscribers can drop duplicates.
    pub publisher_id: u64,
    /// Publisher-local sequence number, starting at 1; a retried send repeats it.
    pub seq: u64,
    /// Wall-clock nanoseconds when the sample was handed to iceoryx2.
    pub publish_ns: i64,
    pub cloud: ShmCloudMeta,
}

/// Why a cloud's metadata does not fit the fixed-size shared-memory header (the
/// transport then sends the cloud as CDR instead).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ShmMetaError {
    TooManyFields { count: usize },
    FieldNameTooLong { name: String },
    FrameIdTooLong { len: usize },
    NotUtf8 { what: &'static str },
}

impl std::fmt::Display for ShmMetaError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::TooManyFields { count } => write!(f, "{count} fields, shared-memory header holds {SHM_MAX_FIELDS}"),
            Self::FieldNameTooLong { name } => write!(f, "field name '{name}' longer than {SHM_MAX_FIELD_NAME} bytes"),
            Self::FrameIdTooLong { len } => write!(f, "frame_id of {len} bytes, header holds {SHM_MAX_FRAME_ID}"),
            Self::NotUtf8 { what } => write!(f, "{what} in shared-memory header is not UTF-8"),
        }
    }
}

impl std::error::Error for ShmMetaError {}

impl Default for ShmHeader {
    fn default() -> Self {
        Self { kind: kind::CDR, _pad: 0, publisher_id: 0, seq: 0, publish_ns: 0, cloud: ShmCloudMeta::EMPTY }
    }
}

const EMPTY_FIELD: ShmPointField =
    ShmPointField { name: [0; SHM_MAX_FIELD_NAME], name_len: 0, offset: 0, count: 0, datatype: 0, _pad: [0; 3] };

impl ShmCloudMeta {
    pub const EMPTY: Self = Self {
        stamp_sec: 0,
        stamp_nanosec: 0,
        frame_id: [0; SHM_MAX_FRAME_ID],
        frame_id_len: 0,
        height: 0,
        width: 0,
        point_step: 0,
        row_step: 0,
        num_fields: 0,
        is_bigendian: 0,
        is_dense: 0,
        _pad: [0; 2],
        fields: [EMPTY_FIELD; SHM_MAX_FIELDS],
    };

    /// Everything of `cloud` but its `data`.
    pub fn from_cloud(cloud: &PointCloud2) -> Result<Self, ShmMetaError> {
        let mut m = Self::EMPTY;
        if cloud.fields.len() > SHM_MAX_FIELDS {
            return Err(ShmMetaError::TooManyFields { count: cloud.fields.len() });
        }
        let frame = cloud.header.frame_id.as_bytes();
        if frame.len() > SHM_MAX_FRAME_ID {
            return Err(ShmMetaError::FrameIdTooLong { len: frame.len() });
        }
        m.frame_id[..frame.len()].copy_from_slice(frame);
        m.frame_id_len = frame.len() as u32;
        for (dst, f) in m.fields.iter_mut().zip(&cloud.fields) {
            let n = f.name.as_bytes();
            if n.len() > SHM_MAX_FIELD_NAME {
                return Err(ShmMetaError::FieldNameTooLong { name: f.name.clone() });
            }
            dst.name[..n.len()].copy_from_slice(n);
            dst.name_len = n.len() as u32;
            dst.offset = f.offset;
            dst.count = f.count;
            dst.datatype = f.datatype;
        }
        m.num_fields = cloud.fields.len() as u32;
        m.stamp_sec = cloud.header.stamp.sec;
        m.stamp_nanosec = cloud.header.stamp.nanosec;
        m.height = cloud.height;
        m.width = cloud.width;
        m.point_step = cloud.point_step;
        m.row_step = cloud.row_step;
        m.is_bigendian = u8::from(cloud.is_bigendian);
        m.is_dense = u8::from(cloud.is_dense);
        Ok(m)
    }

    /// The cloud's header and layout with empty `data` (pair it with the shared-memory
    /// slice through [`crate::PointCloud2View::new`]). The values come from another
    /// process, so lengths are checked, never trusted.
    pub fn to_meta_cloud(&self) -> Result<PointCloud2, ShmMetaError> {
        let flen = (self.frame_id_len as usize).min(SHM_MAX_FRAME_ID);
        let frame_id = std::str::from_utf8(&self.frame_id[..flen])
            .map_err(|_| ShmMetaError::NotUtf8 { what: "frame_id" })?
            .to_string();
        let nf = self.num_fields as usize;
        if nf > SHM_MAX_FIELDS {
            return Err(ShmMetaError::TooManyFields { count: nf });
        }
        let mut fields = Vec::with_capacity(nf);
        for f in &self.fields[..nf] {
            let nlen = (f.name_len as usize).min(SHM_MAX_FIELD_NAME);
            let name =
                std::str::from_utf8(&f.name[..nlen]).map_err(|_| ShmMetaError::NotUtf8 { what: "field name" })?;
            fields.push(PointField::new(name, f.offset, f.datatype, f.count));
        }
        Ok(PointCloud2 {
            header: Header { stamp: Time { sec: self.stamp_sec, nanosec: self.stamp_nanosec }, frame_id },
            height: self.height,
            width: self.width,
            fields,
            is_bigendian: self.is_bigendian != 0,
            point_step: self.point_step,
            row_step: self.row_step,
            data: Vec::new(),
            is_dense: self.is_dense != 0,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::CloudLayout;

    #[test]
    fn meta_round_trips_everything_but_data() {
        let mut c = CloudLayout::xyzi()
            .with("label", PointField::UINT8, 1)
            .zeroed_cloud(Header::new(123_456_789_012, "map"), 3);
        c.is_dense = false;
        let m = ShmCloudMeta::from_cloud(&c).unwrap();
        let back = m.to_meta_cloud().unwrap();
        let mut expect = c.clone();
        expect.data.clear();
        assert_eq!(back, expect);
    }

    #[test]
    fn oversized_metadata_is_refused_by_name() {
        let mut c = CloudLayout::xyzi().zeroed_cloud(Header::new(0, "x".repeat(200)), 1);
        assert!(matches!(ShmCloudMeta::from_cloud(&c), Err(ShmMetaError::FrameIdTooLong { len: 200 })));
        c.header.frame_id = "map".into();
        c.fields[0].name = "n".repeat(40);
        assert!(matches!(ShmCloudMeta::from_cloud(&c), Err(ShmMetaError::FieldNameTooLong { .. })));
    }
}
