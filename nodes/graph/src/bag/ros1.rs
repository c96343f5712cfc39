//! ROS 1 bags (format 2.0, `#ROSBAG V2.0`), read for the recordings robotics teams bring
//! from ROS 1 (`tjy ingest` takes Ouster packet bags of ouster-ros). Read only; messages
//! stay in ROS 1 serialisation, which the caller decodes.
//!
//! The file is a sequence of records, each a header of `name=value` fields (the `op`
//! field gives its kind) and a data block: the bag header, chunks holding connection and
//! message records, then the index (connections again, chunk infos, index data, which
//! this reader does not need: it walks the chunks in file order). Chunks stored `none`,
//! `bz2` (rosbag's `--bz2`, one bzip2 stream per chunk) or `lz4` (an LZ4 frame, as roslz4
//! writes) are read; any other compression is refused by name.
//! [`Ros1Bag::stream`] reads a record at a time (one chunk in memory), [`Ros1Bag::read`]
//! the whole file; both accept the same files and give the same messages or the same
//! error. Every
//! length is checked against the bytes that remain, so a truncated or corrupt file is an
//! error naming its byte offset, never a panic or a huge allocation.

use std::collections::BTreeMap;
use std::io::Read;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

/// A topic of the bag (a ROS 1 connection).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ros1Connection {
    pub id: u32,
    pub topic: String,
    /// The message type, `package/Name` (ROS 1 spelling: no `msg/`).
    pub msgtype: String,
    pub md5sum: String,
    /// The full message definition (the `.msg` text, then each type it uses after a
    /// separator and `MSG: pkg/Name`).
    pub definition: String,
    /// The recording node (`callerid`), when the bag says.
    pub callerid: String,
    /// A latched topic (`latching=1`): ROS 2 offers such topics transient local.
    pub latching: bool,
}

/// One message: its connection, its record time (ns since the epoch) and its ROS 1
/// serialised bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ros1Message {
    pub conn: u32,
    pub time_ns: u64,
    pub data: Vec<u8>,
}

/// Why a ROS 1 bag could not be read.
#[derive(Debug, thiserror::Error)]
pub enum Ros1Error {
    #[error("{path}: {error}")]
    Io { path: PathBuf, error: std::io::Error },
    #[error("{path}: not a ROS 1 bag (no '#ROSBAG V2.0' line at the start)")]
    NotABag { path: PathBuf },
    #[error("{path}: byte {at}: {what}")]
    Corrupt { path: PathBuf, at: u64, what: String },
    #[error("{path}: byte {at}: chunk compression '{compression}' is not read (none, bz2 and lz4 are)")]
    Compression { path: PathBuf, at: u64, compression: String },
}

const MAGIC: &[u8] = b"#ROSBAG V2.0\n";

/// The largest chunk read (rosbag closes a chunk past 768 KiB, so only a single message
/// larger than this would need more): a corrupt size cannot make the reader allocate more.
pub const MAX_CHUNK: usize = 1 << 30;

/// Whether `head` starts a ROS 1 bag.
pub fn is_ros1_bag(head: &[u8]) -> bool {
    head.starts_with(MAGIC)
}

/// A ROS 1 bag read whole: its connections and its messages in file order.
#[derive(Debug, Clone, Default)]
pub struct Ros1Bag {
    pub connections: BTreeMap<u32, Ros1Connection>,
    pub messages: Vec<Ros1Message>,
}

impl Ros1Bag {
    /// Reads a bag file.
    ///
    /// # Errors
    /// [`Ros1Error`] naming the file and the byte where it goes wrong.
    pub fn read(path: &Path) -> Result<Self, Ros1Error> {
        let bytes = std::fs::read(path).map_err(|error| Ros1Error::Io { path: path.to_path_buf(), error })?;
        Self::parse(path, &bytes)
    }

    /// Parses a bag's bytes (`path` names it in errors).
    ///
    /// # Errors
    /// As [`Ros1Bag::read`].
    pub fn parse(path: &Path, bytes: &[u8]) -> Result<Self, Ros1Error> {
        if !is_ros1_bag(bytes) {
            return Err(Ros1Error::NotABag { path: path.to_path_buf() });
        }
        let mut bag = Ros1Bag::default();
        let mut messages = Vec::new();
        let p = Parser { path, stopped: std::cell::Cell::new(false) };
        p.records(
            bytes,
            MAGIC.len(),
            0,
            &mut bag.connections,
            &mut |_, conn, time_ns, data| {
                messages.push(Ros1Message { conn, time_ns, data: data.to_vec() });
                ControlFlow::Continue(())
            },
            true,
        )?;
        bag.messages = messages;
        Ok(bag)
    }

