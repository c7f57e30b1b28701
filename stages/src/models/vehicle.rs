//! The scaled bogie as a multibody model with weakly coupled vertical and lateral
//! dynamics (thesis 5.2, configuration of 5.4; docs/conventions.md 4, 5).
//!
//! Bodies: rear wheelset (driven), front wheelset (instrumented), bogie frame. Each is
//! described in its own track frame, which travels with it along the track (at
//! sigma + its offset): lateral displacement y and yaw psi for the wheelsets, whose
//! vertical position and roll follow from the knife-edge contact constraints
//! (Eqs. 5.20-5.23, solved by Newton to 1e-13 m from the analytic start of Eq. 5.22);
//! y, z, roll, pitch and yaw for the frame: 9 degrees of freedom.
//!
//! Forces:
//! - primary springs (two per bearing box) and dampers between the points of Table 5.5 (docs/conventions.md 4),
//!   with axial stiffness k and shear stiffness `spring_shear_ratio` k; traction rods as
//!   stiff point-to-point links, free at the reference geometry;
//! - the tread normal forces from the wheelset's vertical and roll balance (Eqs. 5.58-5.60),
//!   including the inertia of its constrained motion;
//! - creep forces by Kalker's linear theory (Eq. 5.41) on the Hertz ellipse of each
//!   contact, saturated so |F| <= mu N (contact.rs);
//! - elastic flange contact beyond the clearance h (Eqs. 5.50-5.56) with Coulomb friction;
//! - gravity, and the inertia of the motion along the curved, canted, sloped track: each
//!   track frame's acceleration, angular velocity and angular acceleration, plus the
//!   wheelsets' gyroscopic moments (Eq. 5.37).
//!
//! The suspension geometry is evaluated in the global frame from the exact track frames,
//! so the relative yaw (kappa times the wheelbase) and chord offset of the bodies' frames
//! in a curve, and the twist in a transition, enter without further approximation.
//! Forward motion is imposed on the rear wheelset by a speed profile; all bodies move at
//! that speed (the longitudinal dynamics is not modelled, thesis 5.2.8).

use crate::math;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

use crate::models::contact::{self, CreepForces};
use crate::models::motion::Motion;
use crate::models::ode::System;
use crate::models::run_sample::{BodyMotion, Snapshot, WheelContact};
use crate::models::run_track::{Rails, RunTrack, TrackFrame};
use crate::models::suspension::{self, body_offsets, Element};
use crate::models::track::{rot_x_of, rot_y, rot_z};
use crate::models::vehicle_params::{VehicleParams, GRAVITY_M_S2};

/// Degrees of freedom: wheelset 1 and 2 (y, psi), frame (y, z, roll, pitch, yaw).
pub const DOF: usize = 9;
pub const STATE: usize = 2 * DOF;
const FRAME: usize = 4;
/// The degrees of freedom in state order, with their units, for messages.
const DOF_NAMES: [(&str, &str); DOF] = [
    ("rear wheelset lateral", "m"),
    ("rear wheelset yaw", "rad"),
    ("front wheelset lateral", "m"),
    ("front wheelset yaw", "rad"),
    ("frame lateral", "m"),
    ("frame vertical", "m"),
    ("frame roll", "rad"),
    ("frame pitch", "rad"),
    ("frame yaw", "rad"),
];
/// Norm of the accelerations (m/s2 and rad/s2) below which the start counts as balanced.
const EQUILIBRIUM_TOLERANCE: f64 = 1e-4;

/// One search for the static equilibrium: where it ended and what is left.
struct Balance {
    q: [f64; DOF],
    accelerations: Vec<f64>,
    /// Euclidean norm of the balanced coordinates' accelerations.
    residual_norm: f64,
    iterations: usize,
    stop: crate::models::lsq::Stop,
}

impl Balance {
    fn state(&self) -> [f64; STATE] {
        let mut x = [0.0; STATE];
        x[..DOF].copy_from_slice(&self.q);
        x
    }

    /// What remains, for the error: the worst acceleration and where the search ended.
    fn describe(&self) -> String {
        let k = (0..DOF)
            .max_by(|&i, &j| self.accelerations[i].abs().total_cmp(&self.accelerations[j].abs()))
            .unwrap_or(0);
        let (name, _) = DOF_NAMES[k];
        let at: Vec<String> = DOF_NAMES
            .iter()
            .zip(&self.q)
            .map(|((n, unit), v)| format!("{n} {v:.3e} {unit}"))
            .collect();
        format!(
            "accelerations of norm {:.2e} remain after {} iterations ({}), the largest {:.2e} in the {name} (at {})",
            self.residual_norm,
            self.iterations,
            self.stop.name(),
            self.accelerations[k],
            at.join(", ")
        )
    }
}

/// The knife-edge contact of one wheelset: p = (z*, roll, s_l, s_r) of Eq. 5.20.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct KnifeEdge {
    pub z_star_m: f64,
    pub roll_rad: f64,
    pub s_left_m: f64,
    pub s_right_m: f64,
}

/// Eqs. 5.20's first and third rows at roll phi (al = u_yl - y, ar = u_yr - y): the
/// contact coordinates, their derivatives in phi, and the derivative in phi of the roll
/// equation g that the difference of the second and fourth rows leaves; what Newton's
/// iteration in `knife_edge` and the rates in `knife_edge_rate` both need.
struct RollEquation {
    dl: f64,
    dr: f64,
    sl: f64,
    sr: f64,
    dsl: f64,
    dsr: f64,
    dg: f64,
}

impl RollEquation {
    fn at(phi: f64, al: f64, ar: f64, a: f64, r0: f64, l: f64) -> RollEquation {
        let (dl, dr) = (1.0 - a * phi, 1.0 + a * phi);
        let sl = (al - r0 * phi) / dl;
        let sr = (ar - r0 * phi) / dr;
        let dsl = (a * al - r0) / (dl * dl);
        let dsr = (-a * ar - r0) / (dr * dr);
        let dg = sl + (phi + a) * dsl - sr - (phi - a) * dsr + 2.0 * l;
        RollEquation {
            dl,
            dr,
            sl,
            sr,
            dsl,
            dsr,
            dg,
        }
    }
}

/// Solves Eqs. 5.20 exactly. Their first and third rows give the contact coordinates
/// for a roll angle, s_l = (u_yl - y - r0 phi) / (1 - alpha phi) and
/// s_r = (u_yr - y - r0 phi) / (1 + alpha phi); the difference of the second and fourth
/// leaves one equation in phi, solved by Newton from phi = 0 (the roll of Eq. 5.22's
/// start; Eq. 5.21 is the first step of the same iteration); the second row then gives z*.
pub fn knife_edge(y: f64, rails: &Rails, conicity: f64, r0: f64, half_gauge: f64) -> Result<KnifeEdge, String> {
    let (a, l) = (conicity, half_gauge);
    let (uyl, uyr, uzl, uzr) = (rails.y_left[0], rails.y_right[0], rails.z_left[0], rails.z_right[0]);
    let (al, ar) = (uyl - y, uyr - y);
    let mut phi = 0.0f64;
    for _ in 0..20 {
        let e = RollEquation::at(phi, al, ar, a, r0, l);
        if e.dl <= 0.0 || e.dr <= 0.0 {
            break;
        }
        let g = (phi + a) * e.sl - (phi - a) * e.sr + 2.0 * l * phi - (uzl - uzr);
        if e.dg == 0.0 || !e.dg.is_finite() {
            break;
        }
        let step = g / e.dg;
        phi -= step;
        if step.abs() < 1e-15 {
            let e = RollEquation::at(phi, al, ar, a, r0, l);
            return Ok(KnifeEdge {
                z_star_m: uzl - (phi + a) * e.sl - l * phi,
                roll_rad: phi,
                s_left_m: e.sl,
                s_right_m: e.sr,
            });
        }
    }
    Err(format!("knife-edge contact did not converge at y = {y} m"))
}

