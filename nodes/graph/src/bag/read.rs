//! Reading MCAP bags, intact or damaged.
//!
//! `info` reads the summary section when there is one (instant on large bags) and falls
//! back to a scan otherwise. The scan walks records itself (opcode, length, body), so a
//! damaged region costs only what is in it: a chunk whose CRC or decompression fails is
//! skipped and counted, a corrupt record length makes the scan search forward for the
//! next intact chunk, and a file cut short (a recorder killed with SIGKILL) is read up
//! to its last complete chunk. Nothing here panics on bad input.

use mcap::records::{op, Record};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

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
}

/// One message as read from a bag.
#[derive(Debug, Clone)]
pub struct BagMessage {
    pub topic: String,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub data: Vec<u8>,
}

#[derive(Debug, Clone)]
struct ChannelInfo {
    topic: String,
    encoding: String,
    schema_id: u16,
}

#[derive(Debug, Clone)]
pub struct SchemaInfo {
    pub name: String,
    pub encoding: String,
    pub text: String,
}

/// Everything a scan of one file found.
#[derive(Debug, Default)]
pub struct Scan {
    channels: BTreeMap<u16, ChannelInfo>,
    pub schemas: BTreeMap<u16, SchemaInfo>,
    pub messages: Vec<(u16, BagMessage)>,
    pub damage: Damage,
    pub compression: Vec<String>,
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
    b.get(at..at + 8).map(|s| u64::from_le_bytes([s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7]]))
}

