//! Reading MCAP bags, intact or damaged, in bounded memory.
//!
//! One record walker ([`Walker`]) serves every reader here: the streaming reader
//! ([`BagReader::messages`], [`FileStream`]) that `tjy bag play` and the benchmarks use,
//! the in-memory [`Scan`], and the scan branch of [`info`]. It walks records itself
//! (opcode, length, body) over a memory map, file by file and chunk by chunk: messages of
//! an uncompressed chunk are handed out as ranges of the map (no copy), a compressed
//! chunk is decompressed once into a buffer that is reused for the next chunk whenever
//! the caller has let go of the previous one's messages.
//!
//! Damage costs only what is in it: a chunk whose CRC, decompression or record framing
//! fails is skipped as a unit (none of its messages is handed out) and counted, a corrupt
//! record length makes the walk search forward for the next intact chunk, and a file cut
//! short (a recorder killed with SIGKILL) is read up to its last complete chunk. Nothing
//! here panics on bad input.
//!
//! `info` reads the summary section when there is one (instant on large bags) and walks
//! the file otherwise.

use mcap::records::{op, Record};
use memmap2::Mmap;
use std::collections::{BTreeMap, BinaryHeap};
use std::ops::Deref;
use std::path::{Path, PathBuf};
use std::sync::Arc;

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// A chunk that claims to decompress to more than this is treated as damaged (a flipped
/// bit in its size field must not become a 2^60-byte allocation).
const MAX_CHUNK_BYTES: u64 = 16 << 30;

/// What a damaged file lost, and where.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Damage {
    /// One line per damaged place: `file@offset: what`.
    pub regions: Vec<String>,
    pub skipped_chunks: u64,
    /// Bytes that could not be read as records.
    pub unreadable_bytes: u64,
    /// The file ends inside a record.
    pub truncated: bool,
}

impl Damage {
    pub fn is_empty(&self) -> bool {
        self.regions.is_empty()
    }

    fn note(&mut self, file: &str, offset: usize, what: impl std::fmt::Display) {
        self.regions.push(format!("{file}@{offset}: {what}"));
    }

    fn absorb(&mut self, other: &Damage) {
        self.regions.extend(other.regions.iter().cloned());
        self.skipped_chunks += other.skipped_chunks;
        self.unreadable_bytes += other.unreadable_bytes;
        self.truncated |= other.truncated;
    }
}

/// One message as read from a bag (an owned copy; see [`StreamMessage`] for the
/// streaming reader's borrowed form).
#[derive(Debug, Clone)]
pub struct BagMessage {
    pub topic: String,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub data: Vec<u8>,
}

#[derive(Debug, Clone)]
pub struct ChannelInfo {
    pub topic: Arc<str>,
    pub encoding: String,
    pub schema_id: u16,
}

#[derive(Debug, Clone)]
pub struct SchemaInfo {
    pub name: String,
    pub encoding: String,
    pub text: String,
}

#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("bag {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("bag {path}: no .mcap file in it")]
    NoMcap { path: String },
    #[error("bag {path}: nothing readable ({why})")]
    Unreadable { path: String, why: String },
}

fn read_u64(b: &[u8], at: usize) -> Option<u64> {
    b.get(at..at.checked_add(8)?).map(|s| u64::from_le_bytes([s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7]]))
}

fn read_u32(b: &[u8], at: usize) -> Option<u32> {
    b.get(at..at.checked_add(4)?).map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}

fn read_u16(b: &[u8], at: usize) -> Option<u16> {
    b.get(at..at.checked_add(2)?).map(|s| u16::from_le_bytes([s[0], s[1]]))
}

/// An LZ4 frame decompression context (liblz4's, through the `lz4` crate's bindings).
struct Lz4Context(lz4::liblz4::LZ4FDecompressionContext);

impl Lz4Context {
    fn new() -> Result<Self, String> {
        let mut ctx = lz4::liblz4::LZ4FDecompressionContext(std::ptr::null_mut());
        // SAFETY: liblz4 writes a freshly allocated context into `ctx`.
        let code = unsafe { lz4::liblz4::LZ4F_createDecompressionContext(&mut ctx, lz4::liblz4::LZ4F_VERSION) };
        lz4::liblz4::check_error(code).map_err(|e| format!("lz4: {e}"))?;
        Ok(Self(ctx))
    }

    /// Decompress the LZ4 frame(s) in `src` into exactly `dst`, in one pass straight into
    /// `dst` (the `lz4` crate's reader goes through a 32 kB staging buffer). With
    /// `skip_checksums` liblz4 does not compute the frames' XXH32 content checksum: the
    /// caller checks the chunk's CRC over the same bytes instead.
    fn decompress(&mut self, src: &[u8], dst: &mut [u8], skip_checksums: bool) -> Result<(), String> {
        let result = self.decompress_inner(src, dst, skip_checksums);
        if result.is_err() {
            // SAFETY: the context is valid; resetting makes it usable for the next frame.
            unsafe { lz4::liblz4::LZ4F_resetDecompressionContext(self.0) };
        }
        result
    }

    fn decompress_inner(&mut self, src: &[u8], dst: &mut [u8], skip_checksums: bool) -> Result<(), String> {
        let (mut si, mut di) = (0usize, 0usize);
        // liblz4 1.10 (bundled by lz4-sys): the first reserved word is `skipChecksums`.
        let opts = lz4::liblz4::LZ4FDecompressOptions { stable_dst: 1, reserved: [u32::from(skip_checksums), 0, 0] };
        loop {
            let mut src_size = src.len() - si;
            let mut dst_size = dst.len() - di;
            // SAFETY: both pointers and sizes describe the unread rest of `src` and the
            // unwritten rest of `dst`; liblz4 reads and writes within them and reports
            // how much it used. `stable_dst`: everything decompressed so far stays in
            // place right before the next output position, as liblz4 requires.
            let code = unsafe {
                lz4::liblz4::LZ4F_decompress(
                    self.0,
                    dst.as_mut_ptr().add(di),
                    &mut dst_size,
                    src.as_ptr().add(si),
                    &mut src_size,
                    &opts,
                )
            };
            let hint = lz4::liblz4::check_error(code).map_err(|e| format!("lz4: {e}"))?;
            si += src_size;
            di += dst_size;
            if hint == 0 && si == src.len() {
                break; // the last frame ended with the input
            }
            if hint != 0 && si == src.len() {
                return Err("lz4: frame cut short".into());
            }
            if src_size == 0 && dst_size == 0 {
                return Err(format!("lz4: more than the {} bytes the chunk header says", dst.len()));
            }
        }
        if di != dst.len() {
            return Err(format!("lz4: {di} bytes where the chunk header says {}", dst.len()));
        }
        Ok(())
    }
}

