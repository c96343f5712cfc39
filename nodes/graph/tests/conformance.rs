//! One transport conformance suite, run against dds, iceoryx2 and inproc: order, no loss
//! under reliable QoS, payloads up to 16 MB, several subscribers, late joiners
//! (transient local and volatile), publisher restart, malformed messages.
//!
//! Publisher and subscribers run in their own threads with their own nodes, as separate
//! nodes of a graph would.

use std::sync::atomic::{AtomicU32, Ordering};
use std::thread;
use std::time::Duration;
use tjy_graph::{Backend, Event, GraphContext, Qos};
use tjy_msgs::{CloudLayout, Header, PointCloud2};

const WAIT: Duration = Duration::from_secs(20);

static NEXT: AtomicU32 = AtomicU32::new(0);

/// A context of its own for each test: its own shm domain, so tests never meet.
fn context(backend: Backend, test: &str) -> (GraphContext, String) {
    let n = NEXT.fetch_add(1, Ordering::SeqCst);
    let domain = format!("c{}_{}_{}", std::process::id(), n, test);
    let ctx = GraphContext::builder().backend(backend).shm_domain(&domain).build();
    (ctx, format!("/conformance/{test}_{n}_{}", std::process::id()))
}

/// Remove the test's shared-memory files (its nodes are gone by now).
fn cleanup(ctx: &GraphContext) {
    tjy_graph::transport::shm::remove_domain_files(ctx.shm_domain());
}

/// Cloud `i` of `n` points with deterministic, index-dependent bytes.
fn cloud(i: u32, n: usize) -> PointCloud2 {
    let mut c = CloudLayout::xyzi().zeroed_cloud(Header::new(i64::from(i) * 1_000_000_000 + 7, "map"), n);
    for (j, b) in c.data.iter_mut().enumerate() {
        *b = ((j as u64 * 31 + u64::from(i)) % 251) as u8;
    }
    c
}

/// Receive `count` clouds, returning (stamp seconds, whether bytes matched `cloud(i, n)`).
fn receive(
    ctx: &GraphContext,
    name: &str,
    topic: &str,
    qos: Qos,
    count: usize,
    ready: std::sync::mpsc::Sender<()>,
) -> thread::JoinHandle<Vec<(i32, bool)>> {
    receive_stalling(ctx, name, topic, qos, count, ready, Duration::ZERO, None)
}

/// Receive until the cloud stamped `last` (seconds) arrives, however many come before it.
fn receive_until(
    ctx: &GraphContext,
    name: &str,
    topic: &str,
    qos: Qos,
    last: i32,
    ready: std::sync::mpsc::Sender<()>,
) -> thread::JoinHandle<Vec<(i32, bool)>> {
    receive_stalling(ctx, name, topic, qos, usize::MAX, ready, Duration::ZERO, Some(last))
}

/// As `receive`, but the subscriber stops taking messages for `stall` after the first
/// one, as a node busy with a heavy callback (or descheduled on a loaded host) would;
/// it stops early once the cloud stamped `last` arrives.
#[allow(clippy::too_many_arguments)]
fn receive_stalling(
    ctx: &GraphContext,
    name: &str,
    topic: &str,
    qos: Qos,
    count: usize,
    ready: std::sync::mpsc::Sender<()>,
    stall: Duration,
    last: Option<i32>,
) -> thread::JoinHandle<Vec<(i32, bool)>> {
    let (ctx, name, topic) = (ctx.clone(), name.to_string(), topic.to_string());
    thread::spawn(move || {
        let node = ctx.node(&name).build().expect("node");
        let mut sub = node.subscriber::<PointCloud2>(&topic, qos).expect("subscriber");
        ready.send(()).ok();
        let mut got = Vec::new();
        while got.len() < count {
            let Some(s) = sub.recv_timeout(WAIT).expect("recv") else {
                break;
            };
            let v = s.view();
            let i = v.header().stamp.sec;
            let expect = cloud(i as u32, v.len());
            got.push((i, v.data == expect.data.as_slice() && v.meta.fields == expect.fields));
            if got.len() == 1 && !stall.is_zero() {
                thread::sleep(stall);
            }
            if last == Some(i) {
                break;
            }
        }
        got
    })
}

