//! [`FuseConfig`]: the one typed configuration of the fuser (command line, node parameters
//! and tests all build one). Every default is written here; unknown fields are refused.

use serde::{Deserialize, Serialize};
use tjy_cloud::label;

use crate::coarse::{CoarseOptions, Prior};
use crate::features::{MatchOptions, NormalSign};
use crate::icp::{Directions, IcpOptions, Method};
use crate::transform::from_row_major;
use crate::FuseError;

/// Configuration of [`crate::fuse()`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct FuseConfig {
    /// ICP variant of every fine step.
    pub method: Method,
    /// Register road and façades separately (paper §4) when both clouds carry labels.
    pub per_class: bool,
    /// Initial `target_from_source`, 16 numbers row-major (identity when absent).
    pub init_target_from_source: Option<[f64; 16]>,
    /// With an initial transform: bound the coarse search around it (a GNSS prior).
    pub prior: Option<PriorConfig>,
    pub coarse: CoarseConfig,
    pub fine: FineConfig,
    pub road: RoadConfig,
    pub facade: FacadeConfig,
    /// Fewest finite points a cloud must have.
    pub min_points: usize,
    /// A fine step that pairs fewer than this fraction of its source points means the
    /// clouds do not overlap.
    pub min_fitness: f64,
}

impl Default for FuseConfig {
    fn default() -> Self {
        FuseConfig {
            method: Method::Gicp,
            per_class: false,
            init_target_from_source: None,
            prior: None,
            coarse: CoarseConfig::default(),
            fine: FineConfig::default(),
            road: RoadConfig::default(),
            facade: FacadeConfig::default(),
            min_points: 30,
            min_fitness: 0.1,
        }
    }
}

/// Bounds of a prior around the initial transform.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PriorConfig {
    pub max_rotation_deg: f64,
    pub max_translation_m: f64,
}

/// The coarse step (FPFH + RANSAC, [`crate::coarse`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct CoarseConfig {
    /// Off: the fine steps start from the initial transform.
    pub enabled: bool,
    /// Voxel of the descriptors (m); normals and FPFH radii are 2 and 5 voxels.
    pub voxel_m: f64,
    pub normal_sign: NormalSign,
    pub mutual: bool,
    pub ratio: f32,
    /// Inlier residual (m); `None`: 1.5 voxels.
    pub inlier_threshold_m: Option<f64>,
    pub confidence: f64,
    pub max_iterations: usize,
    pub seed: u64,
    /// A runner-up scoring at least this fraction of the winner makes the result ambiguous.
    pub ambiguity_ratio: f64,
    /// Both clouds are gravity-aligned to within this tilt (°), as a georeferenced laser
    /// cloud and image cloud are: 2-point yaw-and-translation hypotheses (see
    /// [`crate::coarse`]). `None` for clouds in arbitrary frames (any rotation).
    pub max_tilt_deg: Option<f64>,
}

impl Default for CoarseConfig {
    fn default() -> Self {
        let o = CoarseOptions::for_voxel(0.5);
        let m = MatchOptions::default();
        CoarseConfig {
            enabled: true,
            voxel_m: 0.5,
            normal_sign: NormalSign::PositiveZ,
            mutual: m.mutual,
            ratio: m.ratio,
            inlier_threshold_m: None,
            confidence: o.confidence,
            max_iterations: o.max_iterations,
            seed: o.seed,
            ambiguity_ratio: o.ambiguity_ratio,
            max_tilt_deg: Some(10.0),
        }
    }
}

/// The fine steps (ICP, [`crate::icp`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct FineConfig {
    /// Voxel of both clouds in the all-class step, and of the target in the class steps (m).
    pub voxel_m: f64,
    /// `None`: twice the coarse voxel.
    pub max_correspondence_m: Option<f64>,
    pub max_iterations: usize,
    pub neighbours: usize,
    pub translation_eps_m: f64,
    pub rotation_eps_rad: f64,
    pub degenerate_ratio: f64,
    pub robust_kernel_m: f64,
}

