//! The wheel web as an annular Kirchhoff plate: the twin's stand-in for the thesis's
//! ANSYS model (thesis 3.2, Fig. 3.18; docs/conventions.md).
//!
//! The web (thickness h, flexural rigidity D = E h^3 / 12 (1 - nu^2)) is clamped at
//! the hub radius a and free at the rim radius b, where the tread loads enter:
//! - the lateral force Fy as a transverse edge force;
//! - the vertical force Fz, in the web plane, through its lateral offset e from the
//!   web's mid-plane: a radial edge moment Fz e;
//! - the longitudinal force Fx, tangential, through the same offset: a twisting edge
//!   moment Fx e, which Kirchhoff's free-edge condition turns into the equivalent
//!   transverse edge force d(Fx e delta)/(b d theta), odd in the angle.
//!
//! In-plane loads do not bend a Kirchhoff plate, and the bridges read the differential
//! (bending) strain only, so that is all the strain gauges can see (Eq. 3.2).
//!
//! Each load is concentrated at the load line theta = 0 and expanded in a Fourier
//! series; every harmonic k is solved in closed form: W_k(r) from the four solutions
//! of the biharmonic equation (r^k, r^(k+2), r^-k, r^(2-k), with the logarithmic ones
//! for k = 0 and 1), clamped at a (W = W' = 0), and at b the radial moment
//! M_r = -D [W'' + nu (W'/r - k^2 W/r^2)] and the Kirchhoff shear
//! V_r = -D [d/dr lap W - (1 - nu) k^2 (W' - W/r) / r^2] equal to the applied edge
//! loads (Szilard, Theories and Applications of Plate Analysis, 2004, 2.8).
//!
//! Positive w is the direction of a positive lateral force (towards the track centre
//! on the instrumented wheel, docs/conventions.md 1). The differential radial strain of a bridge
//! is that of the face the force points away from minus that of the other face:
//! eps = h d2w/dr2 (the two faces at z = -+h/2 with eps_r = -z d2w/dr2).

use nalgebra::{Matrix4, Vector4};
use stages::math;

/// What the plate is made of and where it is held and loaded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlateGeometry {
    pub youngs_modulus_pa: f64,
    pub poisson_ratio: f64,
    pub thickness_m: f64,
    pub hub_radius_m: f64,
    pub rim_radius_m: f64,
    /// Standard deviation (rad) of the wrapped Gaussian over which the tread ring
    /// spreads a contact load along the rim; 0 loads the web edge at a point.
    pub load_spread_rad: f64,
    /// Harmonics kept in every series; the edge deflection under a point load
    /// converges as k^-3, the interior far faster.
    pub harmonics: usize,
}

/// The four basis functions of one harmonic: c r^p for plain powers, or (r/b)^q ln(r/b).
#[derive(Debug, Clone, Copy)]
enum Basis {
    /// (scale / r)^(-p) style: value = (r / r_ref)^p with r_ref chosen so the value
    /// stays within [0, 1] on the web.
    Power {
        p: f64,
        r_ref: f64,
    },
    PowLog {
        q: f64,
        b: f64,
    },
}

impl Basis {
    /// Value and first three derivatives in r.
    fn eval(self, r: f64) -> [f64; 4] {
        match self {
            Basis::Power { p, r_ref } => {
                let f = math::powf(r / r_ref, p);
                [
                    f,
                    p * f / r,
                    p * (p - 1.0) * f / (r * r),
                    p * (p - 1.0) * (p - 2.0) * f / (r * r * r),
                ]
            }
            Basis::PowLog { q, b } => {
                let rho = r / b;
                let l = math::ln(rho);
                let g = math::powf(rho, q);
                // d/dr of (r/b)^q ln(r/b), written with g = (r/b)^q
                [
                    g * l,
                    g / r * (q * l + 1.0),
                    g / (r * r) * (q * (q - 1.0) * l + 2.0 * q - 1.0),
                    g / (r * r * r) * (q * (q - 1.0) * (q - 2.0) * l + 3.0 * q * q - 6.0 * q + 2.0),
                ]
            }
        }
    }
}

/// The radial shapes W_k(r) of one load, harmonic by harmonic: w = sum W_k(r) cos(k theta)
/// for even loads, sin for the odd one.
#[derive(Debug, Clone)]
pub struct Response {
    basis: Vec<[Basis; 4]>,
    coefficients: Vec<Vector4<f64>>,
}

impl Response {
    /// d^n W_k / dr^n at r (n = 0..3).
    pub fn radial(&self, k: usize, r: f64, n: usize) -> f64 {
        let c = &self.coefficients[k];
        self.basis[k].iter().enumerate().map(|(i, b)| c[i] * b.eval(r)[n]).sum()
    }

    pub fn harmonics(&self) -> usize {
        self.coefficients.len()
    }
}

/// The unit loads of one contact point: Fy, Fz through the offset, Fx through the offset.
#[derive(Debug, Clone)]
pub struct UnitResponses {
    pub lateral: Response,
    pub vertical: Response,
    pub longitudinal: Response,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Parity {
    Even,
    Odd,
}

impl PlateGeometry {
    pub fn rigidity_n_m(&self) -> f64 {
        let nu = self.poisson_ratio;
        self.youngs_modulus_pa * self.thickness_m.powi(3) / (12.0 * (1.0 - nu * nu))
    }