/// The rates of the knife-edge solution `ke` at lateral displacement `y` as the
/// wheelset moves sideways at `y_rate` and along the rails at `speed` (the rails'
/// first derivatives along the track times the speed), by the implicit function
/// theorem on the roll equation g(phi) = 0 that `knife_edge` solves:
/// phi' = -(dg/dal al' + dg/dar ar' - uzl' + uzr') / (dg/dphi), with al = u_yl - y and
/// ar = u_yr - y; the contact coordinates and z* follow by the chain rule.
#[allow(clippy::too_many_arguments)]
pub fn knife_edge_rate(
    ke: &KnifeEdge,
    y: f64,
    y_rate: f64,
    rails: &Rails,
    speed: f64,
    conicity: f64,
    r0: f64,
    half_gauge: f64,
) -> KnifeEdge {
    let (a, l, phi) = (conicity, half_gauge, ke.roll_rad);
    let (al, ar) = (rails.y_left[0] - y, rails.y_right[0] - y);
    let (al_rate, ar_rate) = (speed * rails.y_left[1] - y_rate, speed * rails.y_right[1] - y_rate);
    let (uzl_rate, uzr_rate) = (speed * rails.z_left[1], speed * rails.z_right[1]);
    let RollEquation {
        dl, dr, sl, dsl, dsr, dg, ..
    } = RollEquation::at(phi, al, ar, a, r0, l);
    let phi_rate = -((phi + a) / dl * al_rate - (phi - a) / dr * ar_rate - uzl_rate + uzr_rate) / dg;
    let sl_rate = dsl * phi_rate + al_rate / dl;
    let sr_rate = dsr * phi_rate + ar_rate / dr;
    KnifeEdge {
        z_star_m: uzl_rate - phi_rate * sl - (phi + a) * sl_rate - l * phi_rate,
        roll_rad: phi_rate,
        s_left_m: sl_rate,
        s_right_m: sr_rate,
    }
}

/// The pose of a body in its track frame, and that frame.
#[derive(Debug, Clone, Copy)]
struct Pose {
    frame: TrackFrame,
    rails: Rails,
    centre: Vector3<f64>,
    rotation: Matrix3<f64>,
    /// Sine and cosine of the body's roll about its own x (the last factor of
    /// `rotation`), kept for the contact geometry that needs them again.
    roll_sin_cos: (f64, f64),
    /// The body's yaw in its track frame, the angle `rotation` was built from.
    yaw_rad: f64,
}

/// A body's velocity in its track frame: its centre's, and its angular velocity
/// relative to the track frame (track-frame axes).
#[derive(Debug, Clone, Copy)]
struct BodyRate {
    centre: Vector3<f64>,
    angular: Vector3<f64>,
}

impl BodyRate {
    /// For B = Rz(psi) Ry(theta) Rx(phi): omega = psi' z + theta' Rz y + phi' Rz Ry x,
    /// where Rz Ry x is B's first column and Rz y follows from its heading.
    fn new(centre: Vector3<f64>, rotation: &Matrix3<f64>, rates: [f64; 3]) -> BodyRate {
        let [phi_rate, theta_rate, psi_rate] = rates;
        let roll_axis = rotation.column(0).into_owned();
        // no overflow to guard against in a unit vector's components
        let heading = (roll_axis.x * roll_axis.x + roll_axis.y * roll_axis.y).sqrt();
        let pitch_axis = Vector3::new(-roll_axis.y / heading, roll_axis.x / heading, 0.0);
        let angular = Vector3::z() * psi_rate + pitch_axis * theta_rate + roll_axis * phi_rate;
        BodyRate { centre, angular }
    }
}

pub struct Vehicle<'a> {
    pub params: VehicleParams,
    pub track: &'a RunTrack,
    pub speed: Motion,
    half_gauge: f64,
    elements: Vec<Element>,
    creep: contact::CreepLaw,
    /// sin and cos of the conicity taken as the tread's angle, and of the flange angle
    sin_cos_conicity: (f64, f64),
    sin_cos_flange: (f64, f64),
    pub last: Snapshot,
    pub record: bool,
}

