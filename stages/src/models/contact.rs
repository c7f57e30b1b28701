//! Wheel-rail contact mechanics for the vehicle model (thesis 5.2.11; docs/conventions.md 4, 5):
//! - the Hertz contact ellipse of a conical tread on a rail head of radius R, by the
//!   closed-form approximations of Hamrock & Brewe (ASME J. Lubr. Tech. 105, 1983),
//!   within a few per cent of the elliptic-integral solution;
//! - Kalker's linear creep coefficients C11, C22, C23, C33 against the semi-axis ratio
//!   and Poisson's ratio (Kalker 1990, Table E.3, as reproduced in the railway
//!   literature), interpolated linearly;
//! - the linear creep law of Eq. 5.41, saturated by Shen, Hedrick and Elkins (1983) so
//!   the tangential force never exceeds mu N.

use crate::math;

/// Semi-axis ratio g (b/a when a < b, as "a/b" rows; a/b when a > b, as "b/a" rows) and
/// the coefficients for nu = 0, 0.25, 0.5: C11 x3, C22 x3, C23 x3, C33 x3.
/// Rows run from a/b = 0.1 (ellipse long across the rail) through 1 to b/a = 0.1
/// (long along the rail); `ratio_a_over_b` below gives each row's a/b.
// 3.14 in the table is Kalker's value, not an approximation of pi
#[allow(clippy::approx_constant)]
const KALKER: [[f64; 12]; 19] = [
    // a/b = 0.1 .. 0.9
    [2.51, 3.31, 4.85, 2.51, 2.52, 2.53, 0.334, 0.473, 0.731, 6.42, 8.28, 11.7],
    [2.59, 3.37, 4.81, 2.59, 2.63, 2.66, 0.483, 0.603, 0.809, 3.46, 4.27, 5.66],
    [2.68, 3.44, 4.80, 2.68, 2.75, 2.81, 0.607, 0.715, 0.889, 2.49, 2.96, 3.72],
    [2.78, 3.53, 4.82, 2.78, 2.88, 2.98, 0.720, 0.823, 0.977, 2.02, 2.32, 2.77],
    [2.88, 3.62, 4.83, 2.88, 3.01, 3.14, 0.827, 0.929, 1.07, 1.74, 1.93, 2.22],
    [2.98, 3.72, 4.91, 2.98, 3.14, 3.31, 0.930, 1.03, 1.18, 1.56, 1.68, 1.86],
    [3.09, 3.81, 4.97, 3.09, 3.28, 3.48, 1.03, 1.14, 1.29, 1.43, 1.50, 1.60],
    [3.19, 3.91, 5.05, 3.19, 3.41, 3.65, 1.13, 1.25, 1.40, 1.34, 1.37, 1.42],
    [3.29, 4.01, 5.12, 3.29, 3.54, 3.82, 1.23, 1.36, 1.51, 1.27, 1.27, 1.27],
    // a/b = 1
    [3.40, 4.12, 5.20, 3.40, 3.67, 3.98, 1.33, 1.47, 1.63, 1.21, 1.19, 1.16],
    // b/a = 0.9 .. 0.1
    [3.51, 4.22, 5.30, 3.51, 3.81, 4.16, 1.44, 1.59, 1.77, 1.16, 1.11, 1.06],
    [3.65, 4.36, 5.42, 3.65, 3.99, 4.39, 1.58, 1.75, 1.94, 1.10, 1.04, 0.954],
    [3.82, 4.54, 5.58, 3.82, 4.21, 4.67, 1.76, 1.95, 2.18, 1.05, 0.965, 0.852],
    [4.06, 4.78, 5.80, 4.06, 4.50, 5.04, 2.01, 2.23, 2.50, 1.01, 0.892, 0.751],
    [4.37, 5.10, 6.11, 4.37, 4.90, 5.56, 2.35, 2.62, 2.96, 0.958, 0.819, 0.650],
    [4.84, 5.57, 6.57, 4.84, 5.48, 6.31, 2.88, 3.24, 3.70, 0.912, 0.747, 0.549],
    [5.57, 6.34, 7.34, 5.57, 6.40, 7.51, 3.79, 4.32, 5.01, 0.868, 0.674, 0.446],
    [6.96, 7.78, 8.82, 6.96, 8.14, 9.79, 5.72, 6.63, 7.89, 0.828, 0.601, 0.341],
    [10.7, 11.7, 12.9, 10.7, 12.8, 16.0, 12.2, 14.6, 18.0, 0.795, 0.526, 0.228],
];