impl Drop for Lz4Context {
    fn drop(&mut self) {
        // SAFETY: the context was created by LZ4F_createDecompressionContext and is freed
        // once, here.
        unsafe { lz4::liblz4::LZ4F_freeDecompressionContext(self.0) };
    }
}

// SAFETY: a liblz4 context is plain heap state used by one thread at a time (the
// walker owns it; `&mut self` serialises every use).
unsafe impl Send for Lz4Context {}

/// Decompression contexts kept from chunk to chunk.
#[derive(Default)]
struct Decoders {
    zstd: Option<zstd::bulk::Decompressor<'static>>,
    lz4: Option<Lz4Context>,
}

impl Decoders {
    /// Decompress `data` into exactly `out` (the chunk's declared uncompressed size).
    /// `crc_follows`: the caller checks a CRC over `out` (so codec checksums are skipped).
    fn decompress_into(
        &mut self,
        compression: &str,
        data: &[u8],
        out: &mut [u8],
        crc_follows: bool,
    ) -> Result<(), String> {
        match compression {
            "zstd" => {
                let d = match &mut self.zstd {
                    Some(d) => d,
                    None => self.zstd.insert(zstd::bulk::Decompressor::new().map_err(|e| format!("zstd: {e}"))?),
                };
                let n = d.decompress_to_buffer(data, out).map_err(|e| format!("zstd: {e}"))?;
                if n != out.len() {
                    return Err(format!("zstd: {n} bytes where the chunk header says {}", out.len()));
                }
                Ok(())
            }
            "lz4" => {
                let c = match &mut self.lz4 {
                    Some(c) => c,
                    None => self.lz4.insert(Lz4Context::new()?),
                };
                c.decompress(data, out, crc_follows)
            }
            other => Err(format!("unknown chunk compression '{other}'")),
        }
    }
}

/// Records inside a decompressed chunk (or the data section), walked by hand.
fn records(buf: &[u8]) -> impl Iterator<Item = Result<(u8, &[u8], usize), usize>> {
    let mut pos = 0usize;
    std::iter::from_fn(move || {
        if pos >= buf.len() {
            return None;
        }
        let at = pos;
        let opcode = buf[pos];
        let Some(len) = read_u64(buf, pos + 1) else {
            pos = buf.len();
            return Some(Err(at));
        };
        let start = pos + 9;
        if len > (buf.len() - start.min(buf.len())) as u64 {
            pos = buf.len();
            return Some(Err(at));
        }
        let end = start + len as usize;
        pos = end;
        Some(Ok((opcode, &buf[start..end], at)))
    })
}

/// A chunk record's header, parsed by hand so that its data is located, not copied.
struct ChunkHead<'a> {
    uncompressed_size: u64,
    uncompressed_crc: u32,
    compression: &'a str,
    /// Offset of the (compressed) records within the chunk body.
    data_at: usize,
    data: &'a [u8],
}

fn parse_chunk_head(body: &[u8]) -> Result<ChunkHead<'_>, String> {
    let short = || "chunk header cut short".to_string();
    let uncompressed_size = read_u64(body, 16).ok_or_else(short)?;
    let uncompressed_crc = read_u32(body, 24).ok_or_else(short)?;
    let clen = read_u32(body, 28).ok_or_else(short)? as usize;
    let cname = body.get(32..32usize.saturating_add(clen)).ok_or_else(short)?;
    let compression = std::str::from_utf8(cname).map_err(|_| "chunk compression name is not UTF-8".to_string())?;
    let at = 32 + clen;
    let size = read_u64(body, at).ok_or_else(short)?;
    let data_at = at + 8;
    if size > (body.len() - data_at) as u64 {
        return Err(format!("chunk records ({size} bytes) run past the chunk"));
    }
    let data = &body[data_at..data_at + size as usize];
    Ok(ChunkHead { uncompressed_size, uncompressed_crc, compression, data_at, data })
}

/// A message located by the walker: where its bytes are, and its header.
#[derive(Debug, Clone, Copy)]
struct Located {
    channel: u16,
    sequence: u32,
    log_time_ns: u64,
    publish_time_ns: u64,
    start: usize,
    end: usize,
    /// In the file (true) or in the walker's chunk buffer (false).
    in_file: bool,
}

/// Parse a message record body (fixed 22-byte header, then the data).
fn locate_message(body: &[u8], base: usize, in_file: bool) -> Result<Located, String> {
    if body.len() < 22 {
        return Err(format!("message record of {} bytes is shorter than its header", body.len()));
    }
    let (Some(channel), Some(sequence), Some(log), Some(publish)) =
        (read_u16(body, 0), read_u32(body, 2), read_u64(body, 6), read_u64(body, 14))
    else {
        return Err("message header cut short".into());
    };
    Ok(Located {
        channel,
        sequence,
        log_time_ns: log,
        publish_time_ns: publish,
        start: base + 22,
        end: base + body.len(),
        in_file,
    })
}

enum Meta {
    Schema(u16, SchemaInfo),
    Channel(u16, ChannelInfo),
}

fn parse_meta(opcode: u8, body: &[u8]) -> Result<Option<Meta>, String> {
    Ok(match mcap::parse_record(opcode, body).map_err(|e| e.to_string())? {
        Record::Schema { header, data } => Some(Meta::Schema(
            header.id,
            SchemaInfo {
                name: header.name,
                encoding: header.encoding,
                text: String::from_utf8_lossy(&data).into_owned(),
            },
        )),
        Record::Channel(c) => Some(Meta::Channel(
            c.id,
            ChannelInfo { topic: c.topic.into(), encoding: c.message_encoding, schema_id: c.schema_id },
        )),
        _ => None,
    })
}

/// The one record walker: steps through a file's records and hands out the messages
/// it finds, one at a time, with damage tolerance. It owns no view of the file: every
/// step is given the file's bytes, so it serves a map as well as a plain slice.
struct Walker {
    name: String,
    pos: usize,
    started: bool,
    done: bool,
    pub channels: BTreeMap<u16, ChannelInfo>,
    pub schemas: BTreeMap<u16, SchemaInfo>,
    pub damage: Damage,
    pub compression: Vec<String>,
    decoders: Decoders,
    /// The current compressed chunk, decompressed (its length is a high-water mark:
    /// only `chunk_len` bytes belong to the current chunk).
    chunk: Arc<Vec<u8>>,
    /// Messages of the current chunk still to hand out.
    pending: Vec<Located>,
    next_pending: usize,
    scratch: Vec<u8>,
}

impl std::fmt::Debug for Walker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Walker({}@{})", self.name, self.pos)
    }
}

impl Walker {
    pub fn new(name: &str) -> Self {
        Self {
            name: name.to_string(),
            pos: 0,
            started: false,
            done: false,
            channels: BTreeMap::new(),
            schemas: BTreeMap::new(),
            damage: Damage::default(),
            compression: Vec::new(),
            decoders: Decoders::default(),
            chunk: Arc::new(Vec::new()),
            pending: Vec::new(),
            next_pending: 0,
            scratch: Vec::new(),
        }
    }

