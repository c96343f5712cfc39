//! Fuzz the pcd reader: any bytes give a cloud or an IoError, never a panic or an OOM.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    if let Ok(c) = tjy_cloud::io::pcd::read_bytes(Path::new("fuzz.pcd"), data) {
        assert!(c.check().is_ok());
    }
});
