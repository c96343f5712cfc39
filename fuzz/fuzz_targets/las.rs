//! Fuzz the LAS/LAZ reader: any bytes give a cloud or an IoError, never a panic or an OOM.
//!
//! The laz crate panics on some corrupt streams; `read_bytes` catches those and returns
//! `IoError::Corrupt`. libfuzzer-sys's hook aborts on every panic, caught or not, so the
//! hook here lets panics raised inside the laz crate unwind to that catch; any other
//! panic, and any panic that escapes `read_bytes`, still aborts (a crash).
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(
    init: {
        // The decoder runs in this process: libFuzzer sees coverage only here, and an
        // abort inside it must stay a finding.
        tjy_cloud::io::las::set_decode_in_child(false);
        std::panic::set_hook(Box::new(|info| {
            let in_laz = info.location().is_some_and(|l| l.file().contains("/laz-"));
            if !in_laz {
                eprintln!("{info}");
                std::process::abort();
            }
        }));
    },
    |data: &[u8]| {
        if let Ok(c) = tjy_cloud::io::las::read_bytes(Path::new("fuzz.las"), data) {
            assert!(c.check().is_ok());
        }
    }
);
