//! Forward-mode automatic differentiation for the 3D model's kinematics (thesis 5.3.3:
//! "all the formulation ... can be developed using general purpose symbolic
//! programs"): a number that carries, beside its value, its partial derivatives with
//! respect to one body's six coordinates, its rate along the velocities (the
//! directional derivative along q', which is H q' for a position), and the second
//! directional derivative along q' (the velocity-dependent acceleration term
//! h = H' q' of Eq. 5.83). Every derivative is exact to rounding: no differencing.
//!
//! Seeding: coordinate k of a body is `Jet::coordinate(q_k, k, qdot_k)`; a constant is
//! `Jet::constant`.

// the six partials are handled slot by slot
#![allow(clippy::needless_range_loop)]

use crate::math;
use std::ops::{Add, Div, Mul, Neg, Sub};

/// Coordinates per body (s, r_y, r_z, phi, theta, psi: Eq. 5.64).
pub const N: usize = 6;

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Jet {
    pub v: f64,
    /// d/dq_k for the body's six coordinates.
    pub d: [f64; N],
    /// d/dt along the velocities: sum_k d_k qdot_k.
    pub rate: f64,
    /// d2/dt2 along the velocities at zero acceleration: qdot^T (d2/dq2) qdot.
    pub curve: f64,
}

impl Jet {
    pub fn constant(v: f64) -> Jet {
        Jet { v, ..Jet::default() }
    }

    pub fn coordinate(v: f64, k: usize, qdot: f64) -> Jet {
        let mut d = [0.0; N];
        d[k] = 1.0;
        Jet {
            v,
            d,
            rate: qdot,
            curve: 0.0,
        }
    }

    /// f(self) by the chain rule, given f, f' and f'' at self's value.
    #[inline(always)]
    pub fn chain(self, f: f64, df: f64, d2f: f64) -> Jet {
        let mut d = self.d;
        for x in d.iter_mut() {
            *x *= df;
        }
        Jet {
            v: f,
            d,
            rate: df * self.rate,
            curve: df * self.curve + d2f * self.rate * self.rate,
        }
    }

    pub fn sin(self) -> Jet {
        let (s, c) = math::sin_cos(self.v);
        self.chain(s, c, -s)
    }

    pub fn cos(self) -> Jet {
        let (s, c) = math::sin_cos(self.v);
        self.chain(c, -s, -c)
    }

    /// (sin, cos) sharing one evaluation.
    pub fn sin_cos(self) -> (Jet, Jet) {
        let (s, c) = math::sin_cos(self.v);
        (self.chain(s, c, -s), self.chain(c, -s, -c))
    }

    pub fn sqrt(self) -> Jet {
        let r = self.v.sqrt();
        self.chain(r, 0.5 / r, -0.25 / (r * self.v))
    }

    #[inline(always)]
    pub fn scale(self, k: f64) -> Jet {
        let mut d = self.d;
        for x in d.iter_mut() {
            *x *= k;
        }
        Jet {
            v: self.v * k,
            d,
            rate: self.rate * k,
            curve: self.curve * k,
        }
    }

    /// self * a + other * b, in one pass (the rotations' columns).
    #[inline(always)]
    fn mix(self, a: Jet, other: Jet, b: Jet) -> Jet {
        self * a + other * b
    }
}

impl Add for Jet {
    type Output = Jet;
    #[inline(always)]
    fn add(self, o: Jet) -> Jet {
        let mut d = self.d;
        for k in 0..N {
            d[k] += o.d[k];
        }
        Jet {
            v: self.v + o.v,
            d,
            rate: self.rate + o.rate,
            curve: self.curve + o.curve,
        }
    }
}

impl Sub for Jet {
    type Output = Jet;
    #[inline(always)]
    fn sub(self, o: Jet) -> Jet {
        let mut d = self.d;
        for k in 0..N {
            d[k] -= o.d[k];
        }
        Jet {
            v: self.v - o.v,
            d,
            rate: self.rate - o.rate,
            curve: self.curve - o.curve,
        }
    }
}

impl Mul for Jet {
    type Output = Jet;
    #[inline(always)]
    fn mul(self, o: Jet) -> Jet {
        let mut d = [0.0; N];
        for k in 0..N {
            d[k] = self.d[k] * o.v + self.v * o.d[k];
        }
        Jet {
            v: self.v * o.v,
            d,
            rate: self.rate * o.v + self.v * o.rate,
            curve: self.curve * o.v + 2.0 * self.rate * o.rate + self.v * o.curve,
        }
    }
}

