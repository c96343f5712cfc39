//! A malformed CDR buffer arriving over DDS (written by a raw DDS writer, as a buggy or
//! hostile peer would) gives the subscriber a named error, is counted, and the next
//! messages still arrive.

use std::time::Duration;
use tjy_graph::transport::dds::{Encoded, PassThrough};
use tjy_graph::{Backend, Event, GraphContext, Qos};
use tjy_msgs::{Header, PointCloud2, RosMessage};

#[test]
fn malformed_cdr_over_dds_is_named_counted_and_skipped() {
    let ctx = GraphContext::with_backend(Backend::Dds);
    let topic = format!("/malformed_raw_{}", std::process::id());
    let node = ctx.node("victim").build().expect("node");
    let mut sub = node.subscriber::<PointCloud2>(&topic, Qos::reliable(10)).expect("subscriber");

    let dp = ctx.dds().expect("dds").participant().clone();
    let qos = rustdds::QosPolicyBuilder::new()
        .reliability(rustdds::policy::Reliability::Reliable { max_blocking_time: rustdds::Duration::from_millis(100) })
        .history(rustdds::policy::History::KeepLast { depth: 10 })
        .build();
    let t = dp
        .create_topic(
            format!("rt{topic}"),
            "sensor_msgs::msg::dds_::PointCloud2_".into(),
            &qos,
            rustdds::TopicKind::NoKey,
        )
        .expect("topic");
    let w = dp
        .create_publisher(&qos)
        .expect("publisher")
        .create_datawriter_no_key::<Encoded, PassThrough>(&t, None)
        .expect("writer");
    std::thread::sleep(Duration::from_secs(2)); // discovery (a raw writer has no match API we use)

    let good = PointCloud2::from_xyzi(Header::new(1_000_000_000, "map"), &[[1.0, 2.0, 3.0, 4.0]]);
    // A header, then a frame_id whose length runs far past the end of the buffer.
    let mut bad = good.to_cdr_body();
    bad[8..12].copy_from_slice(&1_000_000u32.to_le_bytes());
    // A structurally valid cloud whose layout is inconsistent.
    let mut inconsistent = good.clone();
    inconsistent.width = 5;
    for body in [bad, inconsistent.to_cdr_body(), good.to_cdr_body()] {
        w.write(Encoded(rustdds::bytes::Bytes::from(body)), None).expect("write");
    }

    let mut events = Vec::new();
    while events.len() < 3 {
        match sub.next_event(Duration::from_secs(20)).expect("recv") {
            Some(Event::Message(s)) => events.push(format!("ok {}", s.view().len())),
            Some(Event::Malformed(m)) => events.push(m.to_string()),
            None => break,
        }
    }
    assert_eq!(events.len(), 3, "{events:?}");
    assert!(events[0].contains("PointCloud2.header.frame_id") && events[0].contains("truncated"), "{events:?}");
    assert!(events[1].contains("row_step") || events[1].contains("data length"), "{events:?}");
    assert_eq!(events[2], "ok 1");
    assert_eq!((sub.stats().received, sub.stats().malformed), (1, 2));
}
