//! ASPRS LAS 1.0–1.4 and LAZ (LASzip, including COPC files, which are LAZ 1.4 with an
//! index the sequential reader ignores), through the `las` crate with its `laz` feature.
//!
//! Before the crate sees a file, its header is checked against the file's length here:
//! VLR and EVLR lengths, the point-data offset, and the point count (uncompressed: count
//! × record length must fit; compressed: at most [`MAX_POINTS_PER_LAZ_BYTE`] points and
//! [`MAX_LAZ_RATIO`] decoded bytes per byte of point data; the LAZ chunk table's chunk count). Points are then decoded in
//! batches, so nothing is ever reserved from a header count alone. A panic inside the
//! decoder on corrupt data (the laz crate has some) becomes [`IoError::Corrupt`].
//!
//! Columns: positions with scale and offset applied; intensity; colour (16-bit channels
//! shifted down by 8 when any value exceeds 255, else taken as 8-bit: both conventions
//! are found in the wild); the label mapped from the ASPRS class by
//! [`crate::cloud::label::from_asprs`]. Extras: `classification` (raw ASPRS class),
//! `return_number`, `number_of_returns`, `scan_angle` (degrees), `user_data`,
//! `point_source_id`, and where the point format has them `gps_time`, `scanner_channel`
//! (formats 6–10), `nir` (8, 10). Extra-bytes fields described by the Extra Bytes VLR
//! become extras under their own names (scale/offset applied; the deprecated 2- and
//! 3-element types become `name_0..`, undocumented bytes of type 0 uint8 `name_0..`); extra bytes
//! without a descriptor are skipped.
//!
//! Fields the writer itself adds as extra bytes are read back into their typed columns:
//! uint8 `label` (the project label, preferred over the class mapping), float32
//! `intensity` (exact intensity when the values do not fit LAS's u16), float32
//! `normal_x normal_y normal_z`.
//!
//! The writer produces LAS 1.4 with point format 6 (7 with colour, 8 with `nir`). The
//! scale is the finest of 0.1 mm, 1 mm, 1 cm, ... for which the cloud's extent fits the
//! i32 range around an offset at the floor of the minimum, so positions round-trip to
//! 0.05 mm for any cloud under 214 km across. The class is the raw `classification`
//! extra when present, else [`crate::cloud::label::to_asprs`] of the label.

use crate::cloud::{label, Cloud, Extra, Scalar};
use crate::io::columns::WriteColumn;
use crate::io::{At, IoError};
use std::io::Cursor;
use std::path::Path;

/// A LAZ file claiming more points per byte of compressed point data than this is
/// refused before decoding (LASzip reaches ~10 bytes per point on typical data; a file of
/// identical points can get far below one byte, but not 1/256).
pub const MAX_POINTS_PER_LAZ_BYTE: u64 = 256;

/// A LAZ file whose points would decompress to more than this many times its compressed
/// bytes is refused before decoding (LASzip reaches 5–15× on real data).
pub const MAX_LAZ_RATIO: u64 = 1024;

/// Bytes of raw point records decoded per batch (the batch is at least one point).
const BATCH_BYTES: u64 = 16 << 20;

fn u16_at(d: &[u8], o: usize) -> Option<u16> {
    Some(u16::from_le_bytes(d.get(o..o + 2)?.try_into().ok()?))
}
fn u32_at(d: &[u8], o: usize) -> Option<u32> {
    Some(u32::from_le_bytes(d.get(o..o + 4)?.try_into().ok()?))
}
fn u64_at(d: &[u8], o: usize) -> Option<u64> {
    Some(u64::from_le_bytes(d.get(o..o + 8)?.try_into().ok()?))
}