/// a/b of table row i.
fn ratio_a_over_b(i: usize) -> f64 {
    if i <= 9 {
        0.1 * (i + 1) as f64
    } else {
        1.0 / (1.0 - 0.1 * (i - 9) as f64)
    }
}

/// Kalker's coefficients at semi-axis ratio a/b (a along the rolling direction) and
/// Poisson's ratio nu (0..0.5), interpolated linearly in the table's abscissa
/// (a/b below 1, b/a above) and in nu; clamped at the table's ends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KalkerCoefficients {
    pub c11: f64,
    pub c22: f64,
    pub c23: f64,
    pub c33: f64,
}

pub fn kalker(a_over_b: f64, nu: f64) -> KalkerCoefficients {
    // abscissa running monotonically over the rows: a/b up to 1, then 2 - b/a
    let x = if a_over_b <= 1.0 { a_over_b } else { 2.0 - 1.0 / a_over_b };
    // the rows' abscissae: 0.1, 0.2, .. 1.0 for a/b, then 2 - b/a = 1.1, .., 1.9
    let abscissa = |i: usize| {
        let g = ratio_a_over_b(i);
        if g <= 1.0 {
            g
        } else {
            2.0 - 1.0 / g
        }
    };
    let x = x.clamp(abscissa(0), abscissa(KALKER.len() - 1));
    let i = (0..KALKER.len() - 1).find(|&i| x <= abscissa(i + 1)).unwrap_or(KALKER.len() - 2);
    let f = (x - abscissa(i)) / (abscissa(i + 1) - abscissa(i));
    let nu = nu.clamp(0.0, 0.5);
    let (j, g) = if nu <= 0.25 { (0, nu / 0.25) } else { (1, (nu - 0.25) / 0.25) };
    let at = |col: usize| {
        let row = |r: &[f64; 12]| r[col + j] * (1.0 - g) + r[col + j + 1] * g;
        row(&KALKER[i]) * (1.0 - f) + row(&KALKER[i + 1]) * f
    };
    KalkerCoefficients {
        c11: at(0),
        c22: at(3),
        c23: at(6),
        c33: at(9),
    }
}

/// Semi-axes of the contact ellipse (m): a along the rail, b across it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ellipse {
    pub a_m: f64,
    pub b_m: f64,
}

/// Hertz contact of a wheel (rolling radius `wheel_radius_m`, straight conical
/// generatrix) on a rail head of transverse radius `rail_head_radius_m`, both of the
/// same steel, under normal force N. Hamrock-Brewe: with R_y the larger of the two
/// principal radii (here along the rail when the wheel radius exceeds the head radius),
/// k = 1.0339 (R_y/R_x)^0.636, E_bar = 1.0003 + 0.5968 R_x/R_y, and the semi-axes
/// (6 k^2 E_bar N R / (pi E'))^(1/3) along y and (6 E_bar N R / (pi k E'))^(1/3) along x.
pub fn hertz(normal_n: f64, wheel_radius_m: f64, rail_head_radius_m: f64, youngs_pa: f64, nu: f64) -> Ellipse {
    let n = normal_n.max(0.0);
    let e_prime = youngs_pa / (1.0 - nu * nu);
    let (r_long, r_lat) = (wheel_radius_m, rail_head_radius_m);
    let r = 1.0 / (1.0 / r_long + 1.0 / r_lat);
    let (ry, rx, long_is_y) = if r_long >= r_lat {
        (r_long, r_lat, true)
    } else {
        (r_lat, r_long, false)
    };
    let k = 1.0339 * math::powf(ry / rx, 0.636);
    let e_bar = 1.0003 + 0.5968 * rx / ry;
    let semi_y = math::cbrt(6.0 * k * k * e_bar * n * r / (std::f64::consts::PI * e_prime));
    let semi_x = math::cbrt(6.0 * e_bar * n * r / (std::f64::consts::PI * k * e_prime));
    if long_is_y {
        Ellipse { a_m: semi_y, b_m: semi_x }
    } else {
        Ellipse { a_m: semi_x, b_m: semi_y }
    }
}

