//! The Ouster capture decoder against the Ouster SDK (`ouster-sdk` from PyPI, in
//! `.venv-ouster`; `tests/peers/ouster_sdk.py`): on the real OS-0-32 capture of
//! `../shared/data/bags/ouster` (dual-return profile, firmware 2.2 metadata), and on the
//! SDK's own re-encoding of its frame into every profile the decoder reads, with the
//! SDK's nested metadata, Linux cooked framing and IPv4 fragments; and on the ROS 1 bag
//! of ouster-ros packets beside it (an OS-0-128, low-data profile). Every channel of every
//! pixel must be equal and every point within 1 µm of the SDK's XYZLut.

mod common;

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use tjy_cloud::io::ouster::{frame_cloud, read_capture, read_frames, Frame, Profile, Returns, SensorInfo};
use tjy_cloud::IoError;

fn data() -> PathBuf {
    common::data_dir().join("bags/ouster")
}

fn real() -> (PathBuf, PathBuf) {
    let d = data();
    (d.join("OS-0-32-U1_v2.2.0_1024x10.pcap"), d.join("OS-0-32-U1_v2.2.0_1024x10.json"))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tjy_ouster_{}_{name}", std::process::id()));
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

fn sdk(args: &[&str]) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peers/ouster_sdk.py");
    let out = Command::new(tjy_graph::testing::ouster_python())
        .arg(&script)
        .args(args)
        .output()
        .expect("run the Ouster SDK peer");
    assert!(out.status.success(), "ouster_sdk.py {args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

/// The SDK's frames of a capture.
fn sdk_frames(capture: &Path, meta: &Path, dir: &Path) -> Vec<Value> {
    let out = dir.join("sdk.json");
    sdk(&["decode", &capture.to_string_lossy(), &meta.to_string_lossy(), &out.to_string_lossy()]);
    serde_json::from_str(&std::fs::read_to_string(&out).expect("sdk output")).expect("sdk JSON")
}

fn ints(v: &Value, key: &str) -> Option<Vec<i64>> {
    v.get(key).map(|a| a.as_array().expect("array").iter().map(|x| x.as_i64().expect("integer")).collect())
}

fn widen<T: Copy + Into<i64>>(v: &[T]) -> Vec<i64> {
    v.iter().map(|&x| x.into()).collect()
}

/// Our frames equal the SDK's: ids, completeness, column times, every channel, and x, y,
/// z within 1 µm wherever there is a return. Returns the pixels with a first return.
fn compare(what: &str, info: &SensorInfo, ours: &[Frame], sdk: &[Value]) -> usize {
    assert_eq!(ours.len(), sdk.len(), "{what}: frames");
    let lut = info.xyz_lut();
    let mut returns = 0;
    for (f, s) in ours.iter().zip(sdk) {
        assert_eq!(i64::from(f.frame_id), s["frame_id"].as_i64().expect("frame_id"), "{what}: frame id");
        assert_eq!(f.complete, s["complete"].as_bool().expect("complete"), "{what}: frame {} complete", f.frame_id);
        let status = ints(s, "status").expect("status");
        let times = ints(s, "timestamp").expect("timestamp");
        for c in 0..f.width {
            assert_eq!(f.received[c], status[c] == 1, "{what}: column {c} received");
            if f.received[c] {
                assert_eq!(f.timestamp_ns[c] as i64, times[c], "{what}: column {c} timestamp");
            }
        }
        let channels: [(&str, Option<Vec<i64>>); 7] = [
            ("RANGE", Some(widen(&f.range_mm))),
            ("REFLECTIVITY", Some(widen(&f.reflectivity))),
            ("SIGNAL", f.signal.as_deref().map(widen)),
            ("NEAR_IR", Some(widen(&f.near_ir))),
            ("RANGE2", f.second.as_ref().map(|s| widen(&s.0))),
            ("REFLECTIVITY2", f.second.as_ref().map(|s| widen(&s.1))),
            ("SIGNAL2", f.second.as_ref().and_then(|s| s.2.as_deref().map(widen))),
        ];
        for (name, mine) in channels {
            assert_eq!(mine, ints(s, name), "{what}: channel {name}");
        }
        for (returns_of, key, range) in
            [(Returns::First, "xyz", Some(&f.range_mm)), (Returns::Second, "xyz2", f.second.as_ref().map(|s| &s.0))]
        {
            let Some(range) = range else { continue };
            let cloud = frame_cloud(f, &lut, returns_of);
            assert_eq!(cloud.len(), f.width * f.height);
            let theirs = s[key].as_array().expect("xyz");
            let mut worst = 0f64;
            for (i, p) in cloud.xyz.iter().enumerate() {
                if range[i] == 0 || !f.received[i % f.width] {
                    assert!(p.iter().all(|c| c.is_nan()), "{what}: pixel {i} without a return is not NaN");
                    continue;
                }
                let q: Vec<f64> =
                    theirs[i].as_array().expect("point").iter().map(|c| c.as_f64().expect("coordinate")).collect();
                worst = worst.max((0..3).map(|d| (p[d] - q[d]).abs()).fold(0.0, f64::max));
                if returns_of == Returns::First {
                    returns += 1;
                }
            }
            assert!(worst < 1e-6, "{what}: {key} differs from the SDK's XYZLut by {worst} m");
        }
    }
    returns
}

#[test]
fn the_real_capture_decodes_as_the_sdk_decodes_it() {
    let (capture, meta) = real();
    let dir = scratch("real");
    let info = SensorInfo::read(&meta).expect("metadata");
    assert_eq!((info.profile, info.pixels_per_column, info.columns_per_frame), (Profile::Dual, 32, 1024));
    assert_eq!((info.init_id, info.prod_sn, info.udp_port_lidar), (Some(9_599_938), Some(992_137_000_142), Some(7502)));
    let bytes = std::fs::read(&capture).expect("capture");
    let (frames, stats) = read_capture(&capture, &bytes, &info).expect("decode");
    // 74 UDP packets: 64 lidar packets of 16 columns (one whole rotation) and 10 IMU.
    assert_eq!((stats.captured, stats.lidar_packets, stats.other_port, stats.frames), (74, 64, 10, 1), "{stats:?}");
    assert_eq!((stats.incomplete_frames, stats.bad_columns, stats.wrong_size, stats.id_mismatch), (0, 0, 0, 0));
    let returns = compare("real capture", &info, &frames, &sdk_frames(&capture, &meta, &dir));
    assert!(returns > 20_000, "{returns} first returns of 32,768 pixels");

    // Read through a reader that returns 1,000 bytes at a time: records straddle every
    // window, the frames are the same.
    struct Trickle<'a>(&'a [u8]);
    impl std::io::Read for Trickle<'_> {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let n = buf.len().min(self.0.len()).min(1000);
            buf[..n].copy_from_slice(&self.0[..n]);
            self.0 = &self.0[n..];
            Ok(n)
        }
    }
    let mut streamed = Vec::new();
    tjy_cloud::io::ouster::read_capture_from(&capture, &mut Trickle(&bytes), &info, &mut |f| streamed.push(f))
        .expect("streamed decode");
    assert_eq!(streamed, frames);

    // The same packets as pcapng (Wireshark's format), written with pcap-file.
    let ng = dir.join("real.pcapng");
    to_pcapng(&bytes, &ng);
    let (again, st2) = read_capture(&ng, &std::fs::read(&ng).expect("pcapng"), &info).expect("pcapng decode");
    assert_eq!(again, frames, "pcapng and pcap decode differently");
    assert_eq!(st2.lidar_packets, 64);

    // A truncated capture: the records before the cut are decoded, the frame is incomplete.
    let cut = &bytes[..bytes.len() * 3 / 5];
    let (part, st3) = read_capture(&capture, cut, &info).expect("a truncated capture still decodes");
    assert!(st3.truncated_at.is_some() && st3.incomplete_frames == 1, "{st3:?}");
    let kept = part[0].columns();
    assert!(kept > 0 && kept < 1024, "{kept} columns");
    assert!(part[0].received[..kept].iter().all(|&r| r), "the columns before the cut are kept in place");
}

