//! ROS 1 bags into ROS 2 bags (MCAP, profile ros2, with `metadata.yaml`): what
//! `tjy bag convert` does, so that recordings made under ROS 1 replay into a ROS 2 graph.
//!
//! The source is streamed a chunk at a time ([`Ros1Bag::stream`]), so a bag of any size
//! converts in bounded memory. Each connection's type is parsed once from the message
//! definition the bag carries ([`Ros1Type`]); each message is rewritten as CDR along it
//! (`std_msgs/Header` loses `seq`, `time`/`duration` become `builtin_interfaces`) and
//! written with its record time as log time. Connections of one topic (several
//! publishers) become one channel; a topic recorded with two different types is an error.
//!
//! A message that does not match its definition stops the conversion with an error
//! naming the topic, the record time and the field, and the half-written output is
//! removed, unless `skip_malformed` is set: then it is counted per topic with the first
//! error, and the rest is converted.

use super::ros1::{Ros1Bag, Ros1Connection, Ros1Error};
use super::write::{BagOptions, BagWriteError, BagWriter};
use std::collections::{BTreeMap, HashMap};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use tjy_msgs::ros1::Ros1Type;

/// What to convert and how.
#[derive(Debug, Clone, Default)]
pub struct ConvertOptions {
    /// Only these topics (all when empty).
    pub topics: Vec<String>,
    /// Count and skip messages (and topics whose definition cannot be read) instead of
    /// stopping at the first.
    pub skip_malformed: bool,
    pub bag: BagOptions,
}

/// Why a conversion stopped.
#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    #[error(transparent)]
    Read(#[from] Ros1Error),
    #[error("writing {dst}: {error}")]
    Write { dst: PathBuf, error: BagWriteError },
    #[error("{src}: topic {topic} ({msgtype}): its message definition cannot be read: {error}")]
    Definition { src: PathBuf, topic: String, msgtype: String, error: String },
    #[error("{src}: topic {topic}, message recorded at {time_ns} ns: {error}")]
    Message { src: PathBuf, topic: String, time_ns: u64, error: tjy_msgs::ros1::Ros1DecodeError },
    #[error("{src}: topic {topic} is recorded with two types, {first} and {second}")]
    TypeConflict { src: PathBuf, topic: String, first: String, second: String },
    #[error("{src}: a message recorded at {time_ns} ns on connection {conn}, which the bag does not define before it")]
    UnknownConnection { src: PathBuf, conn: u32, time_ns: u64 },
    #[error("{src}: none of the topics asked for ({asked}) is in the bag (it has {has})")]
    NoTopics { src: PathBuf, asked: String, has: String },
}

/// One topic of the output.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct ConvertedTopic {
    /// ROS 2 type name (`pkg/msg/Name`).
    pub msgtype: String,
    pub messages: u64,
    /// Latched in ROS 1 (ROS 2 subscribers want such topics transient local).
    pub latched: bool,
    /// Messages skipped (with `skip_malformed`), and the first one's error.
    pub skipped: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub first_error: Option<String>,
}

/// What a conversion wrote.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ConvertSummary {
    pub src: PathBuf,
    pub dst: PathBuf,
    pub messages: u64,
    pub skipped: u64,
    pub topics: BTreeMap<String, ConvertedTopic>,
    /// Connections of the source left out by the topic filter.
    pub filtered_out: u64,
    /// Messages skipped (with `skip_malformed`) because no connection record of theirs
    /// came before them.
    pub unknown_connection: u64,
}

/// Converts the ROS 1 bag `src` into a new ROS 2 bag folder `dst` (which must not exist).
///
/// # Errors
/// [`ConvertError`], naming the file, topic and message; the partial output is removed.
pub fn convert_ros1(src: &Path, dst: &Path, opts: &ConvertOptions) -> Result<ConvertSummary, ConvertError> {
    let write_err = |error| ConvertError::Write { dst: dst.to_path_buf(), error };
    let mut writer = BagWriter::create(dst, opts.bag.clone()).map_err(write_err)?;
    match convert_into(src, dst, &mut writer, opts) {
        Ok(mut summary) => {
            let dir = writer.finish().map_err(write_err)?;
            summary.dst = dir;
            Ok(summary)
        }
        Err(e) => {
            drop(writer);
            let _ = std::fs::remove_dir_all(dst);
            Err(e)
        }
    }
}

