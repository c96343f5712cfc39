//! Rigid transforms: the 4×4 row-major form of the report and the command line, the
//! closed-form fit of a rotation and translation to point pairs (Kabsch / Umeyama without
//! scale), the SE(3) update of the Gauss–Newton solvers, and the error measures the tests
//! and the report use.
//!
//! Every transform is an [`Isometry3<f64>`] named after the frames it maps between:
//! `p_target = target_from_source * p_source`.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::FuseError;

/// `t` as 16 numbers, row-major, last row `0 0 0 1`.
pub fn to_row_major(t: &Isometry3<f64>) -> [f64; 16] {
    let m = t.to_homogeneous();
    std::array::from_fn(|i| m[(i / 4, i % 4)])
}

/// `t` as four rows of four, for JSON.
pub fn to_rows(t: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let m = to_row_major(t);
    std::array::from_fn(|r| std::array::from_fn(|c| m[4 * r + c]))
}

/// Largest deviation from orthonormality accepted in a given rotation block: the numbers
/// of a text file with 6 significant digits (`T_target_source.txt`) are within 1e-5.
const ORTHONORMAL_TOL: f64 = 1e-4;

/// A rigid transform from 16 row-major numbers; the rotation block is re-orthonormalised
/// (the nearest rotation, by SVD) so that printed matrices with few digits are accepted.
///
/// # Errors
/// [`FuseError::InvalidTransform`] when a number is not finite, the last row is not
/// `0 0 0 1`, or the rotation block is not a rotation within 1e-4 (a reflection, a scale).
pub fn from_row_major(m: &[f64; 16]) -> Result<Isometry3<f64>, FuseError> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err(FuseError::InvalidTransform { reason: "a number is not finite" });
    }
    let last = [m[12], m[13], m[14], m[15]];
    if last.iter().zip([0.0, 0.0, 0.0, 1.0]).any(|(a, b)| (a - b).abs() > 1e-9) {
        return Err(FuseError::InvalidTransform { reason: "the last row is not 0 0 0 1" });
    }
    let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    let deviation = (r.transpose() * r - Matrix3::identity()).abs().max();
    if deviation > ORTHONORMAL_TOL || r.determinant() <= 0.0 {
        return Err(FuseError::InvalidTransform { reason: "the upper-left 3x3 block is not a rotation" });
    }
    let rotation =
        nearest_rotation(&r).ok_or(FuseError::InvalidTransform { reason: "the rotation block is singular" })?;
    Ok(Isometry3::from_parts(Translation3::new(m[3], m[7], m[11]), rotation))
}

/// The rotation nearest `r` in the Frobenius norm (`U Vᵀ` of its SVD, reflection removed).
fn nearest_rotation(r: &Matrix3<f64>) -> Option<UnitQuaternion<f64>> {
    let svd = r.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    Some(UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(u * d * v_t)))
}

/// Angle (rad) of the rotation taking `a`'s rotation to `b`'s: the geodesic distance on
/// SO(3), in `[0, π]`.
pub fn rotation_difference_rad(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    a.rotation.angle_to(&b.rotation)
}

/// Distance (m) between the translations of `a` and `b`.
pub fn translation_difference_m(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    (a.translation.vector - b.translation.vector).norm()
}

/// `t * p` for a plain array point.
#[inline]
pub fn apply(t: &Isometry3<f64>, p: [f64; 3]) -> [f64; 3] {
    let q = t * Point3::new(p[0], p[1], p[2]);
    [q.x, q.y, q.z]
}

/// `t` re-expressed for points shifted by `-offset`: if `p_t = t * p_s` then
/// `(p_t - offset) = local * (p_s - offset)`.
pub fn to_local_frame(t: &Isometry3<f64>, offset: [f64; 3]) -> Isometry3<f64> {
    let c = Translation3::new(offset[0], offset[1], offset[2]);
    c.inverse() * t * c
}

/// The inverse of [`to_local_frame`].
pub fn from_local_frame(local: &Isometry3<f64>, offset: [f64; 3]) -> Isometry3<f64> {
    let c = Translation3::new(offset[0], offset[1], offset[2]);
    c * local * c.inverse()
}

/// The SE(3) update of the solvers: `x ↦ exp(ω) x + v` (rotation by the axis-angle vector
/// `omega` about the origin, then translation by `v`), applied on the left of `t`.
pub fn left_update(t: &Isometry3<f64>, omega: Vector3<f64>, v: Vector3<f64>) -> Isometry3<f64> {
    let step = Isometry3::from_parts(Translation3::from(v), UnitQuaternion::from_scaled_axis(omega));
    step * t
}

/// Below this ratio of the second to the largest singular value of the pairs'
/// cross-covariance the points are taken as collinear and the rotation as undefined.
const COLLINEAR_RATIO: f64 = 1e-9;

/// The rigid transform `target_from_source` minimising `Σ |R s + t − q|²` over the pairs
/// `(s, q)` (Kabsch; Umeyama without scale): centroids, the SVD of the cross-covariance
/// `Σ (s − s̄)(q − q̄)ᵀ = U Σ Vᵀ`, `R = V diag(1, 1, det(V Uᵀ)) Uᵀ`, `t = q̄ − R s̄`.
///
/// `None` for fewer than 3 pairs or for source or target points on one line (the rotation
/// about that line is undefined). Sums run in `f64` in pair order.
pub fn rigid_from_pairs(pairs: impl IntoIterator<Item = ([f64; 3], [f64; 3])> + Clone) -> Option<Isometry3<f64>> {
    let (mut n, mut sum_s, mut sum_q) = (0usize, Vector3::zeros(), Vector3::zeros());
    for (s, q) in pairs.clone() {
        n += 1;
        sum_s += Vector3::from(s);
        sum_q += Vector3::from(q);
    }
    if n < 3 {
        return None;
    }
    let (mean_s, mean_q) = (sum_s / n as f64, sum_q / n as f64);
    let mut h = Matrix3::zeros();
    for (s, q) in pairs {
        h += (Vector3::from(s) - mean_s) * (Vector3::from(q) - mean_q).transpose();
    }
    rigid_from_moments(&mean_s, &mean_q, &h)
}

