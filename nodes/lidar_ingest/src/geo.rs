//! The map frame: a local east-north-up frame at a WGS-84 origin.
//!
//! Positions are mapped by the local tangent-plane (equirectangular) projection at the
//! origin: `x = Δλ·N·cos φ0`, `y = Δφ·M`, `z = Δh`, with `M`, `N` the meridian and
//! prime-vertical radii of curvature at the origin. This is the projection the test world
//! (`tjy_drive_sim`) uses to write its fixes, so the two agree exactly; within the few
//! hundred metres of a survey scene it departs from a rigorous ENU frame only by the
//! Earth's curvature (`d²/2R`: 0.8 mm at 100 m, 7 mm at 300 m), which is a property of the
//! frame definition, not an error of the positions within it.

use serde::{Deserialize, Serialize};

const WGS84_A: f64 = 6_378_137.0;
const WGS84_E2: f64 = 6.694_379_990_14e-3;

/// WGS-84 origin of the map frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MapOrigin {
    pub latitude_deg: f64,
    pub longitude_deg: f64,
    pub altitude_m: f64,
}

impl MapOrigin {
    fn radii(&self) -> (f64, f64) {
        let lat = self.latitude_deg.to_radians();
        let s2 = lat.sin().powi(2);
        let n = WGS84_A / (1.0 - WGS84_E2 * s2).sqrt();
        let m = WGS84_A * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s2).powf(1.5);
        (m, n)
    }

    /// (lat°, lon°, alt m) → map (x east, y north, z up), metres.
    pub fn to_map(&self, lat: f64, lon: f64, alt: f64) -> [f64; 3] {
        let (m, n) = self.radii();
        let y = (lat - self.latitude_deg).to_radians() * m;
        let x = (lon - self.longitude_deg).to_radians() * n * self.latitude_deg.to_radians().cos();
        [x, y, alt - self.altitude_m]
    }

    /// Inverse of [`to_map`](Self::to_map).
    pub fn to_llh(&self, p: [f64; 3]) -> (f64, f64, f64) {
        let (m, n) = self.radii();
        let lat = self.latitude_deg + (p[1] / m).to_degrees();
        let lon = self.longitude_deg + (p[0] / (n * self.latitude_deg.to_radians().cos())).to_degrees();
        (lat, lon, self.altitude_m + p[2])
    }
}