fn convert_into(
    src: &Path,
    dst: &Path,
    writer: &mut BagWriter,
    opts: &ConvertOptions,
) -> Result<ConvertSummary, ConvertError> {
    let mut summary = ConvertSummary { src: src.to_path_buf(), ..Default::default() };
    // Per connection id: the topic's type, or None when the filter leaves it out (or its
    // definition was skipped).
    let mut by_conn: HashMap<u32, Option<Rc<Ros1Type>>> = HashMap::new();
    // One parse per distinct (type, definition).
    let mut types: HashMap<(String, String), Rc<Ros1Type>> = HashMap::new();
    let mut failure: Option<ConvertError> = None;
    let wanted = |topic: &str| opts.topics.is_empty() || opts.topics.iter().any(|t| t == topic);
    let mut on_msg = |conns: &BTreeMap<u32, Ros1Connection>, conn: u32, time_ns: u64, data: &[u8]| {
        let ty = match by_conn.get(&conn) {
            Some(t) => t.clone(),
            None => {
                let t = match conns.get(&conn) {
                    // A message before any record of its connection: nothing says what it is.
                    None if opts.skip_malformed => {
                        summary.skipped += 1;
                        summary.unknown_connection += 1;
                        return ControlFlow::Continue(());
                    }
                    None => {
                        failure = Some(ConvertError::UnknownConnection { src: src.to_path_buf(), conn, time_ns });
                        return ControlFlow::Break(());
                    }
                    Some(c) if !wanted(&c.topic) => {
                        summary.filtered_out += 1;
                        None
                    }
                    Some(c) => match resolve(src, c, &mut types, &mut summary, opts.skip_malformed) {
                        Ok(t) => t,
                        Err(e) => {
                            failure = Some(e);
                            return ControlFlow::Break(());
                        }
                    },
                };
                by_conn.insert(conn, t.clone());
                t
            }
        };
        let (Some(ty), Some(c)) = (ty, conns.get(&conn)) else { return ControlFlow::Continue(()) };
        let topic = summary.topics.entry(c.topic.clone()).or_default();
        match ty.to_cdr(data) {
            Ok(cdr) => {
                if let Err(error) = writer.write_raw(&c.topic, ty.ros2_name(), ty.ros2_text(), time_ns, &cdr) {
                    failure = Some(ConvertError::Write { dst: dst.to_path_buf(), error });
                    return ControlFlow::Break(());
                }
                topic.messages += 1;
                summary.messages += 1;
            }
            Err(error) if opts.skip_malformed => {
                topic.skipped += 1;
                summary.skipped += 1;
                topic.first_error.get_or_insert_with(|| format!("recorded at {time_ns} ns: {error}"));
            }
            Err(error) => {
                failure =
                    Some(ConvertError::Message { src: src.to_path_buf(), topic: c.topic.clone(), time_ns, error });
                return ControlFlow::Break(());
            }
        }
        ControlFlow::Continue(())
    };
    let conns = Ros1Bag::stream(src, &mut on_msg)?;
    if let Some(e) = failure {
        return Err(e);
    }
    if !opts.topics.is_empty() && !conns.values().any(|c| wanted(&c.topic)) {
        let mut has: Vec<&str> = conns.values().map(|c| c.topic.as_str()).collect();
        has.sort_unstable();
        has.dedup();
        return Err(ConvertError::NoTopics {
            src: src.to_path_buf(),
            asked: opts.topics.join(", "),
            has: has.join(", "),
        });
    }
    // Topics with connections but no messages still appear (as rosbag2 lists them).
    for c in conns.values().filter(|c| wanted(&c.topic)) {
        let t = summary.topics.entry(c.topic.clone()).or_default();
        t.latched |= c.latching;
        if t.msgtype.is_empty() {
            t.msgtype = tjy_msgs::ros1::ros2_type_name(&c.msgtype);
        }
    }
    Ok(summary)
}

/// The type of a connection met for the first time: parsed (or reused), and checked
/// against what its topic already carries.
fn resolve(
    src: &Path,
    c: &Ros1Connection,
    types: &mut HashMap<(String, String), Rc<Ros1Type>>,
    summary: &mut ConvertSummary,
    skip: bool,
) -> Result<Option<Rc<Ros1Type>>, ConvertError> {
    let key = (c.msgtype.clone(), c.definition.clone());
    let ty = match types.get(&key) {
        Some(t) => t.clone(),
        None => match Ros1Type::new(&c.msgtype, &c.definition) {
            Ok(t) => {
                let t = Rc::new(t);
                types.insert(key, t.clone());
                t
            }
            Err(e) if skip => {
                let t = summary.topics.entry(c.topic.clone()).or_default();
                t.first_error.get_or_insert_with(|| format!("message definition of {}: {e}", c.msgtype));
                return Ok(None);
            }
            Err(e) => {
                return Err(ConvertError::Definition {
                    src: src.to_path_buf(),
                    topic: c.topic.clone(),
                    msgtype: c.msgtype.clone(),
                    error: e.to_string(),
                })
            }
        },
    };
    let topic = summary.topics.entry(c.topic.clone()).or_default();
    if topic.msgtype.is_empty() {
        topic.msgtype = ty.ros2_name().to_string();
    } else if topic.msgtype != ty.ros2_name() {
        return Err(ConvertError::TypeConflict {
            src: src.to_path_buf(),
            topic: c.topic.clone(),
            first: topic.msgtype.clone(),
            second: ty.ros2_name().to_string(),
        });
    }
    Ok(Some(ty))
}

#[cfg(test)]
mod tests {
    use super::super::ros1::tests::record;
    use super::*;

    #[test]
    fn a_message_before_its_connection_is_named_or_counted() {
        let dir = std::env::temp_dir().join(format!("tjy_from_ros1_{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let src = dir.join("orphan.bag");
        let time = [7u32.to_le_bytes(), 0u32.to_le_bytes()].concat();
        let bytes = [
            b"#ROSBAG V2.0\n".to_vec(),
            record(&[("op", &[3])], &[]),
            record(&[("op", &[2]), ("conn", &9u32.to_le_bytes()), ("time", &time)], b"\x00\x00\x00\x00"),
        ]
        .concat();
        std::fs::write(&src, bytes).expect("write");
        let dst = dir.join("out");
        let e = convert_ros1(&src, &dst, &ConvertOptions::default()).expect_err("orphan message");
        assert!(e.to_string().contains("connection 9") && e.to_string().contains("7000000000 ns"), "{e}");
        assert!(!dst.exists());
        let opts = ConvertOptions { skip_malformed: true, ..Default::default() };
        let s = convert_ros1(&src, &dst, &opts).expect("skipped");
        assert_eq!((s.messages, s.skipped, s.unknown_connection), (0, 1, 1));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