    fn basis(&self, k: usize) -> [Basis; 4] {
        let (a, b) = (self.hub_radius_m, self.rim_radius_m);
        let kf = k as f64;
        match k {
            0 => [
                Basis::Power { p: 0.0, r_ref: b },
                Basis::Power { p: 2.0, r_ref: b },
                Basis::PowLog { q: 0.0, b },
                Basis::PowLog { q: 2.0, b },
            ],
            1 => [
                Basis::Power { p: 1.0, r_ref: b },
                Basis::Power { p: 3.0, r_ref: b },
                Basis::Power { p: -1.0, r_ref: a },
                Basis::PowLog { q: 1.0, b },
            ],
            _ => [
                Basis::Power { p: kf, r_ref: b },
                Basis::Power { p: kf + 2.0, r_ref: b },
                Basis::Power { p: -kf, r_ref: a },
                Basis::Power { p: 2.0 - kf, r_ref: a },
            ],
        }
    }

    /// Solves harmonic k for an edge force amplitude `force_n_per_m` and an edge
    /// moment amplitude `moment_n` (both per unit length of rim).
    fn solve_harmonic(&self, k: usize, force_n_per_m: f64, moment_n: f64) -> (Vector4<f64>, [Basis; 4]) {
        let basis = self.basis(k);
        let (a, b) = (self.hub_radius_m, self.rim_radius_m);
        let (d, nu) = (self.rigidity_n_m(), self.poisson_ratio);
        let k2 = (k * k) as f64;
        let mut m = Matrix4::zeros();
        for (j, f) in basis.iter().enumerate() {
            let at_a = f.eval(a);
            let (moment, shear) = moment_and_shear(d, nu, k2, b, f.eval(b));
            m[(0, j)] = at_a[0];
            m[(1, j)] = at_a[1] * a;
            m[(2, j)] = moment * b * b / d;
            m[(3, j)] = shear * b * b * b / d;
        }
        // rows scaled by b^2/D and b^3/D so every entry is of order one
        let rhs = Vector4::new(0.0, 0.0, moment_n * b * b / d, force_n_per_m * b * b * b / d);
        let c = m.lu().solve(&rhs).unwrap_or_else(Vector4::zeros);
        (c, basis)
    }

    /// The response to a load concentrated at the load line, given the Fourier
    /// amplitude (per unit rim length) of its edge force and edge moment per harmonic.
    fn response(&self, amplitudes: impl Fn(usize) -> (f64, f64)) -> Response {
        let mut basis = Vec::with_capacity(self.harmonics + 1);
        let mut coefficients = Vec::with_capacity(self.harmonics + 1);
        for k in 0..=self.harmonics {
            let (f, m) = amplitudes(k);
            let (c, b) = self.solve_harmonic(k, f, m);
            basis.push(b);
            coefficients.push(c);
        }
        Response { basis, coefficients }
    }

    /// Unit loads at a contact point whose line of action is offset `offset_m` from the
    /// web's mid-plane (> 0 towards the side positive w points to).
    pub fn unit_responses(&self, offset_m: f64) -> UnitResponses {
        let b = self.rim_radius_m;
        let pi = std::f64::consts::PI;
        // a concentrated edge load P at theta = 0 has line density (P / b) delta(theta):
        // amplitude P / (2 pi b) at k = 0 and P / (pi b) above
        // spread by the tread ring: a wrapped Gaussian's Fourier coefficients
        let spread = |k: usize| math::exp(-0.5 * (k as f64 * self.load_spread_rad).powi(2));
        let share = |k: usize| spread(k) * if k == 0 { 1.0 / (2.0 * pi * b) } else { 1.0 / (pi * b) };
        UnitResponses {
            lateral: self.response(|k| (share(k), 0.0)),
            vertical: self.response(|k| (0.0, offset_m * share(k))),
            // twisting moment T delta(theta) / b: equivalent edge force (1/b) dT/dtheta,
            // whose sine amplitude is -k T / (pi b^2)
            longitudinal: self.response(|k| (-(k as f64) * spread(k) * offset_m / (pi * b * b), 0.0)),
        }
    }
}

/// Radial moment M_r = -D [W'' + nu (W'/r - k^2 W/r^2)] and Kirchhoff shear
/// V_r = -D [d/dr lap W - (1 - nu) k^2 (W' - W/r) / r^2] of harmonic k (k2 = k^2) at r,
/// from W and its first three derivatives there; d/dr lap W = W''' + W''/r - W'/r^2 -
/// k^2 (W'/r^2 - 2 W/r^3).
fn moment_and_shear(d: f64, nu: f64, k2: f64, r: f64, [w, w1, w2, w3]: [f64; 4]) -> (f64, f64) {
    let moment = -d * (w2 + nu * (w1 / r - k2 * w / (r * r)));
    let dlap = w3 + w2 / r - w1 / (r * r) - k2 * (w1 / (r * r) - 2.0 * w / (r * r * r));
    let shear = -d * (dlap - (1.0 - nu) * k2 * (w1 - w / r) / (r * r));
    (moment, shear)
}

/// Sums a series at angle theta: cos for even loads, sin for the odd one.
fn series(r: &Response, parity: Parity, theta: f64, term: impl Fn(usize) -> f64) -> f64 {
    (0..r.harmonics())
        .map(|k| {
            let t = k as f64 * theta;
            term(k)
                * match parity {
                    Parity::Even => math::cos(t),
                    Parity::Odd => math::sin(t),
                }
        })
        .sum()
}

impl Response {
    /// Deflection (m per unit load) at radius r and angle theta from the load line.
    pub fn deflection(&self, parity: Parity, r: f64, theta: f64) -> f64 {
        series(self, parity, theta, |k| self.radial(k, r, 0))
    }

