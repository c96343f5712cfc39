//! The `tjy_segmenter` node in a graph (inproc): a tile in, the same tile out with
//! `label` + `confidence`, identical to the offline inference of the same model; an
//! unusable cloud is skipped and the node keeps going.

// A failed unwrap in a test is a failed test.
#![allow(clippy::unwrap_used)]

use burn::tensor::Device;
use std::time::{Duration, Instant};
use tjy_cloud::{from_pointcloud2, to_pointcloud2, Cloud, XyzType};
use tjy_graph::launch::{self, Stop};
use tjy_graph::Qos;
use tjy_msgs::{CloudLayout, Header, PointCloud2, Time};
use tjy_segmenter::config::NetConfig;
use tjy_segmenter::{infer, save_model, InferOptions, Prepared, TjyRoadNet};

fn cloud(n: usize) -> Cloud {
    let xyz = (0..n)
        .map(|i| {
            let a = i as f64 * 0.37;
            [a.sin() * 10.0, (i as f64 * 0.011) % 20.0, if i % 3 == 0 { a.cos() * 3.0 + 3.0 } else { 0.01 * a.sin() }]
        })
        .collect();
    let mut c = Cloud::from_xyz(xyz);
    c.intensity = Some((0..n).map(|i| (i % 97) as f32).collect());
    c
}

#[test]
fn labels_tiles_like_offline_inference_and_survives_bad_input() {
    let dir = std::env::temp_dir().join(format!("tjy_seg_node_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = NetConfig { k: 8, msns_k: vec![4, 8], dilations: vec![2, 3], ..NetConfig::laser(7) }.scaled(0.25);
    let device = Device::flex();
    device.seed(5);
    let model = TjyRoadNet::new(&cfg, &device);
    let base = dir.join("m");
    save_model(&model, &cfg, &base).unwrap();

    let text = format!(
        "transport: inproc\ncomposition: single_process\nnodes:\n  - node: tjy_segmenter\n    name: seg\n    params:\n      \
         streams: [{{ input: /t/in, output: /t/out, model: {} }}]\n      points: 512\n      batch: 2\n",
        serde_json::to_string(&base.display().to_string()).unwrap()
    );
    let kinds = [tjy_segmenter::node::kind()];
    let l = launch::parse(&dir.join("seg.launch.yaml"), &text, &kinds).unwrap();
    let ctx = l.context();
    let stop = Stop::new();
    let node_ctx = ctx.clone();
    let node_stop = stop.clone();
    let resolved = l.nodes[0].clone();
    let kind = kinds[0];
    let h = std::thread::spawn(move || launch::run_single_node(&kind, &resolved, &node_ctx, &node_stop));

    let me = ctx.node("tester").build().unwrap();
    let publ = me.publisher::<PointCloud2>("/t/in", Qos::reliable(16)).unwrap();
    let mut sub = me.subscriber::<PointCloud2>("/t/out", Qos::reliable(16)).unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while publ.subscriber_count() < 1 {
        assert!(Instant::now() < deadline, "node never subscribed");
        std::thread::sleep(Duration::from_millis(20));
    }
    // Unusable: no x/y/z fields.
    let mut bad =
        CloudLayout::new().with("intensity", tjy_msgs::PointField::FLOAT32, 1).zeroed_cloud(Header::default(), 10);
    bad.header.frame_id = "map".into();
    publ.publish(bad).unwrap();
    let c = cloud(1500);
    let header = Header { stamp: Time { sec: 12, nanosec: 5 }, frame_id: "map".into() };
    publ.publish(to_pointcloud2(&c, header.clone(), XyzType::F32)).unwrap();
    let got = sub.recv_timeout(Duration::from_secs(60)).unwrap().expect("a labelled tile").into_owned();
    stop.stop();
    let rep = h.join().unwrap();
    assert_eq!(rep.last_exit, "ok");

    assert_eq!(got.header, header);
    let out = from_pointcloud2(&got).unwrap();
    assert_eq!(out.len(), c.len());
    let conf = out.extra("confidence").expect("confidence field");
    assert!(conf.values.iter().all(|&v| (0.0..=1.0).contains(&v)));
    // Offline, the same model on the same (float32) points gives the same labels.
    let sent = from_pointcloud2(&to_pointcloud2(&c, header, XyzType::F32)).unwrap();
    let offline = infer(
        &model,
        &cfg,
        &Prepared::new(&sent, 7),
        &InferOptions { points: 512, batch: 2, min_votes: 1, seed: 0, ..Default::default() },
        &device,
    );
    assert_eq!(out.label.as_ref().unwrap(), &offline.labels);
    let _ = std::fs::remove_dir_all(&dir);
}
