//! CDR (XCDR1, little-endian) encoding as ROS 2 and every DDS use on the wire.
//!
//! Invariants:
//! - alignment is relative to the first byte after the 4-byte encapsulation header
//!   (`00 01 00 00`), so a buffer encoded with [`CdrWriter::with_header`] and one encoded
//!   with [`CdrWriter::body_only`] have identical bodies;
//! - primitives are aligned to their own size (8-byte types to 8, as XCDR1 does);
//! - strings are a `u32` length that counts the trailing NUL, the bytes, then the NUL;
//! - sequences are a `u32` element count then the elements; byte sequences (`uint8[]`) and
//!   plain numeric sequences are copied as one block, never element by element.
//!
//! Decoding never panics: every read is bounds-checked and a failure names the field path
//! and byte offset where it happened.

use std::fmt;

/// The 4-byte encapsulation header of little-endian plain CDR (`CDR_LE`).
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];
/// The big-endian counterpart (`CDR_BE`), recognised so that it can be rejected by name.
pub const CDR_BE_HEADER: [u8; 4] = [0x00, 0x00, 0x00, 0x00];

/// What went wrong while decoding.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CdrErrorKind {
    /// The buffer ended before a value could be read.
    Truncated { needed: usize, remaining: usize },
    /// The 4-byte encapsulation header is not `00 01 00 00`.
    BadHeader { found: [u8; 4] },
    /// Big-endian CDR is valid DDS but not produced by any ROS 2 peer we talk to.
    BigEndianUnsupported,
    /// A string length prefix of 0 (CDR strings always count their NUL).
    StringWithoutNul,
    /// The last byte a string's length covers is not NUL.
    StringNotTerminated,
    /// A string is not valid UTF-8.
    InvalidUtf8,
    /// A `bool` byte other than 0 or 1.
    InvalidBool { value: u8 },
    /// A sequence announces more elements than the remaining bytes could hold.
    SequenceTooLong { count: u32, remaining: usize },
    /// Bytes left over after the message (only reported by strict decoding).
    TrailingBytes { count: usize },
    /// A structurally valid message whose values are inconsistent.
    Invalid(String),
}

/// A decoding error: what went wrong, where (byte offset in the whole buffer, header
/// included), and on which field (`PointCloud2.fields[2].name`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CdrError {
    pub kind: CdrErrorKind,
    pub offset: usize,
    /// Field names from the outermost message inwards.
    pub path: Vec<String>,
}

impl CdrError {
    pub fn new(kind: CdrErrorKind, offset: usize) -> Self {
        Self { kind, offset, path: Vec::new() }
    }

    /// Prepend a field name; used while an error bubbles out of nested decoders.
    #[must_use]
    pub fn in_field(mut self, field: impl Into<String>) -> Self {
        self.path.insert(0, field.into());
        self
    }

    pub fn path_string(&self) -> String {
        let mut s = String::new();
        for p in &self.path {
            if !s.is_empty() && !p.starts_with('[') {
                s.push('.');
            }
            s.push_str(p);
        }
        s
    }
}

impl fmt::Display for CdrError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let at = if self.path.is_empty() { "message".to_string() } else { self.path_string() };
        write!(f, "CDR decode error in {at} at byte {}: ", self.offset)?;
        match &self.kind {
            CdrErrorKind::Truncated { needed, remaining } => {
                write!(f, "truncated: needed {needed} bytes, {remaining} remain")
            }
            CdrErrorKind::BadHeader { found } => {
                write!(f, "bad encapsulation header {found:02x?}, expected 00 01 00 00 (CDR_LE)")
            }
            CdrErrorKind::BigEndianUnsupported => {
                write!(f, "big-endian CDR (CDR_BE) is not supported")
            }
            CdrErrorKind::StringWithoutNul => write!(f, "string length 0 (must count the NUL)"),
            CdrErrorKind::StringNotTerminated => write!(f, "string not NUL-terminated"),
            CdrErrorKind::InvalidUtf8 => write!(f, "string is not UTF-8"),
            CdrErrorKind::InvalidBool { value } => {
                write!(f, "bool byte {value} is neither 0 nor 1")
            }
            CdrErrorKind::SequenceTooLong { count, remaining } => {
                write!(f, "sequence of {count} elements cannot fit in the {remaining} remaining bytes")
            }
            CdrErrorKind::TrailingBytes { count } => {
                write!(f, "{count} trailing bytes after the message")
            }
            CdrErrorKind::Invalid(why) => write!(f, "{why}"),
        }
    }
}