    /// Reads a bag file a record at a time (a chunk held at once, whatever the file's
    /// size), handing each message to `on_msg` with the connections seen so far (a
    /// message's connection always comes before it); returns every connection. `on_msg`
    /// returning `Break` stops the reading there (the connections so far are returned).
    ///
    /// # Errors
    /// As [`Ros1Bag::read`].
    pub fn stream(path: &Path, on_msg: &mut OnMessage<'_>) -> Result<BTreeMap<u32, Ros1Connection>, Ros1Error> {
        let io = |error| Ros1Error::Io { path: path.to_path_buf(), error };
        let file = std::fs::File::open(path).map_err(io)?;
        let total = file.metadata().map_err(io)?.len();
        Self::stream_from(path, std::io::BufReader::with_capacity(1 << 20, file), total, on_msg)
    }

    /// As [`Ros1Bag::stream`], from any reader of the bag's `total` bytes (`path` names it
    /// in errors).
    ///
    /// # Errors
    /// As [`Ros1Bag::read`].
    pub fn stream_from<R: Read + std::io::Seek>(
        path: &Path,
        mut f: R,
        total: u64,
        on_msg: &mut OnMessage<'_>,
    ) -> Result<BTreeMap<u32, Ros1Connection>, Ros1Error> {
        use std::io::SeekFrom;
        let io = |error| Ros1Error::Io { path: path.to_path_buf(), error };
        let mut magic = [0u8; 13];
        if f.read_exact(&mut magic).is_err() || !is_ros1_bag(&magic) {
            return Err(Ros1Error::NotABag { path: path.to_path_buf() });
        }
        let p = Parser { path, stopped: std::cell::Cell::new(false) };
        let mut conns = BTreeMap::new();
        let mut at = MAGIC.len() as u64;
        while at < total && !p.stopped.get() {
            let left = total - at;
            let mut len = [0u8; 4];
            if left < 4 {
                return Err(p.corrupt(at, "truncated: no record header length"));
            }
            f.read_exact(&mut len).map_err(io)?;
            let hlen = u64::from(le32(&len));
            if 4 + hlen + 4 > left {
                return Err(p.corrupt(at, format!("truncated: record header of {hlen} bytes, {} left", left - 4)));
            }
            let mut header = vec![0u8; hlen as usize];
            f.read_exact(&mut header).map_err(io)?;
            f.read_exact(&mut len).map_err(io)?;
            let dlen = u64::from(le32(&len));
            if 8 + hlen + dlen > left {
                return Err(p.corrupt(at, format!("truncated: record data of {dlen} bytes, {} left", left - 8 - hlen)));
            }
            let fields = p.fields(&header, at)?;
            let op = fields
                .get("op")
                .and_then(|v| v.first().copied())
                .ok_or_else(|| p.corrupt(at, "record without an op field"))?;
            if !matches!(op, 0x02..=0x07) {
                return Err(p.corrupt(at, format!("unknown record op 0x{op:02x}")));
            }
            if matches!(op, 0x02 | 0x05 | 0x07) {
                let mut data = vec![0u8; dlen as usize];
                f.read_exact(&mut data).map_err(io)?;
                let data_at = at + 8 + hlen;
                match op {
                    0x05 => {
                        let body = p.chunk(&fields, &data, at)?;
                        p.records(&body, 0, data_at, &mut conns, on_msg, false)?;
                    }
                    0x07 => p.connection(&fields, &data, at, &mut conns)?,
                    _ => p.message(&fields, &data, at, &conns, on_msg)?,
                }
            } else {
                f.seek(SeekFrom::Current(dlen as i64)).map_err(io)?;
            }
            at += 8 + hlen + dlen;
        }
        Ok(conns)
    }

    /// The messages of one connection, in file order.
    pub fn messages_of(&self, conn: u32) -> impl Iterator<Item = &Ros1Message> {
        self.messages.iter().filter(move |m| m.conn == conn)
    }
}

/// What [`Ros1Bag::stream`] calls per message: the connections so far, the message's
/// connection id, its record time (ns since the epoch) and its ROS 1 serialised bytes.
pub type OnMessage<'a> = dyn FnMut(&BTreeMap<u32, Ros1Connection>, u32, u64, &[u8]) -> ControlFlow<()> + 'a;

struct Parser<'a> {
    path: &'a Path,
    /// The caller's `on_msg` asked to stop.
    stopped: std::cell::Cell<bool>,
}

