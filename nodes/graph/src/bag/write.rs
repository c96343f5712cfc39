//! Writing MCAP bags as rosbag2 does: profile `ros2`, `ros2msg` schemas (the message's
//! concatenated `.msg` text), `cdr` messages with their encapsulation header, chunked
//! (zstd, lz4 or none) with message indexes and a summary (schemas, channels,
//! statistics, chunk indexes, summary offsets), and a rosbag2 `metadata.yaml` beside the
//! `.mcap` files so `ros2 bag info/play` accept the folder.
//!
//! The MCAP records are written here rather than through the `mcap` crate's writer, for
//! throughput: a chunk's CRC is computed once (the data-section CRC is combined from
//! it), lz4 frames carry no XXH32 content checksum on top of the chunk CRC (as the
//! Python `mcap` writer does), a message larger than a chunk goes into an uncompressed
//! chunk without being copied into the chunk buffer, compressed chunks are compressed by
//! worker threads while the next chunk fills and written in order, and the file is
//! written with `O_DIRECT` from one aligned block ([`super::direct`]): no page-cache
//! copy, no page cache filled by a long recording (1 GB uncompressed: 0.29–0.44 →
//! 1.1–1.7 GB/s here).
//! `read.rs` and the independent readers in the tests (rosbags, Python `mcap`) check
//! the format.
//!
//! Crash safety: chunks are closed at `chunk_bytes` and at least every `flush_every_ns`
//! of log time, so a recorder killed with SIGKILL leaves a file whose complete chunks
//! [`super::read`] recovers (all but the last ≤ 4 MB gathered for the next direct
//! write; [`BagWriter::flush`] puts those in the file too). Splitting by size or
//! duration starts `<name>_<n>.mcap`.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use tjy_msgs::MsgDescriptor;

#[derive(Debug, thiserror::Error)]
pub enum BagWriteError {
    #[error("bag {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("bag {path}: {source}")]
    Mcap { path: String, source: mcap::McapError },
    #[error("bag {path}: compressing a chunk: {why}")]
    Compress { path: String, why: String },
    #[error("bag {path} already exists (choose a new folder)")]
    Exists { path: String },
    #[error("message on {topic} is not CDR with an encapsulation header")]
    NotCdr { topic: String },
    #[error("bag {path}: more than 65535 schemas or channels in one file")]
    TooManyIds { path: String },
}

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BagCompression {
    Zstd,
    Lz4,
    None,
}

impl std::str::FromStr for BagCompression {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "zstd" => Ok(Self::Zstd),
            "lz4" => Ok(Self::Lz4),
            "none" => Ok(Self::None),
            o => Err(format!("unknown compression '{o}' (zstd, lz4, none)")),
        }
    }
}

impl BagCompression {
    fn mcap_name(self) -> &'static str {
        match self {
            Self::Zstd => "zstd",
            Self::Lz4 => "lz4",
            Self::None => "",
        }
    }
}

#[derive(Debug, Clone)]
pub struct BagOptions {
    pub compression: BagCompression,
    pub chunk_bytes: u64,
    /// Close the current chunk when this much log time has passed since it opened.
    pub flush_every_ns: u64,
    /// Start a new file past this size (0: never).
    pub split_bytes: u64,
    /// Start a new file past this log-time span (0: never).
    pub split_ns: u64,
}

impl Default for BagOptions {
    fn default() -> Self {
        Self {
            compression: BagCompression::Zstd,
            chunk_bytes: 4 << 20,
            flush_every_ns: 1_000_000_000,
            split_bytes: 0,
            split_ns: 0,
        }
    }
}

// ---- record encoding ----------------------------------------------------------------------

mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const MESSAGE_INDEX: u8 = 0x07;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const STATISTICS: u8 = 0x0B;
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    pub const DATA_END: u8 = 0x0F;
}

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

fn put_u16(b: &mut Vec<u8>, v: u16) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn put_u32(b: &mut Vec<u8>, v: u32) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn put_u64(b: &mut Vec<u8>, v: u64) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn put_str(b: &mut Vec<u8>, s: &str) {
    put_u32(b, s.len() as u32);
    b.extend_from_slice(s.as_bytes());
}

/// Append a record: opcode, length, then what `body` writes.
fn record(b: &mut Vec<u8>, opcode: u8, body: impl FnOnce(&mut Vec<u8>)) {
    b.push(opcode);
    let at = b.len();
    put_u64(b, 0);
    body(b);
    let len = (b.len() - at - 8) as u64;
    b[at..at + 8].copy_from_slice(&len.to_le_bytes());
}

/// The 22-byte message header plus the record prefix: 31 bytes before the data.
fn message_prefix(channel: u16, sequence: u32, log_time: u64, publish_time: u64, data_len: usize) -> [u8; 31] {
    let mut h = [0u8; 31];
    h[0] = op::MESSAGE;
    h[1..9].copy_from_slice(&(22 + data_len as u64).to_le_bytes());
    h[9..11].copy_from_slice(&channel.to_le_bytes());
    h[11..15].copy_from_slice(&sequence.to_le_bytes());
    h[15..23].copy_from_slice(&log_time.to_le_bytes());
    h[23..31].copy_from_slice(&publish_time.to_le_bytes());
    h
}