fn to_pcapng(pcap: &[u8], out: &Path) {
    use pcap_file::pcapng::blocks::enhanced_packet::EnhancedPacketBlock;
    use pcap_file::pcapng::blocks::interface_description::InterfaceDescriptionBlock;
    use pcap_file::pcapng::PcapNgWriter;
    let mut reader = pcap_file::pcap::PcapReader::new(pcap).expect("pcap");
    let mut w = PcapNgWriter::new(Vec::new()).expect("pcapng writer");
    let idb = InterfaceDescriptionBlock { linktype: pcap_file::DataLink::ETHERNET, snaplen: 0xFFFF, options: vec![] };
    w.write_pcapng_block(idb).expect("idb");
    while let Some(p) = reader.next_packet() {
        let p = p.expect("packet");
        let epb = EnhancedPacketBlock {
            interface_id: 0,
            timestamp: p.timestamp,
            original_len: p.orig_len,
            data: p.data.clone(),
            options: vec![],
        };
        w.write_pcapng_block(epb).expect("epb");
    }
    std::fs::write(out, w.into_inner()).expect("write pcapng");
}

#[test]
fn every_profile_the_sdk_encodes_decodes_as_the_sdk_decodes_it() {
    let (capture, meta) = real();
    let dir = scratch("profiles");
    let cases: [(Profile, &[&str]); 7] = [
        (Profile::Legacy, &[]),
        (Profile::Single, &[]),
        (Profile::Dual, &[]),
        (Profile::LowData, &[]),
        (Profile::LowDataDual, &[]),
        // Linux cooked capture, fragments of a 1500-byte MTU, two of each swapped.
        (Profile::Legacy, &["--mtu", "1500", "--sll"]),
        (Profile::Dual, &["--mtu", "1500"]),
    ];
    for (k, (profile, extra)) in cases.iter().enumerate() {
        let what = format!("{} {}", profile.name(), extra.join(" "));
        let (pcap, json) = (dir.join(format!("{k}.pcap")), dir.join(format!("{k}.json")));
        let (c, m) = (capture.to_string_lossy().into_owned(), meta.to_string_lossy().into_owned());
        let (p, j) = (pcap.to_string_lossy().into_owned(), json.to_string_lossy().into_owned());
        let mut args = vec!["reencode", &c, &m, profile.name(), &p, &j];
        args.extend_from_slice(extra);
        sdk(&args);
        let info = SensorInfo::read(&json).unwrap_or_else(|e| panic!("{what}: SDK metadata: {e}"));
        assert_eq!(info.profile, *profile, "{what}");
        let (frames, stats) =
            read_capture(&pcap, &std::fs::read(&pcap).expect("pcap"), &info).unwrap_or_else(|e| panic!("{what}: {e}"));
        assert_eq!(stats.lidar_packets, 64, "{what}: {stats:?}");
        if !extra.is_empty() {
            assert_eq!(stats.reassembled, 64, "{what}: {stats:?}");
        }
        compare(&what, &info, &frames, &sdk_frames(&pcap, &json, &dir));
    }
}

