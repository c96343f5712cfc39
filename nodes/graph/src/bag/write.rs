//! Writing MCAP bags as rosbag2 does: profile `ros2`, `ros2msg` schemas (the message's
//! concatenated `.msg` text), `cdr` messages with their encapsulation header, chunked
//! (zstd, lz4 or none) with summary and message index, and a rosbag2 `metadata.yaml`
//! beside the `.mcap` files so `ros2 bag info/play` accept the folder.
//!
//! Crash safety: chunks are closed at `chunk_bytes` and at least every `flush_every_ns`
//! of log time, so a recorder killed with SIGKILL leaves a file whose complete chunks
//! [`super::read`] recovers. Splitting by size or duration starts `<name>_<n>.mcap`.

use mcap::records::MessageHeader;
use mcap::{Compression, WriteOptions, Writer};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use tjy_msgs::MsgDescriptor;

#[derive(Debug, thiserror::Error)]
pub enum BagWriteError {
    #[error("bag {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("bag {path}: {source}")]
    Mcap { path: String, source: mcap::McapError },
    #[error("bag {path} already exists (choose a new folder)")]
    Exists { path: String },
    #[error("message on {topic} is not CDR with an encapsulation header")]
    NotCdr { topic: String },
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
    writer: Writer<BufWriter<File>>,
    path: PathBuf,
    /// topic -> channel id in this file
    channels: HashMap<String, u16>,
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

    fn mcap_err(&self, source: mcap::McapError) -> BagWriteError {
        BagWriteError::Mcap { path: self.dir.display().to_string(), source }
    }

    fn open_file(&mut self) -> Result<(), BagWriteError> {
        let fname = format!("{}_{}.mcap", self.name, self.files.len());
        let path = self.dir.join(&fname);
        let f = File::create(&path).map_err(|source| BagWriteError::Io { path: path.display().to_string(), source })?;
        let compression = match self.opts.compression {
            BagCompression::Zstd => Some(Compression::Zstd),
            BagCompression::Lz4 => Some(Compression::Lz4),
            BagCompression::None => None,
        };
        let writer = WriteOptions::new()
            .profile("ros2")
            .compression(compression)
            .chunk_size(Some(self.opts.chunk_bytes))
            .create(BufWriter::new(f))
            .map_err(|e| self.mcap_err(e))?;
        self.files.push(FileStats { name: fname, ..FileStats::default() });
        self.current = Some(Current { writer, path, channels: HashMap::new(), bytes: 0, chunk_opened_ns: None });
        Ok(())
    }

    fn close_file(&mut self) -> Result<(), BagWriteError> {
        if let Some(mut c) = self.current.take() {
            c.writer.finish().map_err(|e| self.mcap_err(e))?;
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
        self.types.entry(topic.to_string()).or_insert_with(|| (type_name.to_string(), schema.to_string()));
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
        let (ty, sch) = self.types.get(topic).cloned().unwrap_or_default();
        let flush_every = self.opts.flush_every_ns;
        let Some(cur) = self.current.as_mut() else { return Ok(()) };
        let channel = match cur.channels.get(topic) {
            Some(id) => *id,
            None => {
                let sid = cur
                    .writer
                    .add_schema(&ty, "ros2msg", sch.as_bytes())
                    .map_err(|source| BagWriteError::Mcap { path: cur.path.display().to_string(), source })?;
                let id = cur
                    .writer
                    .add_channel(sid, topic, "cdr", &BTreeMap::new())
                    .map_err(|source| BagWriteError::Mcap { path: cur.path.display().to_string(), source })?;
                cur.channels.insert(topic.to_string(), id);
                id
            }
        };
        self.sequence = self.sequence.wrapping_add(1);
        let header = MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        cur.writer
            .write_to_known_channel(&header, cdr)
            .map_err(|source| BagWriteError::Mcap { path: cur.path.display().to_string(), source })?;
        cur.bytes += cdr.len() as u64 + 31;
        // Close the chunk regularly so a crash loses at most `flush_every_ns` of data.
        let opened = *cur.chunk_opened_ns.get_or_insert(log_time_ns);
        if log_time_ns.saturating_sub(opened) >= flush_every {
            cur.writer
                .flush()
                .map_err(|source| BagWriteError::Mcap { path: cur.path.display().to_string(), source })?;
            cur.chunk_opened_ns = None;
        }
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
                cur.writer
                    .flush()
                    .map_err(|source| BagWriteError::Mcap { path: cur.path.display().to_string(), source })?;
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