fn schema_record(b: &mut Vec<u8>, id: u16, name: &str, encoding: &str, data: &[u8]) {
    record(b, op::SCHEMA, |b| {
        put_u16(b, id);
        put_str(b, name);
        put_str(b, encoding);
        put_u32(b, data.len() as u32);
        b.extend_from_slice(data);
    });
}

fn channel_record(b: &mut Vec<u8>, id: u16, schema_id: u16, topic: &str, encoding: &str) {
    record(b, op::CHANNEL, |b| {
        put_u16(b, id);
        put_u16(b, schema_id);
        put_str(b, topic);
        put_str(b, encoding);
        put_u32(b, 0); // metadata: an empty map
    });
}

// ---- compression --------------------------------------------------------------------------

/// An LZ4 frame compression context (liblz4's, through the `lz4` crate's bindings).
struct Lz4Compressor(lz4::liblz4::LZ4FCompressionContext);

// SAFETY: a liblz4 context is plain heap state; it is used by one thread at a time
// (`&mut self`).
unsafe impl Send for Lz4Compressor {}

impl Lz4Compressor {
    fn new() -> Result<Self, String> {
        let mut ctx = lz4::liblz4::LZ4FCompressionContext(std::ptr::null_mut());
        // SAFETY: liblz4 writes a freshly allocated context into `ctx`.
        let code = unsafe { lz4::liblz4::LZ4F_createCompressionContext(&mut ctx, lz4::liblz4::LZ4F_VERSION) };
        lz4::liblz4::check_error(code).map_err(|e| e.to_string())?;
        Ok(Self(ctx))
    }

    fn prefs() -> lz4::liblz4::LZ4FPreferences {
        use lz4::liblz4::*;
        LZ4FPreferences {
            frame_info: LZ4FFrameInfo {
                block_size_id: BlockSize::Max1MB,
                block_mode: BlockMode::Linked,
                // The chunk's CRC covers the same bytes: no XXH32 on top.
                content_checksum_flag: ContentChecksum::NoChecksum,
                frame_type: FrameType::Frame,
                content_size: 0,
                dict_id: 0,
                block_checksum_flag: BlockChecksum::NoBlockChecksum,
            },
            compression_level: 0,
            auto_flush: 1,
            favor_dec_speed: 0,
            reserved: [0; 3],
        }
    }

    /// One LZ4 frame of `src`, written into `out` (cleared first).
    fn compress(&mut self, src: &[u8], out: &mut Vec<u8>) -> Result<(), String> {
        use lz4::liblz4::*;
        let prefs = Self::prefs();
        // SAFETY: LZ4F_compressBound only reads `prefs`.
        let bound = unsafe { LZ4F_compressBound(src.len(), &prefs) };
        let cap = check_error(bound).map_err(|e| e.to_string())? + 64;
        out.clear();
        out.reserve(cap);
        let opts = LZ4FCompressOptions { stable_src: 1, reserved: [0; 3] };
        let base = out.as_mut_ptr();
        let mut n = 0usize;
        // SAFETY: every call writes at most the capacity it is told is left in `out`
        // (reserved above: the frame header, LZ4F_compressBound for the data and the
        // end mark), reads `src` within its length, and reports how much it wrote; the
        // length is set to exactly what was written.
        unsafe {
            n += check_error(LZ4F_compressBegin(self.0, base, cap, &prefs)).map_err(|e| e.to_string())?;
            n += check_error(LZ4F_compressUpdate(self.0, base.add(n), cap - n, src.as_ptr(), src.len(), &opts))
                .map_err(|e| e.to_string())?;
            n += check_error(LZ4F_compressEnd(self.0, base.add(n), cap - n, &opts)).map_err(|e| e.to_string())?;
            out.set_len(n);
        }
        Ok(())
    }
}

impl Drop for Lz4Compressor {
    fn drop(&mut self) {
        // SAFETY: created by LZ4F_createCompressionContext, freed once here.
        unsafe { lz4::liblz4::LZ4F_freeCompressionContext(self.0) };
    }
}

enum Codec {
    Zstd(zstd::bulk::Compressor<'static>),
    Lz4(Lz4Compressor),
}

impl Codec {
    fn new(c: BagCompression) -> Result<Option<Self>, String> {
        Ok(match c {
            // Level 3 is zstd's default (what rosbag2 and the mcap writers use).
            BagCompression::Zstd => Some(Codec::Zstd(zstd::bulk::Compressor::new(3).map_err(|e| e.to_string())?)),
            BagCompression::Lz4 => Some(Codec::Lz4(Lz4Compressor::new()?)),
            BagCompression::None => None,
        })
    }