/// The creep stiffnesses of Eq. 5.41: f11 = G ab C11, f22 = G ab C22,
/// f23 = G (ab)^1.5 C23, f33 = G (ab)^2 C33.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CreepStiffness {
    pub f11_n: f64,
    pub f22_n: f64,
    pub f23_n_m: f64,
    pub f33_n_m2: f64,
}

pub fn creep_stiffness(e: Ellipse, shear_modulus_pa: f64, nu: f64) -> CreepStiffness {
    let ab = e.a_m * e.b_m;
    if ab <= 0.0 {
        return CreepStiffness {
            f11_n: 0.0,
            f22_n: 0.0,
            f23_n_m: 0.0,
            f33_n_m2: 0.0,
        };
    }
    let c = kalker(e.a_m / e.b_m, nu);
    let g = shear_modulus_pa;
    CreepStiffness {
        f11_n: g * ab * c.c11,
        f22_n: g * ab * c.c22,
        f23_n_m: g * math::powf(ab, 1.5) * c.c23,
        f33_n_m2: g * ab * ab * c.c33,
    }
}

/// The creep stiffnesses of one wheel-rail pair as functions of the normal force: the
/// ellipse's shape (a/b, so Kalker's coefficients) does not change with the load and
/// its size grows as N^(1/3), so f11, f22 go as N^(2/3), f23 as N and f33 as N^(4/3).
/// Precomputed once; each evaluation then costs one cube root.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CreepLaw {
    per_unit_load: CreepStiffness,
    /// The ellipse under 1 N; it grows as N^(1/3).
    unit_ellipse: Ellipse,
    kalker: KalkerCoefficients,
    shear_modulus_pa: f64,
}

impl CreepLaw {
    pub fn new(wheel_radius_m: f64, rail_head_radius_m: f64, youngs_pa: f64, nu: f64, shear_modulus_pa: f64) -> CreepLaw {
        let unit = hertz(1.0, wheel_radius_m, rail_head_radius_m, youngs_pa, nu);
        CreepLaw {
            per_unit_load: creep_stiffness(unit, shear_modulus_pa, nu),
            unit_ellipse: unit,
            kalker: kalker(unit.a_m / unit.b_m, nu),
            shear_modulus_pa,
        }
    }

    /// The contact ellipse under normal force N.
    pub fn ellipse(&self, normal_n: f64) -> Ellipse {
        let n13 = math::cbrt(normal_n.max(0.0));
        Ellipse {
            a_m: self.unit_ellipse.a_m * n13,
            b_m: self.unit_ellipse.b_m * n13,
        }
    }

    pub fn at(&self, normal_n: f64) -> CreepStiffness {
        let n13 = math::cbrt(normal_n.max(0.0));
        let n23 = n13 * n13;
        let u = &self.per_unit_load;
        CreepStiffness {
            f11_n: u.f11_n * n23,
            f22_n: u.f22_n * n23,
            f23_n_m: u.f23_n_m * n23 * n13,
            f33_n_m2: u.f33_n_m2 * n23 * n23,
        }
    }
}