/// Check the raw header's offsets and counts against the file length.
fn precheck(path: &Path, d: &[u8]) -> Result<(), IoError> {
    let len = d.len() as u64;
    let trunc = |at: u64, what: &str, needed: u64| IoError::Truncated {
        path: path.to_path_buf(),
        at: At::Byte(at),
        what: what.to_string(),
        needed,
        available: len.saturating_sub(at),
    };
    let bad = |at: u64, what: String| IoError::BadHeader { path: path.to_path_buf(), at: At::Byte(at), what };
    if d.len() < 227 {
        return Err(trunc(0, "LAS header", 227));
    }
    if &d[..4] != b"LASF" {
        return Err(bad(0, "no LASF signature".into()));
    }
    let (major, minor) = (d[24], d[25]);
    if major != 1 || minor > 4 {
        return Err(IoError::Unsupported { path: path.to_path_buf(), what: format!("LAS version {major}.{minor}") });
    }
    let header_size = u64::from(u16_at(d, 94).unwrap_or(0));
    let offset = u64::from(u32_at(d, 96).unwrap_or(0));
    let n_vlrs = u64::from(u32_at(d, 100).unwrap_or(0));
    let format = d[104];
    let record_len = u64::from(u16_at(d, 105).unwrap_or(0));
    let legacy_count = u64::from(u32_at(d, 107).unwrap_or(0));
    if header_size < 227 || header_size > len {
        return Err(bad(94, format!("header size {header_size} (file has {len} bytes)")));
    }
    if offset < header_size || offset > len {
        return Err(bad(96, format!("offset to point data {offset} (header {header_size}, file {len} bytes)")));
    }
    if record_len < 20 {
        return Err(bad(105, format!("point record length {record_len} (at least 20)")));
    }
    // VLRs: 54-byte headers, each followed by its data, all inside the file.
    let mut at = header_size;
    if n_vlrs > len / 54 {
        return Err(IoError::ImplausibleCount {
            path: path.to_path_buf(),
            at: At::Byte(100),
            what: "VLRs".into(),
            claimed: n_vlrs,
            available: len,
            max: len / 54,
        });
    }
    for _ in 0..n_vlrs {
        let l = u16_at(d, at as usize + 20).ok_or_else(|| trunc(at, "VLR header", 54))?;
        at += 54 + u64::from(l);
        if at > len {
            return Err(trunc(at - u64::from(l), "VLR data", u64::from(l)));
        }
    }
    let mut count = legacy_count;
    let mut points_end = len;
    // The LAS 1.4 fields are read whatever the header size claims: the las crate reads
    // them (and then the EVLRs, each sized by its own u64 length) for every 1.4 file
    // (found by fuzzing: a 256-byte "1.4 header" whose EVLR claimed 2^56 bytes, an
    // allocation abort). It reads EVLRs only when both the start and the count are set.
    if minor >= 4 {
        let evlr_start = u64_at(d, 235).unwrap_or(0);
        let n_evlrs = u64::from(u32_at(d, 243).unwrap_or(0));
        let count14 = u64_at(d, 247).unwrap_or(0);
        if count14 != 0 {
            count = count14;
        }
        if n_evlrs > 0 && evlr_start > 0 {
            if evlr_start < offset || evlr_start > len {
                return Err(bad(235, format!("start of first EVLR {evlr_start} (file {len} bytes)")));
            }
            points_end = evlr_start;
            if n_evlrs > len / 60 {
                return Err(IoError::ImplausibleCount {
                    path: path.to_path_buf(),
                    at: At::Byte(243),
                    what: "EVLRs".into(),
                    claimed: n_evlrs,
                    available: len,
                    max: len / 60,
                });
            }
            let mut at = evlr_start;
            for _ in 0..n_evlrs {
                let l = u64_at(d, at as usize + 20).ok_or_else(|| trunc(at, "EVLR header", 60))?;
                let end = at.checked_add(60).and_then(|v| v.checked_add(l)).filter(|e| *e <= len);
                at = end.ok_or_else(|| trunc(at + 60, "EVLR data", l))?;
            }
        }
    }
    let point_bytes = points_end.saturating_sub(offset);
    let compressed = format & 0xC0 != 0;
    let max = if compressed {
        point_bytes.saturating_mul(MAX_POINTS_PER_LAZ_BYTE).min(point_bytes.saturating_mul(MAX_LAZ_RATIO) / record_len)
    } else {
        point_bytes / record_len
    };
    if count > max {
        return Err(IoError::ImplausibleCount {
            path: path.to_path_buf(),
            at: At::Byte(if minor >= 4 { 247 } else { 107 }),
            what: "points".into(),
            claimed: count,
            available: point_bytes,
            max,
        });
    }
    if compressed {
        precheck_chunk_table(path, d, offset, count)?;
    }
    Ok(())
}

/// LASzip's chunk table: the laz crate reserves one entry per chunk the table claims, so
/// that number is bounded here by the compressed bytes (a chunk takes at least one) and by
/// the point count (a chunk holds at least one point). The offset is found as laz finds
/// it: the i64 at the start of the point data, or the file's last 8 bytes when that one
/// was never filled in.
fn precheck_chunk_table(path: &Path, d: &[u8], offset: u64, count: u64) -> Result<(), IoError> {
    let i64_at = |o: u64| u64_at(d, o as usize).map(|v| v as i64);
    let mut table = i64_at(offset).unwrap_or(-1);
    if table <= offset as i64 {
        table = i64_at((d.len() as u64).saturating_sub(8)).unwrap_or(-1);
    }
    if table <= offset as i64 {
        return Ok(()); // laz reports the missing table itself
    }
    let Some(chunks) = u32_at(d, table as usize + 4) else { return Ok(()) };
    let chunks = u64::from(chunks);
    let max = (table as u64).saturating_sub(offset).min(count.saturating_add(16));
    if chunks > max {
        return Err(IoError::ImplausibleCount {
            path: path.to_path_buf(),
            at: At::Byte(table as u64 + 4),
            what: "LAZ chunks".into(),
            claimed: chunks,
            available: (table as u64).saturating_sub(offset),
            max,
        });
    }
    Ok(())
}