#[test]
fn a_ros1_bag_of_ouster_ros_packets_decodes_as_the_sdk_decodes_it() {
    use tjy_graph::bag::ros1::{ros1_bytes, Ros1Bag};
    // An OS-0-128 in the low-data profile, 512 columns: lidar and IMU packets and the
    // sensor's metadata on /os_node0/metadata.
    let path = data().join("512x10_raw.bag");
    let dir = scratch("ros1");
    let bag = Ros1Bag::read(&path).expect("ROS 1 bag");
    let conn = |topic: &str| bag.connections.values().find(|c| c.topic == topic).expect(topic).id;
    let meta = bag.messages_of(conn("/os_node0/metadata")).next().expect("metadata message");
    let text = std::str::from_utf8(ros1_bytes(&meta.data).expect("string")).expect("UTF-8");
    let info = SensorInfo::parse(&path, text).expect("the bag's metadata");
    assert_eq!((info.profile, info.pixels_per_column, info.columns_per_frame), (Profile::LowData, 128, 512));
    let mut dec = tjy_cloud::io::ouster::Decoder::new(&info);
    for m in bag.messages_of(conn("/os_node0/lidar_packets")) {
        dec.push(ros1_bytes(&m.data).expect("packet"), m.time_ns);
    }
    let (frames, stats) = dec.finish(&path).expect("decode");
    assert_eq!((stats.lidar_packets, stats.wrong_size, stats.frames), (32, 0, 1), "{stats:?}");
    let returns = compare("ROS 1 bag", &info, &frames, &sdk_frames(&path, Path::new("-"), &dir));
    assert!(returns > 25_000, "{returns} returns of 65,536 pixels");
}