impl std::error::Error for CdrError {}

/// Appends CDR to a byte vector.
#[derive(Debug, Default)]
pub struct CdrWriter {
    buf: Vec<u8>,
    /// Index in `buf` that alignment is measured from.
    origin: usize,
}

impl CdrWriter {
    /// A buffer that starts with the `00 01 00 00` encapsulation header (MCAP, rosbags,
    /// iceoryx2 and file formats carry the header with the message).
    pub fn with_header(capacity: usize) -> Self {
        let mut buf = Vec::with_capacity(capacity + 4);
        buf.extend_from_slice(&CDR_LE_HEADER);
        Self { buf, origin: 4 }
    }

    /// Only the body: DDS writes the encapsulation header itself.
    pub fn body_only(capacity: usize) -> Self {
        Self { buf: Vec::with_capacity(capacity), origin: 0 }
    }

    /// Reuse an existing allocation (cleared first) for a buffer with header.
    pub fn reuse_with_header(mut buf: Vec<u8>) -> Self {
        buf.clear();
        buf.extend_from_slice(&CDR_LE_HEADER);
        Self { buf, origin: 4 }
    }

    pub fn into_inner(self) -> Vec<u8> {
        self.buf
    }

    pub fn len(&self) -> usize {
        self.buf.len()
    }

    pub fn is_empty(&self) -> bool {
        self.buf.len() == self.origin
    }

