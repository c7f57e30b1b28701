//! Rigid transforms between survey frames (thesis 2.4.1.3, Eqs. 2.2-2.7): the
//! least-squares fit of rotation and translation from matched points (Kabsch, by SVD
//! of the cross-covariance, with the reflection case guarded), and the yaw-roll-pitch
//! angles of A = A_psi A_phi A_theta (rotations about Z, X, Y; docs/conventions.md 1).

use crate::math;
use nalgebra::{Matrix3, Vector3};

use crate::models::track::{rot_x, rot_y, rot_z};

/// p_to = rotation * p_from + translation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidTransform {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

/// Yaw (about Z), roll (about X), pitch (about Y), in radians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EulerZxy {
    pub yaw: f64,
    pub roll: f64,
    pub pitch: f64,
}

impl RigidTransform {
    pub fn identity() -> Self {
        RigidTransform {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }

    pub fn from_euler(angles: EulerZxy, translation: Vector3<f64>) -> Self {
        RigidTransform {
            rotation: rot_z(angles.yaw) * rot_x(angles.roll) * rot_y(angles.pitch),
            translation,
        }
    }

    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation
    }

    /// self after other: p -> self(other(p)).
    pub fn compose(&self, other: &RigidTransform) -> RigidTransform {
        RigidTransform {
            rotation: self.rotation * other.rotation,
            translation: self.rotation * other.translation + self.translation,
        }
    }

    pub fn inverse(&self) -> RigidTransform {
        let rt = self.rotation.transpose();
        RigidTransform {
            rotation: rt,
            translation: -(rt * self.translation),
        }
    }

    /// A = R_z(yaw) R_x(roll) R_y(pitch): the third row is (-cos(roll) sin(pitch),
    /// sin(roll), cos(roll) cos(pitch)) and the second column's first two entries give yaw.
    pub fn euler(&self) -> EulerZxy {
        let a = &self.rotation;
        let roll = math::asin(a[(2, 1)].clamp(-1.0, 1.0));
        let pitch = math::atan2(-a[(2, 0)], a[(2, 2)]);
        let yaw = math::atan2(-a[(0, 1)], a[(1, 1)]);
        EulerZxy { yaw, roll, pitch }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RigidFitError {
    #[error("{0} point pairs given, at least 3 needed")]
    TooFewPoints(usize),
    #[error("the points are (nearly) collinear: the rotation is not determined")]
    Degenerate,
}

/// The rotation and translation minimising sum |to_i - (R from_i + t)|^2.
pub fn fit_rigid(from: &[Vector3<f64>], to: &[Vector3<f64>]) -> Result<RigidTransform, RigidFitError> {
    let n = from.len().min(to.len());
    if n < 3 {
        return Err(RigidFitError::TooFewPoints(n));
    }
    let centroid = |ps: &[Vector3<f64>]| ps.iter().fold(Vector3::zeros(), |a, p| a + p) / n as f64;
    let cf = centroid(&from[..n]);
    let ct = centroid(&to[..n]);
    let mut h = Matrix3::zeros();
    for (f, t) in from.iter().zip(to) {
        h += (f - cf) * (t - ct).transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u.ok_or(RigidFitError::Degenerate)?, svd.v_t.ok_or(RigidFitError::Degenerate)?);
    let mut sv: Vec<f64> = svd.singular_values.iter().copied().collect();
    sv.sort_by(|a, b| b.total_cmp(a));
    if sv[1] <= 1e-12 * sv[0].max(1e-300) {
        return Err(RigidFitError::Degenerate);
    }
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let correction = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d));
    let rotation = v * correction * u.transpose();
    Ok(RigidTransform {
        rotation,
        translation: ct - rotation * cf,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_angles_round_trip() {
        let e = EulerZxy {
            yaw: 2.5,
            roll: -0.01,
            pitch: 0.02,
        };
        let t = RigidTransform::from_euler(e, Vector3::new(1.0, 2.0, 3.0));
        let back = t.euler();
        assert!((back.yaw - e.yaw).abs() < 1e-14);
        assert!((back.roll - e.roll).abs() < 1e-14);
        assert!((back.pitch - e.pitch).abs() < 1e-14);
    }

    #[test]
    fn fit_recovers_a_known_transform_and_composes() {
        let truth = RigidTransform::from_euler(
            EulerZxy {
                yaw: -1.2,
                roll: 0.003,
                pitch: -0.002,
            },
            Vector3::new(12.0, -3.0, 0.4),
        );
        let from: Vec<_> = (0..12)
            .map(|i| Vector3::new(i as f64 * 0.7, (i % 3) as f64 * 0.4 - 0.4, (i % 2) as f64 * 0.3))
            .collect();
        let to: Vec<_> = from.iter().map(|p| truth.apply(p)).collect();
        let fit = fit_rigid(&from, &to).unwrap();
        assert!((fit.rotation - truth.rotation).norm() < 1e-12);
        assert!((fit.translation - truth.translation).norm() < 1e-12);
        let round = fit.compose(&fit.inverse());
        assert!((round.rotation - Matrix3::identity()).norm() < 1e-12);
        assert!(round.translation.norm() < 1e-12);
    }

    #[test]
    fn collinear_points_are_refused() {
        let from: Vec<_> = (0..5).map(|i| Vector3::new(i as f64, 0.0, 0.0)).collect();
        assert_eq!(fit_rigid(&from, &from), Err(RigidFitError::Degenerate));
        assert_eq!(fit_rigid(&from[..2], &from[..2]), Err(RigidFitError::TooFewPoints(2)));
    }
}