/// [`rigid_from_pairs`] from the centroids and the centred cross-covariance.
pub fn rigid_from_moments(mean_s: &Vector3<f64>, mean_q: &Vector3<f64>, h: &Matrix3<f64>) -> Option<Isometry3<f64>> {
    let svd = h.svd(true, true);
    let s = svd.singular_values;
    if s[0].is_nan() || s[0] <= 0.0 || s[1] <= COLLINEAR_RATIO * s[0] {
        return None;
    }
    let (u, v_t) = (svd.u?, svd.v_t?);
    let v = v_t.transpose();
    let mut d = Matrix3::identity();
    if (v * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = v * d * u.transpose();
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = mean_q - rotation * mean_s;
    Some(Isometry3::from_parts(Translation3::from(t), rotation))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn iso(yaw_deg: f64, t: [f64; 3]) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_euler_angles(0.01, -0.02, yaw_deg.to_radians()),
        )
    }

    #[test]
    fn row_major_round_trip() {
        let t = iso(30.0, [1.0, -2.0, 3.5]);
        let back = from_row_major(&to_row_major(&t)).unwrap();
        assert!(rotation_difference_rad(&t, &back) < 1e-12);
        assert!(translation_difference_m(&t, &back) < 1e-12);
        let rows = to_rows(&t);
        assert_eq!(rows[3], [0.0, 0.0, 0.0, 1.0]);
        assert_eq!(rows[0][3], 1.0);
    }

    #[test]
    fn row_major_rejects_non_rigid() {
        let mut m = to_row_major(&Isometry3::identity());
        m[0] = 2.0;
        assert!(matches!(from_row_major(&m), Err(FuseError::InvalidTransform { .. })));
        let mut m = to_row_major(&Isometry3::identity());
        m[0] = -1.0; // a reflection
        assert!(from_row_major(&m).is_err());
        let mut m = to_row_major(&Isometry3::identity());
        m[3] = f64::NAN;
        assert!(from_row_major(&m).is_err());
        let mut m = to_row_major(&Isometry3::identity());
        m[15] = 2.0;
        assert!(from_row_major(&m).is_err());
    }

    #[test]
    fn six_digit_matrix_is_accepted_and_orthonormalised() {
        // The small_gicp ground truth as printed.
        let m = [
            0.999925,
            0.0121483,
            -0.00177009,
            0.488882,
            -0.0121523,
            0.999924,
            -0.00228657,
            0.121214,
            0.00174218,
            0.00230791,
            0.999996,
            -0.0253342,
            0.0,
            0.0,
            0.0,
            1.0,
        ];
        let t = from_row_major(&m).unwrap();
        let r = t.rotation.to_rotation_matrix().into_inner();
        assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-12);
    }

    #[test]
    fn kabsch_recovers_a_transform() {
        let t = iso(-120.0, [10.0, 0.5, -3.0]);
        let src = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.3, 0.2, 1.0], [-4.0, 1.0, 0.5]];
        let pairs: Vec<_> = src.iter().map(|&s| (s, apply(&t, s))).collect();
        let fit = rigid_from_pairs(pairs.iter().copied()).unwrap();
        assert!(rotation_difference_rad(&t, &fit) < 1e-12);
        assert!(translation_difference_m(&t, &fit) < 1e-12);
        // Three points (the RANSAC sample) are enough.
        let fit3 = rigid_from_pairs(pairs[..3].iter().copied()).unwrap();
        assert!(rotation_difference_rad(&t, &fit3) < 1e-12);
    }

    #[test]
    fn kabsch_refuses_collinear_and_short_input() {
        let line = [
            ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
            ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
            ([2.0, 0.0, 0.0], [0.0, 2.0, 0.0]),
        ];
        assert!(rigid_from_pairs(line).is_none());
        assert!(rigid_from_pairs(line[..2].iter().copied()).is_none());
        let same = [([1.0, 1.0, 1.0], [2.0, 2.0, 2.0]); 5];
        assert!(rigid_from_pairs(same).is_none());
    }

    #[test]
    fn local_frame_round_trip() {
        let t = iso(10.0, [5.0, 6.0, 7.0]);
        let offset = [500_000.0, 4_000_000.0, 30.0];
        let local = to_local_frame(&t, offset);
        let p = [500_010.0, 4_000_020.0, 31.0];
        let via_local = apply(&local, [p[0] - offset[0], p[1] - offset[1], p[2] - offset[2]]);
        let direct = apply(&t, p);
        for d in 0..3 {
            assert!((via_local[d] + offset[d] - direct[d]).abs() < 1e-6);
        }
        let back = from_local_frame(&local, offset);
        assert!(translation_difference_m(&t, &back) < 1e-6);
    }

    #[test]
    fn left_update_is_rotation_then_translation() {
        let t = left_update(&Isometry3::identity(), Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2), Vector3::x());
        let p = apply(&t, [1.0, 0.0, 0.0]);
        assert!((p[0] - 1.0).abs() < 1e-12 && (p[1] - 1.0).abs() < 1e-12);
    }
}