fn decompress(compression: &str, data: &[u8], size: usize) -> Result<Vec<u8>, String> {
    match compression {
        "" => Ok(data.to_vec()),
        "zstd" => zstd::bulk::decompress(data, size).map_err(|e| format!("zstd: {e}")),
        "lz4" => {
            let mut out = Vec::with_capacity(size);
            let mut dec = lz4::Decoder::new(data).map_err(|e| format!("lz4: {e}"))?;
            std::io::copy(&mut dec, &mut out).map_err(|e| format!("lz4: {e}"))?;
            Ok(out)
        }
        other => Err(format!("unknown chunk compression '{other}'")),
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

impl Scan {
    fn on_record(&mut self, file: &str, opcode: u8, body: &[u8], at: usize) -> Result<(), String> {
        match mcap::parse_record(opcode, body).map_err(|e| e.to_string())? {
            Record::Schema { header, data } => {
                self.schemas.insert(
                    header.id,
                    SchemaInfo {
                        name: header.name,
                        encoding: header.encoding,
                        text: String::from_utf8_lossy(&data).into_owned(),
                    },
                );
            }
            Record::Channel(c) => {
                self.channels
                    .insert(c.id, ChannelInfo { topic: c.topic, encoding: c.message_encoding, schema_id: c.schema_id });
            }
            Record::Message { header, data } => {
                // A channel may be defined after its first messages (some writers emit
                // records out of order); topics are resolved when the file is done.
                let topic = self.channels.get(&header.channel_id).map(|c| c.topic.clone()).unwrap_or_default();
                self.messages.push((
                    header.channel_id,
                    BagMessage {
                        topic,
                        log_time_ns: header.log_time,
                        publish_time_ns: header.publish_time,
                        data: data.into_owned(),
                    },
                ));
            }
            Record::Chunk { header, data } => {
                if !self.compression.contains(&header.compression) {
                    self.compression.push(header.compression.clone());
                }
                let raw = decompress(&header.compression, &data, header.uncompressed_size as usize)?;
                if header.uncompressed_crc != 0 && crc32fast::hash(&raw) != header.uncompressed_crc {
                    return Err("chunk CRC mismatch".into());
                }
                // Records of a chunk are applied only once the whole chunk parses, so a
                // damaged chunk is skipped as a unit.
                let mut inner = Vec::new();
                for r in records(&raw) {
                    match r {
                        Ok(x) => inner.push(x),
                        Err(off) => return Err(format!("record at chunk offset {off} runs past the chunk")),
                    }
                }
                for (o, b, a) in inner {
                    self.on_record(file, o, b, at + a)?;
                }
            }
            _ => {}
        }
        Ok(())
    }

    /// Scan a whole MCAP file.
    pub fn file(name: &str, buf: &[u8]) -> Self {
        let mut s = Scan::default();
        let mut pos = if buf.starts_with(MAGIC) {
            MAGIC.len()
        } else {
            s.damage.note(name, 0, "no MCAP magic at the start");
            0
        };
        while pos < buf.len() {
            let opcode = buf[pos];
            let len = read_u64(buf, pos + 1);
            let fits = len.is_some_and(|l| l <= (buf.len().saturating_sub(pos + 9)) as u64);
            if opcode == MAGIC[0] && buf[pos..].starts_with(MAGIC) {
                break; // the closing magic
            }
            if !fits || opcode == 0 || opcode > 0x0f {
                // Corrupt header (a flipped byte) or the end of a cut file: look for the
                // next intact chunk; if there is none, a known opcode whose length runs
                // past the end is a truncation.
                match resync(buf, pos + 1) {
                    Some(next) => {
                        s.damage.note(name, pos, format!("corrupt record header; resumed at {next}"));
                        s.damage.unreadable_bytes += (next - pos) as u64;
                        pos = next;
                        continue;
                    }
                    None => {
                        if fits_prefix(buf, pos) && !fits {
                            s.damage.truncated = true;
                            s.damage.note(name, pos, "file ends inside a record (truncated)");
                        } else {
                            s.damage.note(name, pos, "corrupt record header; no intact chunk after it");
                        }
                        s.damage.unreadable_bytes += (buf.len() - pos) as u64;
                        break;
                    }
                }
            }
            let len = len.unwrap_or(0) as usize;
            let body = &buf[pos + 9..pos + 9 + len];
            if opcode == op::DATA_END || opcode == op::FOOTER {
                // The summary and footer follow; the messages are all read. A cut there
                // only costs the index, but it is damage all the same.
                if !buf.ends_with(MAGIC) {
                    s.damage.truncated = true;
                    s.damage.note(name, pos, "summary/footer cut short (no closing magic); all messages read");
                }
                break;
            }
            if let Err(why) = s.on_record(name, opcode, body, pos) {
                if opcode == op::CHUNK {
                    s.damage.skipped_chunks += 1;
                }
                s.damage.unreadable_bytes += (9 + len) as u64;
                s.damage.note(name, pos, why);
            }
            pos += 9 + len;
        }
        s.resolve_topics(name);
        s
    }

    fn resolve_topics(&mut self, file: &str) {
        let mut unknown: BTreeMap<u16, usize> = BTreeMap::new();
        for (ch, m) in &mut self.messages {
            if m.topic.is_empty() {
                match self.channels.get(ch) {
                    Some(c) => m.topic = c.topic.clone(),
                    None => *unknown.entry(*ch).or_default() += 1,
                }
            }
        }
        // Intact messages whose channel record is missing are kept, under a placeholder
        // channel, so that nothing readable is lost.
        for (ch, n) in unknown {
            self.damage.note(file, 0, format!("{n} messages on channel {ch}, which the file never defines"));
            let topic = format!("<undefined channel {ch}>");
            self.channels
                .insert(ch, ChannelInfo { topic: topic.clone(), encoding: String::new(), schema_id: u16::MAX });
            for (c, m) in &mut self.messages {
                if *c == ch {
                    m.topic = topic.clone();
                }
            }
        }
    }
}

/// A record header whose opcode is known (the length is what is wrong).
fn fits_prefix(buf: &[u8], pos: usize) -> bool {
    matches!(buf.get(pos), Some(1..=0x0f))
}

/// The next offset after `from` where an intact chunk starts (opcode, sane length, a
/// header that parses and data that decompresses to its CRC).
fn resync(buf: &[u8], from: usize) -> Option<usize> {
    let mut i = from;
    while i + 9 < buf.len() {
        if buf[i] == op::CHUNK {
            if let Some(len) = read_u64(buf, i + 1) {
                if len <= (buf.len() - i - 9) as u64 {
                    let body = &buf[i + 9..i + 9 + len as usize];
                    if let Ok(Record::Chunk { header, data }) = mcap::parse_record(op::CHUNK, body) {
                        if let Ok(raw) = decompress(&header.compression, &data, header.uncompressed_size as usize) {
                            if header.uncompressed_crc == 0 || crc32fast::hash(&raw) == header.uncompressed_crc {
                                return Some(i);
                            }
                        }
                    }
                }
            }
        }
        i += 1;
    }
    None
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
    files.sort();
    if files.is_empty() {
        return Err(BagError::NoMcap { path: path.display().to_string() });
    }
    Ok(files)
}

fn info_from_summary(buf: &[u8]) -> Option<(Vec<TopicInfo>, u64, u64, u64, String)> {
    let summary = mcap::Summary::read(buf).ok()??;
    let stats = summary.stats.as_ref()?;
    let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
    for (id, ch) in &summary.channels {
        let count = stats.channel_message_counts.get(id).copied().unwrap_or(0);
        let t = topics.entry(ch.topic.clone()).or_insert_with(|| TopicInfo {
            name: ch.topic.clone(),
            type_name: ch.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default(),
            message_count: 0,
            encoding: ch.message_encoding.clone(),
        });
        t.message_count += count;
    }
    let mut comp: Vec<String> = summary.chunk_indexes.iter().map(|c| c.compression.clone()).collect();
    comp.sort();
    comp.dedup();
    Some((
        topics.into_values().collect(),
        stats.message_count,
        stats.message_start_time,
        stats.message_end_time,
        comp.join(","),
    ))
}

fn map_file(path: &Path) -> Result<memmap2::Mmap, BagError> {
    let io = |source| BagError::Io { path: path.display().to_string(), source };
    let f = std::fs::File::open(path).map_err(io)?;
    // SAFETY: the map is read-only and lives only for this call's reads; a bag being
    // truncated by another process meanwhile is the one hazard, as with any mmap reader
    // (the mcap crate documents the same use).
    unsafe { memmap2::Mmap::map(&f) }.map_err(io)
}

/// Scan one file into messages (used by `info` without summary, and by `play`).
pub fn scan_file(path: &Path) -> Result<Scan, BagError> {
    let buf = map_file(path)?;
    Ok(Scan::file(&path.display().to_string(), &buf))
}

impl Scan {
    pub fn topic_type(&self, channel: u16) -> Option<(&str, &SchemaInfo)> {
        let c = self.channels.get(&channel)?;
        let s = self.schemas.get(&c.schema_id)?;
        Some((c.encoding.as_str(), s))
    }
}

/// `verify`: read every record even when a summary exists (finds damage the summary
/// cannot know about; no longer instant).
pub fn info(path: &Path, verify: bool) -> Result<BagInfo, BagError> {
    let files = bag_files(path)?;
    let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
    let (mut count, mut start, mut end, mut bytes) = (0u64, u64::MAX, 0u64, 0u64);
    let mut compression = Vec::new();
    let mut damage = Damage::default();
    let mut sources = Vec::new();
    let mut readable = false;
    for f in &files {
        // Mapped, not read: with a summary only the footer and summary pages are touched,
        // so `info` stays instant on large bags.
        let buf = map_file(f)?;
        bytes += buf.len() as u64;
        if let Some((ts, n, s, e, comp)) = if verify { None } else { info_from_summary(&buf) } {
            readable = true;
            sources.push("summary");
            for t in ts {
                topics.entry(t.name.clone()).or_insert(TopicInfo { message_count: 0, ..t.clone() }).message_count +=
                    t.message_count;
            }
            count += n;
            if n > 0 {
                start = start.min(s);
                end = end.max(e);
            }
            if !comp.is_empty() {
                compression.push(comp);
            }
            continue;
        }
        sources.push("scan");
        let scan = Scan::file(&f.display().to_string(), &buf);
        readable |= !scan.messages.is_empty() || !scan.channels.is_empty();
        for (_, m) in &scan.messages {
            start = start.min(m.log_time_ns);
            end = end.max(m.log_time_ns);
        }
        count += scan.messages.len() as u64;
        for (ch, c) in &scan.channels {
            let n = scan.messages.iter().filter(|(id, _)| id == ch).count() as u64;
            let ty = scan.schemas.get(&c.schema_id).map(|s| s.name.clone()).unwrap_or_default();
            topics
                .entry(c.topic.clone())
                .or_insert(TopicInfo {
                    name: c.topic.clone(),
                    type_name: ty,
                    message_count: 0,
                    encoding: c.encoding.clone(),
                })
                .message_count += n;
        }
        compression.extend(scan.compression.iter().filter(|c| !c.is_empty()).cloned());
        damage.regions.extend(scan.damage.regions);
        damage.skipped_chunks += scan.damage.skipped_chunks;
        damage.unreadable_bytes += scan.damage.unreadable_bytes;
        damage.truncated |= scan.damage.truncated;
    }
    if !readable && !damage.is_empty() {
        return Err(BagError::Unreadable { path: path.display().to_string(), why: damage.regions.join("; ") });
    }
    compression.sort();
    compression.dedup();
    sources.dedup();
    if start == u64::MAX {
        start = 0;
    }
    Ok(BagInfo {
        path: path.display().to_string(),
        files: files.iter().map(|f| f.display().to_string()).collect(),
        duration_ns: end.saturating_sub(start),
        start_ns: start,
        end_ns: end,
        message_count: count,
        topics: topics.into_values().collect(),
        compression: if compression.is_empty() { "none".into() } else { compression.join(",") },
        bytes,
        source: sources.join(","),
        damaged: damage,
    })
}