impl Default for FineConfig {
    fn default() -> Self {
        let o = IcpOptions::default();
        FineConfig {
            voxel_m: 0.1,
            max_correspondence_m: None,
            max_iterations: o.max_iterations,
            neighbours: o.neighbours,
            translation_eps_m: o.translation_eps_m,
            rotation_eps_rad: o.rotation_eps_rad,
            degenerate_ratio: o.degenerate_ratio,
            robust_kernel_m: o.robust_kernel_m,
        }
    }
}

/// The road step: which classes are road, and how far the source road is thinned.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct RoadConfig {
    pub classes: Vec<u8>,
    /// The source road is voxel-downsampled to about this fraction of its points. `None`
    /// (the default): to as many points as the target road has, never more than it has
    /// itself — the paper's intent (its image cloud had ~20× more ground points than the
    /// laser, so it kept 1/20) for any density. A fixed 1/20 of the test world's 20 pts/m²
    /// image road left 2.5 k points and 0.03° of roll noise.
    pub keep_fraction: Option<f64>,
    /// Fewest road points (each cloud, after thinning) for the step to run.
    pub min_points: usize,
    /// What the step estimates; the rest keeps the all-class value. A road fixes roll,
    /// pitch and height only (`vertical`); its crown and slopes give yaw and the
    /// horizontal shift too little, and biased, information.
    pub free: Directions,
}

impl Default for RoadConfig {
    fn default() -> Self {
        RoadConfig {
            classes: vec![label::ROAD_MARKING, label::ROAD_SURFACE],
            keep_fraction: None,
            min_points: 100,
            free: Directions::Vertical,
        }
    }
}

/// The façade step: region growing on the building class, vertical planes kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct FacadeConfig {
    pub classes: Vec<u8>,
    /// Voxel of the building points before region growing (m); `None`: the fine voxel.
    pub voxel_m: Option<f64>,
    /// Neighbours of the normals and of region growing.
    pub neighbours: usize,
    pub smoothness_deg: f32,
    pub curvature_threshold: f32,
    pub min_region_points: usize,
    /// A region is a façade when its plane normal has `|n_z|` at most this (sin 15°).
    pub max_normal_z: f64,
    /// Fewest façade points (each cloud) for the step to run.
    pub min_points: usize,
    /// What the step estimates; the rest keeps the value it starts from (the road step's).
    /// Vertical walls fix yaw and the horizontal shift (`horizontal`); height only through
    /// window recesses and the edges of the walls, which the two sensors see differently.
    pub free: Directions,
}

impl Default for FacadeConfig {
    fn default() -> Self {
        FacadeConfig {
            classes: vec![label::BUILDING],
            voxel_m: None,
            neighbours: 20,
            smoothness_deg: 8.0,
            curvature_threshold: 0.05,
            min_region_points: 50,
            max_normal_z: 0.26,
            min_points: 100,
            free: Directions::Horizontal,
        }
    }
}

impl FuseConfig {
    /// The initial transform (identity when none is set).
    ///
    /// # Errors
    /// [`FuseError::InvalidTransform`] when the 16 numbers are not a rigid transform.
    pub fn init(&self) -> Result<nalgebra::Isometry3<f64>, FuseError> {
        self.init_target_from_source.as_ref().map_or(Ok(nalgebra::Isometry3::identity()), from_row_major)
    }

    /// Checks every field that the steps do not check themselves.
    ///
    /// # Errors
    /// [`FuseError::InvalidParameter`] naming the field.
    pub fn check(&self) -> Result<(), FuseError> {
        FuseError::check_positive("coarse.voxel_m", self.coarse.voxel_m)?;
        FuseError::check_positive("fine.voxel_m", self.fine.voxel_m)?;
        if let Some(m) = self.fine.max_correspondence_m {
            FuseError::check_positive("fine.max_correspondence_m", m)?;
        }
        if let Some(f) = self.road.keep_fraction {
            FuseError::check_range("road.keep_fraction", f, 1e-6, 1.0, "in (0, 1]")?;
        }
        FuseError::check_range("min_fitness", self.min_fitness, 0.0, 1.0, "in [0, 1]")?;
        FuseError::check_range("facade.max_normal_z", self.facade.max_normal_z, 0.0, 1.0, "in [0, 1]")?;
        if let Some(v) = self.facade.voxel_m {
            FuseError::check_positive("facade.voxel_m", v)?;
        }
        FuseError::check_range("facade.neighbours", self.facade.neighbours as f64, 3.0, f64::MAX, ">= 3")?;
        if let Some(p) = &self.prior {
            if self.init_target_from_source.is_none() {
                return Err(FuseError::InvalidParameter {
                    name: "prior",
                    value: p.max_rotation_deg,
                    expected: "set together with init_target_from_source",
                });
            }
        }
        FuseError::check_range("min_points", self.min_points as f64, 3.0, f64::MAX, ">= 3")?;
        if let Some(t) = self.coarse.max_tilt_deg {
            FuseError::check_range("coarse.max_tilt_deg", t, 0.0, 180.0, "in [0, 180]")?;
        }
        self.init().map(|_| ())
    }

