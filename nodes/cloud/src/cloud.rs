//! The in-memory point cloud every tjy_cloud algorithm works on.
//!
//! Columnar (structure of arrays): positions are one contiguous `Vec<[f64; 3]>` that a
//! KD-tree or voxel grid can borrow as is, and each attribute is its own column of the
//! same length. Positions are `f64` because LAS/UTM coordinates need it (a float32 UTM
//! easting has a ~0.5 m quantum); algorithms that want `f32` subtract a local origin first.
//!
//! Invariant (checked by [`Cloud::check`], kept by every reader and by [`Cloud::concat`]):
//! every present column has exactly `xyz.len()` entries and extra names are unique.
//!
//! Attributes without a typed column (time, scanner, return number, ring, the raw ASPRS
//! class, `treeID`, ...) are [`Extra`] columns of `f64` values plus the [`Scalar`] type they
//! came in, so writers can store them in their original width. `f64` holds every 8/16/32-bit
//! integer and every `f32` exactly; 64-bit integers above 2^53 lose low bits.

use std::fmt;

/// The project's seven classes (`label` column); [`label::IGNORE`] is not scored.
pub mod label {
    pub const ROAD_MARKING: u8 = 0;
    pub const ROAD_SURFACE: u8 = 1;
    pub const GREEN_BELT: u8 = 2;
    pub const CAR: u8 = 3;
    pub const TRAFFIC_POLE: u8 = 4;
    pub const TREE: u8 = 5;
    pub const BUILDING: u8 = 6;
    pub const IGNORE: u8 = 255;
    /// Class names, indexed by label.
    pub const NAMES: [&str; 7] =
        ["road_marking", "road_surface", "green_belt", "car", "traffic_pole", "tree", "building"];

    /// ASPRS LAS class → project label, as `shared/data/README.md` fixes it: 2 ground → road
    /// surface, 3/4/5 vegetation → tree, 6 building, everything else ignored.
    pub fn from_asprs(class: u8) -> u8 {
        match class {
            2 => ROAD_SURFACE,
            3..=5 => TREE,
            6 => BUILDING,
            _ => IGNORE,
        }
    }

    /// Project label → the ASPRS class a LAS writer stores when the cloud has no raw
    /// class: road marking and road surface → 11 (road surface, LAS 1.4), green belt → 3
    /// (low vegetation), tree → 5, building → 6; car, pole and ignore → 1 (unclassified,
    /// ASPRS has no class for them). Lossy by nature: LAS writers also store the label
    /// itself as an extra-bytes field `label`, which the reader prefers.
    pub fn to_asprs(label: u8) -> u8 {
        match label {
            ROAD_MARKING | ROAD_SURFACE => 11,
            GREEN_BELT => 3,
            TREE => 5,
            BUILDING => 6,
            _ => 1,
        }
    }

    /// SemanticKITTI raw semantic id (`.label` low 16 bits) → learning id 0..=19
    /// (the `learning_map` of semantic-kitti.yaml; moving classes fold into their static
    /// class, lane-marking into road).
    pub fn semantickitti_learning_id(raw: u32) -> u8 {
        match raw {
            10 | 252 => 1,
            11 => 2,
            15 => 3,
            18 | 258 => 4,
            13 | 16 | 20 | 256 | 257 | 259 => 5,
            30 | 254 => 6,
            31 | 253 => 7,
            32 | 255 => 8,
            40 | 60 => 9,
            44 => 10,
            48 => 11,
            49 => 12,
            50 => 13,
            51 => 14,
            70 => 15,
            71 => 16,
            72 => 17,
            80 => 18,
            81 => 19,
            _ => 0,
        }
    }

    /// SemanticKITTI learning id → project label (`shared/data/README.md`).
    pub fn from_semantickitti(learning_id: i64) -> u8 {
        match learning_id {
            1 | 4 | 5 => CAR,
            9 | 10 => ROAD_SURFACE,
            17 => GREEN_BELT,
            15 | 16 => TREE,
            18 | 19 => TRAFFIC_POLE,
            13 => BUILDING,
            _ => IGNORE,
        }
    }
}