impl<'a> Vehicle<'a> {
    pub fn new(params: VehicleParams, track: &'a RunTrack, speed: impl Into<Motion>, gauge_m: f64) -> Vehicle<'a> {
        let speed = speed.into();
        let p = &params;
        let elements = suspension::elements(p);
        let creep = contact::CreepLaw::new(
            p.nominal_radius_m,
            p.rail_head_radius_m,
            p.youngs_modulus_pa,
            p.poisson_ratio,
            p.shear_modulus_pa,
        );
        let sin_cos_conicity = math::sin_cos(p.conicity);
        let sin_cos_flange = math::sin_cos(p.flange_angle_deg.to_radians());
        Vehicle {
            params,
            track,
            speed,
            half_gauge: 0.5 * gauge_m,
            elements,
            creep,
            sin_cos_conicity,
            sin_cos_flange,
            last: Snapshot::default(),
            record: false,
        }
    }

    /// The track frame and the rails under each wheelset at sigma.
    fn under_wheelsets(&self, sigma: f64) -> [(TrackFrame, Rails); 2] {
        let x = body_offsets(&self.params);
        [self.track.at(sigma + x[0]), self.track.at(sigma + x[1])]
    }

    /// The knife-edge contacts of both wheelsets at q on the rails under them: the
    /// fallible part of placing the bodies.
    fn contacts(&self, q: &[f64], under: &[(TrackFrame, Rails); 2]) -> Result<[KnifeEdge; 2], String> {
        let p = &self.params;
        let contact = |y: f64, rails: &Rails| knife_edge(y, rails, p.conicity, p.nominal_radius_m, self.half_gauge);
        Ok([contact(q[0], &under[0].1)?, contact(q[2], &under[1].1)?])
    }

    /// Poses of the three bodies at (sigma, q), on the track under the wheelsets and
    /// their contacts. Infallible, so that the poses are built where they are returned
    /// (a pose is 48 numbers: moving the three out of a Result copied them, which
    /// showed in the profile).
    fn place(&self, sigma: f64, q: &[f64], under: &[(TrackFrame, Rails); 2], ke: &[KnifeEdge; 2]) -> [Pose; 3] {
        let p = &self.params;
        let x = body_offsets(p);
        let wheelset = |w: usize| {
            let roll_sin_cos = math::sin_cos(ke[w].roll_rad);
            Pose {
                frame: under[w].0,
                rails: under[w].1,
                centre: Vector3::new(0.0, q[2 * w], p.nominal_radius_m + ke[w].z_star_m),
                rotation: rot_z(q[2 * w + 1]) * rot_x_of(roll_sin_cos),
                roll_sin_cos,
                yaw_rad: q[2 * w + 1],
            }
        };
        let roll_sin_cos = math::sin_cos(q[FRAME + 2]);
        let frame = Pose {
            frame: self.track.frame(sigma + x[2]),
            rails: Rails::default(),
            centre: Vector3::new(0.0, q[FRAME], p.nominal_radius_m + p.frame_cg_z_m + q[FRAME + 1]),
            rotation: rot_z(q[FRAME + 4]) * rot_y(q[FRAME + 3]) * rot_x_of(roll_sin_cos),
            roll_sin_cos,
            yaw_rad: q[FRAME + 4],
        };
        [wheelset(0), wheelset(1), frame]
    }

    /// Poses of the three bodies at (sigma, q) and the wheelsets' contacts.
    #[cfg(test)]
    fn poses(&self, sigma: f64, q: &[f64]) -> Result<([Pose; 3], [KnifeEdge; 2]), String> {
        let under = self.under_wheelsets(sigma);
        let ke = self.contacts(q, &under)?;
        Ok((self.place(sigma, q, &under, &ke), ke))
    }

    /// Velocity (global axes) of every element's two ends, from the bodies' rates.
    #[cfg(test)]
    fn element_velocities(&self, poses: &[Pose; 3], rates: &[BodyRate; 3], v: f64) -> Vec<(Vector3<f64>, Vector3<f64>)> {
        let origin = Vector3::zeros();
        let bodies: [BodyInSpace; 3] = std::array::from_fn(|b| BodyInSpace::new(&poses[b], &rates[b], v, &origin));
        self.elements
            .iter()
            .map(|e| {
                (
                    bodies[e.wheelset].point(&e.on_wheelset).velocity,
                    bodies[2].point(&e.on_frame).velocity,
                )
            })
            .collect()
    }

    /// Both ends of every element, relative to `origin`.
    #[cfg(test)]
    fn element_points(&self, poses: &[Pose; 3], origin: &Vector3<f64>) -> Vec<(Vector3<f64>, Vector3<f64>)> {
        let still = BodyRate {
            centre: Vector3::zeros(),
            angular: Vector3::zeros(),
        };
        let bodies: [BodyInSpace; 3] = std::array::from_fn(|b| BodyInSpace::new(&poses[b], &still, 0.0, origin));
        self.elements
            .iter()
            .map(|e| {
                (
                    bodies[e.wheelset].point(&e.on_wheelset).position,
                    bodies[2].point(&e.on_frame).position,
                )
            })
            .collect()
    }

    /// The static equilibrium at rest at sigma = 0 on the track as it is there, by
    /// Levenberg-Marquardt on the accelerations.
    ///
    /// At rest the creep forces only damp, and only the conicity's small gravitational
    /// stiffness resists the bogie turning as a whole about a vertical axis: the
    /// Jacobian is nearly singular in that direction. Where the irregularities under
    /// the bogie leave a yaw moment that this stiffness cannot balance, the search
    /// stalls with the bogie walked sideways (the backward runs of seeds 1 and 2, at the
    /// far end of the track: 0.12 and 0.03 N m left). A bogie at rest is then held by
    /// static friction, which the creep law does not model: the fallback holds the
    /// bogie's yaw where the rails put it (`rest_start`), balances the other eight
    /// accelerations, and accepts the yaw moment left over only within what friction at
    /// the four contacts can carry, mu W L.
    pub fn equilibrium(&mut self) -> Result<[f64; STATE], String> {
        let balanced = self.balance(&[0.0; DOF], None)?;
        if balanced.residual_norm <= EQUILIBRIUM_TOLERANCE {
            return Ok(balanced.state());
        }
        let start = self.rest_start();
        let held = self.balance(&start, Some(FRAME + 4))?;
        let friction_limit_n_m = self.friction_yaw_limit_n_m();
        let yaw_moment_n_m = self.params.frame_inertia_kg_m2[2] * held.accelerations[FRAME + 4].abs();
        if held.residual_norm <= EQUILIBRIUM_TOLERANCE && yaw_moment_n_m <= friction_limit_n_m {
            return Ok(held.state());
        }
        Err(format!(
            "no static equilibrium at the start: {}; with the bogie's yaw held on the rails, {}, and a yaw moment of {yaw_moment_n_m:.3} N m left against {friction_limit_n_m:.3} N m of friction",
            balanced.describe(),
            held.describe()
        ))
    }

    /// The yaw moment static friction at the four contacts can carry at rest, mu W L.
    fn friction_yaw_limit_n_m(&self) -> f64 {
        self.params.friction_coefficient * self.params.weight_n() * self.half_gauge
    }

    /// Levenberg-Marquardt on the accelerations from `start`, with one coordinate held
    /// at its start value (and its acceleration left out) if `held` names it.
    fn balance(&mut self, start: &[f64; DOF], held: Option<usize>) -> Result<Balance, String> {
        let free: Vec<usize> = (0..DOF).filter(|&k| Some(k) != held).collect();
        let cell = std::cell::RefCell::new(self);
        let accelerations = |q: &[f64; DOF]| -> Result<Vec<f64>, String> {
            let mut x = [0.0; STATE];
            x[..DOF].copy_from_slice(q);
            let mut dx = [0.0; STATE];
            cell.borrow_mut().rhs(0.0, &x, &mut dx)?;
            Ok(dx[DOF..].to_vec())
        };
        let state = |free_values: &[f64]| {
            let mut q = *start;
            for (k, v) in free.iter().zip(free_values) {
                q[*k] = *v;
            }
            q
        };
        let residuals = |free_values: &[f64]| -> Result<Vec<f64>, String> {
            let all = accelerations(&state(free_values))?;
            Ok(free.iter().map(|k| all[*k]).collect())
        };
        let opts = crate::models::lsq::Options {
            max_iterations: 200,
            gradient_tolerance: 1e-20,
            step_tolerance: 1e-12,
            cost_tolerance: 1e-14,
            ..Default::default()
        };
        let initial: Vec<f64> = free.iter().map(|k| start[*k]).collect();
        let report = crate::models::lsq::minimise(residuals, &initial, &vec![1e-3; free.len()], &opts).map_err(|e| e.to_string())?;
        let q = state(&report.params);
        Ok(Balance {
            accelerations: accelerations(&q)?,
            q,
            residual_norm: (2.0 * report.cost).sqrt(),
            iterations: report.iterations,
            stop: report.stop,
        })
    }

    /// The bogie centred between the rails under each wheelset at sigma = 0, its frame
    /// and wheelsets yawed along the line through the wheelset centres; heave, roll and
    /// pitch from zero (the search finds them and the springs' deflection).
    fn rest_start(&self) -> [f64; DOF] {
        let p = &self.params;
        let x = body_offsets(p);
        let sigma = self.speed.at(0.0).0;
        let centre = |w: usize| {
            let rails = self.track.rails(sigma + x[w]);
            0.5 * (rails.y_left[0] + rails.y_right[0])
        };
        let (y_rear, y_front) = (centre(0), centre(1));
        let yaw = (y_front - y_rear) / (x[1] - x[0]);
        let mut q = [0.0; DOF];
        q[0] = y_rear;
        q[1] = yaw;
        q[2] = y_front;
        q[3] = yaw;
        q[FRAME] = y_rear + yaw * (x[2] - x[0]);
        q[FRAME + 4] = yaw;
        q
    }

    /// Acceleration of a body's reference point and its angular acceleration in its
    /// track frame, due to that frame's motion, plus the frame's angular velocity.
    fn frame_motion(pose: &Pose, velocity_rel: &Vector3<f64>, v: f64, a: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let f = &pose.frame;
        let omega = f.rate * v;
        let alpha = f.rate * a + f.rate_slope * v * v;
        let c = pose.centre;
        let acc = f.curvature * v * v
            + Vector3::new(a, 0.0, 0.0)
            + alpha.cross(&c)
            + omega.cross(&omega.cross(&c))
            + 2.0 * omega.cross(velocity_rel);
        (acc, alpha, omega)
    }

    /// The tread and flange forces on wheelset w, given everything else acting on it.
    #[allow(clippy::too_many_arguments)]
    fn wheelset_contact(
        &self,
        pose: &Pose,
        ke: &KnifeEdge,
        ke_rate: &KnifeEdge,
        rates: (f64, f64),
        required: (f64, f64),
        other: (Vector3<f64>, Vector3<f64>),
        v: f64,
        yaw_rate_abs: f64,
    ) -> (Vector3<f64>, Vector3<f64>, [WheelContact; 2]) {
        let p = &self.params;
        let (a, r0, l) = (p.conicity, p.nominal_radius_m, self.half_gauge);
        let (ydot, psidot) = rates;
        let psi = pose.yaw_rad;
        let phi = ke.roll_rad;
        // the body's first column is Rz(psi)'s exactly (Rx leaves x alone), and every
        // rotation about x below is phi plus or minus a constant angle: the pose's sine
        // and cosine of phi serve them all. Rz(psi) Rx(phi +- b) is written out (a
        // product of the two did 27 multiplications for 4 that are not trivial)
        let (cos_psi, sin_psi) = (pose.rotation[(0, 0)], pose.rotation[(1, 0)]);
        let (sin_phi, cos_phi) = pose.roll_sin_cos;
        let rolled_by =
            |(sin_b, cos_b): (f64, f64), sign: f64| (sin_phi * cos_b + sign * cos_phi * sin_b, cos_phi * cos_b - sign * sin_phi * sin_b);
        let yaw_roll = |(s, c): (f64, f64)| Matrix3::new(cos_psi, -sin_psi * c, sin_psi * s, sin_psi, cos_psi * c, -cos_psi * s, 0.0, s, c);
        // its third column: the normal of a surface rolled by phi +- b
        let yaw_roll_normal = |(s, c): (f64, f64)| Vector3::new(sin_psi * s, -cos_psi * s, c);
        let axes = pose.rotation;
        let v_creep = v.max(p.creep_speed_floor_m_s);
        let omega_spin = v / r0;
        let kappa = pose.frame.rate.z;
        // contact points relative to the wheelset centre (track frame), and frames
        let arm = |s: f64, side: f64| axes * Vector3::new(0.0, side * l + s, -r0 + side * a * s);
        let r_l = arm(ke.s_left_m, 1.0);
        let r_r = arm(ke.s_right_m, -1.0);
        let (tread_l, tread_r) = (rolled_by(self.sin_cos_conicity, 1.0), rolled_by(self.sin_cos_conicity, -1.0));
        let (c_l, c_r) = (yaw_roll(tread_l), yaw_roll(tread_r));
        let (n_l, n_r) = (yaw_roll_normal(tread_l), yaw_roll_normal(tread_r));
        // creepages (thesis 5.2.11, small angles)
        let radius_l = r0 - a * ke.s_left_m;
        let radius_r = r0 + a * ke.s_right_m;
        let xi_x_l = (v * (1.0 - kappa * (l + ke.s_left_m)) - psidot * (l + ke.s_left_m) - omega_spin * radius_l) / v_creep;
        let xi_x_r = (v * (1.0 + kappa * (l - ke.s_right_m)) + psidot * (l - ke.s_right_m) - omega_spin * radius_r) / v_creep;
        let xi_y = (ydot + r0 * ke_rate.roll_rad) / v_creep - psi * v / v_creep;
        let spin_l = (yaw_rate_abs - omega_spin * (phi + a)) / v_creep;
        let spin_r = (yaw_rate_abs - omega_spin * (phi - a)) / v_creep;
        // flange (Eqs. 5.50-5.52): left flange when s_l < -h, right when s_r > h
        let h = p.flange_clearance_m;
        let flange = |delta: f64, delta_rate: f64| {
            if delta > 0.0 {
                (p.flange_stiffness_n_per_m_n * math::powf(delta, p.flange_exponent) + p.flange_damping_n_s_per_m2 * delta_rate * delta)
                    .max(0.0)
            } else {
                0.0
            }
        };
        let f_lf = flange(-ke.s_left_m - h, -ke_rate.s_left_m);
        let f_rf = flange(ke.s_right_m - h, ke_rate.s_right_m);
        let nf_l = yaw_roll_normal(rolled_by(self.sin_cos_flange, 1.0));
        let nf_r = yaw_roll_normal(rolled_by(self.sin_cos_flange, -1.0));
        let fric = p.friction_coefficient * math::tanh(v / 0.05);
        let forward = Vector3::new(cos_psi, sin_psi, 0.0);
        let rf_l = arm(-h, 1.0);
        let rf_r = arm(h, -1.0);
        let flange_force_l = nf_l * f_lf + forward * (fric * f_lf);
        let flange_force_r = nf_r * f_rf + forward * (fric * f_rf);
        let flange_moment = rf_l.cross(&flange_force_l) + rf_r.cross(&flange_force_r);
        let flange_force = flange_force_l + flange_force_r;

        // normal forces from the vertical and roll balance (Eq. 5.60), creep forces
        // with the normal forces of the previous pass
        let m = Matrix2::new(n_l.z, n_r.z, r_l.cross(&n_l).x, r_r.cross(&n_r).x);
        let lu = m.lu();
        let mut normal = [0.0f64; 2];
        let mut creep = [CreepForces::default(); 2];
        let mut creep_force = Vector3::zeros();
        let mut creep_moment = Vector3::zeros();
        for pass in 0..3 {
            let rhs = Vector2::new(
                required.0 - other.0.z - flange_force.z - creep_force.z,
                required.1 - other.1.x - flange_moment.x - creep_moment.x,
            );
            let sol = lu.solve(&rhs).unwrap_or_else(Vector2::zeros);
            normal = [sol[0].max(0.0), sol[1].max(0.0)];
            if pass == 2 {
                break;
            }
            for (k, (xi_x, spin)) in [(xi_x_l, spin_l), (xi_x_r, spin_r)].into_iter().enumerate() {
                let stiff = self.creep.at(normal[k]);
                creep[k] = contact::creep_forces(&stiff, xi_x, xi_y, spin, normal[k], p.friction_coefficient);
            }
            creep_force = Vector3::zeros();
            creep_moment = Vector3::zeros();
            for (k, (c, r)) in [(&c_l, &r_l), (&c_r, &r_r)].into_iter().enumerate() {
                let f = c * Vector3::new(creep[k].fx_n, creep[k].fy_n, 0.0);
                creep_force += f;
                creep_moment += r.cross(&f) + c * Vector3::new(0.0, 0.0, creep[k].mz_n_m);
            }
        }
        let normal_force = n_l * normal[0] + n_r * normal[1];
        let normal_moment = r_l.cross(&(n_l * normal[0])) + r_r.cross(&(n_r * normal[1]));
        let force = normal_force + creep_force + flange_force;
        let moment = normal_moment + creep_moment + flange_moment;

        // per wheel, in the wheelset's axes (axle along y)
        let wheel = |k: usize, c: &Matrix3<f64>, n: &Vector3<f64>, ff: &Vector3<f64>, fn_: f64, s: f64, side: f64| {
            let tread = n * normal[k] + c * Vector3::new(creep[k].fx_n, creep[k].fy_n, 0.0);
            let local = axes.transpose() * (tread + ff);
            let local_flange = axes.transpose() * ff;
            WheelContact {
                normal_n: normal[k],
                flange_n: fn_,
                // towards the track centre: -y on the left wheel, +y on the right one
                lateral_n: -side * local.y,
                lateral_flange_n: -side * local_flange.y,
                longitudinal_n: local.x,
                vertical_n: local.z,
                tread_position_m: s,
                tangential_n: math::hypot(creep[k].fx_n, creep[k].fy_n),
                saturation: creep[k].factor,
            }
        };
        // only an output sample reads them
        let wheels = if self.record {
            [
                wheel(0, &c_l, &n_l, &flange_force_l, f_lf, ke.s_left_m, 1.0),
                wheel(1, &c_r, &n_r, &flange_force_r, f_rf, ke.s_right_m, -1.0),
            ]
        } else {
            [WheelContact::default(); 2]
        };
        (force, moment, wheels)
    }
}

/// A body's placement and motion in global axes, relative to an origin near the bogie:
/// its axes (its track frame's rotation times its own), its centre, the centre's
/// velocity and the body's angular velocity. Working relative to a nearby origin keeps
/// the suspension's millimetre deflections free of the rounding of coordinates tens of
/// metres from the track's start.
#[derive(Debug, Clone, Copy)]
struct BodyInSpace {
    axes: Matrix3<f64>,
    centre: Vector3<f64>,
    velocity: Vector3<f64>,
    angular: Vector3<f64>,
}

/// One point of a body: its arm from the body's centre, its position and velocity.
struct BodyEnd {
    arm: Vector3<f64>,
    position: Vector3<f64>,
    velocity: Vector3<f64>,
}

impl BodyInSpace {
    /// From the pose in its track frame and the rates there: the track frame travels
    /// and turns (dR/dt = V A x, dA/dt = V A [rate]x), and the body moves in it; a
    /// point's velocity is then the centre's plus the angular velocity across its arm.
    fn new(pose: &Pose, rate: &BodyRate, v: f64, origin: &Vector3<f64>) -> BodyInSpace {
        let f = &pose.frame;
        let frame_angular = f.rate * v;
        BodyInSpace {
            axes: f.rotation * pose.rotation,
            centre: (f.position - origin) + f.rotation * pose.centre,
            velocity: f.rotation * (Vector3::new(v, 0.0, 0.0) + frame_angular.cross(&pose.centre) + rate.centre),
            angular: f.rotation * (frame_angular + rate.angular),
        }
    }

