//! Inputs as a real graph delivers them: topics interleaved differently, duplicates,
//! late messages, gaps and invalid values. The output depends on the stamps only, and
//! every dropped input is counted under its reason.

use std::path::PathBuf;
use tjy_lidar_ingest::geo::MapOrigin;
use tjy_lidar_ingest::offline::{self, DriveInput, Topics};
use tjy_lidar_ingest::{GeoPoint, IngestConfig};

fn repo() -> PathBuf {
    tjy_graph::testing::workspace_root()
}

fn cfg() -> IngestConfig {
    IngestConfig {
        map_origin: Some(MapOrigin { latitude_deg: 31.2865, longitude_deg: 121.215, altitude_m: 4.0 }),
        ..IngestConfig::default()
    }
}

fn inputs() -> Vec<DriveInput> {
    let (i, bad) = offline::read_drive(&repo().join("bags/demo_drive"), &Topics::default()).expect("bag");
    assert!(bad.is_empty());
    i
}

fn stream(m: &DriveInput) -> u8 {
    match m {
        DriveInput::Scan(k, _) => 10 + k,
        DriveInput::Fix(_) => 1,
        DriveInput::Imu(_) => 2,
        DriveInput::Odom(_) => 3,
        DriveInput::Tf(_) => 4,
    }
}

fn run(inputs: &[DriveInput]) -> (Vec<GeoPoint>, tjy_lidar_ingest::IngestStats) {
    let mut points = Vec::new();
    let core = offline::run(inputs, cfg(), |t| points.extend(t.points)).expect("run");
    (points, core.stats())
}

/// Each topic keeps its order, but the topics arrive interleaved differently (as two
/// transports would deliver them): the same points, bit for bit.
#[test]
fn interleaving_of_topics_does_not_change_the_output() {
    let base = inputs();
    let (want, _) = run(&base);
    // Each topic delayed by its own latency (0 to 300 ms, as different publishers,
    // transports and queue depths give), each topic still in order.
    let delay_ms = |m: &DriveInput| match stream(m) {
        1 => 250,
        2 => 0,
        3 => 120,
        4 => 0,
        s => 60 * i64::from(s - 9),
    };
    let stamp = |m: &DriveInput| match m {
        DriveInput::Scan(_, x) => x.header.stamp.as_nanos(),
        DriveInput::Fix(x) => x.header.stamp.as_nanos(),
        DriveInput::Imu(x) => x.header.stamp.as_nanos(),
        DriveInput::Odom(x) => x.header.stamp.as_nanos(),
        DriveInput::Tf(_) => i64::MIN,
    };
    let mut shuffled = base.clone();
    shuffled.sort_by_key(|m| stamp(m).saturating_add(delay_ms(m) * 1_000_000));
    let (got, _) = run(&shuffled);
    assert!(got == want, "interleaved delivery changed the output ({} vs {} points)", got.len(), want.len());
}

#[test]
fn duplicates_are_dropped_and_counted() {
    let base = inputs();
    let (want, _) = run(&base);
    let mut dup = Vec::new();
    let mut n = 0u64;
    for (i, m) in base.iter().enumerate() {
        dup.push(m.clone());
        if i % 10 == 5 && !matches!(m, DriveInput::Tf(_)) {
            dup.push(m.clone());
            n += 1;
        }
    }
    let (got, st) = run(&dup);
    assert_eq!(st.dropped.get("duplicate").copied(), Some(n), "{st:?}");
    assert!(got == want, "duplicates changed the output");
}

#[test]
fn late_invalid_and_missing_inputs_are_counted_and_the_run_completes() {
    let mut v = inputs();
    // A GNSS fix re-sent 3 s after its time: late.
    let late = v.iter().find_map(|m| if let DriveInput::Fix(f) = m { Some(f.clone()) } else { None }).expect("fix");
    let at = v.len() / 2;
    v.insert(at, DriveInput::Fix(late));
    // A scan with a non-finite angle increment, an IMU sample with NaN.
    let mut bad_scan =
        v.iter().find_map(|m| if let DriveInput::Scan(_, s) = m { Some(s.clone()) } else { None }).expect("scan");
    bad_scan.angle_increment = f32::NAN;
    v.insert(at + 1, DriveInput::Scan(0, bad_scan));
    let mut bad_imu =
        v.iter().find_map(|m| if let DriveInput::Imu(i) = m { Some(i.clone()) } else { None }).expect("imu");
    bad_imu.linear_acceleration.x = f64::NAN;
    bad_imu.header.stamp = tjy_msgs::Time::from_nanos(bad_imu.header.stamp.as_nanos() + 1);
    v.insert(at + 2, DriveInput::Imu(bad_imu));
    // Every third IMU sample of one second lost (the filter bridges the gaps).
    let mut k = 0;
    v.retain(|m| {
        if let DriveInput::Imu(i) = m {
            let t = i.header.stamp.as_nanos() - 1_700_000_000_000_000_000;
            if (5_000_000_000..6_000_000_000).contains(&t) {
                k += 1;
                return k % 3 != 0;
            }
        }
        true
    });
    let (got, st) = run(&v);
    assert_eq!(st.dropped.get("late").copied(), Some(1), "{st:?}");
    assert_eq!(st.dropped.get("invalid").copied(), Some(2), "{st:?}");
    assert!(got.len() > 360_000, "{} points", got.len());
}