/// Polach's creep force model (Polach, Wear 258, 2005, "Creep forces in simulations
/// of traction vehicles running on adhesion limit", the thesis's ref. [38]): the
/// tangential stress grows linearly from the leading edge of the contact ellipse up to
/// the friction limit, which gives
///   F = (2 Q mu / pi) [k_A e / (1 + (k_A e)^2) + atan(k_S e)],
///   e = pi G a b c_jj s_C / (4 Q mu),  c_jj = sqrt((c11 s_x / s)^2 + (c22 s_y / s)^2),
/// along the creepage, with a friction falling with the slip velocity w,
/// mu = mu0 ((1 - A) exp(-B w) + A), and the lateral force of spin of Polach's 1999
/// method (Vehicle System Dynamics 33 suppl., "A fast wheel-rail forces calculation
/// computer code"), which adds the spin to the lateral creepage it acts with. For small
/// creepages it is Kalker's linear law (Eq. 5.41) times (k_A + k_S) / 2.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PolachParams {
    /// k_A, the reduction of Kalker's coefficient in the area of adhesion.
    pub k_a: f64,
    /// k_S, in the area of slip (k_S <= k_A <= 1).
    pub k_s: f64,
    /// A = mu_infinity / mu0, the friction left at infinite slip velocity.
    pub friction_ratio_at_slip: f64,
    /// B (s/m), how fast the friction falls with the slip velocity.
    pub friction_decay_s_per_m: f64,
}

impl PolachParams {
    /// Polach 2005's parameters for dry rails (its recommended set for engineering
    /// applications): k_A 1, k_S 0.4, A 0.4, B 0.6 s/m.
    pub const DRY: PolachParams = PolachParams {
        k_a: 1.0,
        k_s: 0.4,
        friction_ratio_at_slip: 0.4,
        friction_decay_s_per_m: 0.6,
    };
}

/// Polach's tangential forces on the wheel (contact frame, opposing the creepages as
/// Kalker's do) for creepages xi_x, xi_y (-), spin (1/m), normal force N, friction
/// mu0 and the rolling speed (m/s, for the slip velocity). `factor` is |F| / (mu N),
/// the share of the friction limit in use; the spin moment is left out, as Polach does.
#[allow(clippy::too_many_arguments)]
pub fn polach_forces(
    law: &CreepLaw,
    xi_x: f64,
    xi_y: f64,
    spin_1_m: f64,
    normal_n: f64,
    mu0: f64,
    speed_m_s: f64,
    p: &PolachParams,
) -> CreepForces {
    let none = CreepForces::default();
    if normal_n <= 0.0 || mu0 <= 0.0 {
        return none;
    }
    let e = law.ellipse(normal_n);
    let (a, b, g) = (e.a_m, e.b_m, law.shear_modulus_pa);
    let c = law.kalker;
    // the spin joins the lateral creepage where it acts with it (Polach 1999)
    let with_spin = xi_y + spin_1_m * a;
    let xi_yc = if with_spin.abs() > xi_y.abs() { with_spin } else { xi_y };
    let s_c = (xi_x * xi_x + xi_yc * xi_yc).sqrt();
    if s_c == 0.0 {
        return none;
    }
    let mu =
        mu0 * ((1.0 - p.friction_ratio_at_slip) * math::exp(-p.friction_decay_s_per_m * s_c * speed_m_s.abs()) + p.friction_ratio_at_slip);
    let s = (xi_x * xi_x + xi_y * xi_y).sqrt();
    let c_jj = if s > 0.0 {
        ((c.c11 * xi_x).powi(2) + (c.c22 * xi_y).powi(2)).sqrt() / s
    } else {
        0.0
    };
    let eps = std::f64::consts::PI * g * a * b * c_jj * s_c / (4.0 * normal_n * mu);
    let ka_eps = p.k_a * eps;
    let f = 2.0 * normal_n * mu / std::f64::consts::PI * (ka_eps / (1.0 + ka_eps * ka_eps) + math::atan(p.k_s * eps));
    // lateral force of spin (Polach 1999)
    let k_shape = 1.0 + 6.3 * (1.0 - math::exp(-a / b));
    let eps_m = 8.0 * b * (a * b).sqrt() * g * c.c23 * xi_yc.abs() / (3.0 * k_shape * normal_n * mu);
    let delta = (eps_m * eps_m - 1.0) / (eps_m * eps_m + 1.0);
    let f_spin = 9.0 / 16.0
        * a
        * normal_n
        * mu
        * k_shape
        * (eps_m * (-delta.powi(3) / 3.0 + delta * delta / 2.0 - 1.0 / 6.0) + {
            let rest = (1.0 - delta * delta).max(0.0);
            rest * rest.sqrt() / 3.0
        });
    let fx = -f * xi_x / s_c;
    let fy = -(f * xi_y + f_spin * spin_1_m) / s_c;
    CreepForces {
        fx_n: fx,
        fy_n: fy,
        mz_n_m: 0.0,
        factor: (fx * fx + fy * fy).sqrt() / (mu0 * normal_n),
    }
}

