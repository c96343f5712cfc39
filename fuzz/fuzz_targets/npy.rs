//! Fuzz the .npy reader (as an array, as a cloud, and as labels for a cloud).
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let p = Path::new("fuzz.npy");
    let _ = tjy_cloud::io::npy::read_array(p, data);
    if let Ok(mut c) = tjy_cloud::io::npy::read_cloud(p, data) {
        assert!(c.check().is_ok());
        if tjy_cloud::io::npy::attach_labels(p, data, &mut c).is_ok() {
            assert!(c.check().is_ok());
        }
    }
});
