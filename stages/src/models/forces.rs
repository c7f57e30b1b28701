//! The three wheel-rail force estimators of the dynamometric wheelset (thesis 3.2.3,
//! 4.2, 4.3; docs/conventions.md):
//! - strain gauges: harmonic elimination over N equally spaced bridges (six in the
//!   thesis, beta_j = (j - 1) 60 deg), Eqs. 3.29-3.30 and 3.37-3.38, then the 2x2
//!   system of Eq. 3.43 for (Fy, Fz) with E'_S in its second row (the thesis prints E_A),
//!   and Fx from Eq. 3.40;
//! - lasers: u_i = y + r_i beta + v(r_i) p + rug(r_i, theta) at three radii (Eq. 4.1-4.2),
//!   the roughness subtracted, a 3x3 solve for bearing play y, bearing roll beta and web
//!   deflection p, and Fy = K_FEM p (Eq. 4.3);
//! - suspension: the normal force from the primary-suspension deflection and the
//!   calibrated spring stiffness.
//!
//! Signs follow the influence coefficients they are given: the strain-gauge and laser
//! estimators return the force whose unit load produced those coefficients, so the
//! calibration fixes the convention (docs/conventions.md 1: lateral > 0 from the rail towards
//! the track centre).
//!
//! Aliasing: with N bridges the first-harmonic sum also picks up harmonics N - 1 and
//! N + 1 (5 and 7 for six bridges), and the second-harmonic sum N - 2 and N + 2. The
//! estimate is exact for influence functions without harmonics from N - 2 up; beyond
//! that, the aliased harmonics ripple with the wheel angle.

use crate::math;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ForceError {
    #[error("{0} bridges given; harmonic elimination needs at least 5 equally spaced bridges")]
    TooFewBridges(usize),
    #[error("the influence coefficients give a singular system (determinant {0:e}): check the FEM import")]
    Singular(f64),
    #[error("the laser radii or deflection shapes make the 3x3 system singular: the lasers must sit at three distinct radii with a non-linear deflection shape")]
    LaserGeometry,
    #[error("a signal is not finite")]
    NotFinite,
}

/// The first- and second-harmonic coefficients of the influence functions
/// (Eq. 3.5), strain per newton: A_k^Y, A_k^Z cosine, B_k^X sine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HarmonicCoefficients {
    pub a1_y: f64,
    pub a1_z: f64,
    pub a2_y: f64,
    pub a2_z: f64,
    pub b1_x: f64,
    pub b2_x: f64,
}

/// E_S, E_A, E'_S, E'_A of Eqs. 3.29, 3.30, 3.37, 3.38.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HarmonicSums {
    pub e_s: f64,
    pub e_a: f64,
    pub e_s2: f64,
    pub e_a2: f64,
}

/// The harmonic sums of N bridge strains at equal spacing, bridge j at
/// gamma_j = alpha + j 2 pi / N (j from 0): E = (2 / N) sum eps_j cos(k gamma_j), etc.
/// For N = 6 the factor is the thesis's 1/3.
pub fn harmonic_sums(strains: &[f64], alpha_rad: f64) -> Result<HarmonicSums, ForceError> {
    let n = strains.len();
    if n < 5 {
        return Err(ForceError::TooFewBridges(n));
    }
    if !alpha_rad.is_finite() || strains.iter().any(|e| !e.is_finite()) {
        return Err(ForceError::NotFinite);
    }
    let mut sums = HarmonicSums {
        e_s: 0.0,
        e_a: 0.0,
        e_s2: 0.0,
        e_a2: 0.0,
    };
    for (j, eps) in strains.iter().enumerate() {
        let gamma = alpha_rad + std::f64::consts::TAU * j as f64 / n as f64;
        let (s1, c1) = math::sin_cos(gamma);
        let (s2, c2) = math::sin_cos(2.0 * gamma);
        sums.e_s += eps * c1;
        sums.e_a += eps * s1;
        sums.e_s2 += eps * c2;
        sums.e_a2 += eps * s2;
    }
    let f = 2.0 / n as f64;
    sums.e_s *= f;
    sums.e_a *= f;
    sums.e_s2 *= f;
    sums.e_a2 *= f;
    Ok(sums)
}

/// Forces from the strain gauges (N).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaugeForces {
    pub fx_n: f64,
    pub fy_n: f64,
    /// Poorly conditioned: A^Z is three orders below A^Y, so only Fy is trusted and
    /// the normal force comes from the suspension.
    pub fz_n: f64,
}

