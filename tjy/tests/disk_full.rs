//! The output disk full: `tjy reconstruct` writing into a 1 MiB tmpfs
//! (mounted by the test; root, as scripts/test.sh runs in CI) fail with an error naming
//! the file and the cause, leave no `.part` file behind, and every file left under a
//! final name is whole (the same bytes as the same run on a roomy disk). The reconstructor
//! writes `report.json` last, so a failed run never leaves a report that reads as done.
//! (The fuser's files go through the same `tjy_cloud::io::write_atomic`.)

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

fn tjy() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tjy"))
}

fn truth() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../bags/demo_truth")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tjy_disk_full_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A 1 MiB tmpfs at `dir`, unmounted on drop.
struct SmallDisk(PathBuf);

impl SmallDisk {
    fn mount(dir: &Path) -> Self {
        let s = Command::new("mount").args(["-t", "tmpfs", "-o", "size=1m", "tmpfs"]).arg(dir).status().unwrap();
        assert!(s.success(), "mount tmpfs on {} (this test needs root)", dir.display());
        Self(dir.to_path_buf())
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

/// Every file under `full` is whole (the same bytes as in `roomy`); none is a `.part`.
fn only_whole_files(full: &Path, roomy: &Path) -> Vec<String> {
    let mut names = Vec::new();
    for e in std::fs::read_dir(full).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().into_owned();
        assert!(!name.ends_with(".part"), "temporary file {name} left behind");
        let (a, b) = (std::fs::read(full.join(&name)).unwrap(), std::fs::read(roomy.join(&name)).unwrap());
        assert!(a == b, "{name} under a final name is not whole ({} of {} bytes)", a.len(), b.len());
        names.push(name);
    }
    names.sort();
    names
}

#[test]
fn reconstruct_onto_a_full_disk_names_the_file_and_leaves_nothing_half_written() {
    let input = truth().join("reference_top.ply");
    let roomy = tmp("recon_roomy");
    let o = tjy().args(["reconstruct", "--in"]).arg(&input).arg("--out").arg(&roomy).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(std::fs::metadata(roomy.join("road.obj")).unwrap().len() > 2 << 20, "road.obj must outgrow the small disk");

    let dir = tmp("recon_full");
    let disk = SmallDisk::mount(&dir);
    let o = tjy().args(["reconstruct", "--in"]).arg(&input).arg("--out").arg(&dir).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "a full disk must fail the command");
    assert!(err.contains(&dir.display().to_string()) && err.contains("No space left on device"), "{err}");
    let left = only_whole_files(&dir, &roomy);
    assert!(!left.iter().any(|n| n == "report.json"), "report.json written although the run failed: {left:?}");
    println!("full disk: {err}left (whole): {left:?}");
    drop(disk);
}
