//! Point-cloud files: one [`read`] for every format, one [`write`] for the writable ones.
//!
//! | format | read | write | module |
//! |---|---|---|---|
//! | LAS/LAZ 1.0–1.4 (incl. COPC), point formats 0–10 | yes | LAS 1.4, point format 6/7/8 | [`las`] |
//! | PCD ascii, binary, binary_compressed | yes | ascii, binary | [`pcd`] |
//! | PLY ascii, binary LE/BE | yes | ascii, binary LE | [`ply`] |
//! | KITTI / nuScenes `.bin`, SemanticKITTI `.label` | yes | no | [`kitti`] |
//! | NumPy `.npy` v1/v2/v3 | yes | no | [`npy`] |
//! | Ouster lidar captures (pcap / pcapng + metadata JSON) | yes, one cloud per frame | no | [`ouster`] |
//!
//! The format is chosen by the file's magic bytes where it has one (`LASF`, `ply`,
//! `\x93NUMPY`, a PCD header keyword), else by the extension (`.bin`).
//!
//! Decisions shared by all readers:
//! - The whole file is read into memory first; the readers parse a byte slice (the
//!   fuzz targets call the same functions). The cloud is larger than the file anyway.
//! - No count from a header is trusted for an allocation: every count is checked against
//!   the bytes the file actually has before anything is reserved, so a header claiming
//!   10^12 points is an [`IoError`], not an out-of-memory abort.
//! - Points whose coordinates are NaN (PCL's invalid pixels of organised clouds) are
//!   **kept**, so the point count always matches the header and organised clouds keep
//!   their grid; [`Cloud::remove_non_finite`] drops them.
//! - A field named `label` of type uint8 is the project label in every format; any
//!   other type of `label` is kept as an extra.

pub(crate) mod columns;
pub mod error;
pub mod kitti;
pub mod las;
pub mod lzf;
pub mod npy;
pub mod ouster;
pub mod pcd;
pub mod ply;
#[cfg(target_os = "linux")]
mod sandbox;
mod text;

pub use error::{At, IoError};

use crate::cloud::Cloud;
use std::path::{Path, PathBuf};

/// The file formats [`read`] knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// LAS or LAZ (COPC is LAZ).
    Las,
    Pcd,
    Ply,
    /// Raw float32 records: KITTI (4 per point) or nuScenes `.pcd.bin` (5 per point).
    Bin,
    Npy,
}

impl Format {
    /// From magic bytes first, then from the extension.
    pub fn detect(path: &Path, head: &[u8]) -> Option<Format> {
        if head.starts_with(b"LASF") {
            return Some(Format::Las);
        }
        if head.starts_with(b"ply\n") || head.starts_with(b"ply\r\n") {
            return Some(Format::Ply);
        }
        if head.starts_with(b"\x93NUMPY") {
            return Some(Format::Npy);
        }
        let ext = extension(path);
        match ext.as_str() {
            "las" | "laz" => Some(Format::Las),
            "pcd" => Some(Format::Pcd),
            "ply" => Some(Format::Ply),
            "bin" => Some(Format::Bin),
            "npy" => Some(Format::Npy),
            _ => {
                let starts_pcd = [&b"# .PCD"[..], b"VERSION", b"FIELDS"].iter().any(|m| head.starts_with(m));
                starts_pcd.then_some(Format::Pcd)
            }
        }
    }
}

/// Lower-case extension of a path ("" when none).
pub(crate) fn extension(path: &Path) -> String {
    path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default()
}

/// Options of [`read_with`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReadOptions {
    /// float32 values per point of a `.bin` file. `None`: 5 for nuScenes sweeps (named
    /// `*.pcd.bin`: x y z intensity ring), else 4 (KITTI: x y z reflectance).
    pub bin_columns: Option<usize>,
    /// Attach SemanticKITTI labels found beside the points: `velodyne/N.bin` →
    /// `labels/N.label` (or `N.label` in the same folder), `points/N.npy` → `labels/N.npy`.
    pub sidecar_labels: bool,
}

impl Default for ReadOptions {
    fn default() -> Self {
        Self { bin_columns: None, sidecar_labels: true }
    }
}

/// Read any supported point-cloud file with the default [`ReadOptions`].
///
/// # Errors
/// [`IoError`] naming the file and what is wrong with it.
pub fn read(path: impl AsRef<Path>) -> Result<Cloud, IoError> {
    read_with(path, &ReadOptions::default())
}