    /// The same body in other axes; `to_axes` turns global vectors into them.
    fn seen_in(&self, to_axes: &Matrix3<f64>) -> BodyInSpace {
        BodyInSpace {
            axes: to_axes * self.axes,
            centre: to_axes * self.centre,
            velocity: to_axes * self.velocity,
            angular: to_axes * self.angular,
        }
    }

    /// The body's point u (body axes).
    fn point(&self, u: &Vector3<f64>) -> BodyEnd {
        self.end(self.axes * u)
    }

    /// The point at `arm` from the centre, in the axes the body is seen in.
    fn end(&self, arm: Vector3<f64>) -> BodyEnd {
        BodyEnd {
            position: self.centre + arm,
            velocity: self.velocity + self.angular.cross(&arm),
            arm,
        }
    }
}

impl System for Vehicle<'_> {
    fn dim(&self) -> usize {
        STATE
    }

    fn second_order(&self) -> bool {
        true
    }

    fn rhs(&mut self, t: f64, x: &[f64], dx: &mut [f64]) -> Result<(), String> {
        let p = &self.params;
        let (sigma, v, a) = self.speed.at(t);
        let (q, qd) = (&x[..DOF], &x[DOF..]);
        let under = self.under_wheelsets(sigma);
        let ke = self.contacts(q, &under)?;
        let poses = self.place(sigma, q, &under, &ke);
        // the wheelsets' constrained rates (vertical, roll, contact coordinates)
        let ke_rates: [KnifeEdge; 2] = std::array::from_fn(|w| {
            knife_edge_rate(
                &ke[w],
                q[2 * w],
                qd[2 * w],
                &poses[w].rails,
                v,
                p.conicity,
                p.nominal_radius_m,
                self.half_gauge,
            )
        });
        let body_rates = |w: usize| {
            let kr = ke_rates[w];
            BodyRate::new(
                Vector3::new(0.0, qd[2 * w], kr.z_star_m),
                &poses[w].rotation,
                [kr.roll_rad, 0.0, qd[2 * w + 1]],
            )
        };
        let rates = [
            body_rates(0),
            body_rates(1),
            BodyRate::new(
                Vector3::new(0.0, qd[FRAME], qd[FRAME + 1]),
                &poses[2].rotation,
                [qd[FRAME + 2], qd[FRAME + 3], qd[FRAME + 4]],
            ),
        ];
        // the wheelsets' constrained vertical and roll accelerations, from the rails'
        // curvature along the track (the terms in the wheelset's own lateral
        // acceleration are of order conicity times it, and left out)
        let half = self.half_gauge;
        let accel = |w: usize| {
            let r = &poses[w].rails;
            let (zl, zr) = (r.z_left[2], r.z_right[2]);
            (0.5 * (zl + zr) * v * v, (zl - zr) / (2.0 * half) * v * v)
        };
        // suspension forces, applied to wheelsets and frame: every element end in the
        // frame's axes, where the springs' law is written, each body turned into them
        // once (its ends then cost one product with its axes; the frame's none)
        let origin = poses[2].frame.position;
        // arrays written out, not from_fn: that built them elsewhere and copied them in
        let in_space_of = |b: usize| BodyInSpace::new(&poses[b], &rates[b], v, &origin);
        let in_space = [in_space_of(0), in_space_of(1), in_space_of(2)];
        let frame_axes = in_space[2].axes;
        let to_frame = frame_axes.transpose();
        let seen = [
            in_space[0].seen_in(&to_frame),
            in_space[1].seen_in(&to_frame),
            in_space[2].seen_in(&to_frame),
        ];
        let mut force_in_frame = [Vector3::zeros(); 3];
        let mut moment_in_frame = [Vector3::zeros(); 3];
        for e in &self.elements {
            let w = e.wheelset;
            let end_w = seen[w].point(&e.on_wheelset);
            let end_f = seen[2].end(e.on_frame);
            let f = e.force_in_frame_axes(p, &(end_f.position - end_w.position), &(end_f.velocity - end_w.velocity));
            force_in_frame[w] += f;
            moment_in_frame[w] += end_w.arm.cross(&f);
            force_in_frame[2] -= f;
            moment_in_frame[2] -= end_f.arm.cross(&f);
        }
        let force = force_in_frame.map(|f| frame_axes * f);
        let moment = moment_in_frame.map(|m| frame_axes * m);

        let g = Vector3::new(0.0, 0.0, -GRAVITY_M_S2);
        // only an output sample reads it
        let mut snapshot = self.record.then(|| Snapshot {
            t_s: t,
            sigma_m: sigma,
            speed_m_s: v,
            motion: BodyMotion {
                rear_y_m: q[0],
                rear_yaw_rad: q[1],
                front_y_m: q[2],
                front_yaw_rad: q[3],
                front_roll_rad: ke[1].roll_rad,
                frame_y_m: q[FRAME],
                frame_z_m: q[FRAME + 1],
                frame_roll_rad: q[FRAME + 2],
                frame_pitch_rad: q[FRAME + 3],
                frame_yaw_rad: q[FRAME + 4],
            },
            // no spin coordinate in this model: the wheels roll at V / r0
            front_wheel_angle_rad: f64::NAN,
            ..Snapshot::default()
        });
        // wheelsets
        for w in 0..2 {
            let pose = &poses[w];
            let rot_t = pose.frame.rotation.transpose();
            let m = p.wheelset_mass_kg[w];
            let [ixx, iyy, izz] = p.wheelset_inertia_kg_m2[w];
            let kr = ke_rates[w];
            let (zdd, phidd) = accel(w);
            let vel_rel = Vector3::new(0.0, qd[2 * w], kr.z_star_m);
            let (acc_t, alpha_t, omega_t) = Self::frame_motion(pose, &vel_rel, v, a);
            let f_susp = rot_t * force[w] + rot_t * g * m;
            let m_susp = rot_t * moment[w];
            let spin = iyy * v / p.nominal_radius_m;
            let yaw_rate_abs = omega_t.z + qd[2 * w + 1];
            let required = (m * (zdd + acc_t.z), ixx * (phidd + alpha_t.x) - spin * yaw_rate_abs);
            let (fc, mc, wheels) = self.wheelset_contact(
                pose,
                &ke[w],
                &kr,
                (qd[2 * w], qd[2 * w + 1]),
                required,
                (f_susp, m_susp),
                v,
                yaw_rate_abs,
            );
            let fy = f_susp.y + fc.y;
            let mz = m_susp.z + mc.z;
            dx[2 * w] = qd[2 * w];
            dx[2 * w + 1] = qd[2 * w + 1];
            dx[DOF + 2 * w] = fy / m - acc_t.y;
            dx[DOF + 2 * w + 1] = (mz - spin * kr.roll_rad) / izz - alpha_t.z;
            if let Some(snapshot) = snapshot.as_mut() {
                snapshot.wheels[w] = wheels;
            }
            if let (1, Some(snapshot)) = (w, snapshot.as_mut()) {
                // the front-left bearing box: specific force and angular velocity, box axes
                let axes = pose.rotation;
                let r_box = axes * Vector3::new(0.0, p.spring_wheelset_point_m[1], 0.0);
                let omega = omega_t + Vector3::new(kr.roll_rad, 0.0, qd[3]);
                let alpha = alpha_t + Vector3::new(phidd, 0.0, dx[DOF + 3]);
                let acc_centre = acc_t + Vector3::new(0.0, dx[DOF + 2], zdd);
                let acc_box = acc_centre + alpha.cross(&r_box) + omega.cross(&omega.cross(&r_box));
                let specific = axes.transpose() * (acc_box - rot_t * g);
                let omega_body = axes.transpose() * omega;
                snapshot.imu_box = [specific.x, specific.y, specific.z, omega_body.x, omega_body.y, omega_body.z];
            }
        }
        // frame
        let pose = &poses[2];
        let rot_t = pose.frame.rotation.transpose();
        let m = p.frame_mass_kg;
        let [ixx, iyy, izz] = p.frame_inertia_kg_m2;
        let vel_rel = Vector3::new(0.0, qd[FRAME], qd[FRAME + 1]);
        let (acc_t, alpha_t, omega_t) = Self::frame_motion(pose, &vel_rel, v, a);
        let f = rot_t * force[2] + rot_t * g * m;
        let mm = rot_t * moment[2];
        dx[FRAME..FRAME + 5].copy_from_slice(&qd[FRAME..FRAME + 5]);
        dx[DOF + FRAME] = f.y / m - acc_t.y;
        dx[DOF + FRAME + 1] = f.z / m - acc_t.z;
        dx[DOF + FRAME + 2] = mm.x / ixx - alpha_t.x;
        dx[DOF + FRAME + 3] = mm.y / iyy - alpha_t.y;
        dx[DOF + FRAME + 4] = mm.z / izz - alpha_t.z;
        if let Some(mut snapshot) = snapshot {
            let axes = pose.rotation;
            let omega = omega_t + Vector3::new(qd[FRAME + 2], qd[FRAME + 3], qd[FRAME + 4]);
            let acc = acc_t + Vector3::new(0.0, dx[DOF + FRAME], dx[DOF + FRAME + 1]);
            let specific = axes.transpose() * (acc - rot_t * g);
            let omega_body = axes.transpose() * omega;
            snapshot.imu_frame = [specific.x, specific.y, specific.z, omega_body.x, omega_body.y, omega_body.z];
            self.last = snapshot;
        }
        Ok(())
    }
}