    /// The bytes of a located message.
    fn bytes<'a>(&'a self, file: &'a [u8], m: &Located) -> &'a [u8] {
        if m.in_file {
            &file[m.start..m.end]
        } else {
            &self.chunk[m.start..m.end]
        }
    }

    /// The next message of the file (`file` must be the same bytes at every call).
    fn next(&mut self, file: &[u8]) -> Option<Located> {
        loop {
            if let Some(m) = self.pending.get(self.next_pending) {
                self.next_pending += 1;
                return Some(*m);
            }
            if self.done {
                return None;
            }
            if let Some(m) = self.step(file) {
                return Some(m);
            }
        }
    }

    /// Process one top-level record; a message outside chunks is returned directly,
    /// a chunk's messages are queued in `pending`.
    fn step(&mut self, buf: &[u8]) -> Option<Located> {
        if !self.started {
            self.started = true;
            if buf.starts_with(MAGIC) {
                self.pos = MAGIC.len();
            } else {
                self.damage.note(&self.name, 0, "no MCAP magic at the start");
            }
        }
        let pos = self.pos;
        if pos >= buf.len() {
            // Every record ended cleanly, but a finished file ends with data end, summary,
            // footer and magic: this one was cut at a record boundary (a writer killed
            // between two chunks).
            self.damage.truncated = true;
            self.damage.note(
                &self.name,
                pos,
                "file ends after its last complete record, without data end or footer (not finished)",
            );
            self.done = true;
            return None;
        }
        let opcode = buf[pos];
        let len = read_u64(buf, pos + 1);
        let fits = len.is_some_and(|l| l <= (buf.len().saturating_sub(pos + 9)) as u64);
        if opcode == MAGIC[0] && buf[pos..].starts_with(MAGIC) {
            self.done = true; // the closing magic
            return None;
        }
        if !fits || opcode == 0 || opcode > 0x0f {
            // Corrupt header (a flipped byte) or the end of a cut file: look for the next
            // intact chunk; if there is none, a known opcode whose length runs past the
            // end is a truncation.
            match self.resync(buf, pos + 1) {
                Some(next) => {
                    self.damage.note(&self.name, pos, format!("corrupt record header; resumed at {next}"));
                    self.damage.unreadable_bytes += (next - pos) as u64;
                    self.pos = next;
                }
                None => {
                    if fits_prefix(buf, pos) && !fits {
                        self.damage.truncated = true;
                        self.damage.note(&self.name, pos, "file ends inside a record (truncated)");
                    } else {
                        self.damage.note(&self.name, pos, "corrupt record header; no intact chunk after it");
                    }
                    self.damage.unreadable_bytes += (buf.len() - pos) as u64;
                    self.done = true;
                }
            }
            return None;
        }
        let len = len.unwrap_or(0) as usize;
        let body_at = pos + 9;
        let body = &buf[body_at..body_at + len];
        self.pos = body_at + len;
        if opcode == op::DATA_END || opcode == op::FOOTER {
            // The summary and footer follow; the messages are all read. A cut there only
            // costs the index, but it is damage all the same.
            if !buf.ends_with(MAGIC) {
                self.damage.truncated = true;
                self.damage.note(&self.name, pos, "summary/footer cut short (no closing magic); all messages read");
            }
            self.done = true;
            return None;
        }
        let result = match opcode {
            op::MESSAGE => match locate_message(body, body_at, true) {
                Ok(m) => return Some(m),
                Err(e) => Err(e),
            },
            op::CHUNK => self.enter_chunk(buf, body_at, len),
            _ => parse_meta(opcode, body).map(|m| self.apply(m)),
        };
        if let Err(why) = result {
            if opcode == op::CHUNK {
                self.damage.skipped_chunks += 1;
            }
            self.damage.unreadable_bytes += (9 + len) as u64;
            self.damage.note(&self.name, pos, why);
        }
        None
    }

    fn apply(&mut self, m: Option<Meta>) {
        match m {
            Some(Meta::Schema(id, s)) => {
                self.schemas.insert(id, s);
            }
            Some(Meta::Channel(id, c)) => {
                self.channels.insert(id, c);
            }
            None => {}
        }
    }

    /// Decompress (or locate) a chunk, check its CRC and framing, and queue its
    /// messages; nothing of a chunk that fails any check is applied.
    fn enter_chunk(&mut self, buf: &[u8], body_at: usize, len: usize) -> Result<(), String> {
        let body = &buf[body_at..body_at + len];
        let head = parse_chunk_head(body)?;
        if !self.compression.iter().any(|c| c == head.compression) {
            self.compression.push(head.compression.to_string());
        }
        let in_file = head.compression.is_empty();
        let (records_buf, base): (&[u8], usize) = if in_file {
            (head.data, body_at + head.data_at)
        } else {
            if head.uncompressed_size > MAX_CHUNK_BYTES {
                return Err(format!("chunk claims {} uncompressed bytes (implausible)", head.uncompressed_size));
            }
            let size = head.uncompressed_size as usize;
            if Arc::get_mut(&mut self.chunk).is_none() {
                // The caller still holds messages of the previous chunk: start a new buffer.
                self.chunk = Arc::new(Vec::new());
            }
            let Some(out) = Arc::get_mut(&mut self.chunk) else { return Err("chunk buffer busy".into()) };
            if out.len() < size {
                out.try_reserve_exact(size - out.len())
                    .map_err(|_| format!("cannot allocate {size} bytes for a chunk"))?;
                out.resize(size, 0);
            }
            self.decoders.decompress_into(head.compression, head.data, &mut out[..size], head.uncompressed_crc != 0)?;
            (&self.chunk[..size], 0)
        };
        if head.uncompressed_crc != 0 && crc32fast::hash(records_buf) != head.uncompressed_crc {
            return Err("chunk CRC mismatch".into());
        }
        // Records of a chunk are applied only once the whole chunk parses, so a damaged
        // chunk is skipped as a unit.
        let mut pending = std::mem::take(&mut self.pending);
        pending.clear();
        let mut metas = Vec::new();
        for r in records(records_buf) {
            let checked = match r {
                Err(off) => Err(format!("record at chunk offset {off} runs past the chunk")),
                Ok((op::MESSAGE, b, a)) => locate_message(b, base + a + 9, in_file).map(|m| pending.push(m)),
                Ok((o, b, _)) => parse_meta(o, b).map(|m| metas.push(m)),
            };
            if let Err(e) = checked {
                pending.clear();
                self.pending = pending;
                self.next_pending = 0;
                return Err(e);
            }
        }
        for m in metas {
            self.apply(m);
        }
        self.pending = pending;
        self.next_pending = 0;
        Ok(())
    }