/// Tangential forces (contact frame): longitudinal, lateral, spin moment.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CreepForces {
    pub fx_n: f64,
    pub fy_n: f64,
    pub mz_n_m: f64,
    /// Saturation factor applied to the linear forces (1 = linear); for Polach's law
    /// the share of the friction limit in use, |F| / (mu0 N).
    pub factor: f64,
}

/// Eq. 5.41 with the creepages (longitudinal, lateral, spin in 1/m), then saturated
/// (Shen-Hedrick-Elkins): with u = |F_lin| / (mu N), |F| = mu N (u - u^2/3 + u^3/27)
/// for u < 3 and mu N beyond. Fx and Fy are scaled alike; the spin moment too, so that
/// nothing of the tangential law grows without bound.
pub fn creep_forces(f: &CreepStiffness, xi_x: f64, xi_y: f64, xi_spin_1_m: f64, normal_n: f64, mu: f64) -> CreepForces {
    let fx = -f.f11_n * xi_x;
    let fy = -f.f22_n * xi_y - f.f23_n_m * xi_spin_1_m;
    let mz = f.f23_n_m * xi_y - f.f33_n_m2 * xi_spin_1_m;
    // forces of newtons: nothing for hypot's scaling to guard against
    let linear = (fx * fx + fy * fy).sqrt();
    let limit = mu * normal_n.max(0.0);
    let factor = if linear <= 0.0 || limit <= 0.0 {
        if limit <= 0.0 {
            0.0
        } else {
            1.0
        }
    } else {
        let u = linear / limit;
        if u < 3.0 {
            (u - u * u / 3.0 + u * u * u / 27.0) / u
        } else {
            1.0 / u
        }
    };
    CreepForces {
        fx_n: fx * factor,
        fy_n: fy * factor,
        mz_n_m: mz * factor,
        factor,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kalker_table_gives_the_published_values_and_interpolates_between_them() {
        let c = kalker(1.0, 0.25);
        assert!((c.c11 - 4.12).abs() < 1e-12 && (c.c22 - 3.67).abs() < 1e-12 && (c.c23 - 1.47).abs() < 1e-12);
        // b/a = 0.5 row, nu = 0.25
        let c = kalker(2.0, 0.25);
        assert!((c.c11 - 5.10).abs() < 1e-12 && (c.c33 - 0.819).abs() < 1e-12);
        // half-way in nu and in the abscissa
        let c = kalker(0.95, 0.125);
        let expected = 0.25 * (3.29 + 4.01 + 3.40 + 4.12);
        assert!((c.c11 - expected).abs() < 1e-9, "{}", c.c11);
        // monotone in the ratio for C22
        assert!(kalker(0.3, 0.3).c22 < kalker(3.0, 0.3).c22);
    }

    #[test]
    fn hertz_ellipse_of_equal_radii_is_a_circle_of_the_classic_size() {
        // crossed cylinders of equal radius r: a sphere of radius r on a flat,
        // a = (3 N r / (4 E*))^(1/3) with E* = E / (2 (1 - nu^2))
        let (n, r, e, nu) = (100.0, 0.05, 210e9, 0.3);
        let c = hertz(n, r, r, e, nu);
        let e_star = e / (1.0 - nu * nu) / 2.0;
        let a = math::cbrt(3.0 * n * r / (4.0 * e_star));
        assert!((c.a_m / c.b_m - 1.0339).abs() < 1e-3);
        assert!(((c.a_m * c.b_m).sqrt() / a - 1.0).abs() < 0.02, "{} vs {a}", (c.a_m * c.b_m).sqrt());
        // the scaled wheel on a 30 mm head: long along the rail, grows as N^(1/3)
        let w = hertz(59.0, 0.0635, 0.03, e, nu);
        assert!(w.a_m > w.b_m);
        let w8 = hertz(8.0 * 59.0, 0.0635, 0.03, e, nu);
        assert!((w8.a_m / w.a_m - 2.0).abs() < 1e-9);
    }

    #[test]
    fn polach_is_kalker_times_the_reduction_for_small_creepage_and_saturates_at_mu_n() {
        let law = CreepLaw::new(0.0635, 0.03, 200e9, 0.3, 77e9);
        let (n, mu) = (59.0, 0.3);
        let k = law.at(n);
        let p = PolachParams::DRY;
        let reduction = 0.5 * (p.k_a + p.k_s);
        // longitudinal, lateral and spin alone, each against the linear law
        let small = 1e-6;
        let x = polach_forces(&law, small, 0.0, 0.0, n, mu, 2.0, &p);
        assert!((x.fx_n / (-k.f11_n * small) - reduction).abs() < 1e-3, "{x:?}");
        let y = polach_forces(&law, 0.0, small, 0.0, n, mu, 2.0, &p);
        assert!((y.fy_n / (-k.f22_n * small) - reduction).abs() < 1e-3, "{y:?}");
        let spin = polach_forces(&law, 0.0, 0.0, small, n, mu, 2.0, &p);
        assert!((spin.fy_n / (-k.f23_n_m * small) - 1.0).abs() < 1e-2, "{spin:?}");
        // large creepage: the force tends to the friction at that slip velocity, never above mu0 N
        for xi in [1e-3, 1e-2, 0.1, 1.0] {
            let c = polach_forces(&law, xi, -0.5 * xi, 0.0, n, mu, 2.0, &p);
            assert!(c.factor <= 1.0 + 1e-12 && c.factor > 0.0, "{xi}: {c:?}");
        }
        let slow = polach_forces(&law, 0.05, 0.0, 0.0, n, mu, 0.01, &p);
        let fast = polach_forces(&law, 0.05, 0.0, 0.0, n, mu, 20.0, &p);
        assert!(fast.factor < slow.factor, "friction falls with the slip velocity");
        assert_eq!(polach_forces(&law, 0.01, 0.0, 0.0, 0.0, mu, 2.0, &p), CreepForces::default());
    }

    #[test]
    fn saturated_creep_never_exceeds_mu_n_and_is_linear_for_small_creepage() {
        let f = creep_stiffness(hertz(59.0, 0.0635, 0.03, 210e9, 0.3), 80e9, 0.3);
        let small = creep_forces(&f, 1e-6, 0.0, 0.0, 59.0, 0.3);
        assert!((small.fx_n + f.f11_n * 1e-6).abs() < 1e-3 * f.f11_n * 1e-6);
        for xi in [1e-4, 1e-3, 1e-2, 0.1, 1.0] {
            let c = creep_forces(&f, xi, -2.0 * xi, 5.0 * xi, 59.0, 0.3);
            assert!(math::hypot(c.fx_n, c.fy_n) <= 0.3 * 59.0 * (1.0 + 1e-12), "{xi}");
        }
        // the precomputed law agrees with the ellipse computed at the load
        let law = CreepLaw::new(0.0635, 0.03, 210e9, 0.3, 80e9).at(59.0);
        for (a, b) in [
            (law.f11_n, f.f11_n),
            (law.f22_n, f.f22_n),
            (law.f23_n_m, f.f23_n_m),
            (law.f33_n_m2, f.f33_n_m2),
        ] {
            assert!((a / b - 1.0).abs() < 1e-12, "{a} vs {b}");
        }
        let lifted = creep_forces(&f, 0.01, 0.01, 0.0, -5.0, 0.3);
        assert_eq!((lifted.fx_n, lifted.fy_n), (0.0, 0.0));
    }
}