/// One output sample: the model's snapshot and the state.
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    pub snapshot: Snapshot,
    pub state: [f64; STATE],
}

/// Integration tolerances suited to the model: displacements to 1 um and 1 mm/s,
/// angles to 10 urad and 10 mrad/s (an angle of 10 urad moves a point at the wheel's
/// half gauge by 0.6 um).
///
/// ROS34PW2, whose error estimate holds with the aged Jacobian: with ode23s, whose
/// estimate does not, the run over the track took twice the steps (17 900 against
/// 8 000 at 2.5 m/s), most of them in the curves where the creep forces saturate and
/// the Jacobian ages fastest. Now most steps are the largest allowed (`max_step_s`).
pub fn default_options(h_max_s: f64) -> crate::models::ode::Options {
    const ANGLES: [usize; 5] = [1, 3, FRAME + 2, FRAME + 3, FRAME + 4];
    let mut atol = vec![0.0; STATE];
    for (k, a) in atol.iter_mut().enumerate() {
        let angle = ANGLES.contains(&(k % DOF));
        *a = match (k < DOF, angle) {
            (true, false) => 1e-6,
            (true, true) => 1e-5,
            (false, false) => 1e-3,
            (false, true) => 1e-2,
        };
    }
    crate::models::ode::Options {
        method: crate::models::ode::Method::Ros34pw2,
        rtol: 1e-4,
        atol,
        h_initial_s: 1e-5,
        h_max_s,
        h_min_s: 1e-12,
        jacobian_max_age: 200,
        max_steps: 20_000_000,
    }
}