    /// The next offset after `from` where an intact chunk starts (opcode, sane length, a
    /// header that parses and data that decompresses to its CRC).
    fn resync(&mut self, buf: &[u8], from: usize) -> Option<usize> {
        let mut i = from;
        while i + 9 < buf.len() {
            if buf[i] == op::CHUNK {
                if let Some(len) = read_u64(buf, i + 1) {
                    if len <= (buf.len() - i - 9) as u64 && self.chunk_is_intact(&buf[i + 9..i + 9 + len as usize]) {
                        return Some(i);
                    }
                }
            }
            i += 1;
        }
        None
    }

    fn chunk_is_intact(&mut self, body: &[u8]) -> bool {
        let Ok(head) = parse_chunk_head(body) else { return false };
        let raw: &[u8] = if head.compression.is_empty() {
            head.data
        } else {
            if head.uncompressed_size > MAX_CHUNK_BYTES {
                return false;
            }
            let size = head.uncompressed_size as usize;
            if self.scratch.len() < size {
                if self.scratch.try_reserve_exact(size - self.scratch.len()).is_err() {
                    return false;
                }
                self.scratch.resize(size, 0);
            }
            if self
                .decoders
                .decompress_into(head.compression, head.data, &mut self.scratch[..size], head.uncompressed_crc != 0)
                .is_err()
            {
                return false;
            }
            &self.scratch[..size]
        };
        head.uncompressed_crc == 0 || crc32fast::hash(raw) == head.uncompressed_crc
    }
}

/// A record header whose opcode is known (the length is what is wrong).
fn fits_prefix(buf: &[u8], pos: usize) -> bool {
    matches!(buf.get(pos), Some(1..=0x0f))
}

/// Everything a scan of one file found, with every message copied into memory (small
/// bags and tests; large bags are read with [`BagReader::messages`]).
#[derive(Debug, Default)]
pub struct Scan {
    channels: BTreeMap<u16, ChannelInfo>,
    pub schemas: BTreeMap<u16, SchemaInfo>,
    pub messages: Vec<(u16, BagMessage)>,
    pub damage: Damage,
    pub compression: Vec<String>,
}

impl Scan {
    /// Scan a whole MCAP file.
    pub fn file(name: &str, buf: &[u8]) -> Self {
        let mut w = Walker::new(name);
        let mut messages = Vec::new();
        while let Some(m) = w.next(buf) {
            // A channel may be defined after its first messages (some writers emit
            // records out of order); topics are resolved when the file is done.
            let topic = w.channels.get(&m.channel).map(|c| c.topic.to_string()).unwrap_or_default();
            messages.push((
                m.channel,
                BagMessage {
                    topic,
                    log_time_ns: m.log_time_ns,
                    publish_time_ns: m.publish_time_ns,
                    data: w.bytes(buf, &m).to_vec(),
                },
            ));
        }
        let mut s = Scan {
            channels: std::mem::take(&mut w.channels),
            schemas: std::mem::take(&mut w.schemas),
            messages,
            damage: std::mem::take(&mut w.damage),
            compression: std::mem::take(&mut w.compression),
        };
        s.resolve_topics(name);
        s
    }

    fn resolve_topics(&mut self, file: &str) {
        let mut unknown: BTreeMap<u16, usize> = BTreeMap::new();
        for (ch, m) in &mut self.messages {
            if m.topic.is_empty() {
                match self.channels.get(ch) {
                    Some(c) => m.topic = c.topic.to_string(),
                    None => *unknown.entry(*ch).or_default() += 1,
                }
            }
        }
        // Intact messages whose channel record is missing are kept, under a placeholder
        // channel, so that nothing readable is lost.
        for (ch, n) in unknown {
            self.damage.note(file, 0, format!("{n} messages on channel {ch}, which the file never defines"));
            let topic = undefined_topic(ch);
            self.channels
                .insert(ch, ChannelInfo { topic: topic.as_str().into(), encoding: String::new(), schema_id: u16::MAX });
            for (c, m) in &mut self.messages {
                if *c == ch {
                    m.topic = topic.clone();
                }
            }
        }
    }

    pub fn topic_type(&self, channel: u16) -> Option<(&str, &SchemaInfo)> {
        let c = self.channels.get(&channel)?;
        let s = self.schemas.get(&c.schema_id)?;
        Some((c.encoding.as_str(), s))
    }
}

fn undefined_topic(ch: u16) -> String {
    format!("<undefined channel {ch}>")
}

// ---- streaming ---------------------------------------------------------------------------

#[derive(Clone)]
enum Backing {
    File(Arc<Mmap>),
    Chunk(Arc<Vec<u8>>),
}

/// A message's bytes where the reader found them: in the file's memory map (records of
/// uncompressed chunks, or outside chunks) or in a decompressed chunk. Never a copy;
/// holding one keeps its map or chunk buffer alive.
#[derive(Clone)]
pub struct MessageBytes {
    backing: Backing,
    start: usize,
    end: usize,
}

impl MessageBytes {
    /// Whether the bytes are read in place from the file's map (not decompressed).
    pub fn is_in_file(&self) -> bool {
        matches!(self.backing, Backing::File(_))
    }
}

impl Deref for MessageBytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match &self.backing {
            Backing::File(m) => &m[self.start..self.end],
            Backing::Chunk(c) => &c[self.start..self.end],
        }
    }
}

impl AsRef<[u8]> for MessageBytes {
    fn as_ref(&self) -> &[u8] {
        self
    }
}

impl std::fmt::Debug for MessageBytes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "MessageBytes({} bytes, {})", self.end - self.start, if self.is_in_file() { "map" } else { "chunk" })
    }
}

/// One message from the streaming reader.
#[derive(Debug, Clone)]
pub struct StreamMessage {
    pub channel_id: u16,
    pub topic: Arc<str>,
    pub sequence: u32,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    /// Which file of the bag it came from (0-based).
    pub file_index: usize,
    pub data: MessageBytes,
}

fn map_file(path: &Path) -> Result<Mmap, BagError> {
    let io = |source| BagError::Io { path: path.display().to_string(), source };
    let f = std::fs::File::open(path).map_err(io)?;
    // SAFETY: the map is read-only; a bag being truncated by another process meanwhile
    // is the one hazard, as with any mmap reader (the mcap crate documents the same use).
    unsafe { memmap2::Mmap::map(&f) }.map_err(io)
}

/// The messages of one `.mcap` file, streamed from a memory map in file order.
pub struct FileStream {
    map: Arc<Mmap>,
    walker: Walker,
    file_index: usize,
    /// Placeholder topics for messages whose channel was not known when they came.
    undefined: BTreeMap<u16, (Arc<str>, usize)>,
    finished: bool,
}

impl std::fmt::Debug for FileStream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "FileStream({:?})", self.walker)
    }
}

