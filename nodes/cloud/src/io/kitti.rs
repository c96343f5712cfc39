//! Raw float32 scans: KITTI / SemanticKITTI `.bin` (x y z reflectance), nuScenes
//! `.pcd.bin` sweeps (x y z intensity ring), and SemanticKITTI `.label` files.
//!
//! A `.bin` has no header, so the number of floats per point cannot be read from it: it
//! is 5 for files named `*.pcd.bin` (nuScenes' naming) and 4 otherwise, or what
//! [`crate::io::ReadOptions::bin_columns`] says. A size that is not a whole number of
//! points is an error rather than a guess. Column 3 is the intensity (KITTI reflectance in
//! 0..1, nuScenes intensity 0..255); column 4 of a nuScenes sweep is the extra `ring`;
//! further columns are extras `c5`, `c6`, ....
//!
//! `.label`: one little-endian u32 per point; the low 16 bits are the raw semantic id,
//! the high 16 bits the instance id. They become the extras `semantic_id` and
//! `instance_id`, and the project label via the SemanticKITTI learning map
//! ([`crate::cloud::label::semantickitti_learning_id`], then
//! [`crate::cloud::label::from_semantickitti`]).

use crate::cloud::{label, Cloud, Scalar};
use crate::io::{At, IoError};
use std::path::Path;

/// Floats per point a `.bin` at `path` has by its name: 5 for `*.pcd.bin`, else 4.
pub fn default_columns(path: &Path) -> usize {
    let name = path.file_name().map(|n| n.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    if name.ends_with(".pcd.bin") {
        5
    } else {
        4
    }
}

/// Read a raw float32 scan with `columns` floats per point (at least 3).
///
/// # Errors
/// [`IoError::Unsupported`] for fewer than 3 columns, [`IoError::Truncated`] when the
/// size is not a whole number of points (naming where the partial point starts).
pub fn read_bin(path: &Path, data: &[u8], columns: usize) -> Result<Cloud, IoError> {
    if !(3..=64).contains(&columns) {
        return Err(IoError::Unsupported {
            path: path.to_path_buf(),
            what: format!("{columns} floats per point (3..=64 are readable)"),
        });
    }
    let stride = 4 * columns;
    let n = data.len() / stride;
    if !data.len().is_multiple_of(stride) {
        return Err(IoError::Truncated {
            path: path.to_path_buf(),
            at: At::Byte((n * stride) as u64),
            what: format!(
                "point {n} of {columns} float32 (file size {} is not a multiple of {stride}; \
                 nuScenes sweeps are named *.pcd.bin, or set the column count)",
                data.len()
            ),
            needed: stride as u64,
            available: (data.len() % stride) as u64,
        });
    }
    let f = |i: usize, k: usize| Scalar::F32.decode(&data[i * stride + 4 * k..], false);
    let mut cloud = Cloud::from_xyz((0..n).map(|i| [f(i, 0), f(i, 1), f(i, 2)]).collect());
    if columns >= 4 {
        cloud.intensity = Some((0..n).map(|i| f(i, 3) as f32).collect());
    }
    for k in 4..columns {
        let name = if k == 4 && columns == 5 { "ring".to_string() } else { format!("c{}", k + 1) };
        cloud.set_extra(&name, Scalar::F32, (0..n).map(|i| f(i, k)).collect());
    }
    Ok(cloud)
}

/// Decode a SemanticKITTI `.label` file and attach it to `cloud` (label, `semantic_id`,
/// `instance_id`).
///
/// # Errors
/// [`IoError::CountMismatch`] when the file does not hold exactly one u32 per point.
pub fn attach_labels(path: &Path, data: &[u8], cloud: &mut Cloud) -> Result<(), IoError> {
    if data.len() != cloud.len() * 4 {
        return Err(IoError::CountMismatch {
            path: path.to_path_buf(),
            at: At::Byte(0),
            what: "labels (4 bytes each) for the points of the scan".into(),
            expected: cloud.len() as u64,
            actual: (data.len() / 4) as u64,
        });
    }
    let raw: Vec<u32> = data.chunks_exact(4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    cloud.label = Some(
        raw.iter()
            .map(|v| label::from_semantickitti(i64::from(label::semantickitti_learning_id(v & 0xFFFF))))
            .collect(),
    );
    cloud.set_extra("semantic_id", Scalar::U16, raw.iter().map(|v| f64::from(v & 0xFFFF)).collect());
    cloud.set_extra("instance_id", Scalar::U16, raw.iter().map(|v| f64::from(v >> 16)).collect());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_by_name_and_partial_points() {
        assert_eq!(default_columns(Path::new("a/n015__LIDAR_TOP__1.pcd.bin")), 5);
        assert_eq!(default_columns(Path::new("velodyne/000001.bin")), 4);
        let data: Vec<u8> = (0..10).flat_map(|v| (v as f32).to_le_bytes()).collect();
        let c = read_bin(Path::new("x.bin"), &data, 5).unwrap();
        assert_eq!(c.xyz[1], [5.0, 6.0, 7.0]);
        assert_eq!(c.extra("ring").unwrap().values, vec![4.0, 9.0]);
        assert!(matches!(read_bin(Path::new("x.bin"), &data, 4), Err(IoError::Truncated { at: At::Byte(32), .. })));
    }

    #[test]
    fn labels_split_semantic_and_instance() {
        let mut c = Cloud::from_xyz(vec![[0.0; 3]; 2]);
        let data: Vec<u8> = [40u32 | (7 << 16), 10].iter().flat_map(|v| v.to_le_bytes()).collect();
        attach_labels(Path::new("x.label"), &data, &mut c).unwrap();
        assert_eq!(c.label, Some(vec![label::ROAD_SURFACE, label::CAR]));
        assert_eq!(c.extra("instance_id").unwrap().values, vec![7.0, 0.0]);
        assert!(attach_labels(Path::new("x.label"), &data[..4], &mut c).is_err());
    }
}