/// LAZ 1.4 (point formats 6–10) stores each chunk as layers whose byte sizes precede
/// them; laz sizes a buffer from each before reading it, so a corrupt size is a
/// multi-gigabyte allocation. Checked here, for every chunk laz will read: its layer
/// sizes must fit in the rest of the file.
///
/// The walk follows laz 0.13's sequential decompressor step by step: the VLR, point count
/// and compressor are the ones `las` hands it (its own header parse, which can move an
/// EVLR of an old version into the VLRs); the layered decoder is chosen by the first
/// item's version (3 or 4), not by the point format; a chunk is the raw first point (the
/// decoders' field sizes, not the VLR's item sizes), a u32 point count, the layer sizes
/// and the layers; the next chunk starts where the last layer ends; a chunk holds
/// `chunk_size` points (fixed), the chunk table's count (variable: laz reads one chunk
/// past the table before it fails), the chunk's own count (variable, no table), or all
/// points (point-wise).
fn precheck_layers(path: &Path, data: &[u8]) -> Result<(), IoError> {
    use laz::laszip::{ChunkTable, LazItemType, LazVlr};
    let Ok(header) = las::Header::new(Cursor::new(data)) else { return Ok(()) };
    if !header.point_format().is_compressed {
        return Ok(());
    }
    let Some(raw) = header.vlrs().iter().find(|v| v.user_id == LazVlr::USER_ID && v.record_id == LazVlr::RECORD_ID)
    else {
        return Ok(());
    };
    let Ok(vlr) = LazVlr::from_buffer(&raw.data) else { return Ok(()) };
    let compressor = raw.data.get(..2).map_or(0, |b| u16::from_le_bytes([b[0], b[1]]));
    if !vlr.items().first().is_some_and(|i| matches!(i.version(), 3 | 4)) {
        return Ok(()); // the point-wise decoders read no layer sizes
    }
    let (mut first_len, mut layers) = (0u64, 0u64);
    for item in vlr.items() {
        let (len, n) = match item.item_type() {
            LazItemType::Point14 => (30, 9),
            LazItemType::RGB14 => (6, 1),
            LazItemType::RGBNIR14 => (8, 2),
            LazItemType::WavePacket14 => (29, 1),
            LazItemType::Byte14(n) => (u64::from(n), u64::from(n)),
            _ => return Ok(()), // laz refuses the item list before reading a chunk
        };
        first_len += len;
        layers += n;
    }
    let len = data.len() as u64;
    let offset = u64::from(u32_at(data, 96).unwrap_or(0));
    let count = header.number_of_points();
    // 1: point-wise (one chunk, no chunk table offset); 2, 3: chunked.
    let (start, table) = match compressor {
        1 => (offset, None),
        2 | 3 => {
            let mut cursor = Cursor::new(data);
            cursor.set_position(offset);
            (offset + 8, ChunkTable::read_from(&mut cursor, &vlr).ok())
        }
        _ => return Ok(()),
    };
    // The chunk at `at`: its own point count and where the next one starts, or None
    // where laz fails reading it (past the end of the file) before allocating.
    let chunk = |at: u64| -> Result<Option<(u64, u64)>, IoError> {
        let count_at = at + first_len;
        let Some(own) = u32_at(data, count_at as usize) else { return Ok(None) };
        let sizes_at = count_at + 4;
        let mut total = 0u64;
        for k in 0..layers {
            let Some(s) = u32_at(data, (sizes_at + 4 * k) as usize) else { return Ok(None) };
            total += u64::from(s);
        }
        let data_at = sizes_at + 4 * layers;
        let available = len.saturating_sub(data_at);
        if total > available {
            return Err(IoError::ImplausibleCount {
                path: path.to_path_buf(),
                at: At::Byte(sizes_at),
                what: "LAZ layer bytes".into(),
                claimed: total,
                available,
                max: available,
            });
        }
        Ok(Some((u64::from(own), data_at + total)))
    };
    let (mut at, mut read, mut k) = (start, 0u64, 0usize);
    while read < count && at < len {
        let Some((own, next)) = chunk(at)? else { break };
        let points = match (compressor, &table) {
            (1, _) => u64::from(u32::MAX),
            _ if !vlr.uses_variable_size_chunks() => u64::from(vlr.chunk_size()),
            (_, Some(t)) => match t.as_ref().get(k) {
                Some(e) => e.point_count,
                None => break, // laz indexes past the table here and fails
            },
            (_, None) => own,
        };
        if points == 0 {
            break; // laz never leaves a chunk it counts no points in
        }
        read = read.saturating_add(points);
        at = next;
        k += 1;
    }
    Ok(())
}

/// One Extra Bytes VLR descriptor, resolved to where its values sit in the extra bytes.
#[derive(Debug, Clone)]
struct ExtraDim {
    name: String,
    datatype: Scalar,
    /// Byte offset inside the point's extra bytes.
    offset: usize,
    elements: usize,
    scale: [f64; 3],
    offset_value: [f64; 3],
}

impl ExtraDim {
    /// Scale of element `k` (only the first three elements of a dimension have one).
    fn scale(&self, k: usize) -> f64 {
        self.scale.get(k).copied().unwrap_or(1.0)
    }

    fn offset_value(&self, k: usize) -> f64 {
        self.offset_value.get(k).copied().unwrap_or(0.0)
    }
}