fn expect_in_order(got: &[(i32, bool)], want: impl IntoIterator<Item = i32>) {
    let want: Vec<i32> = want.into_iter().collect();
    let ids: Vec<i32> = got.iter().map(|g| g.0).collect();
    assert_eq!(ids, want, "sequence of received messages");
    assert!(got.iter().all(|g| g.1), "every payload byte-identical");
}

/// Publish `n` clouds as fast as possible to one reliable subscriber that stalls for
/// `stall` after the first: every one arrives, in order, byte for byte.
fn burst(backend: Backend, tag: &str, n: u32, stall: Duration) {
    let (ctx, topic) = context(backend, tag);
    let (tx, rx) = std::sync::mpsc::channel();
    let h = receive_stalling(&ctx, "sub", &topic, Qos::reliable(10), n as usize, tx, stall, None);
    rx.recv().ok();
    let node = ctx.node("pub").build().expect("node");
    let p = node.publisher::<PointCloud2>(&topic, Qos::reliable(10)).expect("publisher");
    assert!(p.wait_for_subscribers(1, WAIT), "subscriber matched");
    for i in 0..n {
        p.publish(cloud(i, 1000)).expect("publish");
    }
    let got = h.join().expect("subscriber thread");
    expect_in_order(&got, 0..n as i32);
    cleanup(&ctx);
}

fn order_and_no_loss(backend: Backend) {
    burst(backend, "order", 200, Duration::ZERO);
}

/// Reliable delivery survives a subscriber that stops taking messages while a burst of
/// 300 arrives (the publisher outruns it by far more than `depth`).
fn slow_subscriber_loses_nothing(backend: Backend) {
    burst(backend, "slow", 300, Duration::from_millis(1500));
}

fn large_payloads(backend: Backend) {
    let (ctx, topic) = context(backend, "large");
    let sizes = [1usize, 1_000, 100_000, 1_000_000]; // 16 B .. 16 MB
    let (tx, rx) = std::sync::mpsc::channel();
    let h = receive(&ctx, "sub", &topic, Qos::reliable(4), sizes.len(), tx);
    rx.recv().ok();
    let node = ctx.node("pub").build().expect("node");
    let p = node.publisher::<PointCloud2>(&topic, Qos::reliable(4)).expect("publisher");
    assert!(p.wait_for_subscribers(1, WAIT));
    for (i, n) in sizes.iter().enumerate() {
        p.publish(cloud(i as u32, *n)).expect("publish");
    }
    let got = h.join().expect("subscriber thread");
    expect_in_order(&got, 0..sizes.len() as i32);
    cleanup(&ctx);
}

fn several_subscribers(backend: Backend) {
    let (ctx, topic) = context(backend, "multi");
    let (tx, rx) = std::sync::mpsc::channel();
    let hs: Vec<_> =
        (0..3).map(|k| receive(&ctx, &format!("sub{k}"), &topic, Qos::reliable(10), 50, tx.clone())).collect();
    for _ in 0..3 {
        rx.recv().ok();
    }
    let node = ctx.node("pub").build().expect("node");
    let p = node.publisher::<PointCloud2>(&topic, Qos::reliable(10)).expect("publisher");
    assert!(p.wait_for_subscribers(3, WAIT));
    for i in 0..50 {
        p.publish(cloud(i, 5000)).expect("publish");
    }
    for h in hs {
        expect_in_order(&h.join().expect("subscriber thread"), 0..50);
    }
    cleanup(&ctx);
}