impl FileStream {
    pub fn open(path: &Path) -> Result<Self, BagError> {
        let map = map_file(path)?;
        // Read front to back: let the kernel read ahead (matters on a cold cache).
        let _ = map.advise(memmap2::Advice::Sequential);
        Ok(Self::from_map(&path.display().to_string(), Arc::new(map), 0))
    }

    fn from_map(name: &str, map: Arc<Mmap>, file_index: usize) -> Self {
        Self { map, walker: Walker::new(name), file_index, undefined: BTreeMap::new(), finished: false }
    }

    /// Channels known before the walk reaches their records (from the summary or a
    /// first pass), so that messages that precede their channel record get their topic.
    fn seed(&mut self, channels: &BTreeMap<u16, ChannelInfo>, schemas: &BTreeMap<u16, SchemaInfo>) {
        self.walker.channels.extend(channels.iter().map(|(k, v)| (*k, v.clone())));
        self.walker.schemas.extend(schemas.iter().map(|(k, v)| (*k, v.clone())));
    }

    /// Damage found so far (complete once the stream has ended).
    pub fn damage(&self) -> &Damage {
        &self.walker.damage
    }

    pub fn channels(&self) -> &BTreeMap<u16, ChannelInfo> {
        &self.walker.channels
    }

    pub fn schemas(&self) -> &BTreeMap<u16, SchemaInfo> {
        &self.walker.schemas
    }

    pub fn file_bytes(&self) -> u64 {
        self.map.len() as u64
    }

    fn finish(&mut self) {
        if self.finished {
            return;
        }
        self.finished = true;
        let name = self.walker.name.clone();
        for (ch, (_, n)) in &self.undefined {
            let defined_late = self.walker.channels.contains_key(ch);
            let what = if defined_late { "defines only after them" } else { "never defines" };
            self.walker.damage.note(&name, 0, format!("{n} messages on channel {ch}, which the file {what}"));
        }
    }
}

impl Iterator for FileStream {
    type Item = StreamMessage;

    fn next(&mut self) -> Option<StreamMessage> {
        let Some(m) = self.walker.next(&self.map) else {
            self.finish();
            return None;
        };
        let topic = match self.walker.channels.get(&m.channel) {
            Some(c) => c.topic.clone(),
            None => {
                let e = self.undefined.entry(m.channel).or_insert_with(|| (undefined_topic(m.channel).into(), 0));
                e.1 += 1;
                e.0.clone()
            }
        };
        let backing =
            if m.in_file { Backing::File(self.map.clone()) } else { Backing::Chunk(self.walker.chunk.clone()) };
        Some(StreamMessage {
            channel_id: m.channel,
            topic,
            sequence: m.sequence,
            log_time_ns: m.log_time_ns,
            publish_time_ns: m.publish_time_ns,
            file_index: self.file_index,
            data: MessageBytes { backing, start: m.start, end: m.end },
        })
    }
}

/// Summary of one topic.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TopicInfo {
    pub name: String,
    #[serde(rename = "type")]
    pub type_name: String,
    pub message_count: u64,
    pub encoding: String,
}

/// What is known about one file before streaming it.
#[derive(Debug, Clone, Default)]
pub struct FileMeta {
    pub path: PathBuf,
    pub channels: BTreeMap<u16, ChannelInfo>,
    pub schemas: BTreeMap<u16, SchemaInfo>,
    /// Messages per channel.
    pub counts: BTreeMap<u16, u64>,
    pub message_count: u64,
    /// Smallest and largest log time (both 0 without messages).
    pub start_ns: u64,
    pub end_ns: u64,
    pub compression: Vec<String>,
    pub bytes: u64,
    /// "summary" when the summary section answered, "scan" when the file was walked.
    pub source: &'static str,
    /// Damage found by the walk (empty when the summary answered: damage in the data
    /// section is then found while streaming).
    pub damage: Damage,
}

fn meta_from_summary(path: &Path, buf: &[u8]) -> Option<FileMeta> {
    let summary = mcap::Summary::read(buf).ok()??;
    let stats = summary.stats.as_ref()?;
    if summary.channels.is_empty() && stats.message_count > 0 {
        return None;
    }
    let mut m =
        FileMeta { path: path.to_path_buf(), bytes: buf.len() as u64, source: "summary", ..FileMeta::default() };
    for (id, s) in &summary.schemas {
        m.schemas.insert(
            *id,
            SchemaInfo {
                name: s.name.clone(),
                encoding: s.encoding.clone(),
                text: String::from_utf8_lossy(&s.data).into_owned(),
            },
        );
    }
    for (id, ch) in &summary.channels {
        m.channels.insert(
            *id,
            ChannelInfo {
                topic: ch.topic.as_str().into(),
                encoding: ch.message_encoding.clone(),
                schema_id: ch.schema.as_ref().map(|s| s.id).unwrap_or(0),
            },
        );
        if let Some(s) = &ch.schema {
            m.schemas.entry(s.id).or_insert_with(|| SchemaInfo {
                name: s.name.clone(),
                encoding: s.encoding.clone(),
                text: String::from_utf8_lossy(&s.data).into_owned(),
            });
        }
        m.counts.insert(*id, stats.channel_message_counts.get(id).copied().unwrap_or(0));
    }
    m.message_count = stats.message_count;
    if m.message_count > 0 {
        m.start_ns = stats.message_start_time;
        m.end_ns = stats.message_end_time;
    }
    let mut comp: Vec<String> = summary.chunk_indexes.iter().map(|c| c.compression.clone()).collect();
    comp.sort();
    comp.dedup();
    m.compression = comp;
    Some(m)
}

/// Walk a whole file (no summary, or `verify`): counts, time span, channels and damage,
/// without keeping any message.
fn meta_from_walk(path: &Path, buf: &[u8]) -> FileMeta {
    let name = path.display().to_string();
    let mut w = Walker::new(&name);
    let mut m = FileMeta { path: path.to_path_buf(), bytes: buf.len() as u64, source: "scan", ..FileMeta::default() };
    let (mut start, mut end) = (u64::MAX, 0u64);
    while let Some(msg) = w.next(buf) {
        *m.counts.entry(msg.channel).or_default() += 1;
        m.message_count += 1;
        start = start.min(msg.log_time_ns);
        end = end.max(msg.log_time_ns);
    }
    if m.message_count > 0 {
        m.start_ns = start;
        m.end_ns = end;
    }
    // Intact messages whose channel is never defined are kept under a placeholder.
    for (ch, n) in &m.counts {
        if !w.channels.contains_key(ch) {
            w.damage.note(&name, 0, format!("{n} messages on channel {ch}, which the file never defines"));
            w.channels.insert(
                *ch,
                ChannelInfo { topic: undefined_topic(*ch).into(), encoding: String::new(), schema_id: u16::MAX },
            );
        }
    }
    m.channels = w.channels;
    m.schemas = w.schemas;
    m.damage = w.damage;
    m.compression = w.compression;
    m
}