impl Div for Jet {
    type Output = Jet;
    #[inline]
    fn div(self, o: Jet) -> Jet {
        let inv = o.chain(1.0 / o.v, -1.0 / (o.v * o.v), 2.0 / (o.v * o.v * o.v));
        self * inv
    }
}

impl Neg for Jet {
    type Output = Jet;
    fn neg(self) -> Jet {
        self.scale(-1.0)
    }
}

impl Add<f64> for Jet {
    type Output = Jet;
    fn add(mut self, o: f64) -> Jet {
        self.v += o;
        self
    }
}

impl Sub<f64> for Jet {
    type Output = Jet;
    fn sub(mut self, o: f64) -> Jet {
        self.v -= o;
        self
    }
}

impl Mul<f64> for Jet {
    type Output = Jet;
    fn mul(self, o: f64) -> Jet {
        self.scale(o)
    }
}

/// A 3-vector of jets.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct V3(pub [Jet; 3]);

/// A 3x3 matrix of jets, row-major.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct M3(pub [[Jet; 3]; 3]);

impl V3 {
    pub fn constant(v: [f64; 3]) -> V3 {
        V3(v.map(Jet::constant))
    }

    pub fn value(&self) -> nalgebra::Vector3<f64> {
        nalgebra::Vector3::new(self.0[0].v, self.0[1].v, self.0[2].v)
    }

    /// d/dq_k of the vector.
    pub fn partial(&self, k: usize) -> nalgebra::Vector3<f64> {
        nalgebra::Vector3::new(self.0[0].d[k], self.0[1].d[k], self.0[2].d[k])
    }

    pub fn rate(&self) -> nalgebra::Vector3<f64> {
        nalgebra::Vector3::new(self.0[0].rate, self.0[1].rate, self.0[2].rate)
    }

    pub fn curve(&self) -> nalgebra::Vector3<f64> {
        nalgebra::Vector3::new(self.0[0].curve, self.0[1].curve, self.0[2].curve)
    }

    pub fn dot(&self, o: &V3) -> Jet {
        self.0[0] * o.0[0] + self.0[1] * o.0[1] + self.0[2] * o.0[2]
    }

    pub fn add(&self, o: &V3) -> V3 {
        V3(std::array::from_fn(|i| self.0[i] + o.0[i]))
    }

    pub fn sub(&self, o: &V3) -> V3 {
        V3(std::array::from_fn(|i| self.0[i] - o.0[i]))
    }
}

impl M3 {
    pub fn identity() -> M3 {
        M3(std::array::from_fn(|i| {
            std::array::from_fn(|j| Jet::constant(if i == j { 1.0 } else { 0.0 }))
        }))
    }

    /// Rotation about x, y or z (axis 0, 1, 2) by the jet angle.
    pub fn rotation(axis: usize, angle: Jet) -> M3 {
        let (s, c) = angle.sin_cos();
        let (one, zero) = (Jet::constant(1.0), Jet::constant(0.0));
        M3(match axis {
            0 => [[one, zero, zero], [zero, c, -s], [zero, s, c]],
            1 => [[c, zero, s], [zero, one, zero], [-s, zero, c]],
            _ => [[c, -s, zero], [s, c, zero], [zero, zero, one]],
        })
    }

    /// self R_axis(angle): a rotation about one axis changes two columns only.
    pub fn rotate(&self, axis: usize, angle: Jet) -> M3 {
        let (sn, cs) = angle.sin_cos();
        let (i, j) = match axis {
            0 => (1, 2),
            1 => (2, 0),
            _ => (0, 1),
        };
        let mut out = *self;
        for r in 0..3 {
            let (a, b) = (self.0[r][i], self.0[r][j]);
            // R_axis maps e_i -> c e_i + s e_j and e_j -> -s e_i + c e_j
            out.0[r][i] = a.mix(cs, b, sn);
            out.0[r][j] = b.mix(cs, -a, sn);
        }
        out
    }

    pub fn mul(&self, o: &M3) -> M3 {
        M3(std::array::from_fn(|i| {
            std::array::from_fn(|j| self.0[i][0] * o.0[0][j] + self.0[i][1] * o.0[1][j] + self.0[i][2] * o.0[2][j])
        }))
    }

    pub fn apply(&self, v: &V3) -> V3 {
        V3(std::array::from_fn(|i| {
            self.0[i][0] * v.0[0] + self.0[i][1] * v.0[1] + self.0[i][2] * v.0[2]
        }))
    }

    /// self^T v.
    pub fn apply_transpose(&self, v: &V3) -> V3 {
        V3(std::array::from_fn(|i| {
            self.0[0][i] * v.0[0] + self.0[1][i] * v.0[1] + self.0[2][i] * v.0[2]
        }))
    }