impl Parser<'_> {
    fn corrupt(&self, at: u64, what: impl Into<String>) -> Ros1Error {
        Ros1Error::Corrupt { path: self.path.to_path_buf(), at, what: what.into() }
    }

    /// The records of `b` from `start`; `base` is `b`'s offset in the file (for errors).
    fn records(
        &self,
        b: &[u8],
        start: usize,
        base: u64,
        conns: &mut BTreeMap<u32, Ros1Connection>,
        on_msg: &mut OnMessage<'_>,
        top: bool,
    ) -> Result<(), Ros1Error> {
        let mut at = start;
        while at < b.len() && !self.stopped.get() {
            let here = base + at as u64;
            let (header, data, next) = self.record(b, at, here)?;
            let fields = self.fields(header, here)?;
            let op = fields
                .get("op")
                .and_then(|v| v.first().copied())
                .ok_or_else(|| self.corrupt(here, "record without an op field"))?;
            match op {
                // Chunk: its records, after decompression.
                0x05 if top => {
                    let body = self.chunk(&fields, data, here)?;
                    let data_at = here + (data.as_ptr() as usize - b[at..].as_ptr() as usize) as u64;
                    self.records(&body, 0, data_at, conns, on_msg, false)?;
                }
                0x07 => self.connection(&fields, data, here, conns)?,
                0x02 => self.message(&fields, data, here, conns, on_msg)?,
                // Bag header, index data, chunk info: nothing needed from them.
                0x03 | 0x04 | 0x06 => {}
                other => return Err(self.corrupt(here, format!("unknown record op 0x{other:02x}"))),
            }
            at = next;
        }
        Ok(())
    }

    /// A chunk's records, decompressed.
    fn chunk(&self, fields: &BTreeMap<&str, &[u8]>, data: &[u8], here: u64) -> Result<Vec<u8>, Ros1Error> {
        let compression = text(fields.get("compression").copied().unwrap_or(&b"none"[..]));
        let size = u32_field(fields, "size").ok_or_else(|| self.corrupt(here, "chunk without a size"))? as usize;
        if size > MAX_CHUNK {
            return Err(self.corrupt(here, format!("chunk of {size} bytes (at most {MAX_CHUNK} are read)")));
        }
        let body = match compression.as_str() {
            "none" => data.to_vec(),
            // The stated size bounds the output: no more than one byte past it is ever
            // decoded, whatever the stream claims.
            "lz4" => {
                let dec = lz4::Decoder::new(data).map_err(|e| self.corrupt(here, format!("lz4 chunk: {e}")))?;
                self.inflate(dec, size, data.len().saturating_mul(255), here, "lz4")?
            }
            "bz2" => {
                self.inflate(bzip2::read::BzDecoder::new(data), size, data.len().saturating_mul(64), here, "bz2")?
            }
            other => {
                return Err(Ros1Error::Compression {
                    path: self.path.to_path_buf(),
                    at: here,
                    compression: other.into(),
                })
            }
        };
        if body.len() != size {
            return Err(self.corrupt(here, format!("chunk holds {} bytes, its header says {size}", body.len())));
        }
        Ok(body)
    }

    /// Up to `size + 1` bytes of a decompressing reader (`most`: what `size` can
    /// plausibly be, to bound the first allocation).
    fn inflate(&self, dec: impl Read, size: usize, most: usize, here: u64, what: &str) -> Result<Vec<u8>, Ros1Error> {
        let mut out = Vec::with_capacity(size.min(most));
        dec.take(size as u64 + 1)
            .read_to_end(&mut out)
            .map_err(|e| self.corrupt(here, format!("{what} chunk: {e}")))?;
        Ok(out)
    }

    fn connection(
        &self,
        fields: &BTreeMap<&str, &[u8]>,
        data: &[u8],
        here: u64,
        conns: &mut BTreeMap<u32, Ros1Connection>,
    ) -> Result<(), Ros1Error> {
        let id = u32_field(fields, "conn").ok_or_else(|| self.corrupt(here, "connection without a conn id"))?;
        let topic = fields.get("topic").map(|t| text(t)).unwrap_or_default();
        let info = self.fields(data, here)?;
        let msgtype = info
            .get("type")
            .map(|t| text(t))
            .ok_or_else(|| self.corrupt(here, format!("connection {id} ({topic}) without a type")))?;
        let md5sum = info.get("md5sum").map(|t| text(t)).unwrap_or_default();
        let definition = info.get("message_definition").map(|t| text(t)).unwrap_or_default();
        let callerid = info.get("callerid").map(|t| text(t)).unwrap_or_default();
        let latching = info.get("latching").is_some_and(|t| t.first() == Some(&b'1'));
        conns.entry(id).or_insert(Ros1Connection { id, topic, msgtype, md5sum, definition, callerid, latching });
        Ok(())
    }

    fn message(
        &self,
        fields: &BTreeMap<&str, &[u8]>,
        data: &[u8],
        here: u64,
        conns: &BTreeMap<u32, Ros1Connection>,
        on_msg: &mut OnMessage<'_>,
    ) -> Result<(), Ros1Error> {
        let conn = u32_field(fields, "conn").ok_or_else(|| self.corrupt(here, "message without a conn id"))?;
        let time = fields
            .get("time")
            .filter(|t| t.len() == 8)
            .map(|t| u64::from(le32(&t[..4])) * 1_000_000_000 + u64::from(le32(&t[4..])))
            .ok_or_else(|| self.corrupt(here, "message without an 8-byte time"))?;
        if on_msg(conns, conn, time, data).is_break() {
            self.stopped.set(true);
        }
        Ok(())
    }

    /// The record at `at`: its header, its data and where the next one starts.
    fn record<'b>(&self, b: &'b [u8], at: usize, here: u64) -> Result<(&'b [u8], &'b [u8], usize), Ros1Error> {
        let take = |from: usize, what: &str| -> Result<(&'b [u8], usize), Ros1Error> {
            let len = b
                .get(from..from + 4)
                .map(le32)
                .ok_or_else(|| self.corrupt(here, format!("truncated: no {what} length")))?
                as usize;
            let end = (from + 4).checked_add(len).filter(|&e| e <= b.len()).ok_or_else(|| {
                self.corrupt(here, format!("truncated: {what} of {len} bytes, {} left", b.len() - from - 4))
            })?;
            Ok((&b[from + 4..end], end))
        };
        let (header, after) = take(at, "record header")?;
        let (data, next) = take(after, "record data")?;
        Ok((header, data, next))
    }

    /// `name=value` fields, each prefixed by its length.
    fn fields<'b>(&self, mut h: &'b [u8], here: u64) -> Result<BTreeMap<&'b str, &'b [u8]>, Ros1Error> {
        let mut out = BTreeMap::new();
        while !h.is_empty() {
            let len = h.get(..4).map(le32).ok_or_else(|| self.corrupt(here, "truncated header field"))? as usize;
            let f = h
                .get(4..4 + len)
                .ok_or_else(|| self.corrupt(here, format!("header field of {len} bytes, {} left", h.len() - 4)))?;
            let eq = f.iter().position(|&c| c == b'=').ok_or_else(|| self.corrupt(here, "header field without '='"))?;
            let name =
                std::str::from_utf8(&f[..eq]).map_err(|_| self.corrupt(here, "header field name is not UTF-8"))?;
            out.insert(name, &f[eq + 1..]);
            h = &h[4 + len..];
        }
        Ok(out)
    }
}