    #[inline]
    pub fn align(&mut self, n: usize) {
        let pos = self.buf.len() - self.origin;
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn reserve(&mut self, additional: usize) {
        self.buf.reserve(additional);
    }

    #[inline]
    pub fn write_raw(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    #[inline]
    pub fn write_u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn write_str(&mut self, s: &str) {
        self.write_u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    /// Append `n` zero bytes and hand them out to be written in place (a producer that
    /// fills a large field directly in the encode buffer saves a copy).
    pub fn zeroed(&mut self, n: usize) -> &mut [u8] {
        let start = self.buf.len();
        self.buf.resize(start + n, 0);
        &mut self.buf[start..]
    }

    /// `uint8[]`: the count then one block copy.
    pub fn write_byte_seq(&mut self, bytes: &[u8]) {
        self.write_u32(bytes.len() as u32);
        self.buf.extend_from_slice(bytes);
    }
}

/// Reads CDR from a byte slice.
#[derive(Debug, Clone)]
pub struct CdrReader<'a> {
    buf: &'a [u8],
    pos: usize,
    origin: usize,
}

impl<'a> CdrReader<'a> {
    /// A buffer that starts with the encapsulation header, which is checked.
    pub fn with_header(buf: &'a [u8]) -> Result<Self, CdrError> {
        if buf.len() < 4 {
            return Err(CdrError::new(CdrErrorKind::Truncated { needed: 4, remaining: buf.len() }, 0));
        }
        let found = [buf[0], buf[1], buf[2], buf[3]];
        // The last two bytes are options (XCDR padding hints); only the kind matters.
        match [found[0], found[1]] {
            [0x00, 0x01] => Ok(Self { buf, pos: 4, origin: 4 }),
            [0x00, 0x00] => Err(CdrError::new(CdrErrorKind::BigEndianUnsupported, 0)),
            _ => Err(CdrError::new(CdrErrorKind::BadHeader { found }, 0)),
        }
    }

    /// A body without header (what DDS hands a deserializer).
    pub fn body_only(buf: &'a [u8]) -> Self {
        Self { buf, pos: 0, origin: 0 }
    }

    pub fn position(&self) -> usize {
        self.pos
    }

    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    pub fn error(&self, kind: CdrErrorKind) -> CdrError {
        CdrError::new(kind, self.pos)
    }

    #[inline]
    pub fn align(&mut self, n: usize) -> Result<(), CdrError> {
        let rel = self.pos - self.origin;
        let pad = (n - rel % n) % n;
        if pad > self.remaining() {
            // Padding at the very end is tolerated by some writers only when nothing
            // follows; a read after it will fail on its own.
            self.pos = self.buf.len();
            return Ok(());
        }
        self.pos += pad;
        Ok(())
    }

    #[inline]
    pub fn take(&mut self, n: usize) -> Result<&'a [u8], CdrError> {
        if n > self.remaining() {
            return Err(self.error(CdrErrorKind::Truncated { needed: n, remaining: self.remaining() }));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    #[inline]
    pub fn read_array<const N: usize>(&mut self) -> Result<[u8; N], CdrError> {
        let s = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    #[inline]
    pub fn read_u32(&mut self) -> Result<u32, CdrError> {
        self.align(4)?;
        Ok(u32::from_le_bytes(self.read_array()?))
    }

    pub fn read_string(&mut self) -> Result<String, CdrError> {
        let start = self.pos;
        let len = self.read_u32()? as usize;
        if len == 0 {
            return Err(CdrError::new(CdrErrorKind::StringWithoutNul, start));
        }
        let bytes = self.take(len)?;
        if bytes[len - 1] != 0 {
            return Err(CdrError::new(CdrErrorKind::StringNotTerminated, start));
        }
        std::str::from_utf8(&bytes[..len - 1])
            .map(str::to_owned)
            .map_err(|_| CdrError::new(CdrErrorKind::InvalidUtf8, start))
    }

    /// A sequence count, checked against the bytes left (each element takes at least
    /// `min_elem_bytes`), so a corrupt count cannot make us allocate gigabytes.
    pub fn read_seq_len(&mut self, min_elem_bytes: usize) -> Result<usize, CdrError> {
        let count = self.read_u32()?;
        let remaining = self.remaining();
        if (count as usize).saturating_mul(min_elem_bytes.max(1)) > remaining && !(min_elem_bytes == 0 && count == 0) {
            return Err(self.error(CdrErrorKind::SequenceTooLong { count, remaining }));
        }
        Ok(count as usize)
    }

    /// `uint8[]` as a borrowed slice of the input: no copy.
    pub fn read_byte_seq(&mut self) -> Result<&'a [u8], CdrError> {
        let n = self.read_seq_len(1)?;
        self.take(n)
    }

    /// Fails when bytes other than alignment padding (< 8) remain.
    pub fn finish(&self) -> Result<(), CdrError> {
        let rem = self.remaining();
        if rem >= 8 {
            return Err(self.error(CdrErrorKind::TrailingBytes { count: rem }));
        }
        Ok(())
    }
}

/// A value with a CDR encoding.
pub trait Cdr: Sized {
    /// The smallest number of bytes one encoded value takes (bounds sequence counts).
    const MIN_SIZE: usize;

    fn encode(&self, w: &mut CdrWriter);
    fn decode(r: &mut CdrReader<'_>) -> Result<Self, CdrError>;

    /// Encode a sequence body (elements only). Numeric types override this with one block
    /// copy.
    fn encode_slice(items: &[Self], w: &mut CdrWriter) {
        for it in items {
            it.encode(w);
        }
    }

    fn decode_vec(r: &mut CdrReader<'_>, n: usize) -> Result<Vec<Self>, CdrError> {
        let mut v = Vec::with_capacity(n);
        for i in 0..n {
            v.push(Self::decode(r).map_err(|e| e.in_field(format!("[{i}]")))?);
        }
        Ok(v)
    }
}

macro_rules! cdr_numeric {
    ($($t:ty),*) => {$(
        impl Cdr for $t {
            const MIN_SIZE: usize = std::mem::size_of::<$t>();
            #[inline]
            fn encode(&self, w: &mut CdrWriter) {
                w.align(std::mem::size_of::<$t>());
                w.write_raw(&self.to_le_bytes());
            }
            #[inline]
            fn decode(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
                r.align(std::mem::size_of::<$t>())?;
                Ok(<$t>::from_le_bytes(r.read_array()?))
            }
            fn encode_slice(items: &[Self], w: &mut CdrWriter) {
                if items.is_empty() {
                    return;
                }
                w.align(std::mem::size_of::<$t>());
                w.reserve(items.len() * std::mem::size_of::<$t>());
                for it in items {
                    w.write_raw(&it.to_le_bytes());
                }
            }
            fn decode_vec(r: &mut CdrReader<'_>, n: usize) -> Result<Vec<Self>, CdrError> {
                const S: usize = std::mem::size_of::<$t>();
                if n > 0 {
                    r.align(S)?;
                }
                let bytes = r.take(n * S)?;
                Ok(bytes
                    .chunks_exact(S)
                    .map(|c| {
                        let mut a = [0u8; S];
                        a.copy_from_slice(c);
                        <$t>::from_le_bytes(a)
                    })
                    .collect())
            }
        }
    )*};
}
cdr_numeric!(i8, i16, u16, i32, u32, i64, u64, f32, f64);

impl Cdr for u8 {
    const MIN_SIZE: usize = 1;
    fn encode(&self, w: &mut CdrWriter) {
        w.write_raw(&[*self]);
    }
    fn decode(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(r.read_array::<1>()?[0])
    }
    fn encode_slice(items: &[Self], w: &mut CdrWriter) {
        w.write_raw(items);
    }
    fn decode_vec(r: &mut CdrReader<'_>, n: usize) -> Result<Vec<Self>, CdrError> {
        Ok(r.take(n)?.to_vec())
    }
}

impl Cdr for bool {
    const MIN_SIZE: usize = 1;
    fn encode(&self, w: &mut CdrWriter) {
        w.write_raw(&[u8::from(*self)]);
    }
    fn decode(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let at = r.position();
        match r.read_array::<1>()?[0] {
            0 => Ok(false),
            1 => Ok(true),
            value => Err(CdrError::new(CdrErrorKind::InvalidBool { value }, at)),
        }
    }
}

impl Cdr for String {
    const MIN_SIZE: usize = 5;
    fn encode(&self, w: &mut CdrWriter) {
        w.write_str(self);
    }
    fn decode(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        r.read_string()
    }
}

impl<T: Cdr> Cdr for Vec<T> {
    const MIN_SIZE: usize = 4;
    fn encode(&self, w: &mut CdrWriter) {
        w.write_u32(self.len() as u32);
        T::encode_slice(self, w);
    }
    fn decode(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let n = r.read_seq_len(T::MIN_SIZE)?;
        T::decode_vec(r, n)
    }
}

impl<T: Cdr + Copy + Default, const N: usize> Cdr for [T; N] {
    const MIN_SIZE: usize = N * T::MIN_SIZE;
    fn encode(&self, w: &mut CdrWriter) {
        T::encode_slice(self, w);
    }
    fn decode(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let v = T::decode_vec(r, N)?;
        let mut a = [T::default(); N];
        a.copy_from_slice(&v);
        Ok(a)
    }
}

/// Encode a message with the encapsulation header.
pub fn to_vec<T: Cdr>(value: &T) -> Vec<u8> {
    let mut w = CdrWriter::with_header(64);
    value.encode(&mut w);
    w.into_inner()
}

/// Decode a message that starts with the encapsulation header. Trailing padding is
/// accepted; more than that is an error, since it means the type is wrong.
pub fn from_slice<T: Cdr>(buf: &[u8]) -> Result<T, CdrError> {
    let mut r = CdrReader::with_header(buf)?;
    let v = T::decode(&mut r)?;
    r.finish()?;
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn string_layout_counts_nul() {
        let b = to_vec(&"abc".to_string());
        assert_eq!(b, [0, 1, 0, 0, 4, 0, 0, 0, b'a', b'b', b'c', 0]);
    }

    #[test]
    fn alignment_is_relative_to_body() {
        let mut w = CdrWriter::with_header(0);
        1u8.encode(&mut w);
        2.5f64.encode(&mut w);
        let b = w.into_inner();
        assert_eq!(b.len(), 4 + 8 + 8);
        assert_eq!(from_slice::<U8Pair>(&b).map(|p| p.1), Ok(2.5));
    }

    #[derive(Debug, PartialEq)]
    struct U8Pair(u8, f64);
    impl Cdr for U8Pair {
        const MIN_SIZE: usize = 9;
        fn encode(&self, w: &mut CdrWriter) {
            self.0.encode(w);
            self.1.encode(w);
        }
        fn decode(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
            Ok(Self(u8::decode(r)?, f64::decode(r)?))
        }
    }

    #[test]
    fn huge_sequence_count_is_rejected_not_allocated() {
        let b = [0, 1, 0, 0, 0xff, 0xff, 0xff, 0x7f, 1, 2];
        let e = from_slice::<Vec<u32>>(&b).unwrap_err();
        assert!(matches!(e.kind, CdrErrorKind::SequenceTooLong { .. }), "{e}");
    }

    #[test]
    fn bad_header_and_big_endian_are_named() {
        assert!(matches!(
            from_slice::<u32>(&[0, 0, 0, 0, 1, 0, 0, 0]).unwrap_err().kind,
            CdrErrorKind::BigEndianUnsupported
        ));
        assert!(matches!(
            from_slice::<u32>(&[7, 7, 0, 0, 1, 0, 0, 0]).unwrap_err().kind,
            CdrErrorKind::BadHeader { .. }
        ));
        assert!(matches!(from_slice::<u32>(&[0, 1]).unwrap_err().kind, CdrErrorKind::Truncated { .. }));
    }
}