    pub fn value(&self) -> nalgebra::Matrix3<f64> {
        nalgebra::Matrix3::from_fn(|i, j| self.0[i][j].v)
    }

    fn part(&self, f: impl Fn(&Jet) -> f64) -> nalgebra::Matrix3<f64> {
        nalgebra::Matrix3::from_fn(|i, j| f(&self.0[i][j]))
    }

    /// The body-frame angular velocity's column for coordinate k: axial(A^T dA/dq_k).
    pub fn angular_partial(&self, k: usize) -> nalgebra::Vector3<f64> {
        axial(&(self.value().transpose() * self.part(|x| x.d[k])))
    }

    /// The body-frame angular velocity: axial(A^T dA/dt).
    pub fn angular_rate(&self) -> nalgebra::Vector3<f64> {
        axial(&(self.value().transpose() * self.part(|x| x.rate)))
    }

    /// The velocity-dependent part of the body-frame angular acceleration,
    /// axial(A^T d2A/dt2) at zero coordinate accelerations (A'^T A' is symmetric, so
    /// it adds nothing to the axial part).
    pub fn angular_curve(&self) -> nalgebra::Vector3<f64> {
        axial(&(self.value().transpose() * self.part(|x| x.curve)))
    }
}

/// The axial vector of the skew part of a matrix.
pub fn axial(m: &nalgebra::Matrix3<f64>) -> nalgebra::Vector3<f64> {
    nalgebra::Vector3::new(
        0.5 * (m[(2, 1)] - m[(1, 2)]),
        0.5 * (m[(0, 2)] - m[(2, 0)]),
        0.5 * (m[(1, 0)] - m[(0, 1)]),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// f(q) = sin(q0) q1^2 / sqrt(q2): the jet's partials, rate and curve against the
    /// closed forms.
    #[test]
    fn a_jet_carries_exact_partials_rate_and_curvature_along_the_velocities() {
        let q = [0.7, -1.3, 2.2];
        let qd = [0.4, 0.9, -0.6];
        let j: Vec<Jet> = (0..3).map(|k| Jet::coordinate(q[k], k, qd[k])).collect();
        let f = j[0].sin() * j[1] * j[1] / j[2].sqrt();
        let (s0, c0) = math::sin_cos(q[0]);
        let r2 = q[2].sqrt();
        let grad = [c0 * q[1] * q[1] / r2, 2.0 * s0 * q[1] / r2, -0.5 * s0 * q[1] * q[1] / (q[2] * r2)];
        assert!((f.v - s0 * q[1] * q[1] / r2).abs() < 1e-14);
        for k in 0..3 {
            assert!((f.d[k] - grad[k]).abs() < 1e-13, "{k}");
        }
        assert!((f.rate - (0..3).map(|k| grad[k] * qd[k]).sum::<f64>()).abs() < 1e-13);
        // the second derivative along qd, by differencing the rate along qd
        let h = 1e-5;
        let rate_at = |t: f64| {
            let jt: Vec<Jet> = (0..3).map(|k| Jet::coordinate(q[k] + t * qd[k], k, qd[k])).collect();
            (jt[0].sin() * jt[1] * jt[1] / jt[2].sqrt()).rate
        };
        let curve = (rate_at(h) - rate_at(-h)) / (2.0 * h);
        assert!((f.curve - curve).abs() < 1e-8, "{} vs {curve}", f.curve);
    }

    #[test]
    fn rotation_jets_give_the_angular_velocity_of_their_angle() {
        let a = Jet::coordinate(0.3, 3, 2.0);
        let r = M3::rotation(0, a);
        // a right-multiplied rotation is the product with the rotation matrix
        let base = M3::rotation(2, Jet::coordinate(0.7, 1, -0.4)).rotate(1, Jet::coordinate(-0.2, 2, 0.3));
        for axis in 0..3 {
            let (by_rotate, by_mul) = (base.rotate(axis, a), base.mul(&M3::rotation(axis, a)));
            for i in 0..3 {
                for j in 0..3 {
                    let (x, y) = (by_rotate.0[i][j], by_mul.0[i][j]);
                    assert!((x.v - y.v).abs() < 1e-15 && (x.rate - y.rate).abs() < 1e-14 && (x.curve - y.curve).abs() < 1e-13);
                    assert!(x.d.iter().zip(&y.d).all(|(p, q)| (p - q).abs() < 1e-14));
                }
            }
        }
        let w = r.angular_rate();
        assert!((w - nalgebra::Vector3::new(2.0, 0.0, 0.0)).norm() < 1e-14);
        assert!((r.angular_partial(3) - nalgebra::Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-14);
        assert!(r.angular_curve().norm() < 1e-14);
    }
}
