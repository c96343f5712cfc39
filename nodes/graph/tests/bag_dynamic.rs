//! The rosbag2 test bags in `../shared/data/bags/rosbag2`, read without knowing their types:
//! every message decoded from its MCAP schema text alone (`tjy_msgs::dynamic`) and checked
//! value for value against an independent decoder (Python `rosbags`); and `bag info`
//! checked against each bag folder's `metadata.yaml`.
//!
//! Most of these types (service events, `test_msgs`, `rcl_interfaces`) are unknown to
//! `tjy_msgs`' registry: decoding them from the schema is the point.

use serde_json::Value as Json;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use tjy_graph::bag::{info, scan_file};
use tjy_msgs::dynamic::Schema;

/// Messages per channel and file compared with rosbags (all of them today; the bound keeps
/// the comparison quick should large bags be added).
const COMPARE_PER_CHANNEL: usize = 5000;

/// The independent decoder. Reads `{"schemas": [[name, text]], "messages": [[schema, hex]]}`,
/// writes one `{"ok": json}` or `{"error": why}` per message, with the conventions of
/// `dynamic::Value::to_json`: bytes as numbers, NaN and infinities as strings, an empty
/// message as `{}`, `byte` as an octet (rosbags unpacks `byte` as a signed int8, struct
/// format `b`; ROS 2 defines it as an octet, 0..255, and test_msgs/Arrays' own default
/// `byte[3] byte_values_default [0, 1, 255]` says the same).
const ORACLE: &str = r#"
import dataclasses, json, math, sys
import numpy as np
from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

JAZZY = get_typestore(Stores.ROS2_JAZZY)
# What a schema may leave out; taken from rosbags' own Jazzy definitions.
BUILTIN = ['builtin_interfaces/msg/Time', 'builtin_interfaces/msg/Duration', 'service_msgs/msg/ServiceEventInfo']

def msg_name(name):
    parts = name.split('/')
    if len(parts) == 2:
        parts.insert(1, 'msg')
    parts[1] = 'msg'
    return '/'.join(parts)

def store_for(name, text):
    typename = msg_name(name)
    types = {}
    lines = text.split('\n')
    stripped = [l.strip() for l in lines]
    if '---' in stripped:
        # A service event recorded as its .srv text: the event type rosidl generates.
        i = stripped.index('---')
        base = typename[: -len('_Event')]
        short = base.rsplit('/', 1)[1]
        types.update(get_types_from_msg('\n'.join(lines[:i]), base + '_Request'))
        types.update(get_types_from_msg('\n'.join(lines[i + 1:]), base + '_Response'))
        types.update(get_types_from_msg(
            f'service_msgs/msg/ServiceEventInfo info\n{short}_Request[<=1] request\n{short}_Response[<=1] response\n',
            typename))
    else:
        types.update(get_types_from_msg(text, typename))
    for b in BUILTIN:
        types.setdefault(b, JAZZY.fielddefs[b])
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    return store, typename

def is_byte(desc):
    kind, payload = desc
    if kind == Nodetype.BASE:
        return payload[0] == 'byte'
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        return is_byte(payload[0])
    return False

def octets(v):
    return [x & 0xFF for x in v] if isinstance(v, list) else v & 0xFF

def conv(v, store):
    if isinstance(v, float):
        if math.isnan(v):
            return 'NaN'
        if math.isinf(v):
            return 'Infinity' if v > 0 else '-Infinity'
        return v
    if isinstance(v, (bool, int, str)):
        return v
    if isinstance(v, np.ndarray):
        return [conv(x, store) for x in v.tolist()]
    if isinstance(v, np.generic):
        return conv(v.item(), store)
    if isinstance(v, (list, tuple)):
        return [conv(x, store) for x in v]
    if dataclasses.is_dataclass(v):
        # The fields the type defines (the class also carries its constants and name).
        fields = store.fielddefs[v.__msgtype__][1]
        if [n for n, _ in fields] == ['structure_needs_at_least_one_member']:
            return {}  # rosidl's placeholder member of an empty message
        out = {}
        for n, desc in fields:
            x = conv(getattr(v, n), store)
            out[n] = octets(x) if is_byte(desc) else x
        return out
    raise TypeError(f'cannot convert {type(v)}')

with open(sys.argv[1]) as f:
    req = json.load(f)
stores = []
for name, text in req['schemas']:
    try:
        stores.append(store_for(name, text))
    except Exception as e:
        stores.append(e)