/// A late joiner on a latched topic (depth 3) gets the last 3 messages, then the live
/// one. Over DDS it may get some older ones before them, in order: RustDDS trims a
/// durable writer's history only in its cache cleaning every 6 s (see
/// `transport::dds::writer_qos`; `dds_latched_history_is_bounded` checks the bound).
/// A cleaning that runs while the history is on its way (a loaded host stretches the
/// test past 6 s) sends a GAP for what it trimmed, so the older ones need not be
/// contiguous: `[0, 2, 3, 4, 5]` is what KEEP_LAST promises, `[0, 2, 4, 5]` is not.
fn late_joiner_transient_local(backend: Backend) {
    let (ctx, topic) = context(backend, "latched");
    let node = ctx.node("pub").build().expect("node");
    let p = node.publisher::<PointCloud2>(&topic, Qos::transient_local(3)).expect("publisher");
    for i in 0..5 {
        p.publish(cloud(i, 100)).expect("publish");
    }
    let (tx, rx) = std::sync::mpsc::channel();
    // Until the live message: a joiner that got all of the history and left at once would
    // be gone before the publisher saw it matched.
    let h = receive_until(&ctx, "late", &topic, Qos::transient_local(3), 5, tx);
    rx.recv().ok();
    assert!(p.wait_for_subscribers(1, WAIT));
    // Let the history arrive before the live message, so the order is defined.
    thread::sleep(Duration::from_millis(500));
    p.publish(cloud(5, 100)).expect("publish");
    let got = h.join().expect("subscriber thread");
    if backend == Backend::Dds {
        let ids: Vec<i32> = got.iter().map(|g| g.0).collect();
        let older = ids.len().saturating_sub(4);
        assert!(ids[..older].iter().all(|i| (0..2).contains(i)), "older history is 0 or 1: {ids:?}");
        assert!(ids[..older].windows(2).all(|w| w[0] < w[1]), "older history in order: {ids:?}");
        let mut want: Vec<i32> = ids[..older].to_vec();
        want.extend([2, 3, 4, 5]);
        expect_in_order(&got, want);
    } else {
        expect_in_order(&got, [2, 3, 4, 5]);
    }
    cleanup(&ctx);
}

/// DDS: a latched writer that never had a reader keeps only its depth (and, RustDDS's
/// cleaning keeping `max_samples + 1`, one more) once its cache cleaning (every 6 s) has
/// run; before `writer_qos` it handed a late joiner every sample (up to 8,192).
#[test]
fn dds_latched_history_is_bounded() {
    let (ctx, topic) = context(Backend::Dds, "latched_bounded");
    let node = ctx.node("pub").build().expect("node");
    let p = node.publisher::<PointCloud2>(&topic, Qos::transient_local(3)).expect("publisher");
    for i in 0..20 {
        p.publish(cloud(i, 100)).expect("publish");
    }
    // The writer's first cleaning is 6 s after it was created.
    thread::sleep(Duration::from_secs(8));
    let (tx, rx) = std::sync::mpsc::channel();
    let h = receive_until(&ctx, "late", &topic, Qos::transient_local(3), 20, tx);
    rx.recv().ok();
    assert!(p.wait_for_subscribers(1, WAIT));
    thread::sleep(Duration::from_millis(500));
    p.publish(cloud(20, 100)).expect("publish");
    let got = h.join().expect("subscriber thread");
    let first = got.first().map_or(-1, |g| g.0);
    assert!((16..=17).contains(&first), "history starts at {first} (17 or one older expected): {got:?}");
    expect_in_order(&got, first..=20);
    cleanup(&ctx);
}

/// A latched topic's publisher that never sends again (a fuser after its one fusion,
/// waiting for input) still hands its history to a subscriber that joins later (a
/// respawned reconstructor).
fn late_joiner_gets_history_without_another_send(backend: Backend) {
    let (ctx, topic) = context(backend, "latched_idle");
    let node = ctx.node("pub").build().expect("node");
    let p = node.publisher::<PointCloud2>(&topic, Qos::transient_local(3)).expect("publisher");
    let mut input = node.subscriber::<PointCloud2>(&format!("{topic}_input"), Qos::reliable(10)).expect("subscriber");
    for i in 0..3 {
        p.publish(cloud(i, 100)).expect("publish");
    }
    let (tx, rx) = std::sync::mpsc::channel();
    let h = receive(&ctx, "late", &topic, Qos::transient_local(3), 3, tx);
    rx.recv().ok();
    while !h.is_finished() {
        let _ = input.recv_timeout(Duration::from_millis(20)).expect("recv");
    }
    expect_in_order(&h.join().expect("subscriber thread"), 0..3);
    cleanup(&ctx);
}

fn late_joiner_volatile(backend: Backend) {
    let (ctx, topic) = context(backend, "volatile");
    let node = ctx.node("pub").build().expect("node");
    let p = node.publisher::<PointCloud2>(&topic, Qos::reliable(10)).expect("publisher");
    for i in 0..5 {
        p.publish(cloud(i, 100)).expect("publish");
    }
    let (tx, rx) = std::sync::mpsc::channel();
    let h = receive(&ctx, "late", &topic, Qos::reliable(10), 3, tx);
    rx.recv().ok();
    assert!(p.wait_for_subscribers(1, WAIT));
    thread::sleep(Duration::from_millis(200));
    for i in 5..8 {
        p.publish(cloud(i, 100)).expect("publish");
    }
    expect_in_order(&h.join().expect("subscriber thread"), 5..8);
    cleanup(&ctx);
}