fn scalar_of_code(code: u8) -> Option<(Scalar, usize)> {
    if code == 0 || code > 30 {
        return None;
    }
    let base = (code - 1) % 10;
    let elements = usize::from((code - 1) / 10) + 1;
    let s = [
        Scalar::U8,
        Scalar::I8,
        Scalar::U16,
        Scalar::I16,
        Scalar::U32,
        Scalar::I32,
        Scalar::U64,
        Scalar::I64,
        Scalar::F32,
        Scalar::F64,
    ][usize::from(base)];
    Some((s, elements))
}

fn cstr(b: &[u8]) -> String {
    let end = b.iter().position(|c| *c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).trim().to_string()
}

/// Parse the Extra Bytes VLR (LASF_Spec / 4): 192-byte descriptors laid out in order.
fn extra_dims(header: &las::Header) -> Vec<ExtraDim> {
    let Some(vlr) = header.all_vlrs().find(|v| v.user_id == "LASF_Spec" && v.record_id == 4) else {
        return Vec::new();
    };
    let mut dims = Vec::new();
    let mut offset = 0usize;
    for d in vlr.data.chunks_exact(192) {
        let (code, options) = (d[2], d[3]);
        let name = cstr(&d[4..36]);
        let f3 = |o: usize| {
            let v = |k: usize| f64::from_le_bytes(d[o + 8 * k..o + 8 * k + 8].try_into().unwrap_or([0; 8]));
            [v(0), v(1), v(2)]
        };
        if code == 0 {
            // Undocumented bytes: `options` is their count; kept as uint8 values.
            let elements = usize::from(options);
            if elements > 0 {
                let (scale, offset_value) = ([1.0; 3], [0.0; 3]);
                dims.push(ExtraDim { name, datatype: Scalar::U8, offset, elements, scale, offset_value });
            }
            offset += elements;
            continue;
        }
        let Some((datatype, elements)) = scalar_of_code(code) else {
            // A reserved type: its size is unknown, so nothing after it can be placed.
            break;
        };
        let scale = if options & 0x08 != 0 { f3(112) } else { [1.0; 3] };
        let offset_value = if options & 0x10 != 0 { f3(136) } else { [0.0; 3] };
        dims.push(ExtraDim { name, datatype, offset, elements, scale, offset_value });
        offset += datatype.size() * elements;
    }
    dims
}

fn las_err(path: &Path) -> impl Fn(las::Error) -> IoError + '_ {
    move |e| IoError::Las { path: path.to_path_buf(), error: Box::new(e) }
}

/// Read LAS/LAZ bytes.
///
/// # Errors
/// [`IoError`]: a header inconsistent with the file (checked here), or anything the
/// `las` crate rejects ([`IoError::Las`]), or fewer points than the header says.
pub fn read_bytes(path: &Path, data: &[u8]) -> Result<Cloud, IoError> {
    read_owned(path, data.to_vec())
}

/// Read LAS/LAZ bytes the caller hands over (no copy).
///
/// # Errors
/// As [`read_bytes`].
pub fn read_owned(path: &Path, data: Vec<u8>) -> Result<Cloud, IoError> {
    precheck(path, &data)?;
    let compressed = data.get(104).is_some_and(|f| f & 0xC0 != 0);
    if !compressed {
        return decode_caught(path, data, compressed);
    }
    read_laz(path, data, LAZ_STACK_BYTES)
}

/// [`read_owned`] for LAZ with a chosen decoding stack (tests use a small one to show
/// that exhausting it is an error, not an abort).
#[doc(hidden)]
pub fn read_laz(path: &Path, data: Vec<u8>, stack_bytes: usize) -> Result<Cloud, IoError> {
    // LAZ decodes on a thread of its own with a large (lazily committed) stack, so that
    // the recursion guard of `StackGuarded` trips long before the stack ends; on Linux
    // that thread forks and the decode runs in the child (`sandbox`): laz's LAZ 1.4
    // GPS-time recursion cannot be guarded, and a stack overflow there ends only the
    // child.
    let corrupt = |what: String| IoError::Corrupt { path: path.to_path_buf(), at: At::Byte(0), what };
    std::thread::scope(|s| {
        let worker =
            std::thread::Builder::new().name("laz-decode".into()).stack_size(stack_bytes).spawn_scoped(s, || {
                #[cfg(target_os = "linux")]
                if DECODE_IN_CHILD.load(std::sync::atomic::Ordering::Relaxed) {
                    match super::sandbox::run(|| decode_caught(path, data.clone(), true).ok()) {
                        super::sandbox::Child::Decoded(cloud) => return Ok(cloud),
                        super::sandbox::Child::Crashed(signal) => {
                            return Err(corrupt(format!(
                                "LAZ decoder crashed ({signal}; a corrupt stream the laz crate recursed on \
                                 without end, or a fault in it): decoded in a child process, so only that ended"
                            )));
                        }
                        // An error: decoding in-process gives its typed form (the child has
                        // just shown that this input returns).
                        super::sandbox::Child::Failed | super::sandbox::Child::Unavailable => {}
                    }
                }
                decode_caught(path, data, true)
            });
        match worker {
            Ok(h) => h.join().unwrap_or_else(|_| Err(corrupt("LAZ decoder failed".into()))),
            Err(e) => Err(IoError::Io { path: path.to_path_buf(), error: e }),
        }
    })
}

