//! Bags written by `BagWriter` are read by independent readers: rosbags' `AnyReader`
//! (which needs profile `ros2`, `ros2msg` schemas and `metadata.yaml`) decodes every
//! message to the values written, and our own reader agrees from summary and from scan.

use std::path::PathBuf;
use tjy_graph::bag::{info, BagCompression, BagOptions, BagWriter};
use tjy_msgs::{Header, NavSatFix, PointCloud2, RosMessage, TFMessage, TransformStamped};

fn python() -> PathBuf {
    tjy_graph::testing::peer_python()
}

fn write_bag(compression: BagCompression, split_bytes: u64) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tjy_bagw_{}_{compression:?}_{split_bytes}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let mut w = BagWriter::create(
        &dir,
        BagOptions { compression, chunk_bytes: 64 << 10, split_bytes, ..BagOptions::default() },
    )
    .expect("create");
    for i in 0..30u32 {
        let t = 1_700_000_000_000_000_000 + u64::from(i) * 100_000_000;
        let pts: Vec<[f32; 4]> = (0..500).map(|k| [k as f32, i as f32, 0.5, (k % 7) as f32]).collect();
        let c = PointCloud2::from_xyzi(Header::new(t as i64, "map"), &pts);
        w.write("/lidar/cloud", PointCloud2::DESCRIPTOR, t, &c.to_cdr()).expect("write");
        let f =
            NavSatFix { header: Header::new(t as i64, "gnss"), latitude: 31.0 + f64::from(i), ..Default::default() };
        w.write("/ips2/gnss/fix", NavSatFix::DESCRIPTOR, t, &f.to_cdr()).expect("write");
        if i % 10 == 0 {
            let tf = TFMessage {
                transforms: vec![TransformStamped { child_frame_id: format!("f{i}"), ..Default::default() }],
            };
            w.write("/tf", TFMessage::DESCRIPTOR, t, &tf.to_cdr()).expect("write");
        }
    }
    w.finish().expect("finish")
}

#[test]
fn rosbags_reads_what_we_record() {
    for (comp, split) in [(BagCompression::Zstd, 0), (BagCompression::Lz4, 200_000), (BagCompression::None, 0)] {
        let dir = write_bag(comp, split);
        let script = r#"
import sys, json
from pathlib import Path
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
out = {"count": {}, "lat": [], "width": [], "child": []}
with AnyReader([Path(sys.argv[1])], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
    for conn, t, raw in r.messages():
        m = r.deserialize(raw, conn.msgtype)
        out["count"][conn.topic] = out["count"].get(conn.topic, 0) + 1
        if conn.topic == "/ips2/gnss/fix": out["lat"].append(m.latitude)
        if conn.topic == "/lidar/cloud": out["width"].append(int(m.width))
        if conn.topic == "/tf": out["child"].append(m.transforms[0].child_frame_id)
print(json.dumps(out))
"#;
        let out = std::process::Command::new(python()).arg("-c").arg(script).arg(&dir).output().expect("rosbags");
        assert!(out.status.success(), "{comp:?}: {}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
        assert_eq!(v["count"]["/lidar/cloud"], 30, "{comp:?} {v}");
        assert_eq!(v["count"]["/ips2/gnss/fix"], 30);
        assert_eq!(v["count"]["/tf"], 3);
        let lats: Vec<f64> = v["lat"].as_array().expect("lat").iter().filter_map(|x| x.as_f64()).collect();
        assert_eq!(lats, (0..30).map(|i| 31.0 + f64::from(i)).collect::<Vec<_>>());
        assert!(v["width"].as_array().expect("w").iter().all(|w| w == 500));
        assert_eq!(v["child"], serde_json::json!(["f0", "f10", "f20"]));

        let files = std::fs::read_dir(&dir)
            .expect("dir")
            .filter(|e| e.as_ref().is_ok_and(|e| e.path().extension().is_some_and(|x| x == "mcap")))
            .count();
        assert_eq!(files > 1, split > 0, "{comp:?}: {files} files");
        for verify in [false, true] {
            let i = info(&dir, verify).expect("info");
            assert_eq!(i.message_count, 63, "{comp:?} scan={verify}");
            assert!(i.damaged.is_empty());
            assert_eq!(i.duration_ns, 29 * 100_000_000);
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