/// A bag (one `.mcap` file or a rosbag2 folder) opened for streaming: what is in it
/// (from each file's summary, or a first walk where a file has none), and its messages
/// one at a time in bounded memory.
#[derive(Debug, Clone)]
pub struct BagReader {
    pub path: PathBuf,
    pub files: Vec<FileMeta>,
}

impl BagReader {
    pub fn open(path: &Path) -> Result<Self, BagError> {
        Self::open_with(path, false)
    }

    /// `verify`: walk every file even where a summary exists (finds damage up front).
    pub fn open_with(path: &Path, verify: bool) -> Result<Self, BagError> {
        let mut files = Vec::new();
        for f in bag_files(path)? {
            // Mapped, not read: with a summary only the footer and summary pages are
            // touched, so opening stays instant on large bags.
            let buf = map_file(&f)?;
            let meta = if verify { None } else { meta_from_summary(&f, &buf) };
            files.push(meta.unwrap_or_else(|| meta_from_walk(&f, &buf)));
        }
        Ok(Self { path: path.to_path_buf(), files })
    }

    pub fn message_count(&self) -> u64 {
        self.files.iter().map(|f| f.message_count).sum()
    }

    /// Smallest log time over all files (0 without messages).
    pub fn start_ns(&self) -> u64 {
        self.files.iter().filter(|f| f.message_count > 0).map(|f| f.start_ns).min().unwrap_or(0)
    }

    pub fn end_ns(&self) -> u64 {
        self.files.iter().map(|f| f.end_ns).max().unwrap_or(0)
    }

    /// Topics over all files, by name.
    pub fn topics(&self) -> Vec<TopicInfo> {
        let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
        for f in &self.files {
            for (id, c) in &f.channels {
                let ty = f.schemas.get(&c.schema_id).map(|s| s.name.clone()).unwrap_or_default();
                topics
                    .entry(c.topic.to_string())
                    .or_insert_with(|| TopicInfo {
                        name: c.topic.to_string(),
                        type_name: ty,
                        message_count: 0,
                        encoding: c.encoding.clone(),
                    })
                    .message_count += f.counts.get(id).copied().unwrap_or(0);
            }
        }
        topics.into_values().collect()
    }

    /// Damage found while opening (walked files only).
    pub fn damage(&self) -> Damage {
        let mut d = Damage::default();
        for f in &self.files {
            d.absorb(&f.damage);
        }
        d
    }

    /// Every message, file by file in file order, streamed.
    pub fn messages(&self) -> BagStream {
        BagStream {
            files: self.files.clone(),
            next_file: 0,
            current: None,
            damage: Damage::default(),
            reported: 0,
            error: None,
        }
    }
}

/// The streaming iterator of [`BagReader::messages`]. Files whose walk already reported
/// damage report it again here (damage belongs to the read that met it).
pub struct BagStream {
    files: Vec<FileMeta>,
    next_file: usize,
    current: Option<FileStream>,
    damage: Damage,
    reported: usize,
    error: Option<BagError>,
}

impl std::fmt::Debug for BagStream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "BagStream(file {} of {})", self.next_file, self.files.len())
    }
}

impl BagStream {
    /// All damage met so far (files already finished, and the current one so far).
    pub fn damage(&self) -> Damage {
        let mut d = self.damage.clone();
        if let Some(c) = &self.current {
            d.absorb(c.damage());
        }
        d
    }

    /// Damage regions met since the last call (for reporting as playback goes).
    pub fn new_damage(&mut self) -> Vec<String> {
        let all = self.damage().regions;
        let out = all.get(self.reported..).map(|s| s.to_vec()).unwrap_or_default();
        self.reported = all.len();
        out
    }

    /// A file that could not be opened while streaming (it was readable at `open`).
    pub fn error(&self) -> Option<&BagError> {
        self.error.as_ref()
    }

    /// Only messages in log-time order, within a window of `max_messages` held back
    /// (ties keep file order). Bags written in arrival order are nearly sorted; a
    /// message later than the window allows comes out late rather than never.
    pub fn log_time_ordered(self, max_messages: usize, max_bytes: usize) -> LogTimeOrdered<Self> {
        LogTimeOrdered::new(self, max_messages, max_bytes)
    }
}

impl Iterator for BagStream {
    type Item = StreamMessage;

    fn next(&mut self) -> Option<StreamMessage> {
        loop {
            if let Some(c) = &mut self.current {
                if let Some(m) = c.next() {
                    return Some(m);
                }
                self.damage.absorb(c.damage());
                self.current = None;
            }
            let meta = self.files.get(self.next_file)?;
            let i = self.next_file;
            self.next_file += 1;
            match map_file(&meta.path) {
                Ok(map) => {
                    let _ = map.advise(memmap2::Advice::Sequential);
                    let mut s = FileStream::from_map(&meta.path.display().to_string(), Arc::new(map), i);
                    s.seed(&meta.channels, &meta.schemas);
                    self.current = Some(s);
                }
                Err(e) => {
                    self.damage.note(&meta.path.display().to_string(), 0, format!("cannot open: {e}"));
                    self.error = Some(e);
                }
            }
        }
    }
}

struct Held {
    key: (u64, u64),
    msg: StreamMessage,
}

impl PartialEq for Held {
    fn eq(&self, o: &Self) -> bool {
        self.key == o.key
    }
}
impl Eq for Held {}
impl PartialOrd for Held {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Held {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        o.key.cmp(&self.key) // min-heap
    }
}

/// Reorders a nearly sorted stream by log time within a bounded window.
pub struct LogTimeOrdered<I> {
    inner: I,
    heap: BinaryHeap<Held>,
    max_messages: usize,
    max_bytes: usize,
    bytes: usize,
    seq: u64,
    exhausted: bool,
}

impl<I> LogTimeOrdered<I> {
    fn new(inner: I, max_messages: usize, max_bytes: usize) -> Self {
        Self {
            inner,
            heap: BinaryHeap::new(),
            max_messages: max_messages.max(1),
            max_bytes,
            bytes: 0,
            seq: 0,
            exhausted: false,
        }
    }

    pub fn inner(&self) -> &I {
        &self.inner
    }

    pub fn inner_mut(&mut self) -> &mut I {
        &mut self.inner
    }
}

impl<I: Iterator<Item = StreamMessage>> Iterator for LogTimeOrdered<I> {
    type Item = StreamMessage;

    fn next(&mut self) -> Option<StreamMessage> {
        while !self.exhausted
            && self.heap.len() < self.max_messages
            && (self.bytes < self.max_bytes || self.heap.is_empty())
        {
            match self.inner.next() {
                Some(m) => {
                    self.seq += 1;
                    self.bytes += m.data.len();
                    self.heap.push(Held { key: (m.log_time_ns, self.seq), msg: m });
                }
                None => self.exhausted = true,
            }
        }
        let h = self.heap.pop()?;
        self.bytes -= h.msg.data.len();
        Some(h.msg)
    }
}