#[cfg_attr(not(target_os = "linux"), allow(dead_code))]
static DECODE_IN_CHILD: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Whether LAZ decodes in a forked child process (Linux; on by default). Fuzz targets
/// turn it off: libFuzzer sees coverage only in its own process, and an abort of the
/// decoder must stay a finding there rather than become an error.
pub fn set_decode_in_child(on: bool) {
    DECODE_IN_CHILD.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// Stack of the LAZ decoding thread: virtual, committed only as far as it is used.
const LAZ_STACK_BYTES: usize = 1 << 30;

/// Deepest the LAZ decoder may recurse (stack bytes below where decoding began) before
/// its next read from the file is refused. laz 0.13's GPS-time decoders recurse once per
/// "switch sequence" symbol, and a corrupt stream can repeat that symbol without end
/// (found by fuzzing: a stack overflow, which no `catch_unwind` can catch; the case kept
/// in the regression tests reaches 23 MB). A valid stream switches at most once per
/// point, a few kB deep. At most ~10^5 symbols decode per byte read
/// (LASzip's models keep every symbol's count at least 1 in 2^16), so the stack grows by
/// far less than `LAZ_STACK_BYTES - LAZ_MAX_DEPTH` between two reads.
const LAZ_MAX_DEPTH: usize = 8 << 20;

/// The file's bytes as the `las` reader sees them, refusing reads once the decoding
/// thread's stack has grown [`LAZ_MAX_DEPTH`] below the depth at which decoding began.
struct StackGuarded {
    inner: Cursor<Vec<u8>>,
    base: usize,
    tripped: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

/// The address of a local: how deep the stack is here (it grows downwards).
#[inline(never)]
fn stack_here() -> usize {
    let marker = 0u8;
    std::hint::black_box(std::ptr::addr_of!(marker)) as usize
}

impl std::io::Read for StackGuarded {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if self.base.saturating_sub(stack_here()) > LAZ_MAX_DEPTH {
            self.tripped.store(true, std::sync::atomic::Ordering::Relaxed);
            return Err(std::io::Error::other("LAZ decoder recursion too deep"));
        }
        self.inner.read(buf)
    }
}

impl std::io::Seek for StackGuarded {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(pos)
    }
}

/// [`decode`], with a panic inside the decoder, or the recursion guard tripping, turned
/// into [`IoError::Corrupt`].
fn decode_caught(path: &Path, data: Vec<u8>, compressed: bool) -> Result<Cloud, IoError> {
    let tripped = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let source = StackGuarded { inner: Cursor::new(data), base: stack_here(), tripped: tripped.clone() };
    let corrupt = |what: String| IoError::Corrupt { path: path.to_path_buf(), at: At::Byte(0), what };
    // The laz crate's arithmetic decoder indexes its tables with values read from the
    // stream and panics on some corrupt streams (found by fuzzing, laz 0.13.0). Such a
    // panic is turned into an error here; nothing it touched outlives the call.
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| decode(path, source)));
    if tripped.load(std::sync::atomic::Ordering::Relaxed) {
        return Err(corrupt(format!(
            "LAZ decoder recursed more than {} MiB deep (a corrupt GPS-time stream)",
            LAZ_MAX_DEPTH >> 20
        )));
    }
    match result {
        Ok(r) => r,
        Err(payload) => {
            let msg = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            Err(corrupt(format!("{} decoder failed: {msg}", if compressed { "LAZ" } else { "LAS" })))
        }
    }
}

