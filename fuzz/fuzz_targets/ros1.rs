//! Fuzz the ROS 1 bag reader, both ways in: the whole-file parser and the streaming
//! reader (over the same bytes through a `Cursor`). Besides never panicking or
//! allocating past the input's bounds, the two must agree: the same connections and
//! messages, or an error of the same kind at the same byte.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;
use tjy_graph::bag::ros1::{Ros1Bag, Ros1Error, Ros1Message};

fn kind(e: &Ros1Error) -> (u8, u64) {
    match e {
        Ros1Error::Io { .. } => (0, 0),
        Ros1Error::NotABag { .. } => (1, 0),
        Ros1Error::Corrupt { at, .. } => (2, *at),
        Ros1Error::Compression { at, .. } => (3, *at),
    }
}

fuzz_target!(|data: &[u8]| {
    // Most inputs should start as a bag does: the magic line is prepended unless the
    // first byte asks for the input as it is.
    let owned;
    let bytes = match data.split_first() {
        Some((&0xff, rest)) => rest,
        Some((_, rest)) => {
            owned = [&b"#ROSBAG V2.0\n"[..], rest].concat();
            &owned[..]
        }
        None => data,
    };
    let p = Path::new("fuzz.bag");
    let whole = Ros1Bag::parse(p, bytes);
    let mut streamed = Vec::new();
    let conns = Ros1Bag::stream_from(p, std::io::Cursor::new(bytes), bytes.len() as u64, &mut |conns, conn, time_ns, d| {
        let _ = conns.get(&conn);
        streamed.push(Ros1Message { conn, time_ns, data: d.to_vec() });
        std::ops::ControlFlow::Continue(())
    });
    match (whole, conns) {
        (Ok(b), Ok(c)) => {
            assert_eq!(b.connections, c);
            assert_eq!(b.messages, streamed);
        }
        (Err(a), Err(b)) => assert_eq!(kind(&a), kind(&b), "whole: {a}; streamed: {b}"),
        (a, b) => panic!("whole: {:?}; streamed: {:?}", a.map(|b| b.messages.len()), b.map(|c| c.len())),
    }
});