fn publisher_restart(backend: Backend) {
    let (ctx, topic) = context(backend, "restart");
    let (tx, rx) = std::sync::mpsc::channel();
    let h = receive(&ctx, "sub", &topic, Qos::reliable(10), 10, tx);
    rx.recv().ok();
    for round in 0..2u32 {
        let node = ctx.node(&format!("pub{round}")).build().expect("node");
        let p = node.publisher::<PointCloud2>(&topic, Qos::reliable(10)).expect("publisher");
        assert!(p.wait_for_subscribers(1, WAIT));
        for i in 0..5 {
            p.publish(cloud(round * 5 + i, 1000)).expect("publish");
        }
        // A reliable publisher that goes away must first get its samples acknowledged.
        thread::sleep(Duration::from_millis(500));
    }
    expect_in_order(&h.join().expect("subscriber thread"), 0..10);
    cleanup(&ctx);
}

fn malformed_cloud_is_counted_and_skipped(backend: Backend) {
    let (ctx, topic) = context(backend, "malformed");
    let (tx, rx) = std::sync::mpsc::channel();
    let c2 = ctx.clone();
    let t2 = topic.clone();
    let h = thread::spawn(move || {
        let node = c2.node("sub").build().expect("node");
        let mut sub = node.subscriber::<PointCloud2>(&t2, Qos::reliable(10)).expect("subscriber");
        tx.send(()).ok();
        let mut events = Vec::new();
        while events.len() < 3 {
            match sub.next_event(WAIT).expect("recv") {
                Some(Event::Message(s)) => events.push(format!("ok {}", s.view().header().stamp.sec)),
                Some(Event::Malformed(m)) => events.push(format!("bad {}", m.why)),
                None => break,
            }
        }
        (events, sub.stats())
    });
    rx.recv().ok();
    let node = ctx.node("pub").build().expect("node");
    let p = node.publisher::<PointCloud2>(&topic, Qos::reliable(10)).expect("publisher");
    assert!(p.wait_for_subscribers(1, WAIT));
    p.publish(cloud(1, 10)).expect("publish");
    let mut bad = cloud(2, 10);
    bad.row_step += 16; // data no longer row_step * height
    p.publish(bad).expect("publish");
    p.publish(cloud(3, 10)).expect("publish");
    let (events, stats) = h.join().expect("subscriber thread");
    assert_eq!(events.len(), 3, "{events:?}");
    assert_eq!(events[0], "ok 1");
    assert!(events[1].starts_with("bad ") && events[1].contains("data length"), "{events:?}");
    assert_eq!(events[2], "ok 3");
    assert_eq!((stats.received, stats.malformed), (2, 1));
    cleanup(&ctx);
}

macro_rules! suite {
    ($m:ident, $b:expr) => {
        mod $m {
            use super::*;
            #[test]
            fn order_and_no_loss() {
                super::order_and_no_loss($b)
            }
            #[test]
            fn slow_subscriber_loses_nothing() {
                super::slow_subscriber_loses_nothing($b)
            }
            #[test]
            fn large_payloads() {
                super::large_payloads($b)
            }
            #[test]
            fn several_subscribers() {
                super::several_subscribers($b)
            }
            #[test]
            fn late_joiner_transient_local() {
                super::late_joiner_transient_local($b)
            }
            #[test]
            fn late_joiner_gets_history_without_another_send() {
                super::late_joiner_gets_history_without_another_send($b)
            }
            #[test]
            fn late_joiner_volatile() {
                super::late_joiner_volatile($b)
            }
            #[test]
            fn publisher_restart() {
                super::publisher_restart($b)
            }
            #[test]
            fn malformed_cloud_is_counted_and_skipped() {
                super::malformed_cloud_is_counted_and_skipped($b)
            }
        }
    };
}

suite!(dds, Backend::Dds);
suite!(iceoryx2, Backend::Iceoryx2);
suite!(inproc, Backend::Inproc);