fn le32(b: &[u8]) -> u32 {
    u32::from_le_bytes([b[0], b[1], b[2], b[3]])
}

fn u32_field(fields: &BTreeMap<&str, &[u8]>, name: &str) -> Option<u32> {
    fields.get(name).filter(|v| v.len() == 4).map(|v| le32(v))
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// A ROS 1 `uint8[]` or `string` field at the start of `b`: its bytes (`None` if the
/// length runs past the end).
pub fn ros1_bytes(b: &[u8]) -> Option<&[u8]> {
    let len = b.get(..4).map(le32)? as usize;
    b.get(4..4usize.checked_add(len)?)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn encode(fields: &[(&str, &[u8])]) -> Vec<u8> {
        let mut h = Vec::new();
        for (k, v) in fields {
            let f = [k.as_bytes(), b"=", v].concat();
            h.extend((f.len() as u32).to_le_bytes());
            h.extend(f);
        }
        h
    }

    /// One record: its header of `fields`, then `data` (also for `from_ros1`'s tests).
    pub(crate) fn record(fields: &[(&str, &[u8])], data: &[u8]) -> Vec<u8> {
        let h = encode(fields);
        let mut r = (h.len() as u32).to_le_bytes().to_vec();
        r.extend(h);
        r.extend((data.len() as u32).to_le_bytes());
        r.extend(data);
        r
    }

    fn bag(compression: &str, chunk: &[u8], stored: &[u8]) -> Vec<u8> {
        let mut b = MAGIC.to_vec();
        b.extend(record(&[("op", &[3])], &[]));
        b.extend(record(
            &[("op", &[5]), ("compression", compression.as_bytes()), ("size", &(chunk.len() as u32).to_le_bytes())],
            stored,
        ));
        b
    }

    fn chunk() -> Vec<u8> {
        let info = encode(&[("type", b"std_msgs/String"), ("md5sum", b"992ce8a1687cec8c8bd883ec73ca41d1")]);
        let conn = record(&[("op", &[7]), ("conn", &5u32.to_le_bytes()), ("topic", b"/chatter")], &info);
        let mut time = 7u32.to_le_bytes().to_vec();
        time.extend(9u32.to_le_bytes());
        let msg = record(&[("op", &[2]), ("conn", &5u32.to_le_bytes()), ("time", &time)], b"\x02\0\0\0hi");
        [conn, msg].concat()
    }

    #[test]
    fn a_chunk_of_a_connection_and_a_message_reads_back() {
        let c = chunk();
        let b = Ros1Bag::parse(Path::new("t.bag"), &bag("none", &c, &c)).expect("bag");
        assert_eq!(b.connections[&5].topic, "/chatter");
        assert_eq!(b.connections[&5].msgtype, "std_msgs/String");
        assert_eq!(b.messages, vec![Ros1Message { conn: 5, time_ns: 7_000_000_009, data: b"\x02\0\0\0hi".to_vec() }]);
        assert_eq!(ros1_bytes(&b.messages[0].data), Some(&b"hi"[..]));
    }

    #[test]
    fn lz4_and_bz2_chunks_read_and_others_are_refused_by_name() {
        let c = chunk();
        let mut enc = lz4::EncoderBuilder::new().build(Vec::new()).expect("encoder");
        std::io::Write::write_all(&mut enc, &c).expect("compress");
        let (z, res) = enc.finish();
        res.expect("finish");
        let b = Ros1Bag::parse(Path::new("t.bag"), &bag("lz4", &c, &z)).expect("lz4 bag");
        assert_eq!(b.messages.len(), 1);
        let mut enc = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::best());
        std::io::Write::write_all(&mut enc, &c).expect("compress");
        let z = enc.finish().expect("finish");
        let b = Ros1Bag::parse(Path::new("t.bag"), &bag("bz2", &c, &z)).expect("bz2 bag");
        assert_eq!(b.messages.len(), 1);
        // A corrupt stream is an error naming the chunk, never a short read taken as whole.
        let e = Ros1Bag::parse(Path::new("t.bag"), &bag("bz2", &c, &z[..z.len() / 2])).expect_err("cut bz2");
        assert!(e.to_string().contains("bz2 chunk") || e.to_string().contains("holds"), "{e}");
        let e = Ros1Bag::parse(Path::new("t.bag"), &bag("zstd", &c, &c)).expect_err("zstd");
        assert!(e.to_string().contains("'zstd'"), "{e}");
    }

    #[test]
    fn streaming_gives_what_reading_whole_gives_and_names_truncations() {
        let c = chunk();
        let whole = bag("none", &c, &c);
        let dir = std::env::temp_dir().join(format!("tjy_ros1_{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let f = dir.join("t.bag");
        for n in [whole.len(), whole.len() - 3, MAGIC.len() + 5] {
            std::fs::write(&f, &whole[..n]).expect("write");
            let mut got = Vec::new();
            let streamed = Ros1Bag::stream(&f, &mut |conns, conn, time_ns, data| {
                assert!(conns.contains_key(&conn), "a message before its connection");
                got.push(Ros1Message { conn, time_ns, data: data.to_vec() });
                ControlFlow::Continue(())
            });
            match (Ros1Bag::parse(&f, &whole[..n]), streamed) {
                (Ok(b), Ok(conns)) => {
                    assert_eq!(b.messages, got);
                    assert_eq!(b.connections, conns);
                }
                (Err(Ros1Error::Corrupt { at: a, .. }), Err(Ros1Error::Corrupt { at: b, .. })) => {
                    assert_eq!(a, b, "{n} bytes")
                }
                (x, y) => panic!("{n} bytes: whole {x:?}, streamed {y:?}"),
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn every_truncation_is_a_named_error() {
        let c = chunk();
        let whole = bag("none", &c, &c);
        for n in MAGIC.len() + 1..whole.len() {
            match Ros1Bag::parse(Path::new("t.bag"), &whole[..n]) {
                // Cut between records: a shorter bag.
                Ok(b) => assert!(b.messages.is_empty(), "{n} bytes"),
                Err(Ros1Error::Corrupt { at, .. }) => assert!(at < n as u64),
                other => panic!("{n} bytes: {other:?}"),
            }
        }
        assert!(matches!(Ros1Bag::parse(Path::new("t.bag"), b"#ROSBAG V1.2\n"), Err(Ros1Error::NotABag { .. })));
    }
}