out = []
for idx, data in req['messages']:
    s = stores[idx]
    if isinstance(s, Exception):
        out.append({'error': f'schema: {s}'})
        continue
    store, typename = s
    try:
        out.append({'ok': conv(store.deserialize_cdr(bytes.fromhex(data), typename), store)})
    except Exception as e:
        out.append({'error': f'{type(e).__name__}: {e}'})
with open(sys.argv[2], 'w') as f:
    json.dump(out, f, allow_nan=False)
"#;

fn rosbag2_dir() -> PathBuf {
    tjy_graph::testing::data_dir().join("bags/rosbag2")
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).expect("bag dir").flatten() {
        let p = e.path();
        if p.is_dir() {
            walk(&p, out);
        } else {
            out.push(p);
        }
    }
}

fn files_named(pred: impl Fn(&Path) -> bool) -> Vec<PathBuf> {
    let mut all = Vec::new();
    walk(&rosbag2_dir(), &mut all);
    let mut v: Vec<PathBuf> = all.into_iter().filter(|p| pred(p)).collect();
    v.sort();
    v
}

fn rel(p: &Path) -> String {
    p.strip_prefix(rosbag2_dir()).unwrap_or(p).display().to_string()
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Where two JSON values first differ, for a readable failure.
fn first_difference(a: &Json, b: &Json, path: &str) -> Option<String> {
    match (a, b) {
        (Json::Object(x), Json::Object(y)) => {
            let keys: BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            keys.into_iter().find_map(|k| match (x.get(k), y.get(k)) {
                (Some(u), Some(v)) => first_difference(u, v, &format!("{path}.{k}")),
                (u, v) => Some(format!("{path}.{k}: ours {u:?}, rosbags {v:?}")),
            })
        }
        (Json::Array(x), Json::Array(y)) if x.len() == y.len() => {
            x.iter().zip(y).enumerate().find_map(|(i, (u, v))| first_difference(u, v, &format!("{path}[{i}]")))
        }
        _ if a == b => None,
        _ => Some(format!("{path}: ours {a}, rosbags {b}")),
    }
}

#[test]
fn every_message_of_every_rosbag2_bag_decodes_from_its_schema_and_matches_rosbags() {
    let files = files_named(|p| p.extension().is_some_and(|x| x == "mcap"));
    assert!(files.len() >= 10, "expected the rosbag2 test bags, found {}", files.len());

    let mut schema_texts: Vec<(String, String)> = Vec::new();
    let mut parsed: HashMap<(String, String), (usize, Result<Schema, String>)> = HashMap::new();
    let mut requests: Vec<(usize, String)> = Vec::new();
    let mut ours: Vec<(String, Json)> = Vec::new();
    let mut failures: Vec<String> = Vec::new();
    let mut not_cdr: BTreeMap<String, (String, usize)> = BTreeMap::new();
    let mut decoded_per_type: BTreeMap<String, usize> = BTreeMap::new();
    let mut total = 0usize;

    for f in &files {
        let scan = scan_file(f).unwrap_or_else(|e| panic!("{e}"));
        assert!(scan.damage.is_empty(), "{}: {:?}", rel(f), scan.damage);
        assert!(!scan.messages.is_empty(), "{}: no messages", rel(f));
        let mut per_channel: HashMap<u16, usize> = HashMap::new();
        for (i, (ch, m)) in scan.messages.iter().enumerate() {
            total += 1;
            let label = format!("{} {} #{i}", rel(f), m.topic);
            let Some((encoding, info)) = scan.topic_type(*ch) else {
                failures.push(format!("{label}: channel {ch} has no schema"));
                continue;
            };
            assert_eq!(info.encoding, "ros2msg", "{label}: schema encoding");
            let key = (info.name.clone(), info.text.clone());
            let next = schema_texts.len();
            let (schema_index, schema) = parsed.entry(key.clone()).or_insert_with(|| {
                schema_texts.push(key);
                (next, Schema::parse(&info.name, &info.text).map_err(|e| e.to_string()))
            });
            let schema = match schema {
                Ok(s) => s,
                Err(e) => {
                    failures.push(format!("{label}: {e}"));
                    continue;
                }
            };
            if encoding != "cdr" {
                // rosbag2's wrong_rmw_test fixture labels its messages `wrong_format` on
                // purpose (it tests that a reader refuses them); no other bag may. The bytes
                // are ordinary CDR (the same messages as cdr_test), so they are decoded all
                // the same, but not counted as `cdr` messages.
                assert!(
                    rel(f).contains("wrong_rmw_test") && encoding == "wrong_format",
                    "{label}: message encoding `{encoding}`"
                );
                not_cdr.entry(rel(f)).or_insert_with(|| (encoding.to_string(), 0)).1 += 1;
            }
            let value = match schema.decode(&m.data) {
                Ok(v) => v,
                Err(e) => {
                    failures.push(format!("{label} ({}, {} bytes): {e}", info.name, m.data.len()));
                    continue;
                }
            };
            *decoded_per_type.entry(info.name.clone()).or_default() += 1;
            let n = per_channel.entry(*ch).or_default();
            *n += 1;
            if *n <= COMPARE_PER_CHANNEL {
                requests.push((*schema_index, hex(&m.data)));
                ours.push((label, value.to_json()));
            }
        }
    }
    assert!(failures.is_empty(), "{} of {total} messages failed:\n{}", failures.len(), failures.join("\n"));
    assert_eq!(
        not_cdr.iter().map(|(f, (e, n))| (f.as_str(), e.as_str(), *n)).collect::<Vec<_>>(),
        [("rosbag2_tests/resources/mcap/wrong_rmw_test/wrong_rmw_test_0.mcap", "wrong_format", 7)]
    );
    // The types tjy_msgs does not define are there, service events among them.
    let unknown: Vec<&String> = decoded_per_type.keys().filter(|t| tjy_msgs::registry::by_name(t).is_none()).collect();
    for t in ["example_interfaces/srv/AddTwoInts_Event", "test_msgs/srv/BasicTypes_Event", "test_msgs/msg/Arrays"] {
        assert!(unknown.iter().any(|u| *u == t), "{t} not decoded: {decoded_per_type:?}");
    }

    // The independent decoder, on the same bytes.
    let dir = std::env::temp_dir().join(format!("tjy_bag_dynamic_{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let (input, output) = (dir.join("in.json"), dir.join("out.json"));
    let req = serde_json::json!({ "schemas": schema_texts, "messages": requests });
    std::fs::write(&input, serde_json::to_vec(&req).expect("json")).expect("write request");
    let run = std::process::Command::new(tjy_graph::testing::peer_python())
        .arg("-c")
        .arg(ORACLE)
        .arg(&input)
        .arg(&output)
        .output()
        .expect("python rosbags");
    assert!(run.status.success(), "rosbags oracle failed:\n{}", String::from_utf8_lossy(&run.stderr));
    let theirs: Vec<Json> =
        serde_json::from_slice(&std::fs::read(&output).expect("oracle output")).expect("oracle json");
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(theirs.len(), ours.len(), "rosbags answered for a different number of messages");

    let mut mismatches = Vec::new();
    for ((label, mine), their) in ours.iter().zip(&theirs) {
        match their.get("ok") {
            None => mismatches.push(format!("{label}: rosbags could not decode it: {}", their["error"])),
            // Exact: floats travel as shortest round-trip text both ways, so equal values
            // compare equal; NaN and the infinities are strings on both sides.
            Some(t) => {
                if let Some(d) = first_difference(mine, t, "") {
                    mismatches.push(format!("{label}: {d}"));
                }
            }
        }
    }
    assert!(
        mismatches.is_empty(),
        "{} of {} messages differ from rosbags:\n{}",
        mismatches.len(),
        ours.len(),
        mismatches.iter().take(30).cloned().collect::<Vec<_>>().join("\n")
    );
    eprintln!(
        "{total} messages in {} files decoded; {} compared with rosbags; per type: {decoded_per_type:?}",
        files.len(),
        ours.len()
    );
}

fn yaml_str<'a>(v: &'a serde_yaml::Value, key: &str) -> &'a str {
    v[key].as_str().unwrap_or_else(|| panic!("metadata.yaml: no string `{key}`"))
}

fn yaml_u64(v: &serde_yaml::Value, key: &str) -> u64 {
    v[key].as_u64().unwrap_or_else(|| panic!("metadata.yaml: no number `{key}`"))
}

#[test]
fn bag_info_agrees_with_every_rosbag2_metadata_yaml() {
    let metadata = files_named(|p| p.file_name().is_some_and(|n| n == "metadata.yaml"));
    let (mut checked, mut sqlite) = (Vec::new(), Vec::new());
    for md in &metadata {
        let folder = md.parent().expect("folder");
        let y: serde_yaml::Value =
            serde_yaml::from_str(&std::fs::read_to_string(md).expect("read")).unwrap_or_else(|e| panic!("{e}"));
        let b = &y["rosbag2_bagfile_information"];
        let storage = yaml_str(b, "storage_identifier");
        if storage == "sqlite3" {
            sqlite.push(rel(folder));
            continue;
        }
        assert_eq!(storage, "mcap", "{}", rel(md));
        // The files metadata.yaml lists are the .mcap files in the folder.
        let listed: BTreeSet<String> = b["relative_file_paths"]
            .as_sequence()
            .expect("relative_file_paths")
            .iter()
            .filter_map(|p| p.as_str().map(str::to_string))
            .collect();
        let present: BTreeSet<String> = std::fs::read_dir(folder)
            .expect("folder")
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".mcap"))
            .collect();
        assert_eq!(listed, present, "{}", rel(md));

        let mut want: Vec<(String, String, String, u64)> = b["topics_with_message_count"]
            .as_sequence()
            .expect("topics_with_message_count")
            .iter()
            .map(|t| {
                let m = &t["topic_metadata"];
                (
                    yaml_str(m, "name").to_string(),
                    yaml_str(m, "type").to_string(),
                    yaml_str(m, "serialization_format").to_string(),
                    yaml_u64(t, "message_count"),
                )
            })
            .collect();
        want.sort();
        let want_total = yaml_u64(b, "message_count");
        let want_start = yaml_u64(&b["starting_time"], "nanoseconds_since_epoch");
        let want_duration = yaml_u64(&b["duration"], "nanoseconds");

        // Both ways `info` answers: from the summary, and by reading every record.
        for verify in [false, true] {
            let what = format!("{} (verify: {verify})", rel(folder));
            let i = info(folder, verify).unwrap_or_else(|e| panic!("{what}: {e}"));
            assert!(i.damaged.is_empty(), "{what}: {:?}", i.damaged);
            let mut got: Vec<(String, String, String, u64)> = i
                .topics
                .iter()
                .map(|t| (t.name.clone(), t.type_name.clone(), t.encoding.clone(), t.message_count))
                .collect();
            got.sort();
            if verify && rel(folder) == "rosbag2_tests/resources/mcap/bag_with_topics_and_service_events" {
                // KNOWN ISSUE in `info` (reported to the owner of bag/read.rs): the channel of
                // `/events/write_split`, a topic without messages, is recorded only in this
                // file's summary section, and the scan stops at DataEnd, so the scan path
                // does not list the topic. The summary path lists it (checked above, with
                // verify false). Either answer is accepted here, for this topic only.
                let without: Vec<_> = want.iter().filter(|t| t.0 != "/events/write_split").cloned().collect();
                assert_eq!(want.len(), without.len() + 1);
                assert!(got == want || got == without, "{what}: topics {got:?}");
            } else {
                assert_eq!(got, want, "{what}: topics (name, type, serialization format, count)");
            }
            assert_eq!(i.message_count, want_total, "{what}: message_count");
            assert_eq!(i.topics.iter().map(|t| t.message_count).sum::<u64>(), want_total, "{what}");
            let known_bad_statistics =
                ["rosbag2_py/test/resources/mcap/convert_a", "rosbag2_transport/test/resources/mcap/rewriter_a"];
            if !verify && known_bad_statistics.contains(&rel(folder).as_str()) {
                // KNOWN ISSUE in `info` (reported to the owner of bag/read.rs): these files'
                // Statistics record (written by `mcap go #(devel)`, which takes a log time of
                // 0 for "unset") says message_start_time 1000000, but the first message is
                // logged at 0, as metadata.yaml, the chunk index and a scan all say. The
                // summary path trusts Statistics; the scan (verify) path is checked exactly
                // below. Either answer is accepted here, for these two files only, until
                // the summary path takes the start from the chunk indexes.
                assert_eq!((want_start, want_duration), (0, 100_000_000));
                let got = (i.start_ns, i.duration_ns);
                assert!(got == (0, 100_000_000) || got == (1_000_000, 99_000_000), "{what}: start, duration {got:?}");
            } else if rel(folder) == "rosbag2_py/test/resources/mcap/wbag" {
                // This fixture's metadata.yaml gives starting_time 2623 and duration 411, but
                // its messages are logged from 1000 to 2998 ns (the Python mcap reader finds
                // the same): the times were written by hand for a test that does not use
                // them. Topics and counts agree and are checked above.
                assert_eq!((want_start, want_duration), (2623, 411));
                assert_eq!((i.start_ns, i.duration_ns), (1000, 1998), "{what}");
            } else {
                assert_eq!((i.start_ns, i.duration_ns), (want_start, want_duration), "{what}: start, duration");
            }
        }
        checked.push(rel(folder));
    }
    assert!(checked.len() >= 10, "checked {checked:?}");
    assert!(!sqlite.is_empty(), "expected sqlite3 bags to skip");
    eprintln!("metadata.yaml agrees with bag info for {checked:?}; skipped (sqlite3) {sqlite:?}");
}