/// Runs the model from its static equilibrium for `duration_s`.
pub fn run(
    params: &VehicleParams,
    track: &RunTrack,
    motion: Motion,
    gauge_m: f64,
    duration_s: f64,
    integration: &crate::models::run_sample::Integration,
) -> Result<crate::models::run_sample::ModelRun, crate::models::run_sample::RunFailure> {
    use crate::models::run_sample::RunFailure;
    let mut model = Vehicle::new(params.clone(), track, motion, gauge_m);
    let x0 = model.equilibrium().map_err(RunFailure::Start)?;
    let mut opts = default_options(integration.max_step_s);
    if let Some(rtol) = integration.relative_tolerance {
        opts.rtol = rtol;
    }
    let (samples, stats) = simulate(&mut model, &x0, 0.0, duration_s, integration.output_step_s, &opts).map_err(RunFailure::Integration)?;
    Ok(model_run(samples, stats))
}

fn model_run(samples: Vec<Sample>, stats: crate::models::ode::Stats) -> crate::models::run_sample::ModelRun {
    crate::models::run_sample::ModelRun {
        states: samples.iter().map(|s| s.state.to_vec()).collect(),
        samples: samples.into_iter().map(|s| s.snapshot).collect(),
        stats,
        // the knife-edge constraints are solved by Newton to 1e-13 m at every evaluation
        max_constraint_violation_m: 0.0,
    }
}

/// The state coordinate of the front wheelset's lateral displacement (m): where an
/// ensemble's members are set apart (simulation_run.rs).
pub const FRONT_LATERAL_STATE: usize = 2;

/// Runs the model on from `state` at `t0_s` to `t_end_s`: a state another run passed
/// through, perturbed (an ensemble's later members).
#[allow(clippy::too_many_arguments)]
pub fn resume(
    params: &VehicleParams,
    track: &RunTrack,
    motion: Motion,
    gauge_m: f64,
    state: &[f64],
    t0_s: f64,
    t_end_s: f64,
    integration: &crate::models::run_sample::Integration,
) -> Result<crate::models::run_sample::ModelRun, crate::models::run_sample::RunFailure> {
    use crate::models::run_sample::RunFailure;
    let x: [f64; STATE] = state
        .try_into()
        .map_err(|_| RunFailure::Start(format!("a state of {} values for a model of {STATE}", state.len())))?;
    let mut model = Vehicle::new(params.clone(), track, motion, gauge_m);
    let mut opts = default_options(integration.max_step_s);
    if let Some(rtol) = integration.relative_tolerance {
        opts.rtol = rtol;
    }
    let (samples, stats) = simulate(&mut model, &x, t0_s, t_end_s, integration.output_step_s, &opts).map_err(RunFailure::Integration)?;
    Ok(model_run(samples, stats))
}