/// Decode a PointCloud2's CDR (with encapsulation header) without copying its points:
/// the metadata (header, layout) with an empty `data`, and the point bytes borrowed from
/// `cdr`. Checked like `PointCloud2::from_cdr` (every field, no trailing bytes); the
/// layout itself is checked by `PointCloud2View::new`.
pub fn cloud_parts(cdr: &[u8]) -> Result<(tjy_msgs::PointCloud2, &[u8]), tjy_msgs::CdrError> {
    use tjy_msgs::cdr::CdrReader;
    use tjy_msgs::{Cdr, Header, PointField};
    let mut r = CdrReader::with_header(cdr)?;
    let named = |e: tjy_msgs::CdrError, f: &str| e.in_field(f).in_field("PointCloud2");
    let header = Header::decode(&mut r).map_err(|e| named(e, "header"))?;
    let height = u32::decode(&mut r).map_err(|e| named(e, "height"))?;
    let width = u32::decode(&mut r).map_err(|e| named(e, "width"))?;
    let fields = Vec::<PointField>::decode(&mut r).map_err(|e| named(e, "fields"))?;
    let is_bigendian = bool::decode(&mut r).map_err(|e| named(e, "is_bigendian"))?;
    let point_step = u32::decode(&mut r).map_err(|e| named(e, "point_step"))?;
    let row_step = u32::decode(&mut r).map_err(|e| named(e, "row_step"))?;
    let data = r.read_byte_seq().map_err(|e| named(e, "data"))?;
    let is_dense = bool::decode(&mut r).map_err(|e| named(e, "is_dense"))?;
    r.finish().map_err(|e| e.in_field("PointCloud2"))?;
    let meta = tjy_msgs::PointCloud2 {
        header,
        height,
        width,
        fields,
        is_bigendian,
        point_step,
        row_step,
        data: Vec::new(),
        is_dense,
    };
    Ok((meta, data))
}

/// `tjy bag info`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BagInfo {
    pub path: String,
    pub files: Vec<String>,
    pub duration_ns: u64,
    pub start_ns: u64,
    pub end_ns: u64,
    pub message_count: u64,
    pub topics: Vec<TopicInfo>,
    pub compression: String,
    pub bytes: u64,
    /// "summary" when the summary section answered, "scan" when the file was read.
    pub source: String,
    pub damaged: Damage,
}

/// The `.mcap` files of a bag: the file itself, or those of a rosbag2 folder in order.
pub fn bag_files(path: &Path) -> Result<Vec<PathBuf>, BagError> {
    let io = |source| BagError::Io { path: path.display().to_string(), source };
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(io)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    // rosbag2 numbers split files `<name>_<n>.mcap`: order by that number, so that
    // `_10` comes after `_9`.
    files.sort_by_key(|p| {
        let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let n = stem.rsplit_once('_').and_then(|(_, n)| n.parse::<u64>().ok());
        (stem.rsplit_once('_').map(|(b, _)| b.to_string()).unwrap_or_else(|| stem.clone()), n, stem)
    });
    if files.is_empty() {
        return Err(BagError::NoMcap { path: path.display().to_string() });
    }
    Ok(files)
}

/// Scan one file into messages held in memory (small bags; see [`BagReader`]).
pub fn scan_file(path: &Path) -> Result<Scan, BagError> {
    let buf = map_file(path)?;
    Ok(Scan::file(&path.display().to_string(), &buf))
}

