//! `bag info` on the real bags in `../shared/data/bags`, checked against an independent
//! reader (Python `mcap`), and on damaged copies: truncated at many offsets and with
//! flipped bytes. Never a panic; every intact message still counted.

use std::path::{Path, PathBuf};
use tjy_graph::bag::info;

fn data() -> PathBuf {
    tjy_graph::testing::data_dir().join("bags")
}

fn mcaps(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).expect("bag dir").flatten() {
        let p = e.path();
        if p.is_dir() {
            mcaps(&p, out);
        } else if p.extension().is_some_and(|x| x == "mcap") {
            out.push(p);
        }
    }
}

fn python() -> PathBuf {
    tjy_graph::testing::peer_python()
}

#[test]
fn counts_match_the_independent_mcap_reader_on_every_rosbag2_bag() {
    let mut files = Vec::new();
    mcaps(&data().join("rosbag2"), &mut files);
    files.sort();
    assert!(files.len() >= 10, "expected the rosbag2 test bags, found {}", files.len());
    let script = "import sys, json, collections\nfrom mcap.reader import make_reader\nout = {}\nfor f in sys.argv[1:]:\n    c = collections.Counter()\n    with open(f, 'rb') as fh:\n        for _s, ch, _m in make_reader(fh).iter_messages():\n            c[ch.topic] += 1\n    out[f] = dict(c)\nprint(json.dumps(out))\n";
    let out = std::process::Command::new(python()).arg("-c").arg(script).args(&files).output().expect("python mcap");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let theirs: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    for f in &files {
        for verify in [false, true] {
            let i = info(f, verify).unwrap_or_else(|e| panic!("{e}"));
            assert!(i.damaged.is_empty(), "{}: {:?}", f.display(), i.damaged);
            let want = &theirs[f.display().to_string()];
            let total: u64 = want.as_object().map(|m| m.values().filter_map(|v| v.as_u64()).sum()).unwrap_or(0);
            assert_eq!(i.message_count, total, "{} (scan: {verify})", f.display());
            for t in i.topics.iter().filter(|t| t.message_count > 0) {
                assert_eq!(Some(t.message_count), want[&t.name].as_u64(), "{} {}", f.display(), t.name);
            }
        }
    }
}

#[test]
fn ros1_profile_mcap_info_works() {
    let i = info(&data().join("mcap-crate/compressed.mcap"), false).expect("info");
    assert_eq!(i.message_count, 826);
    assert_eq!(i.topics.iter().map(|t| t.message_count).sum::<u64>(), 826);
    let s = info(&data().join("mcap-crate/uncompressed.mcap"), true).expect("scan");
    assert_eq!(s.message_count, 826);
    assert_eq!(i.compression, "zstd");
}

#[test]
fn malformed_crate_fixtures_are_reported_not_fatal() {
    let e = info(&data().join("mcap-crate/chunk_not_closed.mcap"), false).unwrap_err().to_string();
    assert!(e.contains("nothing readable") && e.contains("truncated"), "{e}");
    let i = info(&data().join("mcap-crate/zstd_chunk_with_padding.mcap"), false).expect("info");
    assert_eq!(i.message_count, 12);
    assert!(!i.damaged.is_empty());
}

fn tmp(name: &str, bytes: &[u8]) -> PathBuf {
    let p = std::env::temp_dir().join(format!("tjy_bag_{}_{name}.mcap", std::process::id()));
    std::fs::write(&p, bytes).expect("write");
    p
}

#[test]
fn truncated_bags_read_up_to_the_last_complete_chunk() {
    let full = std::fs::read(data().join("mcap-crate/compressed.mcap")).expect("read");
    let mut last = 0;
    for k in 1..=40 {
        let cut = full.len() * k / 41;
        let p = tmp("trunc", &full[..cut]);
        let got = match info(&p, true) {
            Ok(i) => {
                assert!(!i.damaged.is_empty(), "cut at {cut} must be reported");
                i.message_count
            }
            Err(e) => {
                assert!(e.to_string().contains("nothing readable"), "{e}");
                0
            }
        };
        assert!(got >= last && got <= 826, "cut at {cut}: {got} after {last}");
        last = got;
        std::fs::remove_file(&p).ok();
    }
    assert!(last > 700, "a cut near the end keeps most messages ({last})");
}

#[test]
fn flipped_bytes_lose_only_the_damaged_chunks() {
    let full = std::fs::read(data().join("mcap-crate/compressed.mcap")).expect("read");
    let mut x: u64 = 0x9e3779b97f4a7c15;
    for round in 0..25 {
        let mut b = full.clone();
        for _ in 0..3 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let at = 8 + (x as usize) % (b.len() - 8);
            b[at] ^= 0xff;
        }
        let p = tmp(&format!("flip{round}"), &b);
        if let Ok(i) = info(&p, true) {
            assert!(i.message_count <= 826);
            if i.message_count < 826 {
                assert!(!i.damaged.is_empty(), "round {round}: lost messages without a damage report");
            }
        }
        std::fs::remove_file(&p).ok();
    }
}