/// Integrates from state x0 at t0 to t_end, sampling every `output_step_s`.
pub fn simulate(
    vehicle: &mut Vehicle,
    x0: &[f64; STATE],
    t0: f64,
    t_end: f64,
    output_step_s: f64,
    opts: &crate::models::ode::Options,
) -> Result<(Vec<Sample>, crate::models::ode::Stats), crate::models::ode::OdeError> {
    let n = ((t_end - t0) / output_step_s).floor() as usize;
    let times: Vec<f64> = (0..=n).map(|i| t0 + i as f64 * output_step_s).collect();
    let mut samples = Vec::with_capacity(times.len());
    let stats = crate::models::ode::integrate(vehicle, t0, x0, t_end, &times, opts, |v, t, y| {
        let mut dy = [0.0; STATE];
        v.record = true;
        let r = v.rhs(t, y, &mut dy);
        v.record = false;
        r.map_err(|message| crate::models::ode::OdeError::Model { t_s: t, message })?;
        samples.push(Sample {
            snapshot: v.last,
            state: std::array::from_fn(|k| y[k]),
        });
        Ok(())
    })?;
    Ok((samples, stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::motion::SpeedProfile;
    use crate::models::run_track::{Direction, RailGrid};
    use crate::models::suspension::ElementKind;
    use crate::models::test_tracks::crossing_period;
    use crate::models::track::{HorizontalRow, Track, VerticalRow};

    const GAUGE: f64 = 0.1279;

    fn track(rows: &[(f64, f64, f64)]) -> Track {
        let end = rows.last().unwrap().0;
        Track::new(
            &HorizontalRow::table(rows),
            &VerticalRow::table(&[(0.0, 0.0, 0.0), (end, 0.0, 0.0)]),
            GAUGE,
        )
        .unwrap()
    }

    fn straight() -> Track {
        track(&[(0.0, 0.0, 0.0), (60.0, 0.0, 0.0)])
    }

    fn profile(v: f64, distance: f64) -> SpeedProfile {
        SpeedProfile {
            cruise_m_s: v,
            ramp_up_m: 0.5,
            ramp_down_m: 0.5,
            distance_m: distance,
        }
    }

    fn run_track(t: &Track, direction: Direction, start: f64) -> RunTrack {
        RunTrack::new(t, None, direction, start, -0.5, t.length_m() - 0.5, 0.005)
    }

    #[test]
    fn at_rest_the_wheel_loads_carry_the_weight_and_the_springs_their_share() {
        let t = straight();
        let rt = run_track(&t, Direction::Forward, 1.0);
        let p = VehicleParams::default();
        let mut v = Vehicle::new(p.clone(), &rt, profile(1.0, 10.0), GAUGE);
        let x = v.equilibrium().unwrap();
        let mut dx = [0.0; STATE];
        v.record = true;
        v.rhs(0.0, &x, &mut dx).unwrap();
        let s = v.last;
        let weight = p.weight_n();
        let total: f64 = s.wheels.iter().flatten().map(|w| w.vertical_n).sum();
        assert!((total - weight).abs() < 1e-6 * weight, "{total} vs {weight}");
        // lever rule over the wheelbase, and the wheelset's own weight; the slightly
        // inclined traction rods move a fraction of a newton between the axles
        let frame_w = p.frame_mass_kg * GRAVITY_M_S2;
        let front = 0.5 * (frame_w * p.frame_cg_x_m / p.wheelbase_m + p.wheelset_mass_kg[1] * GRAVITY_M_S2);
        let rear = 0.5 * (frame_w * (1.0 - p.frame_cg_x_m / p.wheelbase_m) + p.wheelset_mass_kg[0] * GRAVITY_M_S2);
        for side in 0..2 {
            assert!(
                (s.wheels[1][side].vertical_n - front).abs() < 0.5,
                "front {} vs {front}",
                s.wheels[1][side].vertical_n
            );
            assert!(
                (s.wheels[0][side].vertical_n - rear).abs() < 0.5,
                "rear {} vs {rear}",
                s.wheels[0][side].vertical_n
            );
            assert!((s.wheels[1][side].vertical_n - s.wheels[1][1 - side].vertical_n).abs() < 1e-6);
            assert!((s.wheels[1][side].vertical_n - 58.9).abs() < 6.0);
            // on the cone the normal force leans towards the track centre: N sin(alpha)
            // on each wheel, none net
            let w = s.wheels[1][side];
            assert!(
                w.flange_n == 0.0 && (w.lateral_n - w.normal_n * math::sin(p.conicity)).abs() < 1e-3,
                "{w:?}"
            );
        }
        // both IMUs read gravity's reaction, +g up, and no rotation
        for imu in [s.imu_box, s.imu_frame] {
            assert!(
                (imu[2] - GRAVITY_M_S2).abs() < 1e-3 && imu[0].abs() < 1e-3 && imu[1].abs() < 1e-3,
                "{imu:?}"
            );
            assert!(imu[3..].iter().all(|w| w.abs() < 1e-9), "{imu:?}");
        }
        // each spring compressed by its load over its stiffness (rods carry a little)
        let (poses, _) = v.poses(0.0, &x[..DOF]).unwrap();
        let pts = v.element_points(&poses, &poses[2].frame.position);
        let axes = poses[2].frame.rotation * poses[2].rotation;
        let mut spring_force = [0.0; 2];
        for (k, e) in v.elements.iter().enumerate() {
            if let ElementKind::Spring { .. } = e.kind {
                let len = (axes.transpose() * (pts[k].1 - pts[k].0)).z;
                spring_force[e.wheelset] += p.spring_stiffness_n_per_m * (p.spring_free_length_m - len);
            }
        }
        let frame_share_front = frame_w * p.frame_cg_x_m / p.wheelbase_m;
        let rod_z: f64 = 2.0 * frame_share_front - spring_force[1] * 2.0;
        assert!(
            (spring_force[0] + spring_force[1] - frame_w).abs() < 0.05 * frame_w,
            "{spring_force:?} {rod_z}"
        );
        for (w, share) in [(0, frame_w - frame_share_front), (1, frame_share_front)] {
            let compression = spring_force[w] / 4.0 / p.spring_stiffness_n_per_m;
            assert!(
                ((spring_force[w] - share) / share).abs() < 0.05,
                "wheelset {w}: {} vs {share}",
                spring_force[w]
            );
            assert!((compression - share / 4.0 / p.spring_stiffness_n_per_m).abs() < 0.1e-3);
        }
    }

    /// Rails a few millimetres aside of the fitted line and twisted under the bogie, as
    /// at the far end of seed 1's track: the bogie stands between them on its treads,
    /// balanced, and so does the fallback that holds its yaw on the rails (seed 1's
    /// backward runs need it; `tests/cli.rs` runs that campaign whole).
    #[test]
    fn at_rest_on_rails_set_aside_and_twisted_the_bogie_stands_on_its_treads_between_them() {
        let t = straight();
        let n = 2001;
        let at = |i: usize| i as f64 * 0.01;
        let grid = RailGrid {
            s0_m: 0.0,
            step_m: 0.01,
            y_left_m: (0..n).map(|i| -2.7e-3 + 2e-4 * math::sin(3.0 * at(i))).collect(),
            y_right_m: (0..n).map(|i| -2.3e-3 + 2e-4 * math::sin(3.0 * at(i))).collect(),
            z_left_m: (0..n).map(|i| 4e-4 * math::cos(2.0 * at(i))).collect(),
            z_right_m: (0..n).map(|i| 4e-4 * math::sin(2.0 * at(i))).collect(),
        };
        let p = VehicleParams::default();
        let weight = p.weight_n();
        for direction in [Direction::Forward, Direction::Backward] {
            let start = if direction == Direction::Forward { 5.0 } else { 15.0 };
            let rt = RunTrack::new(&t, Some(&grid), direction, start, -0.5, 9.0, 0.005);
            let mut v = Vehicle::new(p.clone(), &rt, profile(1.0, 8.0), GAUGE);
            let rest = v.rest_start();
            let held = v.balance(&rest, Some(FRAME + 4)).unwrap();
            let balanced = v.equilibrium().unwrap();
            for (x, yaw_held) in [(balanced, false), (held.state(), true)] {
                let mut dx = [0.0; STATE];
                v.record = true;
                v.rhs(0.0, &x, &mut dx).unwrap();
                let s = v.last;
                let case = format!("{direction:?}, yaw held {yaw_held}");
                let total: f64 = s.wheels.iter().flatten().map(|w| w.vertical_n).sum();
                assert!((total - weight).abs() < 1e-5 * weight, "{case}: {total} vs {weight}");
                assert!(s.wheels.iter().flatten().all(|w| w.flange_n == 0.0), "{case}: {:?}", s.wheels);
                let worst = (0..DOF)
                    .filter(|&k| yaw_held.then_some(FRAME + 4) != Some(k))
                    .map(|k| dx[DOF + k].abs())
                    .fold(0.0, f64::max);
                assert!(worst < 1e-4, "{case}: {dx:?}");
                // the yaw moment held is far inside what friction carries, mu W L
                let moment = p.frame_inertia_kg_m2[2] * dx[DOF + FRAME + 4].abs();
                assert!(moment < 0.1 * v.friction_yaw_limit_n_m(), "{case}: {moment} N m");
                // on the treads between the rails, inside the flange clearance (the
                // cross level leans each wheelset towards its low rail, here by up to
                // 1.3 mm: W phi against the gravitational stiffness W a / L)
                for w in 0..2 {
                    let centre = rest[2 * w];
                    assert!(
                        (x[2 * w] - centre).abs() < p.flange_clearance_m,
                        "{case}: wheelset {w} at {} vs {centre}",
                        x[2 * w]
                    );
                }
            }
        }
    }

    #[test]
    fn knife_edge_rates_match_central_differences_of_the_solution() {
        // the rails off their nominal places, wider and twisted, changing along the track
        let rails_at = |sigma: f64| Rails {
            y_left: [3e-4 + 2e-4 * sigma, 2e-4, 0.0],
            y_right: [-1e-4 * sigma, -1e-4, 0.0],
            z_left: [4e-4 * sigma, 4e-4, 0.0],
            z_right: [-2e-4 + 1e-4 * sigma, 1e-4, 0.0],
        };
        let p = VehicleParams::default();
        let (a, r0, l) = (p.conicity, p.nominal_radius_m, 0.5 * GAUGE);
        for (y, y_rate, speed) in [(0.0, 0.0, 2.0), (1.5e-3, 0.02, 1.5), (-2e-3, -0.05, 2.5)] {
            let sigma = 0.7;
            let ke = knife_edge(y, &rails_at(sigma), a, r0, l).unwrap();
            let rate = knife_edge_rate(&ke, y, y_rate, &rails_at(sigma), speed, a, r0, l);
            let h = 1e-6;
            let ahead = knife_edge(y + h * y_rate, &rails_at(sigma + h * speed), a, r0, l).unwrap();
            let behind = knife_edge(y - h * y_rate, &rails_at(sigma - h * speed), a, r0, l).unwrap();
            let fd = |f: fn(&KnifeEdge) -> f64| (f(&ahead) - f(&behind)) / (2.0 * h);
            for (name, analytic, difference) in [
                ("z*", rate.z_star_m, fd(|k| k.z_star_m)),
                ("roll", rate.roll_rad, fd(|k| k.roll_rad)),
                ("s_left", rate.s_left_m, fd(|k| k.s_left_m)),
                ("s_right", rate.s_right_m, fd(|k| k.s_right_m)),
            ] {
                assert!(
                    (analytic - difference).abs() <= 1e-6 * difference.abs().max(1e-4),
                    "y {y}, rate {y_rate}: {name} {analytic} vs {difference}"
                );
            }
        }
    }

    #[test]
    fn analytic_point_velocities_match_the_poses_moved_a_little_ahead() {
        let k = 1.0 / 6.0;
        let t = track(&[(0.0, 0.0, 0.0), (3.0, 0.0, 0.0), (6.0, k, 5.0), (20.0, k, 5.0)]);
        let rt = run_track(&t, Direction::Forward, 0.5);
        let v = Vehicle::new(VehicleParams::default(), &rt, profile(2.0, 15.0), GAUGE);
        let q = [1e-3, 2e-3, -5e-4, 1e-3, 2e-4, -1e-3, 3e-3, -2e-3, 4e-3];
        let qd = [0.01, -0.02, 0.015, 0.03, -0.01, 0.02, -0.05, 0.04, 0.06];
        let (sigma, speed) = (4.5, 2.0);
        let (poses, ke) = v.poses(sigma, &q).unwrap();
        let h = 1e-7;
        let ahead: Vec<f64> = (0..DOF).map(|i| q[i] + h * qd[i]).collect();
        let behind: Vec<f64> = (0..DOF).map(|i| q[i] - h * qd[i]).collect();
        let (pa, ka) = v.poses(sigma + speed * h, &ahead).unwrap();
        let (pb, _) = v.poses(sigma - speed * h, &behind).unwrap();
        let origin = poses[2].frame.position;
        let (a, b) = (v.element_points(&pa, &origin), v.element_points(&pb, &origin));
        let rate_of = |w: usize| {
            BodyRate::new(
                Vector3::new(0.0, qd[2 * w], (ka[w].z_star_m - ke[w].z_star_m) / h),
                &poses[w].rotation,
                [(ka[w].roll_rad - ke[w].roll_rad) / h, 0.0, qd[2 * w + 1]],
            )
        };
        let rates = [
            rate_of(0),
            rate_of(1),
            BodyRate::new(
                Vector3::new(0.0, qd[FRAME], qd[FRAME + 1]),
                &poses[2].rotation,
                [qd[6], qd[7], qd[8]],
            ),
        ];
        let analytic = v.element_velocities(&poses, &rates, speed);
        // each end agrees to the interpolation's consistency: frames are interpolated
        // linearly, their rates by cubics, so the two descriptions differ by ~1e-5 m/s
        // in a transition; a wrong term would show at the scale of the rates themselves
        for k in 0..analytic.len() {
            for (end, fd) in [
                (analytic[k].0, (a[k].0 - b[k].0) / (2.0 * h)),
                (analytic[k].1, (a[k].1 - b[k].1) / (2.0 * h)),
            ] {
                assert!((end - fd).norm() < 1e-5 * fd.norm(), "element {k}: {end} vs {fd}");
            }
            let relative = analytic[k].1 - analytic[k].0;
            let fd = ((a[k].1 - a[k].0) - (b[k].1 - b[k].0)) / (2.0 * h);
            assert!(fd.norm() > 1e-3 && (relative - fd).norm() < 3e-5, "element {k}: {relative} vs {fd}");
        }
    }

    #[test]
    fn the_frame_bounces_on_its_springs_at_the_analytic_frequency() {
        let t = straight();
        let rt = run_track(&t, Direction::Forward, 1.0);
        let p = VehicleParams {
            spring_damping_n_s_per_m: 0.0,
            ..VehicleParams::default()
        };
        let mut v = Vehicle::new(p.clone(), &rt, profile(1.0, 10.0), GAUGE);
        let mut x = v.equilibrium().unwrap();
        let z0 = x[FRAME + 1];
        x[FRAME + 1] += 1e-3;
        // at rest: the profile holds sigma at 0 before t = 0
        let (samples, _) = simulate(&mut v, &x, -2.0, -1.0, 1e-4, &default_options(1e-3)).unwrap();
        let ts: Vec<f64> = samples.iter().map(|s| s.snapshot.t_s).collect();
        let z: Vec<f64> = samples.iter().map(|s| s.state[FRAME + 1] - z0).collect();
        let measured = 1.0 / crossing_period(&ts, &z);
        // springs, plus the vertical share of the slightly inclined traction rods
        let [ux, _, uz] = p.rod_wheelset_point_m;
        let [fx, _, fz] = p.rod_frame_point_m;
        let d = Vector3::new(p.frame_cg_x_m + fx - ux, 0.0, p.frame_cg_z_m + fz - uz);
        let k = 8.0 * p.spring_stiffness_n_per_m + 4.0 * p.rod_stiffness_n_per_m * (d.z / d.norm()).powi(2);
        let analytic = (k / p.frame_mass_kg).sqrt() / std::f64::consts::TAU;
        assert!(((measured - analytic) / analytic).abs() < 0.01, "{measured} Hz vs {analytic} Hz");
    }

    fn lateral_wavelength(params: VehicleParams, speed: f64) -> (f64, f64) {
        let t = straight();
        let rt = run_track(&t, Direction::Forward, 1.0);
        let mut v = Vehicle::new(params, &rt, profile(speed, 40.0), GAUGE);
        let mut x = [0.0; STATE];
        if v.params.spring_stiffness_n_per_m > 0.0 {
            x = v.equilibrium().unwrap();
        }
        x[0] += 1e-3;
        x[2] += 1e-3;
        x[FRAME] += 1e-3;
        let (t_up, t_end) = (0.5 / (0.5 * speed), 0.5 / (0.5 * speed) + 14.0 / speed);
        let (samples, _) = simulate(&mut v, &x, 0.0, t_end, 2e-3, &default_options(2e-3)).unwrap();
        let keep: Vec<&Sample> = samples.iter().filter(|s| s.snapshot.t_s > t_up).collect();
        let s: Vec<f64> = keep.iter().map(|k| k.snapshot.sigma_m).collect();
        let y_front: Vec<f64> = keep.iter().map(|k| k.state[2]).collect();
        let y_rear: Vec<f64> = keep.iter().map(|k| k.state[0]).collect();
        (crossing_period(&s, &y_front), crossing_period(&s, &y_rear))
    }

    #[test]
    fn a_lone_wheelset_oscillates_at_klingels_wavelength_and_the_bogie_between_that_and_the_rigid_value() {
        let p = VehicleParams::default();
        let half = 0.5 * GAUGE;
        let klingel = std::f64::consts::TAU * (p.nominal_radius_m * half / p.conicity).sqrt();
        // no suspension: each wheelset carries only its own weight
        let lone = VehicleParams {
            spring_stiffness_n_per_m: 0.0,
            spring_damping_n_s_per_m: 0.0,
            rod_stiffness_n_per_m: 0.0,
            ..p.clone()
        };
        let (front, rear) = lateral_wavelength(lone, 0.5);
        for l in [front, rear] {
            assert!(((l - klingel) / klingel).abs() < 0.03, "lone wheelset {l} m vs Klingel {klingel} m");
        }
        let rigid = klingel * (1.0 + (0.5 * p.wheelbase_m / half).powi(2)).sqrt();
        let (bogie, _) = lateral_wavelength(p, 0.5);
        assert!(
            bogie > 1.03 * klingel && bogie < 1.03 * rigid,
            "bogie {bogie} m, Klingel {klingel}, rigid {rigid}"
        );
    }

    /// Steady curving at 1.5 m/s: the samples with the whole bogie in the circular part.
    fn curving(radius: f64, cant_mm: f64, direction: Direction) -> Vec<Sample> {
        let k = 1.0 / radius;
        let t = track(&[
            (0.0, 0.0, 0.0),
            (3.0, 0.0, 0.0),
            (6.0, k, cant_mm),
            (18.0, k, cant_mm),
            (21.0, 0.0, 0.0),
            (24.0, 0.0, 0.0),
        ]);
        let (start, sign) = match direction {
            Direction::Forward => (0.5, 1.0),
            Direction::Backward => (23.5, -1.0),
        };
        let rt = run_track(&t, direction, start);
        let mut v = Vehicle::new(VehicleParams::default(), &rt, profile(1.5, 20.0), GAUGE);
        let x = v.equilibrium().unwrap();
        let end = v.speed.duration_s() - 1.0;
        let (samples, _) = simulate(&mut v, &x, 0.0, end, 5e-3, &default_options(2e-3)).unwrap();
        samples
            .into_iter()
            .filter(|s| {
                let track_s = start + sign * s.snapshot.sigma_m;
                (10.0..16.0).contains(&track_s)
            })
            .collect()
    }

    fn mean(samples: &[Sample], f: impl Fn(&Snapshot) -> f64) -> f64 {
        samples.iter().map(|s| f(&s.snapshot)).sum::<f64>() / samples.len() as f64
    }

    #[test]
    fn in_the_6_m_curve_the_leading_outer_wheel_flanges_and_mirror_curves_mirror_the_forces() {
        let left = curving(6.0, 5.18, Direction::Forward);
        assert!(left.len() > 100);
        // a left-hand curve: the outer rail is the right one; front wheelset leads
        let flange_outer = mean(&left, |s| s.wheels[1][1].flange_n);
        assert!(flange_outer > 1.0, "front right flange force {flange_outer} N");
        assert!(mean(&left, |s| s.wheels[1][0].flange_n) == 0.0);
        for s in &left {
            for w in s.snapshot.wheels.iter().flatten() {
                assert!(w.tangential_n <= 0.3 * w.normal_n * (1.0 + 1e-9), "{w:?}");
            }
        }
        let right = curving(-6.0, 5.18, Direction::Forward);
        for (w, side) in [(1, 0), (1, 1), (0, 0), (0, 1)] {
            for (name, f) in [
                ("lateral", (|w: &WheelContact| w.lateral_n) as fn(&WheelContact) -> f64),
                ("normal", |w: &WheelContact| w.normal_n),
                ("flange", |w: &WheelContact| w.flange_n),
            ] {
                let a = mean(&left, |s| f(&s.wheels[w][side]));
                let b = mean(&right, |s| f(&s.wheels[w][1 - side]));
                assert!(
                    (a - b).abs() < 0.02 * a.abs().max(1.0),
                    "{name} of wheelset {w} side {side}: {a} vs mirrored {b}"
                );
            }
        }
    }

    #[test]
    fn the_24_m_curve_keeps_creep_within_mu_n_and_backward_the_instrumented_wheel_flanges() {
        // the traction rods make the bogie nearly rigid in yaw: even at R = 24 m its
        // attack angle (a / R = 0.004) asks more creep force than mu N, so the leading
        // outer wheel leans on its flange there too, if less than at R = 6 m
        let wide = curving(-24.0, 1.3, Direction::Forward);
        for s in &wide {
            for w in s.snapshot.wheels.iter().flatten() {
                assert!(w.tangential_n <= 0.3 * w.normal_n * (1.0 + 1e-9), "{w:?}");
            }
        }
        let tight = curving(-6.0, 5.18, Direction::Forward);
        let (f24, f6) = (mean(&wide, |s| s.wheels[1][0].flange_n), mean(&tight, |s| s.wheels[1][0].flange_n));
        assert!(f24 < f6, "flange force at R 24 m {f24} N, at R 6 m {f6} N");
        // the thesis's second curve turns left going forward; backward, turned round, the
        // vehicle meets a right-hand curve and its front-left wheel is the outer one
        let back = curving(6.0, 5.18, Direction::Backward);
        let instrumented = mean(&back, |s| s.wheels[1][0].flange_n);
        assert!(instrumented > 1.0, "front-left flange force backward {instrumented} N");
        assert!(mean(&back, |s| s.wheels[1][1].flange_n) == 0.0);
        assert!(mean(&back, |s| s.wheels[1][0].lateral_n) > 5.0);
    }
}