fn decode(path: &Path, source: StackGuarded) -> Result<Cloud, IoError> {
    precheck_layers(path, source.inner.get_ref())?;
    let mut reader = las::Reader::new(source).map_err(las_err(path))?;
    let header = reader.header().clone();
    let fmt = *header.point_format();
    let count = header.number_of_points();
    let dims = extra_dims(&header);
    let base_len = usize::from(fmt.len()) - usize::from(fmt.extra_bytes);
    let mut cloud = Cloud::default();
    let (mut intensity, mut class, mut rn, mut nr, mut angle, mut ud, mut psid) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut time, mut channel, mut nir, mut rgb16) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut extra: Vec<Vec<f64>> = dims.iter().flat_map(|d| vec![Vec::new(); d.elements]).collect();
    let mut pd = las::PointDataBuilder::new().for_header(&header).build();
    let mut total = 0u64;
    while total < count {
        let batch = (BATCH_BYTES / pd.record_len().max(1) as u64).clamp(1, 1 << 16);
        let got = reader.fill_points(batch.min(count - total), &mut pd).map_err(las_err(path))?;
        if got == 0 {
            break;
        }
        total += got;
        cloud.xyz.extend(pd.x().zip(pd.y()).zip(pd.z()).map(|((x, y), z)| [x, y, z]));
        intensity.extend(pd.intensity().map(f32::from));
        class.extend(pd.classification());
        rn.extend(pd.return_number().map(f64::from));
        nr.extend(pd.number_of_returns().map(f64::from));
        angle.extend(pd.scan_angle_degrees().map(f64::from));
        ud.extend(pd.user_data().map(f64::from));
        psid.extend(pd.point_source_id().map(f64::from));
        if let Some(t) = pd.gps_time() {
            time.extend(t);
        }
        if let Some(c) = pd.rgb() {
            rgb16.extend(c);
        }
        if let Some(v) = pd.nir() {
            nir.extend(v.map(f64::from));
        }
        let rec = pd.record_len();
        for r in pd.raw_bytes().chunks_exact(rec) {
            if fmt.is_extended {
                channel.push(f64::from((r[15] >> 4) & 3));
            }
            let eb = r.get(base_len..).unwrap_or_default();
            let mut col = 0;
            for d in &dims {
                for k in 0..d.elements {
                    let o = d.offset + k * d.datatype.size();
                    let v = match eb.get(o..o + d.datatype.size()) {
                        Some(b) => d.datatype.decode(b, false) * d.scale(k) + d.offset_value(k),
                        None => f64::NAN,
                    };
                    extra[col].push(v);
                    col += 1;
                }
            }
        }
    }
    if total != count {
        return Err(IoError::CountMismatch {
            path: path.to_path_buf(),
            at: At::Byte(0),
            what: "points decoded".into(),
            expected: count,
            actual: total,
        });
    }
    cloud.intensity = Some(intensity);
    if fmt.has_color {
        let shift = if rgb16.iter().any(|(r, g, b)| *r > 255 || *g > 255 || *b > 255) { 8 } else { 0 };
        cloud.rgb =
            Some(rgb16.iter().map(|(r, g, b)| [(r >> shift) as u8, (g >> shift) as u8, (b >> shift) as u8]).collect());
    }
    cloud.label = Some(class.iter().map(|c| label::from_asprs(*c)).collect());
    cloud.set_extra("classification", Scalar::U8, class.iter().map(|c| f64::from(*c)).collect());
    cloud.set_extra("return_number", Scalar::U8, rn);
    cloud.set_extra("number_of_returns", Scalar::U8, nr);
    cloud.set_extra("scan_angle", Scalar::F32, angle);
    cloud.set_extra("user_data", Scalar::U8, ud);
    cloud.set_extra("point_source_id", Scalar::U16, psid);
    if fmt.has_gps_time {
        cloud.set_extra("gps_time", Scalar::F64, time);
    }
    if fmt.is_extended {
        cloud.set_extra("scanner_channel", Scalar::U8, channel);
    }
    if fmt.has_nir {
        cloud.set_extra("nir", Scalar::U16, nir);
    }
    // Extra-bytes fields: the writer's own ones go back to their typed columns.
    let mut values = extra.into_iter();
    let mut normals: [Option<Vec<f64>>; 3] = [None, None, None];
    for d in &dims {
        for k in 0..d.elements {
            let v = values.next().unwrap_or_default();
            let name = if d.elements == 1 { d.name.clone() } else { format!("{}_{k}", d.name) };
            match (name.as_str(), d.datatype) {
                ("label", Scalar::U8) => cloud.label = Some(v.iter().map(|x| *x as u8).collect()),
                ("intensity", Scalar::F32) => cloud.intensity = Some(v.iter().map(|x| *x as f32).collect()),
                ("normal_x", Scalar::F32) => normals[0] = Some(v),
                ("normal_y", Scalar::F32) => normals[1] = Some(v),
                ("normal_z", Scalar::F32) => normals[2] = Some(v),
                _ => {
                    let mut unique = name.clone();
                    let mut i = 2;
                    while cloud.extra(&unique).is_some() {
                        unique = format!("{name}_{i}");
                        i += 1;
                    }
                    let scaled = d.scale(k) != 1.0 || d.offset_value(k) != 0.0;
                    let datatype = if scaled { Scalar::F64 } else { d.datatype };
                    cloud.extra.push(Extra { name: unique, datatype, values: v });
                }
            }
        }
    }
    match normals {
        [Some(x), Some(y), Some(z)] => {
            cloud.normals = Some((0..cloud.len()).map(|i| [x[i] as f32, y[i] as f32, z[i] as f32]).collect());
        }
        [x, y, z] => {
            for (n, v) in [("normal_x", x), ("normal_y", y), ("normal_z", z)] {
                if let Some(v) = v {
                    cloud.set_extra(n, Scalar::F32, v);
                }
            }
        }
    }
    Ok(cloud)
}

/// Extras that are LAS standard fields (written there, not as extra bytes).
const STANDARD: [&str; 9] = [
    "classification",
    "return_number",
    "number_of_returns",
    "scan_angle",
    "user_data",
    "point_source_id",
    "gps_time",
    "scanner_channel",
    "nir",
];

fn code_of(s: Scalar) -> u8 {
    match s {
        Scalar::U8 => 1,
        Scalar::I8 => 2,
        Scalar::U16 => 3,
        Scalar::I16 => 4,
        Scalar::U32 => 5,
        Scalar::I32 => 6,
        Scalar::U64 => 7,
        Scalar::I64 => 8,
        Scalar::F32 => 9,
        Scalar::F64 => 10,
    }
}