/// Eq. 3.43: [A1^Y A1^Z; A2^Y A2^Z] [Fy; Fz] = [E_S; E'_S], and Fx = E_A / B1^X (Eq. 3.40).
pub fn strain_gauge_forces(c: &HarmonicCoefficients, sums: &HarmonicSums) -> Result<GaugeForces, ForceError> {
    let m = Matrix2::new(c.a1_y, c.a1_z, c.a2_y, c.a2_z);
    let det = m.determinant();
    let scale = m.abs().max().powi(2);
    if det.abs() <= 1e-14 * scale || !det.is_finite() {
        return Err(ForceError::Singular(det));
    }
    let f = m.try_inverse().ok_or(ForceError::Singular(det))? * Vector2::new(sums.e_s, sums.e_s2);
    let fx_n = if c.b1_x != 0.0 { sums.e_a / c.b1_x } else { f64::NAN };
    Ok(GaugeForces {
        fx_n,
        fy_n: f[0],
        fz_n: f[1],
    })
}

/// Fy from the first row of Eq. 3.43, E_S = A1^Y Fy + A1^Z Fz, with the normal force
/// Fz given by the suspension (thesis 3.2.3: only Fy is trusted from the bridges).
///
/// Why not the 2x2: its determinant is A1^Y A2^Z - A1^Z A2^Y, and for a web loaded at
/// the rim the force and the moment Fz e give nearly proportional first and second
/// harmonics at the gauge circle, so the two terms almost cancel. Whatever the
/// second-harmonic sum carries besides the two forces (noise, aliased harmonics 4 and
/// 8) is then multiplied by |A1^Z| / |det|: on the twin's plate hundreds of newtons.
/// The first row alone only needs A1^Y, three orders above A1^Z.
pub fn strain_gauge_lateral_force(c: &HarmonicCoefficients, sums: &HarmonicSums, normal_force_n: f64) -> Result<f64, ForceError> {
    if !normal_force_n.is_finite() {
        return Err(ForceError::NotFinite);
    }
    if c.a1_y == 0.0 || !c.a1_y.is_finite() {
        return Err(ForceError::Singular(c.a1_y));
    }
    Ok((sums.e_s - c.a1_z * normal_force_n) / c.a1_y)
}

/// The condition of Eq. 3.43's matrix: |det| / (|A1^Y A2^Z| + |A1^Z A2^Y|), 1 for
/// well separated columns, near 0 when Fy and Fz cannot be told apart.
pub fn eq_3_43_separation(c: &HarmonicCoefficients) -> f64 {
    let det = c.a1_y * c.a2_z - c.a1_z * c.a2_y;
    det.abs() / ((c.a1_y * c.a2_z).abs() + (c.a1_z * c.a2_y).abs())
}

/// The three lateral lasers: radii from the axle, the normalised deflection shape
/// there (v = 1 at the contact point), and the wheel's lateral stiffness.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaserGeometry {
    pub radius_m: [f64; 3],
    pub shape: [f64; 3],
    pub k_fem_n_per_m: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaserSolution {
    pub play_m: f64,
    pub roll_rad: f64,
    pub deflection_m: f64,
    pub fy_n: f64,
}

/// Eqs. 4.1-4.3 with the roughness at the current wheel angle already looked up.
pub fn laser_force(g: &LaserGeometry, readings_m: [f64; 3], roughness_m: [f64; 3]) -> Result<LaserSolution, ForceError> {
    if readings_m.iter().chain(&roughness_m).any(|v| !v.is_finite()) {
        return Err(ForceError::NotFinite);
    }
    let phi = Matrix3::from_fn(|i, j| match j {
        0 => 1.0,
        1 => g.radius_m[i],
        _ => g.shape[i],
    });
    let lu = phi.lu();
    let scale = g.radius_m.iter().fold(1.0f64, |a, r| a.max(r.abs()));
    if lu.determinant().abs() < 1e-12 * scale {
        return Err(ForceError::LaserGeometry);
    }
    let u = Vector3::from_fn(|i, _| readings_m[i] - roughness_m[i]);
    let q = lu.solve(&u).ok_or(ForceError::LaserGeometry)?;
    Ok(LaserSolution {
        play_m: q[0],
        roll_rad: q[1],
        deflection_m: q[2],
        fy_n: g.k_fem_n_per_m * q[2],
    })
}

