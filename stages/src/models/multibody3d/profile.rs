//! The equivalent wheel profile of the knife-edge contact (thesis 5.3.4, ref. [106]):
//! the wheel's rolling radius against its lateral coordinate, smooth from the tread to
//! the flange, so that the contact point never jumps between integration steps.
//!
//! The scaled wheel is bi-conical (thesis 3.1): a 1/10 tread cone and a 75 deg flange.
//! Its equivalent profile keeps the cone up to the flange clearance, where the flange
//! root begins, and joins the flange's slope through a circular arc of the flange-root
//! radius, tangent to both (continuous radius and slope):
//! - `t` is the contact's lateral coordinate on the wheel, from the tape circle
//!   towards the flange (the reduced model's -s_l on the left wheel, s_r on the right);
//! - r(t) = r0 + alpha t on the tread (t <= h);
//! - on the root arc, with gamma the profile's slope angle, t = h + rho (sin gamma -
//!   sin gamma0) and r = r(h) + rho (cos gamma0 - cos gamma), from gamma0 = atan(alpha)
//!   to the flange angle;
//! - then the flange line, of slope tan(flange angle).
//!
//! The tread constraint holds the rail's knife edge on this profile; past the clearance
//! the flange's own elastic contact (Eq. 5.50) carries the guidance (the 3D model's
//! hybrid contact, thesis 5.3.5), and the root arc lets the contact climb smoothly
//! should the flange force ever be overcome.

use crate::math;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EquivalentProfile {
    r0: f64,
    conicity: f64,
    clearance: f64,
    root_radius: f64,
    /// Slope angles of the tread and of the flange.
    gamma0: f64,
    gamma1: f64,
    /// Where the root arc ends, and the radius there.
    t1: f64,
    r1: f64,
}

impl EquivalentProfile {
    pub fn new(r0: f64, conicity: f64, clearance_m: f64, flange_angle_deg: f64, root_radius_m: f64) -> EquivalentProfile {
        let gamma0 = math::atan(conicity);
        let gamma1 = flange_angle_deg.to_radians();
        let t1 = clearance_m + root_radius_m * (math::sin(gamma1) - math::sin(gamma0));
        let r1 = r0 + conicity * clearance_m + root_radius_m * (math::cos(gamma0) - math::cos(gamma1));
        EquivalentProfile {
            r0,
            conicity,
            clearance: clearance_m,
            root_radius: root_radius_m,
            gamma0,
            gamma1,
            t1,
            r1,
        }
    }

    /// The flange clearance h: where the tread ends and the flange's elastic contact begins.
    pub fn clearance_m(&self) -> f64 {
        self.clearance
    }

    /// r(t), r'(t) and r''(t).
    pub fn at(&self, t: f64) -> (f64, f64, f64) {
        if t <= self.clearance || self.root_radius <= 0.0 {
            (self.r0 + self.conicity * t, self.conicity, 0.0)
        } else if t < self.t1 {
            let sin_g = math::sin(self.gamma0) + (t - self.clearance) / self.root_radius;
            let cos_g = (1.0 - sin_g * sin_g).sqrt();
            let r = self.r0 + self.conicity * self.clearance + self.root_radius * (math::cos(self.gamma0) - cos_g);
            (r, sin_g / cos_g, 1.0 / (self.root_radius * cos_g * cos_g * cos_g))
        } else {
            let slope = math::tan(self.gamma1);
            (self.r1 + slope * (t - self.t1), slope, 0.0)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_profile_is_the_cone_to_the_clearance_then_rises_smoothly_to_the_flange_slope() {
        let p = EquivalentProfile::new(0.0635, 0.1, 0.002, 75.0, 0.002);
        assert_eq!(p.at(0.0), (0.0635, 0.1, 0.0));
        assert!((p.at(-0.004).0 - (0.0635 - 0.0004)).abs() < 1e-15);
        // radius and slope continuous at both joints; the slope climbs monotonically
        for t in [p.clearance, p.t1] {
            let (a, b) = (p.at(t - 1e-9), p.at(t + 1e-9));
            assert!((a.0 - b.0).abs() < 1e-8 && (a.1 - b.1).abs() < 1e-4, "at {t}: {a:?} {b:?}");
        }
        let mut last = 0.0;
        for i in 0..400 {
            let (_, slope, _) = p.at(0.0015 + i as f64 * 1e-5);
            assert!(slope >= last - 1e-12);
            last = slope;
        }
        assert!((last - math::tan(75f64.to_radians())).abs() < 1e-12);
        // r' and r'' are the derivatives of r
        for t in [0.0021, 0.0025, 0.003] {
            let h = 1e-8;
            let (r0, d0, dd0) = p.at(t);
            let (rp, dp, _) = p.at(t + h);
            let (rm, dm, _) = p.at(t - h);
            assert!(((rp - rm) / (2.0 * h) - d0).abs() < 1e-6, "{t}");
            assert!(((dp - dm) / (2.0 * h) - dd0).abs() < 1e-3 * dd0.abs().max(1.0), "{t}");
            assert!(r0 > 0.0635);
        }
    }
}