/// Scale and offset for one axis: the finest power-of-ten scale (0.1 mm at best) for
/// which `[lo, hi]` fits in i32 around `offset = floor(lo)`.
fn transform(lo: f64, hi: f64) -> las::Transform {
    let offset = lo.floor();
    let mut scale = 1e-4;
    while (hi - offset) / scale > 2.0e9 && scale < 1e6 {
        scale *= 10.0;
    }
    las::Transform { scale, offset }
}

/// Encode a cloud as LAS 1.4 (LAZ when `compress`).
///
/// # Errors
/// [`IoError::Write`] for a non-finite position (LAS cannot store NaN: drop such points
/// first) or anything the `las` crate refuses.
pub fn write_bytes(path: &Path, cloud: &Cloud, compress: bool) -> Result<Vec<u8>, IoError> {
    let werr = |what: String| IoError::Write { path: path.to_path_buf(), what };
    if let Some(i) = cloud.xyz.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(werr(format!(
            "point {i} has a non-finite position; LAS cannot store it (drop non-finite points first)"
        )));
    }
    let (lo, hi) = cloud.bounds().unwrap_or(([0.0; 3], [0.0; 3]));
    let has_nir = cloud.extra("nir").is_some();
    let mut format = las::point::Format::new(match (has_nir, cloud.rgb.is_some()) {
        (true, _) => 8,
        (false, true) => 7,
        (false, false) => 6,
    })
    .map_err(|e| werr(e.to_string()))?;
    // Extra bytes: the label, an exact intensity when u16 cannot hold it, normals, and
    // every extra that is not a standard field.
    let intensity_fits =
        cloud.intensity.as_ref().is_none_or(|v| v.iter().all(|x| x.fract() == 0.0 && (0.0..=65535.0).contains(x)));
    let mut eb: Vec<WriteColumn<'_>> = Vec::new();
    if let Some(l) = &cloud.label {
        eb.push(("label".into(), Scalar::U8, Box::new(move |i| f64::from(l[i]))));
    }
    if let (false, Some(v)) = (intensity_fits, &cloud.intensity) {
        eb.push(("intensity".into(), Scalar::F32, Box::new(move |i| f64::from(v[i]))));
    }
    if let Some(n) = &cloud.normals {
        for (k, name) in ["normal_x", "normal_y", "normal_z"].into_iter().enumerate() {
            eb.push((name.into(), Scalar::F32, Box::new(move |i| f64::from(n[i][k]))));
        }
    }
    for e in cloud.extra.iter().filter(|e| !STANDARD.contains(&e.name.as_str())) {
        eb.push((e.name.clone(), e.datatype, Box::new(move |i| e.values[i])));
    }
    let mut vlr_data = Vec::with_capacity(eb.len() * 192);
    for (name, t, _) in &eb {
        let mut d = [0u8; 192];
        d[2] = code_of(*t);
        let nb = name.as_bytes();
        let l = nb.len().min(31);
        d[4..4 + l].copy_from_slice(&nb[..l]);
        vlr_data.extend_from_slice(&d);
    }
    format.extra_bytes = eb.iter().map(|e| e.1.size() as u16).sum();
    format.is_compressed = compress;
    let mut b = las::Builder::from((1, 4));
    b.point_format = format;
    b.generating_software = "tjyroad".into();
    b.system_identifier = "tjyroad".into();
    b.transforms = las::Vector { x: transform(lo[0], hi[0]), y: transform(lo[1], hi[1]), z: transform(lo[2], hi[2]) };
    if !eb.is_empty() {
        b.vlrs.push(las::Vlr {
            user_id: "LASF_Spec".into(),
            record_id: 4,
            description: "Extra Bytes".into(),
            data: vlr_data,
        });
    }
    let header = b.into_header().map_err(las_err(path))?;
    let mut w = las::Writer::new(Cursor::new(Vec::new()), header).map_err(las_err(path))?;
    let ex = |name: &str, i: usize| cloud.extra(name).map(|e| e.values[i]);
    let mut bytes = Vec::new();
    for i in 0..cloud.len() {
        let [x, y, z] = cloud.xyz[i];
        let class = match ex("classification", i) {
            Some(c) => c as u8,
            None => cloud.label.as_ref().map_or(1, |l| label::to_asprs(l[i])),
        };
        bytes.clear();
        for (_, t, f) in &eb {
            t.encode_le(f(i), &mut bytes);
        }
        let point = las::Point {
            x,
            y,
            z,
            intensity: cloud.intensity.as_ref().map_or(0, |v| {
                let x = f64::from(v[i]);
                if intensity_fits {
                    x as u16
                } else if (0.0..=1.0).contains(&x) {
                    (x * 65535.0).round() as u16
                } else {
                    x.round().clamp(0.0, 65535.0) as u16
                }
            }),
            return_number: ex("return_number", i).map_or(1, |v| (v as u8).min(15)),
            number_of_returns: ex("number_of_returns", i).map_or(1, |v| (v as u8).min(15)),
            classification: las::point::Classification::new(class).unwrap_or(las::point::Classification::Unclassified),
            scan_angle: ex("scan_angle", i).map_or(0.0, |v| v as f32),
            user_data: ex("user_data", i).map_or(0, |v| v as u8),
            point_source_id: ex("point_source_id", i).map_or(0, |v| v as u16),
            scanner_channel: ex("scanner_channel", i).map_or(0, |v| (v as u8).min(3)),
            gps_time: Some(ex("gps_time", i).unwrap_or(0.0)),
            color: cloud.rgb.as_ref().map(|c| {
                let [r, g, b] = c[i];
                las::Color::new(u16::from(r) * 257, u16::from(g) * 257, u16::from(b) * 257)
            }),
            nir: has_nir.then(|| ex("nir", i).map_or(0, |v| v as u16)),
            extra_bytes: bytes.clone(),
            ..las::Point::default()
        };
        w.write_point(point).map_err(las_err(path))?;
    }
    let out = w.into_inner().map_err(las_err(path))?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scale_fits_the_extent() {
        let t = transform(500_000.123, 500_100.0);
        assert_eq!(t.offset, 500_000.0);
        assert!((t.scale - 1e-4).abs() < 1e-12);
        let t = transform(0.0, 1.0e6);
        assert!((t.scale - 1e-3).abs() < 1e-12);
    }

    #[test]
    fn round_trip_las_and_laz() {
        let mut c = Cloud::from_xyz(vec![[654_321.123_4, 4_321_987.654_3, 12.345_6], [654_400.0, 4_322_000.0, -3.0]]);
        c.label = Some(vec![label::CAR, label::ROAD_SURFACE]);
        c.intensity = Some(vec![0.25, 0.5]);
        c.rgb = Some(vec![[255, 0, 7], [1, 2, 3]]);
        c.normals = Some(vec![[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]);
        c.set_extra("gps_time", Scalar::F64, vec![1.5, 2.5]);
        c.set_extra("ring", Scalar::U16, vec![3.0, 63.0]);
        for compress in [false, true] {
            let bytes = write_bytes(Path::new("t.las"), &c, compress).unwrap();
            let back = read_bytes(Path::new("t.las"), &bytes).unwrap();
            for (a, b) in back.xyz.iter().zip(&c.xyz) {
                for k in 0..3 {
                    assert!((a[k] - b[k]).abs() <= 0.5e-4 + 1e-9, "{a:?} {b:?}");
                }
            }
            assert_eq!(back.label, c.label);
            assert_eq!(back.intensity, c.intensity);
            assert_eq!(back.rgb, c.rgb);
            assert_eq!(back.normals, c.normals);
            assert_eq!(back.extra("gps_time").unwrap().values, vec![1.5, 2.5]);
            assert_eq!(back.extra("ring").unwrap().values, vec![3.0, 63.0]);
            // Car has no ASPRS class (1), road surface is 11.
            assert_eq!(back.extra("classification").unwrap().values, vec![1.0, 11.0]);
        }
    }

    #[test]
    fn reads_are_refused_past_the_depth_limit() {
        use std::io::Read;
        // Recurses, reading one byte per frame of a little over 4 kB: the guard must
        // refuse a read once the stack is LAZ_MAX_DEPTH below where the source was made,
        // long before the 1 MiB of data runs out.
        fn probe(src: &mut StackGuarded, levels: &mut usize) -> std::io::Result<usize> {
            *levels += 1;
            let mut pad = [0u8; 4096];
            std::hint::black_box(&mut pad);
            src.read_exact(&mut pad[..1])?;
            let below = probe(src, levels)?;
            Ok(below + usize::from(pad[0]))
        }
        let levels = std::thread::Builder::new()
            .stack_size(LAZ_STACK_BYTES)
            .spawn(|| {
                let tripped = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
                let mut src = StackGuarded {
                    inner: Cursor::new(vec![0u8; 1 << 20]),
                    base: stack_here(),
                    tripped: tripped.clone(),
                };
                let mut levels = 0;
                assert!(probe(&mut src, &mut levels).is_err());
                assert!(tripped.load(std::sync::atomic::Ordering::Relaxed), "stopped by the end of the data");
                levels
            })
            .unwrap()
            .join()
            .unwrap();
        assert!((1000..=2100).contains(&levels), "{levels} levels of ~4 kB for an 8 MiB limit");
    }

    #[test]
    fn huge_counts_are_refused_before_decoding() {
        let mut c = Cloud::from_xyz(vec![[0.0; 3]]);
        c.label = Some(vec![1]);
        let mut bytes = write_bytes(Path::new("t.las"), &c, false).unwrap();
        bytes[247..255].copy_from_slice(&1_000_000_000_000u64.to_le_bytes());
        assert!(matches!(read_bytes(Path::new("t.las"), &bytes), Err(IoError::ImplausibleCount { .. })));
        let e = read_bytes(Path::new("t.las"), &bytes[..300]).unwrap_err();
        assert!(matches!(e, IoError::Truncated { .. } | IoError::BadHeader { .. }), "{e}");
    }
}