/// Normal force on the wheel from its side's primary suspension (thesis 4.3): the two
/// springs of the bearing box in parallel, compressed by `deflection_m` beyond their
/// free length, plus the share of the wheelset's own weight on that wheel. The thesis
/// neglects the small offset between the spring and contact points.
pub fn suspension_normal_force(
    spring_stiffness_n_per_m: f64,
    springs_per_side: usize,
    deflection_m: f64,
    unsprung_weight_share_n: f64,
) -> f64 {
    spring_stiffness_n_per_m * springs_per_side as f64 * deflection_m + unsprung_weight_share_n
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Influence functions as Fourier series up to harmonic `kmax` (strain per N).
    struct Influence {
        y: Vec<f64>,
        z: Vec<f64>,
        x: Vec<f64>,
    }

    impl Influence {
        fn new(kmax: usize) -> Influence {
            // decaying harmonics, Z three orders below Y as in the thesis
            let y: Vec<f64> = (0..=kmax)
                .map(|k| 8e-6 * 0.55f64.powi(k as i32) * if k % 2 == 0 { 1.0 } else { -1.0 })
                .collect();
            let z: Vec<f64> = (0..=kmax).map(|k| 7e-9 * 0.6f64.powi(k as i32) * (1.0 + 0.3 * k as f64)).collect();
            let x: Vec<f64> = (0..=kmax)
                .map(|k| if k == 0 { 0.0 } else { 2e-6 * 0.5f64.powi(k as i32) })
                .collect();
            Influence { y, z, x }
        }
        fn strain(&self, gamma: f64, f: [f64; 3]) -> f64 {
            let c = |a: &[f64]| a.iter().enumerate().map(|(k, a)| a * math::cos(k as f64 * gamma)).sum::<f64>();
            let s = |a: &[f64]| a.iter().enumerate().map(|(k, a)| a * math::sin(k as f64 * gamma)).sum::<f64>();
            f[0] * s(&self.x) + f[1] * c(&self.y) + f[2] * c(&self.z)
        }
        fn coefficients(&self) -> HarmonicCoefficients {
            HarmonicCoefficients {
                a1_y: self.y[1],
                a1_z: self.z[1],
                a2_y: self.y[2],
                a2_z: self.z[2],
                b1_x: self.x[1],
                b2_x: self.x[2],
            }
        }
        fn bridges(&self, alpha: f64, f: [f64; 3]) -> Vec<f64> {
            (0..6)
                .map(|j| self.strain(alpha + j as f64 * std::f64::consts::FRAC_PI_3, f))
                .collect()
        }
    }

    #[test]
    fn harmonic_elimination_recovers_the_forces_at_every_wheel_angle() {
        // with six bridges harmonics up to 3 alias onto neither sum (4 reaches E'_S)
        let inf = Influence::new(3);
        let forces = [12.0, 65.0, 590.0];
        for deg in (0..360).step_by(7) {
            let alpha = (deg as f64).to_radians();
            let sums = harmonic_sums(&inf.bridges(alpha, forces), alpha).unwrap();
            let f = strain_gauge_forces(&inf.coefficients(), &sums).unwrap();
            assert!((f.fy_n - 65.0).abs() < 1e-9, "Fy at {deg} deg: {}", f.fy_n);
            assert!((f.fz_n - 590.0).abs() < 1e-6, "Fz at {deg} deg: {}", f.fz_n);
            assert!((f.fx_n - 12.0).abs() < 1e-9, "Fx at {deg} deg: {}", f.fx_n);
        }
    }

    #[test]
    fn higher_harmonics_alias_into_a_ripple_that_repeats_every_sixty_degrees() {
        // harmonics 4, 5, 7 and 8 reach the sums as cos(6 alpha) terms: a ripple of
        // period 60 deg, amplified into Fy through the ill-conditioned Z column
        let inf = Influence::new(8);
        let forces = [0.0, 100.0, 600.0];
        let fy = |deg: f64| {
            let alpha = deg.to_radians();
            let sums = harmonic_sums(&inf.bridges(alpha, forces), alpha).unwrap();
            strain_gauge_forces(&inf.coefficients(), &sums).unwrap().fy_n
        };
        let ripple = (0..60).map(|d| (fy(d as f64) - 100.0).abs()).fold(0.0f64, f64::max);
        assert!(ripple > 1e-3, "no ripple: {ripple}");
        for d in (0..360).step_by(11) {
            let d = d as f64;
            assert!((fy(d) - fy(d + 60.0)).abs() < 1e-9, "ripple period at {d} deg");
        }
    }

    #[test]
    fn the_first_row_with_a_known_normal_force_is_immune_to_the_second_harmonics() {
        // harmonics 4 and 8 alias onto E'_S only: the first row does not see them,
        // while Eq. 3.43's 2x2 passes them on, amplified by its near-singular columns
        let mut inf = Influence::new(3);
        inf.y.extend([0.3e-6, 0.0, 0.0, 0.0, 0.1e-6]);
        inf.z.extend([0.0; 5]);
        inf.x.extend([0.0; 5]);
        let c = inf.coefficients();
        let forces = [0.0, 80.0, 400.0];
        let (mut worst_row, mut worst_full): (f64, f64) = (0.0, 0.0);
        for deg in 0..360 {
            let alpha = (deg as f64).to_radians();
            let sums = harmonic_sums(&inf.bridges(alpha, forces), alpha).unwrap();
            worst_row = worst_row.max((strain_gauge_lateral_force(&c, &sums, 400.0).unwrap() - 80.0).abs());
            worst_full = worst_full.max((strain_gauge_forces(&c, &sums).unwrap().fy_n - 80.0).abs());
        }
        assert!(worst_row < 1e-9, "first row: {worst_row} N");
        assert!(worst_full > 1e-3, "2x2: {worst_full} N");
        assert!(eq_3_43_separation(&c) > 0.0 && eq_3_43_separation(&c) <= 1.0);
        assert_eq!(
            strain_gauge_lateral_force(&c, &harmonic_sums(&[0.0; 6], 0.0).unwrap(), f64::NAN),
            Err(ForceError::NotFinite)
        );
    }

    #[test]
    fn singular_coefficients_and_too_few_bridges_are_errors() {
        let c = HarmonicCoefficients {
            a1_y: 1.0,
            a1_z: 2.0,
            a2_y: 2.0,
            a2_z: 4.0,
            b1_x: 1.0,
            b2_x: 0.0,
        };
        let sums = HarmonicSums {
            e_s: 1.0,
            e_a: 0.0,
            e_s2: 1.0,
            e_a2: 0.0,
        };
        assert!(matches!(strain_gauge_forces(&c, &sums), Err(ForceError::Singular(_))));
        assert_eq!(harmonic_sums(&[1.0; 4], 0.0), Err(ForceError::TooFewBridges(4)));
        assert_eq!(harmonic_sums(&[1.0, 2.0, f64::NAN, 0.0, 0.0, 0.0], 0.0), Err(ForceError::NotFinite));
    }

    #[test]
    fn lasers_separate_bearing_play_roll_and_web_deflection() {
        // deflection shape of a web clamped at the hub: grows faster than linearly
        let shape = |r: f64| ((r - 0.02) / (0.0635 - 0.02)).powi(2);
        let g = LaserGeometry {
            radius_m: [0.045, 0.0, 0.030],
            shape: [shape(0.045), 0.0, shape(0.030)],
            k_fem_n_per_m: 0.8e6,
        };
        let (y, beta, p) = (35e-6, -4e-4, 75e-6);
        let rough = [12e-6, -3e-6, -20e-6];
        let readings: [f64; 3] = std::array::from_fn(|i| y + g.radius_m[i] * beta + g.shape[i] * p + rough[i]);
        let s = laser_force(&g, readings, rough).unwrap();
        assert!((s.play_m - y).abs() < 1e-15 && (s.roll_rad - beta).abs() < 1e-13 && (s.deflection_m - p).abs() < 1e-14);
        assert!((s.fy_n - 60.0).abs() < 1e-8, "{}", s.fy_n);
        // a linear shape cannot be told apart from roll
        let linear = LaserGeometry {
            shape: [0.045 / 0.0635, 0.0, 0.030 / 0.0635],
            ..g
        };
        assert_eq!(laser_force(&linear, readings, rough), Err(ForceError::LaserGeometry));
    }

    #[test]
    fn suspension_force_is_spring_force_plus_unsprung_share() {
        // 17.21 N/mm springs, two per box, 1.5 mm compression, 21 N of wheelset weight
        let n = suspension_normal_force(17_210.0, 2, 1.5e-3, 21.0);
        assert!((n - (2.0 * 17.21 * 1.5 + 21.0)).abs() < 1e-9);
    }
}