    fn compress(&mut self, src: &[u8], out: &mut Vec<u8>) -> Result<(), String> {
        match self {
            Codec::Zstd(z) => {
                out.clear();
                out.reserve(zstd::zstd_safe::compress_bound(src.len()));
                z.compress_to_buffer(src, out).map(|_| ()).map_err(|e| e.to_string())
            }
            Codec::Lz4(l) => l.compress(src, out),
        }
    }
}

/// A chunk handed to a compression worker.
struct Job {
    seq: u64,
    records: Vec<u8>,
    out: Vec<u8>,
}

/// A compressed chunk back from a worker (or its error).
struct Done {
    seq: u64,
    crc: u32,
    records: Vec<u8>,
    compressed: Result<Vec<u8>, String>,
}

/// Compression worker threads; chunks come back in any order and are written in order.
struct Workers {
    jobs: Option<mpsc::Sender<Job>>,
    done: mpsc::Receiver<Done>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Workers {
    fn start(compression: BagCompression, n: usize) -> Result<Self, String> {
        let (jtx, jrx) = mpsc::channel::<Job>();
        let (dtx, drx) = mpsc::channel::<Done>();
        let jrx = std::sync::Arc::new(std::sync::Mutex::new(jrx));
        let mut threads = Vec::new();
        for i in 0..n {
            let mut codec = Codec::new(compression)?.ok_or("no codec for uncompressed chunks")?;
            let (jrx, dtx) = (jrx.clone(), dtx.clone());
            let t = std::thread::Builder::new()
                .name(format!("bag chunk {i}"))
                .spawn(move || loop {
                    let job = match jrx.lock() {
                        Ok(rx) => rx.recv(),
                        Err(_) => return,
                    };
                    let Ok(mut job) = job else { return };
                    let crc = crc32fast::hash(&job.records);
                    let compressed = codec.compress(&job.records, &mut job.out).map(|()| job.out);
                    if dtx.send(Done { seq: job.seq, crc, records: job.records, compressed }).is_err() {
                        return;
                    }
                })
                .map_err(|e| e.to_string())?;
            threads.push(t);
        }
        Ok(Self { jobs: Some(jtx), done: drx, threads })
    }
}

impl Drop for Workers {
    fn drop(&mut self) {
        self.jobs = None;
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// What a chunk in flight needs once it is compressed.
struct PendingChunk {
    start_ns: u64,
    end_ns: u64,
    indexes: BTreeMap<u16, Vec<(u64, u64)>>,
}

struct ChunkIndex {
    start_ns: u64,
    end_ns: u64,
    offset: u64,
    length: u64,
    index_offsets: BTreeMap<u16, u64>,
    index_length: u64,
    compressed_size: u64,
    uncompressed_size: u64,
}

/// One `.mcap` file being written.
struct McapFile {
    out: super::direct::Sink,
    path: PathBuf,
    pos: u64,
    /// CRC of everything written so far (the data section, up to DataEnd).
    crc: crc32fast::Hasher,
    compression: BagCompression,
    chunk_bytes: u64,
    /// The open chunk's records (uncompressed).
    chunk: Vec<u8>,
    chunk_span: Option<(u64, u64)>,
    chunk_indexes_open: BTreeMap<u16, Vec<(u64, u64)>>,
    chunk_has_messages: bool,
    schemas: Vec<(u16, String, Vec<u8>)>,
    channels: Vec<(u16, u16, String)>,
    chunk_indexes: Vec<ChunkIndex>,
    counts: BTreeMap<u16, u64>,
    message_count: u64,
    span: Option<(u64, u64)>,
    workers: Option<Workers>,
    in_flight: BTreeMap<u64, PendingChunk>,
    finished: BTreeMap<u64, Done>,
    next_seq: u64,
    next_write: u64,
    spare: Vec<Vec<u8>>,
}

/// How many chunks may be compressing at once per worker (bounds memory).
const IN_FLIGHT_PER_WORKER: usize = 2;

impl McapFile {
    fn create(path: &Path, opts: &BagOptions) -> Result<Self, BagWriteError> {
        let io = |source| BagWriteError::Io { path: path.display().to_string(), source };
        let out = super::direct::Sink::create(path).map_err(io)?;
        let workers = match opts.compression {
            BagCompression::None => None,
            c => {
                let n = std::thread::available_parallelism().map_or(1, |n| n.get()).clamp(1, 4);
                Some(
                    Workers::start(c, n)
                        .map_err(|why| BagWriteError::Compress { path: path.display().to_string(), why })?,
                )
            }
        };
        let mut m = Self {
            out,
            path: path.to_path_buf(),
            pos: 0,
            crc: crc32fast::Hasher::new(),
            compression: opts.compression,
            chunk_bytes: opts.chunk_bytes.max(1),
            chunk: Vec::new(),
            chunk_span: None,
            chunk_indexes_open: BTreeMap::new(),
            chunk_has_messages: false,
            schemas: Vec::new(),
            channels: Vec::new(),
            chunk_indexes: Vec::new(),
            counts: BTreeMap::new(),
            message_count: 0,
            span: None,
            workers,
            in_flight: BTreeMap::new(),
            finished: BTreeMap::new(),
            next_seq: 0,
            next_write: 0,
            spare: Vec::new(),
        };
        let mut head = MAGIC.to_vec();
        record(&mut head, op::HEADER, |b| {
            put_str(b, "ros2");
            put_str(b, concat!("tjy ", env!("CARGO_PKG_VERSION")));
        });
        m.put(&head)?;
        Ok(m)
    }

    fn io(&self, source: std::io::Error) -> BagWriteError {
        BagWriteError::Io { path: self.path.display().to_string(), source }
    }

    /// Write bytes of the data section (hashed into its CRC).
    fn put(&mut self, b: &[u8]) -> Result<(), BagWriteError> {
        self.crc.update(b);
        self.put_unhashed(b)
    }

    fn put_unhashed(&mut self, b: &[u8]) -> Result<(), BagWriteError> {
        self.out.write_all(b).map_err(|e| self.io(e))?;
        self.pos += b.len() as u64;
        Ok(())
    }

    fn add_schema(&mut self, name: &str, data: &[u8]) -> Result<u16, BagWriteError> {
        let id = u16::try_from(self.schemas.len() + 1)
            .map_err(|_| BagWriteError::TooManyIds { path: self.path.display().to_string() })?;
        // Schemas and channels go into the chunk that holds their first messages (as
        // the mcap writers do), so every chunk a reader recovers is self-describing
        // up to its own records; the summary repeats them.
        schema_record(&mut self.chunk, id, name, "ros2msg", data);
        self.schemas.push((id, name.to_string(), data.to_vec()));
        Ok(id)
    }

    fn add_channel(&mut self, schema_id: u16, topic: &str) -> Result<u16, BagWriteError> {
        let id = u16::try_from(self.channels.len() + 1)
            .map_err(|_| BagWriteError::TooManyIds { path: self.path.display().to_string() })?;
        channel_record(&mut self.chunk, id, schema_id, topic, "cdr");
        self.channels.push((id, schema_id, topic.to_string()));
        Ok(id)
    }

    fn write_message(&mut self, channel: u16, sequence: u32, log_time: u64, data: &[u8]) -> Result<(), BagWriteError> {
        let prefix = message_prefix(channel, sequence, log_time, log_time, data.len());
        self.message_count += 1;
        *self.counts.entry(channel).or_default() += 1;
        self.span = Some(self.span.map_or((log_time, log_time), |(s, e)| (s.min(log_time), e.max(log_time))));
        self.chunk_span =
            Some(self.chunk_span.map_or((log_time, log_time), |(s, e)| (s.min(log_time), e.max(log_time))));
        self.chunk_indexes_open.entry(channel).or_default().push((log_time, self.chunk.len() as u64));
        self.chunk_has_messages = true;
        if self.compression == BagCompression::None && (prefix.len() + data.len()) as u64 >= self.chunk_bytes {
            // Larger than a chunk: written from the caller's buffer, never copied.
            return self.finish_chunk(Some((&prefix, data)));
        }
        self.chunk.extend_from_slice(&prefix);
        self.chunk.extend_from_slice(data);
        if self.chunk.len() as u64 >= self.chunk_bytes {
            self.finish_chunk(None)?;
        }
        Ok(())
    }

    /// Close the open chunk (with an uncompressed `tail` record written in place).
    fn finish_chunk(&mut self, tail: Option<(&[u8], &[u8])>) -> Result<(), BagWriteError> {
        if !self.chunk_has_messages && self.chunk.is_empty() {
            return Ok(());
        }
        let (start_ns, end_ns) = self.chunk_span.take().unwrap_or((0, 0));
        let indexes = std::mem::take(&mut self.chunk_indexes_open);
        self.chunk_has_messages = false;
        let pending = PendingChunk { start_ns, end_ns, indexes };
        if self.workers.is_none() {
            let records = std::mem::take(&mut self.chunk);
            let mut h = crc32fast::Hasher::new();
            h.update(&records);
            let mut size = records.len() as u64;
            if let Some((p, d)) = tail {
                h.update(p);
                h.update(d);
                size += (p.len() + d.len()) as u64;
            }
            let crc = h.clone().finalize();
            self.write_chunk(
                pending,
                crc,
                size,
                &[&records, tail.map_or(&[][..], |t| t.0), tail.map_or(&[][..], |t| t.1)],
                Some(h),
            )?;
            self.chunk = records;
            self.chunk.clear();
            return Ok(());
        }
        // Compressed: hand the records to a worker, keep filling a fresh buffer.
        let records = std::mem::replace(&mut self.chunk, self.spare.pop().unwrap_or_default());
        self.chunk.clear();
        let seq = self.next_seq;
        self.next_seq += 1;
        self.in_flight.insert(seq, pending);
        let out = self.spare.pop().unwrap_or_default();
        let sent = self.workers.as_ref().and_then(|w| w.jobs.as_ref()).map(|j| j.send(Job { seq, records, out }));
        if !matches!(sent, Some(Ok(()))) {
            return Err(BagWriteError::Compress {
                path: self.path.display().to_string(),
                why: "compression workers stopped".into(),
            });
        }
        let limit = self.workers.as_ref().map_or(1, |w| w.threads.len() * IN_FLIGHT_PER_WORKER);
        while self.in_flight.len() > limit {
            self.collect(true)?;
        }
        self.collect(false)
    }

    /// Write every compressed chunk that is next in order; `block`: wait for one.
    fn collect(&mut self, block: bool) -> Result<(), BagWriteError> {
        let mut wait = block;
        loop {
            while let Some(d) = self.finished.remove(&self.next_write) {
                self.write_done(d)?;
                wait = false;
            }
            if self.in_flight.is_empty() {
                return Ok(());
            }
            let Some(w) = self.workers.as_ref() else { return Ok(()) };
            let got = if wait {
                w.done.recv().map_err(|_| ())
            } else {
                match w.done.try_recv() {
                    Ok(d) => Ok(d),
                    Err(mpsc::TryRecvError::Empty) => return Ok(()),
                    Err(mpsc::TryRecvError::Disconnected) => Err(()),
                }
            };
            let d = got.map_err(|()| BagWriteError::Compress {
                path: self.path.display().to_string(),
                why: "compression workers stopped".into(),
            })?;
            self.finished.insert(d.seq, d);
        }
    }

    fn write_done(&mut self, d: Done) -> Result<(), BagWriteError> {
        self.next_write += 1;
        let pending =
            self.in_flight.remove(&d.seq).unwrap_or(PendingChunk { start_ns: 0, end_ns: 0, indexes: BTreeMap::new() });
        let compressed =
            d.compressed.map_err(|why| BagWriteError::Compress { path: self.path.display().to_string(), why })?;
        let size = d.records.len() as u64;
        self.write_chunk(pending, d.crc, size, &[&compressed], None)?;
        let (mut a, mut b) = (d.records, compressed);
        a.clear();
        b.clear();
        self.spare.push(a);
        self.spare.push(b);
        self.spare.truncate(4);
        Ok(())
    }

    /// Write one chunk record (its data given in `parts`) and its message indexes.
    /// `data_crc`: the CRC of `parts` when already computed (uncompressed chunks).
    fn write_chunk(
        &mut self,
        p: PendingChunk,
        crc: u32,
        uncompressed_size: u64,
        parts: &[&[u8]],
        data_crc: Option<crc32fast::Hasher>,
    ) -> Result<(), BagWriteError> {
        let data_len: u64 = parts.iter().map(|x| x.len() as u64).sum();
        let offset = self.pos;
        let mut head = Vec::with_capacity(64);
        let name = self.compression.mcap_name();
        head.push(op::CHUNK);
        put_u64(&mut head, 8 + 8 + 8 + 4 + 4 + name.len() as u64 + 8 + data_len);
        put_u64(&mut head, p.start_ns);
        put_u64(&mut head, p.end_ns);
        put_u64(&mut head, uncompressed_size);
        put_u32(&mut head, crc);
        put_str(&mut head, name);
        put_u64(&mut head, data_len);
        self.put(&head)?;
        match data_crc {
            // The data section's CRC over these bytes is combined, not recomputed.
            Some(h) => {
                self.crc.combine(&h);
                for part in parts {
                    self.put_unhashed(part)?;
                }
            }
            None => {
                for part in parts {
                    self.put(part)?;
                }
            }
        }
        let length = self.pos - offset;
        let mut index_offsets = BTreeMap::new();
        let mut idx = Vec::new();
        let index_start = self.pos;
        for (ch, entries) in &p.indexes {
            index_offsets.insert(*ch, index_start + idx.len() as u64);
            record(&mut idx, op::MESSAGE_INDEX, |b| {
                put_u16(b, *ch);
                put_u32(b, (entries.len() * 16) as u32);
                for (t, o) in entries {
                    put_u64(b, *t);
                    put_u64(b, *o);
                }
            });
        }
        self.put(&idx)?;
        self.chunk_indexes.push(ChunkIndex {
            start_ns: p.start_ns,
            end_ns: p.end_ns,
            offset,
            length,
            index_offsets,
            index_length: idx.len() as u64,
            compressed_size: data_len,
            uncompressed_size,
        });
        Ok(())
    }

    /// Close the open chunk and push everything written so far to the file.
    fn flush(&mut self) -> Result<(), BagWriteError> {
        self.finish_chunk(None)?;
        while !self.in_flight.is_empty() {
            self.collect(true)?;
        }
        self.out.flush().map_err(|e| self.io(e))
    }

    /// Data end, summary, summary offsets, footer, closing magic.
    fn finish(mut self) -> Result<(), BagWriteError> {
        self.flush()?;
        let mut end = Vec::new();
        let crc = self.crc.clone().finalize();
        record(&mut end, op::DATA_END, |b| put_u32(b, crc));
        self.put_unhashed(&end)?;
        let summary_start = self.pos;
        let mut s = Vec::new();
        let mut groups: Vec<(u8, u64, u64)> = Vec::new();
        let mut group = |s: &mut Vec<u8>, opcode: u8, f: &mut dyn FnMut(&mut Vec<u8>)| {
            let at = s.len();
            f(s);
            if s.len() > at {
                groups.push((opcode, summary_start + at as u64, (s.len() - at) as u64));
            }
        };
        group(&mut s, op::SCHEMA, &mut |s| {
            for (id, name, data) in &self.schemas {
                schema_record(s, *id, name, "ros2msg", data);
            }
        });
        group(&mut s, op::CHANNEL, &mut |s| {
            for (id, schema, topic) in &self.channels {
                channel_record(s, *id, *schema, topic, "cdr");
            }
        });
        let (start, stop) = self.span.unwrap_or((0, 0));
        group(&mut s, op::STATISTICS, &mut |s| {
            record(s, op::STATISTICS, |b| {
                put_u64(b, self.message_count);
                put_u16(b, self.schemas.len() as u16);
                put_u32(b, self.channels.len() as u32);
                put_u32(b, 0); // attachments
                put_u32(b, 0); // metadata
                put_u32(b, self.chunk_indexes.len() as u32);
                put_u64(b, start);
                put_u64(b, stop);
                put_u32(b, (self.counts.len() * 10) as u32);
                for (ch, n) in &self.counts {
                    put_u16(b, *ch);
                    put_u64(b, *n);
                }
            });
        });
        let name = self.compression.mcap_name();
        group(&mut s, op::CHUNK_INDEX, &mut |s| {
            for c in &self.chunk_indexes {
                record(s, op::CHUNK_INDEX, |b| {
                    put_u64(b, c.start_ns);
                    put_u64(b, c.end_ns);
                    put_u64(b, c.offset);
                    put_u64(b, c.length);
                    put_u32(b, (c.index_offsets.len() * 10) as u32);
                    for (ch, o) in &c.index_offsets {
                        put_u16(b, *ch);
                        put_u64(b, *o);
                    }
                    put_u64(b, c.index_length);
                    put_str(b, name);
                    put_u64(b, c.compressed_size);
                    put_u64(b, c.uncompressed_size);
                });
            }
        });
        let offsets_start = summary_start + s.len() as u64;
        for (opcode, at, len) in &groups {
            record(&mut s, op::SUMMARY_OFFSET, |b| {
                b.push(*opcode);
                put_u64(b, *at);
                put_u64(b, *len);
            });
        }
        // The footer; the summary CRC covers the summary up to and including the
        // footer's summary_offset_start field.
        s.push(op::FOOTER);
        put_u64(&mut s, 8 + 8 + 4);
        put_u64(&mut s, if groups.is_empty() { 0 } else { summary_start });
        put_u64(&mut s, if groups.is_empty() { 0 } else { offsets_start });
        let summary_crc = crc32fast::hash(&s);
        put_u32(&mut s, summary_crc);
        s.extend_from_slice(MAGIC);
        self.put_unhashed(&s)?;
        self.out.flush().map_err(|e| self.io(e))
    }
}

// ---- the bag ------------------------------------------------------------------------------

#[derive(Debug, Default, Clone)]
struct TopicStats {
    type_name: String,
    count: u64,
}

#[derive(Debug, Clone, Default)]
struct FileStats {
    name: String,
    start_ns: u64,
    end_ns: u64,
    count: u64,
}

struct Current {
    file: McapFile,
    /// topic -> channel id in this file
    channels: HashMap<String, u16>,
    /// type name -> schema id in this file
    schemas: HashMap<String, u16>,
    bytes: u64,
    chunk_opened_ns: Option<u64>,
}

/// Records messages into a rosbag2-style MCAP folder.
pub struct BagWriter {
    dir: PathBuf,
    name: String,
    opts: BagOptions,
    current: Option<Current>,
    /// topic -> (type, schema text)
    types: BTreeMap<String, (String, String)>,
    topics: BTreeMap<String, TopicStats>,
    files: Vec<FileStats>,
    sequence: u32,
}

impl std::fmt::Debug for BagWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "BagWriter({})", self.dir.display())
    }
}

impl BagWriter {
    /// Create the bag folder `dir` (which must not exist yet).
    pub fn create(dir: &Path, opts: BagOptions) -> Result<Self, BagWriteError> {
        let p = dir.display().to_string();
        if dir.exists() {
            return Err(BagWriteError::Exists { path: p });
        }
        std::fs::create_dir_all(dir).map_err(|source| BagWriteError::Io { path: p, source })?;
        let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "bag".into());
        Ok(Self {
            dir: dir.to_path_buf(),
            name,
            opts,
            current: None,
            types: BTreeMap::new(),
            topics: BTreeMap::new(),
            files: Vec::new(),
            sequence: 0,
        })
    }