/// The stored type of an attribute (what a writer uses for it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Scalar {
    /// Bytes per value.
    pub fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::I64 | Self::U64 | Self::F64 => 8,
        }
    }

    pub fn is_float(self) -> bool {
        matches!(self, Self::F32 | Self::F64)
    }

    /// Decode one little- or big-endian value; `b` must hold at least [`Scalar::size`]
    /// bytes (callers slice exactly; a short slice gives NaN instead of panicking).
    pub fn decode(self, b: &[u8], big_endian: bool) -> f64 {
        macro_rules! num {
            ($t:ty) => {{
                let mut a = [0u8; std::mem::size_of::<$t>()];
                let Some(src) = b.get(..a.len()) else { return f64::NAN };
                a.copy_from_slice(src);
                if big_endian {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }
            }};
        }
        match self {
            Self::I8 => f64::from(num!(i8)),
            Self::U8 => f64::from(num!(u8)),
            Self::I16 => f64::from(num!(i16)),
            Self::U16 => f64::from(num!(u16)),
            Self::I32 => f64::from(num!(i32)),
            Self::U32 => f64::from(num!(u32)),
            Self::I64 => num!(i64) as f64,
            Self::U64 => num!(u64) as f64,
            Self::F32 => f64::from(num!(f32)),
            Self::F64 => num!(f64),
        }
    }

    /// Append `v` in this type, little-endian (integers saturate, NaN becomes 0).
    pub fn encode_le(self, v: f64, out: &mut Vec<u8>) {
        match self {
            Self::I8 => out.extend_from_slice(&(v.round() as i8).to_le_bytes()),
            Self::U8 => out.extend_from_slice(&(v.round() as u8).to_le_bytes()),
            Self::I16 => out.extend_from_slice(&(v.round() as i16).to_le_bytes()),
            Self::U16 => out.extend_from_slice(&(v.round() as u16).to_le_bytes()),
            Self::I32 => out.extend_from_slice(&(v.round() as i32).to_le_bytes()),
            Self::U32 => out.extend_from_slice(&(v.round() as u32).to_le_bytes()),
            Self::I64 => out.extend_from_slice(&(v.round() as i64).to_le_bytes()),
            Self::U64 => out.extend_from_slice(&(v.round() as u64).to_le_bytes()),
            Self::F32 => out.extend_from_slice(&(v as f32).to_le_bytes()),
            Self::F64 => out.extend_from_slice(&v.to_le_bytes()),
        }
    }

    /// The wider of two types (used when inputs disagree about an attribute's type).
    pub fn widen(self, other: Scalar) -> Scalar {
        if self == other {
            return self;
        }
        if self.is_float() || other.is_float() || self.size() == 8 || other.size() == 8 {
            return Scalar::F64;
        }
        // Mixed integers: a signed 32-bit integer holds every 8/16-bit value of either sign.
        if self.size() <= 2 && other.size() <= 2 {
            Scalar::I32
        } else {
            Scalar::F64
        }
    }
}

impl fmt::Display for Scalar {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = match self {
            Self::I8 => "int8",
            Self::U8 => "uint8",
            Self::I16 => "int16",
            Self::U16 => "uint16",
            Self::I32 => "int32",
            Self::U32 => "uint32",
            Self::I64 => "int64",
            Self::U64 => "uint64",
            Self::F32 => "float32",
            Self::F64 => "float64",
        };
        f.write_str(s)
    }
}

/// One attribute column without a typed field of its own.
#[derive(Debug, Clone, PartialEq)]
pub struct Extra {
    pub name: String,
    /// The type it was read as (and a writer stores it as).
    pub datatype: Scalar,
    pub values: Vec<f64>,
}

/// Grid shape of an organised cloud (a depth camera's `width × height` image, row-major).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Organised {
    pub width: u32,
    pub height: u32,
}