/// `verify`: read every record even when a summary exists (finds damage the summary
/// cannot know about; no longer instant).
pub fn info(path: &Path, verify: bool) -> Result<BagInfo, BagError> {
    let bag = BagReader::open_with(path, verify)?;
    let damage = bag.damage();
    let readable = bag.files.iter().any(|f| f.source == "summary" || f.message_count > 0 || !f.channels.is_empty());
    if !readable && !damage.is_empty() {
        return Err(BagError::Unreadable { path: path.display().to_string(), why: damage.regions.join("; ") });
    }
    let mut compression: Vec<String> =
        bag.files.iter().flat_map(|f| f.compression.iter().filter(|c| !c.is_empty()).cloned()).collect();
    compression.sort();
    compression.dedup();
    let mut sources: Vec<&str> = bag.files.iter().map(|f| f.source).collect();
    sources.dedup();
    let (start, end) = (bag.start_ns(), bag.end_ns());
    let topics = bag.topics();
    Ok(BagInfo {
        path: path.display().to_string(),
        files: bag.files.iter().map(|f| f.path.display().to_string()).collect(),
        duration_ns: end.saturating_sub(start),
        start_ns: start,
        end_ns: end,
        message_count: bag.message_count(),
        topics,
        compression: if compression.is_empty() { "none".into() } else { compression.join(",") },
        bytes: bag.files.iter().map(|f| f.bytes).sum(),
        source: sources.join(","),
        damaged: damage,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bag::{BagCompression, BagOptions, BagWriter};
    use tjy_msgs::{Header, NavSatFix, PointCloud2, RosMessage};

    fn crate_bag(name: &str) -> PathBuf {
        crate::testing::data_dir().join("bags/mcap-crate").join(name)
    }

    fn tmp_file(name: &str, bytes: &[u8]) -> PathBuf {
        let p = std::env::temp_dir().join(format!("tjy_stream_{}_{name}.mcap", std::process::id()));
        std::fs::write(&p, bytes).expect("write");
        p
    }

    type Row = (String, u64, u64, Vec<u8>);

    fn streamed(path: &Path) -> (Vec<Row>, Damage) {
        let mut s = FileStream::open(path).expect("open");
        let rows: Vec<Row> =
            s.by_ref().map(|m| (m.topic.to_string(), m.log_time_ns, m.publish_time_ns, m.data.to_vec())).collect();
        (rows, s.damage().clone())
    }

    fn scanned(path: &Path) -> (Vec<Row>, Damage) {
        let s = scan_file(path).expect("scan");
        let rows = s.messages.into_iter().map(|(_, m)| (m.topic, m.log_time_ns, m.publish_time_ns, m.data)).collect();
        (rows, s.damage)
    }

    #[test]
    fn streaming_and_scan_agree_on_intact_and_damaged_files() {
        let full = std::fs::read(crate_bag("compressed.mcap")).expect("read");
        let plain = std::fs::read(crate_bag("uncompressed.mcap")).expect("read");
        let mut cases: Vec<(String, Vec<u8>)> = vec![("zstd".into(), full.clone()), ("plain".into(), plain.clone())];
        for k in [3, 10, 20, 33, 40] {
            cases.push((format!("cut{k}"), full[..full.len() * k / 41].to_vec()));
            cases.push((format!("pcut{k}"), plain[..plain.len() * k / 41].to_vec()));
        }
        let mut x: u64 = 0x2545f4914f6cdd1d;
        for round in 0..12 {
            for (label, src) in [("flip", &full), ("pflip", &plain)] {
                let mut b = src.clone();
                for _ in 0..3 {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    let at = 8 + (x as usize) % (b.len() - 8);
                    b[at] ^= 0xff;
                }
                cases.push((format!("{label}{round}"), b));
            }
        }
        for (name, bytes) in cases {
            let p = tmp_file(&name, &bytes);
            let (a, da) = streamed(&p);
            let (b, db) = scanned(&p);
            assert_eq!(a.len(), b.len(), "{name}");
            assert!(a == b, "{name}: streamed messages differ from the scan's");
            assert_eq!(da.skipped_chunks, db.skipped_chunks, "{name}");
            assert_eq!(da.truncated, db.truncated, "{name}");
            assert_eq!(da.unreadable_bytes, db.unreadable_bytes, "{name}");
            std::fs::remove_file(&p).ok();
        }
    }

    fn write_bag(dir: &Path, compression: BagCompression, split_bytes: u64) {
        std::fs::remove_dir_all(dir).ok();
        let mut w = BagWriter::create(
            dir,
            BagOptions { compression, chunk_bytes: 32 << 10, split_bytes, ..BagOptions::default() },
        )
        .expect("create");
        for i in 0..40u32 {
            let t = 1_000_000_000 + u64::from(i) * 10_000_000;
            let pts: Vec<[f32; 4]> = (0..1000).map(|k| [k as f32, i as f32, 0.5, 1.0]).collect();
            let c = PointCloud2::from_xyzi(Header::new(t as i64, "map"), &pts);
            w.write("/cloud", PointCloud2::DESCRIPTOR, t, &c.to_cdr()).expect("write");
            let f = NavSatFix { header: Header::new(t as i64, "gnss"), latitude: f64::from(i), ..Default::default() };
            w.write("/fix", NavSatFix::DESCRIPTOR, t + 1, &f.to_cdr()).expect("write");
        }
        w.finish().expect("finish");
    }

    #[test]
    fn bag_stream_reads_split_bags_in_order_without_copying_uncompressed_chunks() {
        for (comp, split) in
            [(BagCompression::None, 300_000), (BagCompression::Lz4, 0), (BagCompression::Zstd, 200_000)]
        {
            let dir = std::env::temp_dir().join(format!("tjy_stream_bag_{}_{comp:?}", std::process::id()));
            write_bag(&dir, comp, split);
            let bag = BagReader::open(&dir).expect("open");
            assert_eq!(bag.message_count(), 80);
            assert_eq!(bag.start_ns(), 1_000_000_000);
            let topics = bag.topics();
            assert_eq!(topics.len(), 2);
            assert_eq!(topics[0].type_name, "sensor_msgs/msg/PointCloud2");
            let mut s = bag.messages();
            let msgs: Vec<StreamMessage> = s.by_ref().collect();
            assert!(s.damage().is_empty(), "{:?}", s.damage());
            assert_eq!(msgs.len(), 80, "{comp:?}");
            assert!(msgs.windows(2).all(|w| w[0].log_time_ns <= w[1].log_time_ns));
            let mut sum = 0.0f64;
            for m in msgs.iter().filter(|m| &*m.topic == "/cloud") {
                assert_eq!(m.data.is_in_file(), comp == BagCompression::None);
                let (meta, pts) = cloud_parts(&m.data).expect("cloud");
                let v = tjy_msgs::PointCloud2View::new(&meta, pts).expect("view");
                sum += v.iter::<f32>("x").expect("x").map(f64::from).sum::<f64>();
            }
            assert_eq!(sum, 40.0 * (999.0 * 1000.0 / 2.0));
            for (i, m) in msgs.iter().filter(|m| &*m.topic == "/fix").enumerate() {
                assert_eq!(NavSatFix::from_cdr(&m.data).expect("fix").latitude, i as f64);
            }
            if split > 0 {
                assert!(bag.files.len() > 1, "{comp:?}: expected a split bag");
            }
            std::fs::remove_dir_all(&dir).ok();
        }
    }

    #[test]
    fn log_time_order_sorts_within_the_window() {
        let dir = std::env::temp_dir().join(format!("tjy_stream_order_{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        let mut w = BagWriter::create(&dir, BagOptions::default()).expect("create");
        for t in [5u64, 3, 4, 1, 2, 9, 8, 7, 6, 10] {
            let f = NavSatFix { latitude: t as f64, ..Default::default() };
            w.write("/fix", NavSatFix::DESCRIPTOR, t, &f.to_cdr()).expect("write");
        }
        w.finish().expect("finish");
        let bag = BagReader::open(&dir).expect("open");
        let raw: Vec<u64> = bag.messages().map(|m| m.log_time_ns).collect();
        assert_eq!(raw, vec![5, 3, 4, 1, 2, 9, 8, 7, 6, 10]);
        let sorted: Vec<u64> = bag.messages().log_time_ordered(100, usize::MAX).map(|m| m.log_time_ns).collect();
        assert_eq!(sorted, (1..=10).collect::<Vec<_>>());
        let windowed: Vec<u64> = bag.messages().log_time_ordered(2, usize::MAX).map(|m| m.log_time_ns).collect();
        assert_eq!(windowed.len(), 10);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn chunk_buffers_are_reused_once_released() {
        let dir = std::env::temp_dir().join(format!("tjy_stream_reuse_{}", std::process::id()));
        write_bag(&dir, BagCompression::Lz4, 0);
        let bag = BagReader::open(&dir).expect("open");
        let mut ptrs = std::collections::BTreeSet::new();
        for m in bag.messages() {
            ptrs.insert(m.data.as_ptr() as usize & !0xfffff);
        }
        // Each message was dropped before the next chunk: one buffer served them all.
        assert!(ptrs.len() <= 2, "{ptrs:?}");
        let held: Vec<StreamMessage> = bag.messages().collect();
        let (meta, _) = cloud_parts(&held[0].data).expect("first message still readable");
        assert_eq!(meta.width, 1000);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn cloud_parts_rejects_bad_input_without_panicking() {
        let c = PointCloud2::from_xyzi(Header::new(1, "map"), &[[1.0, 2.0, 3.0, 4.0]]);
        let cdr = c.to_cdr();
        let (meta, pts) = cloud_parts(&cdr).expect("ok");
        assert_eq!(pts, &c.data[..]);
        assert_eq!(meta.fields, c.fields);
        for cut in 0..cdr.len() {
            assert!(cloud_parts(&cdr[..cut]).is_err(), "cut at {cut}");
        }
    }
}