    fn open_file(&mut self) -> Result<(), BagWriteError> {
        let fname = format!("{}_{}.mcap", self.name, self.files.len());
        let path = self.dir.join(&fname);
        let file = McapFile::create(&path, &self.opts)?;
        self.files.push(FileStats { name: fname, ..FileStats::default() });
        self.current =
            Some(Current { file, channels: HashMap::new(), schemas: HashMap::new(), bytes: 0, chunk_opened_ns: None });
        Ok(())
    }

    fn close_file(&mut self) -> Result<(), BagWriteError> {
        if let Some(c) = self.current.take() {
            c.file.finish()?;
        }
        Ok(())
    }

    /// Record a message of a known type (`cdr` is the CDR encoding with header).
    pub fn write(&mut self, topic: &str, d: &MsgDescriptor, log_time_ns: u64, cdr: &[u8]) -> Result<(), BagWriteError> {
        self.write_raw(topic, &d.ros_name(), &d.schema_text(), log_time_ns, cdr)
    }

    /// Record a message given its type name and `ros2msg` schema text.
    pub fn write_raw(
        &mut self,
        topic: &str,
        type_name: &str,
        schema: &str,
        log_time_ns: u64,
        cdr: &[u8],
    ) -> Result<(), BagWriteError> {
        if cdr.len() < 4 || cdr[0] != 0 {
            return Err(BagWriteError::NotCdr { topic: topic.into() });
        }
        if !self.types.contains_key(topic) {
            self.types.insert(topic.to_string(), (type_name.to_string(), schema.to_string()));
        }
        let split = match (&self.current, self.files.last()) {
            (Some(c), Some(f)) => {
                (self.opts.split_bytes > 0 && c.bytes >= self.opts.split_bytes)
                    || (self.opts.split_ns > 0
                        && f.count > 0
                        && log_time_ns.saturating_sub(f.start_ns) >= self.opts.split_ns)
            }
            _ => true,
        };
        if split {
            self.close_file()?;
            self.open_file()?;
        }
        let flush_every = self.opts.flush_every_ns;
        let Some((ty, sch)) = self.types.get(topic) else { return Ok(()) };
        let Some(cur) = self.current.as_mut() else { return Ok(()) };
        let channel = match cur.channels.get(topic) {
            Some(id) => *id,
            None => {
                let sid = match cur.schemas.get(ty) {
                    Some(s) => *s,
                    None => {
                        let s = cur.file.add_schema(ty, sch.as_bytes())?;
                        cur.schemas.insert(ty.clone(), s);
                        s
                    }
                };
                let id = cur.file.add_channel(sid, topic)?;
                cur.channels.insert(topic.to_string(), id);
                id
            }
        };
        self.sequence = self.sequence.wrapping_add(1);
        cur.file.write_message(channel, self.sequence, log_time_ns, cdr)?;
        cur.bytes += cdr.len() as u64 + 31;
        // Close the chunk regularly so a crash loses at most `flush_every_ns` of data.
        let opened = *cur.chunk_opened_ns.get_or_insert(log_time_ns);
        if log_time_ns.saturating_sub(opened) >= flush_every {
            cur.file.flush()?;
            cur.chunk_opened_ns = None;
        }
        let ty = ty.clone();
        let t = self.topics.entry(topic.to_string()).or_default();
        t.type_name = ty;
        t.count += 1;
        if let Some(f) = self.files.last_mut() {
            if f.count == 0 {
                f.start_ns = log_time_ns;
            }
            f.start_ns = f.start_ns.min(log_time_ns);
            f.end_ns = f.end_ns.max(log_time_ns);
            f.count += 1;
        }
        Ok(())
    }