/// Read any supported point-cloud file.
///
/// # Errors
/// [`IoError`]: the file cannot be read, its format is not known, or its content is
/// malformed (the error names the byte offset or line).
pub fn read_with(path: impl AsRef<Path>, opts: &ReadOptions) -> Result<Cloud, IoError> {
    let path = path.as_ref();
    let data = std::fs::read(path).map_err(|error| IoError::Io { path: path.to_path_buf(), error })?;
    let format = Format::detect(path, &data).ok_or_else(|| IoError::UnknownFormat {
        path: path.to_path_buf(),
        extension: extension(path),
        magic: data.iter().take(8).copied().collect(),
    })?;
    let mut cloud = match format {
        Format::Las => las::read_owned(path, data)?,
        Format::Pcd => pcd::read_bytes(path, &data)?,
        Format::Ply => ply::read_bytes(path, &data)?,
        Format::Npy => npy::read_cloud(path, &data)?,
        Format::Bin => {
            let cols = opts.bin_columns.unwrap_or_else(|| kitti::default_columns(path));
            kitti::read_bin(path, &data, cols)?
        }
    };
    if opts.sidecar_labels {
        attach_sidecar_labels(path, format, &mut cloud)?;
    }
    cloud.check().map_err(|error| IoError::Cloud { path: path.to_path_buf(), error })?;
    Ok(cloud)
}

/// `dir/../labels/<stem>.<ext>` when `dir` is named `parent_name`, else `dir/<stem>.<ext>`.
fn sidecar(path: &Path, parent_name: &str, ext: &str) -> Option<PathBuf> {
    let stem = path.file_stem()?;
    let dir = path.parent()?;
    let mut candidates = Vec::new();
    if dir.file_name().is_some_and(|n| n == parent_name) {
        if let Some(up) = dir.parent() {
            candidates.push(up.join("labels").join(stem).with_extension(ext));
        }
    }
    candidates.push(dir.join(stem).with_extension(ext));
    candidates.into_iter().find(|p| p.is_file() && p.as_path() != path)
}

fn attach_sidecar_labels(path: &Path, format: Format, cloud: &mut Cloud) -> Result<(), IoError> {
    let io = |p: &Path, error| IoError::Io { path: p.to_path_buf(), error };
    match format {
        Format::Bin => {
            if let Some(lp) = sidecar(path, "velodyne", "label") {
                let bytes = std::fs::read(&lp).map_err(|e| io(&lp, e))?;
                kitti::attach_labels(&lp, &bytes, cloud)?;
            }
        }
        Format::Npy => {
            if let Some(lp) = sidecar(path, "points", "npy") {
                let bytes = std::fs::read(&lp).map_err(|e| io(&lp, e))?;
                npy::attach_labels(&lp, &bytes, cloud)?;
            }
        }
        _ => {}
    }
    Ok(())
}

/// Text or binary body, for the writers that have both.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Encoding {
    #[default]
    Binary,
    Ascii,
}

/// Write a cloud, the format chosen by the extension: `.ply`, `.pcd` (in `encoding`),
/// `.las`, `.laz`.
///
/// # Errors
/// [`IoError::UnknownFormat`] for another extension, [`IoError::Write`] for a cloud the
/// format cannot hold (LAS and non-finite positions), [`IoError::Io`] on a failed write.
pub fn write(path: impl AsRef<Path>, cloud: &Cloud, encoding: Encoding) -> Result<(), IoError> {
    let path = path.as_ref();
    cloud.check().map_err(|error| IoError::Cloud { path: path.to_path_buf(), error })?;
    let bytes = match extension(path).as_str() {
        "ply" => ply::write_bytes(cloud, encoding),
        "pcd" => pcd::write_bytes(cloud, encoding),
        "las" => las::write_bytes(path, cloud, false)?,
        "laz" => las::write_bytes(path, cloud, true)?,
        other => {
            return Err(IoError::UnknownFormat {
                path: path.to_path_buf(),
                extension: other.to_string(),
                magic: Vec::new(),
            })
        }
    };
    write_atomic(path, &bytes).map_err(|error| IoError::Io { path: path.to_path_buf(), error })
}

/// Writes `bytes` to `path` through a temporary file beside it (`NAME.EXT.part`), synced
/// and renamed, so a failure (a full disk) never leaves a half-written file under the
/// final name; the temporary file is removed on failure.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let tmp = path.with_extension(format!(
        "{}.part",
        path.extension().map(|e| e.to_string_lossy().into_owned()).unwrap_or_default()
    ));
    let res = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res
}