    /// The fine steps' ICP options.
    pub fn icp_options(&self) -> IcpOptions {
        IcpOptions {
            method: self.method,
            max_correspondence_m: self.fine.max_correspondence_m.unwrap_or(2.0 * self.coarse.voxel_m),
            max_iterations: self.fine.max_iterations,
            translation_eps_m: self.fine.translation_eps_m,
            rotation_eps_rad: self.fine.rotation_eps_rad,
            neighbours: self.fine.neighbours,
            degenerate_ratio: self.fine.degenerate_ratio,
            robust_kernel_m: self.fine.robust_kernel_m,
            free: Directions::All,
        }
    }

    /// The coarse step's options for points shifted by `-offset` (the working frame of
    /// [`crate::fuse()`]): the prior `init_local` is in that frame, and the sensor origin
    /// (the viewpoint of [`NormalSign::TowardsViewpoint`]) is at `-offset`.
    pub fn coarse_options(&self, init_local: &nalgebra::Isometry3<f64>, offset: [f64; 3]) -> CoarseOptions {
        let c = &self.coarse;
        let mut o = CoarseOptions::for_voxel(c.voxel_m);
        o.features.normal_sign = c.normal_sign;
        o.features.viewpoint = offset.map(|v| -v);
        o.matching = MatchOptions { mutual: c.mutual, ratio: c.ratio };
        if let Some(t) = c.inlier_threshold_m {
            o.inlier_threshold_m = t;
            o.distinct_translation_m = 5.0 * t;
        }
        o.confidence = c.confidence;
        o.max_iterations = c.max_iterations;
        o.min_iterations = o.min_iterations.min(c.max_iterations);
        o.seed = c.seed;
        o.ambiguity_ratio = c.ambiguity_ratio;
        o.max_tilt_rad = c.max_tilt_deg.map(f64::to_radians);
        o.prior = self.prior.map(|p| Prior {
            target_from_source: *init_local,
            max_rotation_rad: p.max_rotation_deg.to_radians(),
            max_translation_m: p.max_translation_m,
        });
        o
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_and_unknown_fields_are_refused() {
        let c = FuseConfig::default();
        let json = serde_json::to_string(&c).unwrap();
        let back: FuseConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(c, back);
        let partial: FuseConfig =
            serde_json::from_str(r#"{"method": "point_to_plane", "fine": {"voxel_m": 0.2}}"#).unwrap();
        assert_eq!(partial.method, Method::PointToPlane);
        assert_eq!(partial.fine.voxel_m, 0.2);
        assert_eq!(partial.fine.max_iterations, FineConfig::default().max_iterations);
        assert!(serde_json::from_str::<FuseConfig>(r#"{"voxel": 1}"#).is_err());
        assert!(c.check().is_ok());
    }

    #[test]
    fn bad_values_are_named() {
        let mut c = FuseConfig::default();
        c.fine.voxel_m = -1.0;
        assert!(matches!(c.check(), Err(FuseError::InvalidParameter { name: "fine.voxel_m", .. })));
        let c = FuseConfig { init_target_from_source: Some([2.0; 16]), ..FuseConfig::default() };
        assert!(matches!(c.check(), Err(FuseError::InvalidTransform { .. })));
        let c = FuseConfig {
            prior: Some(PriorConfig { max_rotation_deg: 10.0, max_translation_m: 5.0 }),
            ..FuseConfig::default()
        };
        assert!(matches!(c.check(), Err(FuseError::InvalidParameter { name: "prior", .. })));
    }
}