    /// Close the open chunk and push it to disk (a recorder calls this when idle, so a
    /// crash cannot take more than the last moments with it).
    pub fn flush(&mut self) -> Result<(), BagWriteError> {
        if let Some(cur) = self.current.as_mut() {
            if cur.chunk_opened_ns.is_some() {
                cur.file.flush()?;
                cur.chunk_opened_ns = None;
            }
        }
        Ok(())
    }

    /// Close the last file and write `metadata.yaml`; returns the folder.
    pub fn finish(mut self) -> Result<PathBuf, BagWriteError> {
        self.close_file()?;
        let start = self.files.iter().filter(|f| f.count > 0).map(|f| f.start_ns).min().unwrap_or(0);
        let end = self.files.iter().map(|f| f.end_ns).max().unwrap_or(0);
        let count: u64 = self.files.iter().map(|f| f.count).sum();
        let mut y = String::from("rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: mcap\n");
        y += &format!("  duration:\n    nanoseconds: {}\n", end.saturating_sub(start));
        y += &format!("  starting_time:\n    nanoseconds_since_epoch: {start}\n");
        y += &format!("  message_count: {count}\n  topics_with_message_count:\n");
        for (name, t) in &self.topics {
            y += &format!(
                "    - topic_metadata:\n        name: {name}\n        type: {}\n        serialization_format: cdr\n        offered_qos_profiles: []\n        type_description_hash: \"\"\n      message_count: {}\n",
                t.type_name, t.count
            );
        }
        y += "  compression_format: \"\"\n  compression_mode: \"\"\n  relative_file_paths:\n";
        for f in &self.files {
            y += &format!("    - {}\n", f.name);
        }
        y += "  files:\n";
        for f in &self.files {
            y += &format!(
                "    - path: {}\n      starting_time:\n        nanoseconds_since_epoch: {}\n      duration:\n        nanoseconds: {}\n      message_count: {}\n",
                f.name,
                f.start_ns,
                f.end_ns.saturating_sub(f.start_ns),
                f.count
            );
        }
        y += "  custom_data: ~\n  ros_distro: jazzy\n";
        let mpath = self.dir.join("metadata.yaml");
        std::fs::write(&mpath, y).map_err(|source| BagWriteError::Io { path: mpath.display().to_string(), source })?;
        Ok(self.dir.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tjy_msgs::{Header, NavSatFix, PointCloud2, RosMessage};

    /// (topic, log time, cdr) of everything written.
    type Written = Vec<(String, u64, Vec<u8>)>;

    fn write_bag(dir: &Path, compression: BagCompression, big: bool) -> Written {
        std::fs::remove_dir_all(dir).ok();
        let mut w = BagWriter::create(dir, BagOptions { compression, chunk_bytes: 64 << 10, ..BagOptions::default() })
            .expect("create");
        let mut out = Vec::new();
        for i in 0..40u32 {
            let t = 1_700_000_000_000_000_000 + u64::from(i) * 50_000_000;
            let n = if big && i % 10 == 3 { 20_000 } else { 300 };
            let pts: Vec<[f32; 4]> = (0..n).map(|k| [k as f32, i as f32, 0.5, 1.0]).collect();
            let c = PointCloud2::from_xyzi(Header::new(t as i64, "map"), &pts).to_cdr();
            w.write("/cloud", PointCloud2::DESCRIPTOR, t, &c).expect("write");
            out.push(("/cloud".to_string(), t, c));
            let f = NavSatFix { header: Header::new(t as i64, "gnss"), latitude: f64::from(i), ..Default::default() }
                .to_cdr();
            w.write("/fix", NavSatFix::DESCRIPTOR, t + 7, &f).expect("write");
            out.push(("/fix".to_string(), t + 7, f));
        }
        w.finish().expect("finish");
        out
    }

    fn mcap_of(dir: &Path) -> PathBuf {
        crate::bag::read::bag_files(dir).expect("files").remove(0)
    }

    #[test]
    fn the_mcap_crate_reads_every_message_with_crcs_checked_and_a_consistent_index() {
        for (comp, big) in [
            (BagCompression::None, false),
            (BagCompression::None, true),
            (BagCompression::Lz4, true),
            (BagCompression::Zstd, true),
        ] {
            let dir = std::env::temp_dir().join(format!("tjy_mcapw_{}_{comp:?}_{big}", std::process::id()));
            let written = write_bag(&dir, comp, big);
            let buf = std::fs::read(mcap_of(&dir)).expect("read");
            let msgs: Written =
                mcap::MessageStream::new_with_options(&buf, mcap::read::Options::ValidateChunkCrcs.into())
                    .expect("stream")
                    .map(|m| {
                        let m = m.expect("message");
                        (m.channel.topic.clone(), m.log_time, m.data.into_owned())
                    })
                    .collect();
            assert!(msgs == written, "{comp:?} big={big}: messages differ");
            let summary = mcap::Summary::read(&buf).expect("summary").expect("a summary");
            let stats = summary.stats.as_ref().expect("stats");
            assert_eq!(stats.message_count, 80);
            assert_eq!(stats.message_start_time, written[0].1);
            assert_eq!(stats.chunk_count as usize, summary.chunk_indexes.len());
            assert_eq!(summary.channels.len(), 2);
            let mut seen = 0;
            for ci in &summary.chunk_indexes {
                assert_eq!(ci.compression, comp.mcap_name());
                for (_, entries) in summary.read_message_indexes(&buf, ci).expect("indexes") {
                    for e in entries {
                        let m = summary.seek_message(&buf, ci, &e).expect("seek");
                        assert_eq!(m.log_time, e.log_time);
                        seen += 1;
                    }
                }
                let n = summary.stream_chunk(&buf, ci).expect("chunk").count();
                assert!(n > 0);
            }
            assert_eq!(seen, 80, "{comp:?}: every message is in a message index");
            std::fs::remove_dir_all(&dir).ok();
        }
    }

    #[test]
    fn python_mcap_validates_every_crc_and_reads_in_log_time_order() {
        let script = r#"
import sys, json
from mcap.stream_reader import StreamReader
from mcap.reader import make_reader
out = {}
for path in sys.argv[1:]:
    with open(path, "rb") as f:
        n = sum(1 for _ in StreamReader(f, validate_crcs=True).records)
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        s = r.get_summary()
        times = [m.log_time for _s, _c, m in r.iter_messages(log_time_order=True)]
    out[path] = {"records": n, "messages": len(times), "sorted": times == sorted(times),
                 "stats": s.statistics.message_count, "chunks": len(s.chunk_indexes)}
print(json.dumps(out))
"#;
        let mut paths = Vec::new();
        let mut dirs = Vec::new();
        for comp in [BagCompression::None, BagCompression::Lz4, BagCompression::Zstd] {
            let dir = std::env::temp_dir().join(format!("tjy_mcapw_py_{}_{comp:?}", std::process::id()));
            write_bag(&dir, comp, true);
            paths.push(mcap_of(&dir));
            dirs.push(dir);
        }
        let out = std::process::Command::new(crate::testing::peer_python())
            .arg("-c")
            .arg(script)
            .args(&paths)
            .output()
            .expect("python mcap");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
        for p in &paths {
            let r = &v[p.display().to_string()];
            assert_eq!(r["messages"], 80, "{r}");
            assert_eq!(r["stats"], 80, "{r}");
            assert_eq!(r["sorted"], true, "{r}");
            assert!(r["chunks"].as_u64().is_some_and(|c| c > 1), "{r}");
        }
        for d in dirs {
            std::fs::remove_dir_all(d).ok();
        }
    }

    #[test]
    fn a_flush_leaves_only_complete_chunks_on_disk() {
        let dir = std::env::temp_dir().join(format!("tjy_mcapw_flush_{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        let mut w = BagWriter::create(&dir, BagOptions { compression: BagCompression::Lz4, ..BagOptions::default() })
            .expect("create");
        for i in 0..10u64 {
            let f = NavSatFix { latitude: i as f64, ..Default::default() };
            w.write("/fix", NavSatFix::DESCRIPTOR, i, &f.to_cdr()).expect("write");
        }
        w.flush().expect("flush");
        // Not finished (as after SIGKILL): a scan recovers all ten from the flushed chunk.
        let s = crate::bag::scan_file(&mcap_of(&dir)).expect("scan");
        assert_eq!(s.messages.len(), 10);
        assert_eq!(s.damage.skipped_chunks, 0);
        drop(w);
        std::fs::remove_dir_all(&dir).ok();
    }
}
