//! Fuzz the raw .bin reader (the first byte picks 3..=6 floats per point) and the
//! SemanticKITTI .label decoder.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Some((&first, rest)) = data.split_first() else { return };
    let columns = 3 + usize::from(first % 4);
    if let Ok(mut c) = tjy_cloud::io::kitti::read_bin(Path::new("fuzz.bin"), rest, columns) {
        assert!(c.check().is_ok());
        let labels = &rest[..(c.len() * 4).min(rest.len())];
        if tjy_cloud::io::kitti::attach_labels(Path::new("fuzz.label"), labels, &mut c).is_ok() {
            assert!(c.check().is_ok());
        }
    }
});