/// A point cloud: positions and optional attribute columns of equal length.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Cloud {
    /// Positions in the file's frame and unit (metres for every format here).
    pub xyz: Vec<[f64; 3]>,
    /// Intensity as stored (LAS u16 counts, KITTI reflectance 0..1, PLY/PCD as written).
    pub intensity: Option<Vec<f32>>,
    /// 8-bit colour.
    pub rgb: Option<Vec<[u8; 3]>>,
    /// Project class per point (see [`label`]).
    pub label: Option<Vec<u8>>,
    pub normals: Option<Vec<[f32; 3]>>,
    pub extra: Vec<Extra>,
    /// `Some` for organised clouds (PCD `HEIGHT > 1`): `width * height == len()`.
    pub organised: Option<Organised>,
}

/// Why a cloud breaks its invariant.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CloudError {
    #[error("column '{column}' has {actual} values for {points} points")]
    ColumnLength { column: String, points: usize, actual: usize },
    #[error("extra column '{name}' appears twice")]
    DuplicateExtra { name: String },
    #[error("organised shape {width}x{height} does not hold {points} points")]
    OrganisedShape { width: u32, height: u32, points: usize },
}

impl Cloud {
    /// A cloud of positions only.
    pub fn from_xyz(xyz: Vec<[f64; 3]>) -> Self {
        Self { xyz, ..Self::default() }
    }

    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    pub fn extra(&self, name: &str) -> Option<&Extra> {
        self.extra.iter().find(|e| e.name == name)
    }

    /// Add (or replace) an extra column.
    pub fn set_extra(&mut self, name: &str, datatype: Scalar, values: Vec<f64>) {
        match self.extra.iter_mut().find(|e| e.name == name) {
            Some(e) => {
                e.datatype = datatype;
                e.values = values;
            }
            None => self.extra.push(Extra { name: name.to_string(), datatype, values }),
        }
    }

    /// Names of every attribute present, typed columns first (`x y z` not included).
    pub fn attribute_names(&self) -> Vec<String> {
        let mut v = Vec::new();
        if self.intensity.is_some() {
            v.push("intensity".to_string());
        }
        if self.rgb.is_some() {
            v.push("rgb".to_string());
        }
        if self.label.is_some() {
            v.push("label".to_string());
        }
        if self.normals.is_some() {
            v.push("normals".to_string());
        }
        v.extend(self.extra.iter().map(|e| e.name.clone()));
        v
    }

    /// Check the column invariant.
    ///
    /// # Errors
    /// [`CloudError`] naming the first column whose length differs from `xyz`, a duplicate
    /// extra name, or an organised shape that does not match the point count.
    pub fn check(&self) -> Result<(), CloudError> {
        let n = self.len();
        let col = |column: &str, actual: usize| {
            if actual == n {
                Ok(())
            } else {
                Err(CloudError::ColumnLength { column: column.into(), points: n, actual })
            }
        };
        if let Some(c) = &self.intensity {
            col("intensity", c.len())?;
        }
        if let Some(c) = &self.rgb {
            col("rgb", c.len())?;
        }
        if let Some(c) = &self.label {
            col("label", c.len())?;
        }
        if let Some(c) = &self.normals {
            col("normals", c.len())?;
        }
        for (i, e) in self.extra.iter().enumerate() {
            col(&e.name, e.values.len())?;
            if self.extra[..i].iter().any(|o| o.name == e.name) {
                return Err(CloudError::DuplicateExtra { name: e.name.clone() });
            }
        }
        if let Some(o) = self.organised {
            if u64::from(o.width) * u64::from(o.height) != n as u64 {
                return Err(CloudError::OrganisedShape { width: o.width, height: o.height, points: n });
            }
        }
        Ok(())
    }