#[test]
fn frames_become_organised_clouds_with_the_sensors_attributes() {
    let (capture, meta) = real();
    let (first, _, _) = read_frames(&capture, &meta, Returns::First).expect("first");
    let (both, _, _) = read_frames(&capture, &meta, Returns::Both).expect("both");
    let (c, stamp) = &first[0];
    // Captured on 2021-10-28 (the pcap's record time), not the sensor's boot clock.
    assert!((1_635_000_000_000_000_000..1_636_000_000_000_000_000).contains(stamp), "{stamp}");
    let o = c.organised.expect("organised");
    assert_eq!((o.width, o.height, c.len()), (1024, 32, 32_768));
    let names: Vec<&str> = c.extra.iter().map(|e| e.name.as_str()).collect();
    assert_eq!(names, ["t", "ring", "range", "reflectivity", "near_ir"]);
    let ring = &c.extra("ring").expect("ring").values;
    assert_eq!((ring[0], ring[1023], ring[1024], ring[32_767]), (0.0, 0.0, 1.0, 31.0));
    // A point's range is its distance from the beam origin, which sits 27.67 mm off the
    // axis and 36.18 mm above the sensor frame's origin: within 3 cm of |xyz|.
    let range = &c.extra("range").expect("range").values;
    for (p, r) in c.xyz.iter().zip(range) {
        if p[0].is_finite() {
            let d = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            assert!((d - r).abs() < 0.07, "range {r} m, |xyz| {d} m");
        }
    }
    let (b, _) = &both[0];
    assert_eq!(b.len(), 2 * 32_768);
    assert!(b.organised.is_none());
    let ret = &b.extra("return").expect("return").values;
    assert_eq!((ret[0], ret[32_768]), (1.0, 2.0));
}

#[test]
fn wrong_metadata_is_named() {
    let (capture, meta) = real();
    let dir = scratch("bad");
    let text = std::fs::read_to_string(&meta).expect("metadata");
    let write = |name: &str, body: &str| {
        let p = dir.join(name);
        std::fs::write(&p, body).expect("write");
        p
    };
    let err = |p: &Path| -> String {
        match read_frames(&capture, p, Returns::First) {
            Ok(_) => panic!("{} was accepted", p.display()),
            Err(e) => e.to_string(),
        }
    };
    let profile = write("profile.json", &text.replace("RNG19_RFL8_SIG16_NIR16_DUAL", "RNG19_RFL8_SIG16_NIR16_RGB16"));
    let e = err(&profile);
    assert!(e.contains("udp_profile_lidar 'RNG19_RFL8_SIG16_NIR16_RGB16'"), "{e}");
    let other = write("other.json", &text.replace("9599938", "1234567"));
    let e = err(&other);
    assert!(e.contains("another sensor session") && e.contains("9599938") && e.contains("1234567"), "{e}");
    let beams = write("beams.json", &text.replacen("43.88, ", "", 1));
    let e = err(&beams);
    assert!(e.contains("beam_altitude_angles") && e.contains("32 finite numbers"), "{e}");
    let broken = write("broken.json", &text[..text.len() / 2]);
    assert!(matches!(SensorInfo::read(&broken), Err(IoError::BadHeader { .. })));
    let not_capture = write("x.pcap", "not a capture at all");
    let info = SensorInfo::read(&meta).expect("metadata");
    let e = read_capture(&not_capture, b"not a capture at all", &info).expect_err("not a capture").to_string();
    assert!(e.contains("x.pcap") && e.contains("pcap header"), "{e}");
}
