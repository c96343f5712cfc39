//! Fuzz the Ouster capture and metadata readers: any bytes give frames or an IoError,
//! never a panic or an OOM. The first byte picks what the rest is: metadata JSON (bit 7
//! set), or a capture decoded with a small sensor of the profile `byte % 5` (8 beams, 32
//! columns, 4 per packet, so that short inputs can hold whole lidar packets).
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;
use tjy_cloud::io::ouster::{frame_cloud, read_capture, Profile, SensorInfo};

const PROFILES: [Profile; 5] = [Profile::Legacy, Profile::Single, Profile::Dual, Profile::LowData, Profile::LowDataDual];

fuzz_target!(|data: &[u8]| {
    let Some((&pick, rest)) = data.split_first() else { return };
    if pick & 0x80 != 0 {
        if let Ok(text) = std::str::from_utf8(rest) {
            let _ = SensorInfo::parse(Path::new("fuzz.json"), text);
        }
        return;
    }
    let info = SensorInfo {
        prod_line: "fuzz".into(),
        prod_sn: (pick & 0x40 != 0).then_some(7),
        init_id: (pick & 0x20 != 0).then_some(9),
        profile: PROFILES[usize::from(pick) % 5],
        pixels_per_column: 8,
        columns_per_packet: 4,
        columns_per_frame: 32,
        column_window: if pick & 0x10 != 0 { (28, 3) } else { (0, 31) },
        udp_port_lidar: (pick & 0x08 != 0).then_some(7502),
        beam_altitude_deg: (0..8).map(|i| 20.0 - 5.0 * f64::from(i)).collect(),
        beam_azimuth_deg: vec![-3.0; 8],
        beam_to_lidar: [1.0, 0.0, 0.0, 27.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        lidar_to_sensor: [-1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 36.0, 0.0, 0.0, 0.0, 1.0],
    };
    if let Ok((frames, _)) = read_capture(Path::new("fuzz.pcap"), rest, &info) {
        let lut = info.xyz_lut();
        for f in &frames {
            for returns in [tjy_cloud::io::ouster::Returns::First, tjy_cloud::io::ouster::Returns::Both] {
                assert!(frame_cloud(f, &lut, returns).check().is_ok());
            }
        }
    }
});