    /// Axis-aligned bounds of the finite points (`None` when there are none).
    pub fn bounds(&self) -> Option<([f64; 3], [f64; 3])> {
        let mut it = self.xyz.iter().filter(|p| p.iter().all(|v| v.is_finite()));
        let first = *it.next()?;
        let (mut lo, mut hi) = (first, first);
        for p in it {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        Some((lo, hi))
    }

    /// Gives back the spare capacity of every column (after [`Self::retain_indices`],
    /// which keeps it): for clouds held long, such as a map's tiles.
    pub fn shrink_to_fit(&mut self) {
        self.xyz.shrink_to_fit();
        if let Some(c) = &mut self.intensity {
            c.shrink_to_fit();
        }
        if let Some(c) = &mut self.rgb {
            c.shrink_to_fit();
        }
        if let Some(c) = &mut self.label {
            c.shrink_to_fit();
        }
        if let Some(c) = &mut self.normals {
            c.shrink_to_fit();
        }
        for e in &mut self.extra {
            e.values.shrink_to_fit();
        }
    }

    /// Keep the points where `keep(i)` is true, in order, in every column. The cloud
    /// stops being organised unless every point is kept.
    pub fn retain_indices(&mut self, keep: impl Fn(usize) -> bool) {
        let mask: Vec<bool> = (0..self.len()).map(keep).collect();
        if mask.iter().all(|k| *k) {
            return;
        }
        fn filt<T: Copy>(v: &mut Vec<T>, mask: &[bool]) {
            let mut i = 0;
            v.retain(|_| {
                let k = mask.get(i).copied().unwrap_or(false);
                i += 1;
                k
            });
        }
        filt(&mut self.xyz, &mask);
        if let Some(c) = &mut self.intensity {
            filt(c, &mask);
        }
        if let Some(c) = &mut self.rgb {
            filt(c, &mask);
        }
        if let Some(c) = &mut self.label {
            filt(c, &mask);
        }
        if let Some(c) = &mut self.normals {
            filt(c, &mask);
        }
        for e in &mut self.extra {
            filt(&mut e.values, &mask);
        }
        self.organised = None;
    }

    /// Drop the points whose x, y or z is NaN or infinite (PCL marks invalid pixels of an
    /// organised cloud with NaN). Returns how many were dropped.
    pub fn remove_non_finite(&mut self) -> usize {
        let before = self.len();
        let finite: Vec<bool> = self.xyz.iter().map(|p| p.iter().all(|v| v.is_finite())).collect();
        self.retain_indices(|i| finite[i]);
        before - self.len()
    }

    /// Concatenate clouds in order.
    ///
    /// An attribute present in only some inputs is kept, and the points of the inputs
    /// without it get a fill value: intensity 0, colour black, label [`label::IGNORE`],
    /// normals NaN, extras NaN. An extra whose type differs between inputs gets the wider
    /// type ([`Scalar::widen`]). The result is unorganised unless there is one input.
    pub fn concat(clouds: Vec<Cloud>) -> Cloud {
        if clouds.len() == 1 {
            return clouds.into_iter().next().unwrap_or_default();
        }
        let total: usize = clouds.iter().map(Cloud::len).sum();
        let has_i = clouds.iter().any(|c| c.intensity.is_some());
        let has_rgb = clouds.iter().any(|c| c.rgb.is_some());
        let has_label = clouds.iter().any(|c| c.label.is_some());
        let has_n = clouds.iter().any(|c| c.normals.is_some());
        // Extra names in first-seen order, with their widened types.
        let mut extras: Vec<(String, Scalar)> = Vec::new();
        for c in &clouds {
            for e in &c.extra {
                match extras.iter_mut().find(|(n, _)| *n == e.name) {
                    Some((_, t)) => *t = t.widen(e.datatype),
                    None => extras.push((e.name.clone(), e.datatype)),
                }
            }
        }
        let mut out = Cloud {
            xyz: Vec::with_capacity(total),
            intensity: has_i.then(|| Vec::with_capacity(total)),
            rgb: has_rgb.then(|| Vec::with_capacity(total)),
            label: has_label.then(|| Vec::with_capacity(total)),
            normals: has_n.then(|| Vec::with_capacity(total)),
            extra: extras
                .into_iter()
                .map(|(name, datatype)| Extra { name, datatype, values: Vec::with_capacity(total) })
                .collect(),
            organised: None,
        };
        fn append<T: Copy>(dst: &mut Option<Vec<T>>, src: Option<Vec<T>>, n: usize, fill: T) {
            if let Some(d) = dst {
                match src {
                    Some(s) => d.extend(s),
                    None => d.extend(std::iter::repeat_n(fill, n)),
                }
            }
        }
        for c in clouds {
            let n = c.len();
            out.xyz.extend(c.xyz);
            append(&mut out.intensity, c.intensity, n, 0.0);
            append(&mut out.rgb, c.rgb, n, [0, 0, 0]);
            append(&mut out.label, c.label, n, label::IGNORE);
            append(&mut out.normals, c.normals, n, [f32::NAN; 3]);
            let mut src = c.extra;
            for e in &mut out.extra {
                match src.iter_mut().find(|s| s.name == e.name) {
                    Some(s) => e.values.append(&mut s.values),
                    None => e.values.extend(std::iter::repeat_n(f64::NAN, n)),
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn concat_fills_missing_attributes() {
        let mut a = Cloud::from_xyz(vec![[0.0; 3]; 2]);
        a.label = Some(vec![1, 2]);
        a.set_extra("t", Scalar::F32, vec![0.5, 0.25]);
        let mut b = Cloud::from_xyz(vec![[1.0; 3]]);
        b.intensity = Some(vec![7.0]);
        b.set_extra("t", Scalar::U16, vec![3.0]);
        let c = Cloud::concat(vec![a, b]);
        c.check().unwrap();
        assert_eq!(c.len(), 3);
        assert_eq!(c.label, Some(vec![1, 2, label::IGNORE]));
        assert_eq!(c.intensity, Some(vec![0.0, 0.0, 7.0]));
        let t = c.extra("t").unwrap();
        assert_eq!(t.datatype, Scalar::F64);
        assert_eq!(t.values, vec![0.5, 0.25, 3.0]);
    }

    #[test]
    fn check_names_the_bad_column() {
        let mut c = Cloud::from_xyz(vec![[0.0; 3]; 2]);
        c.intensity = Some(vec![1.0]);
        assert_eq!(c.check(), Err(CloudError::ColumnLength { column: "intensity".into(), points: 2, actual: 1 }));
    }

    #[test]
    fn non_finite_points_are_dropped_from_every_column() {
        let mut c = Cloud::from_xyz(vec![[0.0; 3], [f64::NAN, 0.0, 0.0], [2.0; 3]]);
        c.label = Some(vec![1, 2, 3]);
        c.organised = Some(Organised { width: 3, height: 1 });
        assert_eq!(c.remove_non_finite(), 1);
        assert_eq!(c.label, Some(vec![1, 3]));
        assert_eq!(c.organised, None);
        assert_eq!(c.bounds(), Some(([0.0; 3], [2.0; 3])));
    }

    #[test]
    fn class_maps_follow_the_data_readme() {
        assert_eq!(label::from_asprs(2), label::ROAD_SURFACE);
        for c in [3, 4, 5] {
            assert_eq!(label::from_asprs(c), label::TREE);
        }
        assert_eq!(label::from_asprs(6), label::BUILDING);
        for c in [0, 1, 7, 9, 11, 17, 65] {
            assert_eq!(label::from_asprs(c), label::IGNORE);
        }
        assert_eq!(label::from_semantickitti(i64::from(label::semantickitti_learning_id(60))), label::ROAD_SURFACE);
        assert_eq!(label::from_semantickitti(i64::from(label::semantickitti_learning_id(252))), label::CAR);
        assert_eq!(label::from_semantickitti(11), label::IGNORE);
    }
}