    /// Differential radial strain of a bridge (per unit load) at radius r, angle theta.
    pub fn bridge_strain(&self, parity: Parity, thickness_m: f64, r: f64, theta: f64) -> f64 {
        series(self, parity, theta, |k| thickness_m * self.radial(k, r, 2))
    }

    /// Fourier amplitudes of the differential strain at radius r, harmonic by harmonic.
    pub fn strain_harmonics(&self, thickness_m: f64, r: f64) -> Vec<f64> {
        (0..self.harmonics()).map(|k| thickness_m * self.radial(k, r, 2)).collect()
    }

    /// The radial moment and Kirchhoff shear of harmonic k at r, for checks.
    #[cfg(test)]
    fn edge_loads(&self, plate: &PlateGeometry, k: usize, r: f64) -> (f64, f64) {
        let w = [0, 1, 2, 3].map(|n| self.radial(k, r, n));
        moment_and_shear(plate.rigidity_n_m(), plate.poisson_ratio, (k * k) as f64, r, w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn web() -> PlateGeometry {
        PlateGeometry {
            youngs_modulus_pa: 193e9,
            poisson_ratio: 0.3,
            thickness_m: 2e-3,
            hub_radius_m: 0.02,
            rim_radius_m: 0.0635,
            load_spread_rad: 0.0,
            harmonics: 400,
        }
    }

    #[test]
    fn every_harmonic_meets_its_boundary_conditions() {
        let p = web();
        let u = p.unit_responses(1e-3);
        let (a, b) = (p.hub_radius_m, p.rim_radius_m);
        let pi = std::f64::consts::PI;
        for k in [0usize, 1, 2, 3, 7, 40, 300] {
            for (resp, force, moment) in [
                (&u.lateral, if k == 0 { 1.0 / (2.0 * pi * b) } else { 1.0 / (pi * b) }, 0.0),
                (&u.vertical, 0.0, 1e-3 * if k == 0 { 1.0 / (2.0 * pi * b) } else { 1.0 / (pi * b) }),
            ] {
                let scale = resp.radial(k, b, 0).abs().max(1e-30);
                assert!(resp.radial(k, a, 0).abs() < 1e-9 * scale, "W(a), k {k}");
                assert!(resp.radial(k, a, 1).abs() * a < 1e-9 * scale, "W'(a), k {k}");
                let (m, v) = resp.edge_loads(&p, k, b);
                assert!(
                    (m - moment).abs() < 1e-8 * (force * b).max(moment.abs()),
                    "M_r(b), k {k}: {m} vs {moment}"
                );
                assert!(
                    (v - force).abs() < 1e-8 * force.max(moment.abs() / b),
                    "V_r(b), k {k}: {v} vs {force}"
                );
            }
        }
    }

    #[test]
    fn edge_compliance_is_reciprocal() {
        // Maxwell-Betti: the deflection under a unit edge moment equals minus the edge
        // slope under a unit edge force at the same points (the moment's work conjugate
        // is -dw/dr); a wrong twisting term in the Kirchhoff shear breaks it for k >= 1
        let p = web();
        let b = p.rim_radius_m;
        let u = p.unit_responses(1.0);
        for theta in [0.0, 0.4, 1.3, 3.0] {
            let w_from_moment = u.vertical.deflection(Parity::Even, b, theta);
            let slope_from_force = series(&u.lateral, Parity::Even, theta, |k| u.lateral.radial(k, b, 1));
            assert!(
                (w_from_moment + slope_from_force).abs() < 1e-6 * slope_from_force.abs().max(1e-12),
                "at {theta}: {w_from_moment} vs {slope_from_force}"
            );
        }
    }

    #[test]
    fn a_lateral_force_bends_the_web_towards_it() {
        let p = web();
        let u = p.unit_responses(0.0);
        let w = u.lateral.deflection(Parity::Even, p.rim_radius_m, 0.0);
        assert!(w > 0.0);
        // the far side of the rim moves less than the loaded side
        assert!(u.lateral.deflection(Parity::Even, p.rim_radius_m, std::f64::consts::PI) < 0.3 * w);
        // the bridge under the load line reads a positive strain near the hub
        assert!(u.lateral.bridge_strain(Parity::Even, p.thickness_m, 0.025, 0.0) > 0.0);
    }
}
