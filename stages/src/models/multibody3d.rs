//! The scaled bogie as a full 3D multibody model (thesis 5.3, configuration of 5.4;
//! docs/conventions.md 4, 6): the same three bodies as the reduced model of 5.2 (rear
//! wheelset, front instrumented wheelset, frame), each with six relative body-track
//! frame coordinates, coupled vertical, lateral and longitudinal dynamics, knife-edge
//! contact constraints with equivalent wheel profiles enforced by Lagrange multipliers,
//! elastic flange contact and Polach's creep forces.
//!
//! Coordinates (Eqs. 5.63-5.68), per body: s, r_y, r_z, phi, theta, psi. The body's
//! track frame sits at arc length s along the run; the body frame is at (0, r_y,
//! h + r_z) in it (h: the wheelset centre at the nominal radius above the rails, the
//! frame's centre of gravity `frame_cg_z_m` higher), turned by
//! A = R_z(psi) R_x(phi) R_y(theta) (docs/conventions.md 1). For a wheelset theta is
//! its rotation about the axle. The longitudinal coordinates and the wheelsets' spin
//! are stored as departures from the motion imposed on the rear wheelset, sigma(t):
//! s = sigma + x_b + ds and theta = sigma / r0 + dtheta, so that the integrator's
//! relative tolerance acts on millimetres, not on tens of metres. The kinematics sees
//! sigma(t) through its derivatives (the rheonomic part), exactly.
//!
//! Kinematics (Eqs. 5.73-5.83): positions and rotations are evaluated with forward-mode
//! automatic differentiation (`models/jet.rs`), which gives the velocity transformation
//! matrices H = dR_G/dq and G (the body-frame angular velocity per coordinate rate) and
//! the velocity-dependent accelerations h = H' q' and g = G' q' exactly, the track
//! frame's own motion included (its interpolants are differentiated, not differenced).
//!
//! Dynamics (Eqs. 5.84-5.89): Newton-Euler per body, M_b = m H^T H + G^T I G and
//! Q_b = H^T F + G^T M - m H^T h - G^T (I g + w x I w), assembled block-diagonally
//! (Eq. 5.90); the suspension (`models/suspension.rs`) acts between the bearing boxes
//! (the wheelsets' non-spinning frames) and the frame, as in the reduced model.
//!
//! Contact (5.3.4, 5.3.5, the hybrid method): per wheel, a knife-edge constraint: the
//! rail's head line, at the rail irregularity in the wheelset's track cross-section,
//! lies on the wheel's surface of revolution of the equivalent profile
//! (`multibody3d/profile.rs`): C = r(t) - rho = 0, with rho the point's distance from
//! the axle and t its lateral coordinate towards the flange. Their multipliers are the
//! tread normal forces (Eq. 5.91), the constraint drift held by Baumgarte's
//! stabilisation (C'' + 2 alpha C' + beta^2 C = 0). Past the flange clearance the
//! flange's elastic contact acts, f = k_f d^n_f + c_f d' |d| (Eq. 5.50), with Coulomb
//! friction against its slip. The tread's tangential forces follow Polach's law
//! (`contact::polach_forces`) from the creepages of the wheel's material point at the
//! contact, with the normal force of the multiplier (two fixed-point passes, as in the
//! reduced model). The forward motion is imposed on the rear wheelset (thesis 5.4) by
//! a fifth, rheonomic constraint on its s, whose multiplier is the drive's force.

// wheels and sides are parallel fixed-size arrays: an index reads best
#![allow(clippy::needless_range_loop)]

pub mod profile;

use crate::math;
use nalgebra::{Matrix3, Matrix5, Matrix6, SMatrix, Vector3, Vector5, Vector6};

use crate::models::contact::{self, CreepForces, CreepLaw, PolachParams};
use crate::models::jet::{Jet, M3, V3};
use crate::models::motion::Motion;
use crate::models::multibody3d::profile::EquivalentProfile;
use crate::models::ode::{self, OdeError, Stats, System};
use crate::models::run_sample::{BodyMotion, Snapshot, WheelContact};
use crate::models::run_track::RunTrack;
use crate::models::suspension::{self, body_offsets, Element};
use crate::models::track::rot_y;
use crate::models::vehicle_params::{VehicleParams, GRAVITY_M_S2};

pub const BODIES: usize = 3;
/// Coordinates per body and in all.
pub const PER_BODY: usize = 6;
pub const COORDINATES: usize = BODIES * PER_BODY;
pub const STATE: usize = 2 * COORDINATES;
/// The four wheels' knife edges (rear left, rear right, front left, front right), then
/// the drive.
pub const CONSTRAINTS: usize = 5;
const FRAME: usize = 2;
const S: usize = 0;
const Y: usize = 1;
const Z: usize = 2;
const ROLL: usize = 3;
const PITCH: usize = 4;
const YAW: usize = 5;
const BODY_NAMES: [&str; BODIES] = ["rear wheelset", "front wheelset", "frame"];
const COORDINATE_NAMES: [(&str, &str); PER_BODY] = [
    ("s", "m"),
    ("lateral", "m"),
    ("vertical", "m"),
    ("roll", "rad"),
    ("pitch", "rad"),
    ("yaw", "rad"),
];
/// Friction on the flange is Coulomb's, regularised below this slip speed.
const FLANGE_SLIP_REGULARISATION_M_S: f64 = 1e-3;
/// Accelerations (m/s2, rad/s2) and constraint values (weighted as 1 um per 1e-3
/// m/s2) below which the start counts as balanced.
const EQUILIBRIUM_TOLERANCE: f64 = 1e-4;
const CONSTRAINT_WEIGHT: f64 = 1e3;

type Jacobian = SMatrix<f64, 3, PER_BODY>;

/// How the constraints' drift is held (thesis 5.3.5 leaves it open).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Stabilisation {
    /// Baumgarte: the acceleration-level constraints become C'' + 2 alpha C' +
    /// beta^2 C = 0, so a violation decays instead of growing.
    Baumgarte { alpha_1_s: f64, beta_1_s: f64 },
    /// The acceleration-level constraints alone (C'' = 0), no projection: the drift of
    /// the position and velocity constraints goes unchecked (for the test that shows it).
    Off,
}

/// A step that leaves a knife edge further than this off its profile is projected back
/// (with Baumgarte on): during a flange impact the integrator's error norm, an RMS over
/// 36 components, lets one wheelset's vertical error grow past what the stabilisation
/// removes within the step.
pub const PROJECTION_THRESHOLD_M: f64 = 1e-7;

impl Stabilisation {
    /// Critically damped at 1000 1/s (alpha = beta: a double root at -1000 1/s, a 1 ms
    /// time constant): the implicit integrator takes its stiffness in its stride.
    pub const DEFAULT: Stabilisation = Stabilisation::Baumgarte {
        alpha_1_s: 1000.0,
        beta_1_s: 1000.0,
    };
}

/// One body's kinematics at (t, q, q'): what Newton-Euler and the forces need.
struct Body {
    position: Vector3<f64>,
    velocity: Vector3<f64>,
    /// h = H' q' (with the imposed motion's acceleration).
    accel_bias: Vector3<f64>,
    h: Jacobian,
    rotation: Matrix3<f64>,
    /// G, the body-frame angular velocity per coordinate rate, and w = G q' + rheonomic.
    g: Jacobian,
    omega: Vector3<f64>,
    alpha_bias: Vector3<f64>,
    /// The frame the suspension acts on: the bearing boxes (a wheelset without its
    /// spin) or the body's own.
    carrier_rotation: Matrix3<f64>,
    carrier_g: Jacobian,
    carrier_omega: Vector3<f64>,
    carrier_alpha_bias: Vector3<f64>,
    /// The track frame's rotation at the body, and the body's s rate.
    track_rotation: Matrix3<f64>,
    forward_speed: f64,
}

/// A wheelset's jets that its knife edges need (kept only while they are computed).
struct WheelsetJets {
    position: V3,
    carrier: M3,
    track_position: V3,
    track_rotation: M3,
    rails: [Jet; 4],
}

/// One wheel's contact geometry at the knife edge.
struct WheelGeometry {
    /// The constraint r(t) - rho, with its partials, rate and curvature.
    c: Jet,
    /// Lateral coordinate on the wheel towards the flange, and its rate.
    t: f64,
    t_rate: f64,
    /// Contact point (global) and its offset from the wheelset centre.
    arm: Vector3<f64>,
    /// Unit normal into the wheel, and |grad C| (the multiplier times it is the normal force).
    normal: Vector3<f64>,
    grad_norm: f64,
    /// The wheel material point's velocity there, and the contact frame.
    slip: Vector3<f64>,
    tangent_x: Vector3<f64>,
    tangent_y: Vector3<f64>,
    spin_rate: f64,
}

/// The constraint rows (body, dC/dq_b) and C, C', C_q' q' of each.
struct Constraints {
    rows: [(usize, Vector6<f64>); CONSTRAINTS],
    values: [f64; CONSTRAINTS],
    rates: [f64; CONSTRAINTS],
    curves: [f64; CONSTRAINTS],
}

/// The augmented system of Eq. 5.91 by the Schur complement of the block-diagonal
/// mass matrix: M_b factored once, S = C_q M^-1 C_q^T (5 x 5).
struct Solver {
    mass: [nalgebra::Cholesky<f64, nalgebra::U6>; BODIES],
    /// The body of each row, and M_b^-1 of the row.
    row_bodies: [usize; CONSTRAINTS],
    m_inv_rows: [Vector6<f64>; CONSTRAINTS],
    schur: nalgebra::Cholesky<f64, nalgebra::U5>,
}

impl Solver {
    fn new(mass: &[Matrix6<f64>; BODIES], rows: &[(usize, Vector6<f64>); CONSTRAINTS]) -> Result<Solver, String> {
        let factor = |b: usize| {
            mass[b]
                .cholesky()
                .ok_or_else(|| format!("the {}'s mass matrix is not positive definite", BODY_NAMES[b]))
        };
        // an array literal, not a Vec turned into one: that moved the factors twice
        let mass = [factor(0)?, factor(1)?, factor(FRAME)?];
        let m_inv_rows: [Vector6<f64>; CONSTRAINTS] = std::array::from_fn(|i| mass[rows[i].0].solve(&rows[i].1));
        let mut schur = Matrix5::<f64>::zeros();
        for i in 0..CONSTRAINTS {
            for j in 0..CONSTRAINTS {
                if rows[i].0 == rows[j].0 {
                    schur[(i, j)] = rows[i].1.dot(&m_inv_rows[j]);
                }
            }
        }
        let schur = schur
            .cholesky()
            .ok_or("the contact constraints are not independent (a wheel off its rail?)")?;
        Ok(Solver {
            mass,
            row_bodies: rows.map(|(b, _)| b),
            m_inv_rows,
            schur,
        })
    }

    /// The multipliers and accelerations for the generalized forces and the constraint
    /// rows' right-hand side: M q'' + C_q^T lambda = Q, C_q q'' = rhs.
    fn solve(
        &self,
        rows: &[(usize, Vector6<f64>); CONSTRAINTS],
        forces: &[Vector6<f64>; BODIES],
        rhs: &Vector5<f64>,
    ) -> (Vector5<f64>, [Vector6<f64>; BODIES]) {
        let free: [Vector6<f64>; BODIES] = std::array::from_fn(|b| self.mass[b].solve(&forces[b]));
        let lhs = Vector5::from_fn(|i, _| rows[i].1.dot(&free[rows[i].0]) - rhs[i]);
        let lambda = self.schur.solve(&lhs);
        let mut acc = free;
        for i in 0..CONSTRAINTS {
            acc[rows[i].0] -= self.m_inv_rows[i] * lambda[i];
        }
        (lambda, acc)
    }

    /// The mass-weighted least change of the coordinates (or rates) that removes a
    /// constraint error e to first order: dq = -M^-1 C_q^T S^-1 e.
    fn correction(&self, error: &Vector5<f64>) -> [Vector6<f64>; BODIES] {
        let mu = self.schur.solve(error);
        let mut dq = [Vector6::zeros(); BODIES];
        for i in 0..CONSTRAINTS {
            dq[self.row_bodies[i]] -= self.m_inv_rows[i] * mu[i];
        }
        dq
    }
}

/// Forces and moments on the bodies, summed before they are projected on the
/// coordinates: per body the force (global), and the moments (global, about its centre)
/// on the bearing boxes and on the spinning body; for the frame both are its own.
#[derive(Clone, Copy)]
struct Loads {
    force: [Vector3<f64>; BODIES],
    moment_on_carrier: [Vector3<f64>; BODIES],
    moment_on_body: [Vector3<f64>; BODIES],
}

impl Loads {
    fn zero() -> Loads {
        Loads {
            force: [Vector3::zeros(); BODIES],
            moment_on_carrier: [Vector3::zeros(); BODIES],
            moment_on_body: [Vector3::zeros(); BODIES],
        }
    }

    /// A force at a point of body b, `arm` from its centre (global): on the bearing
    /// boxes' frame (`on_carrier`) or on the spinning body itself.
    fn add(&mut self, b: usize, on_carrier: bool, arm: &Vector3<f64>, force: &Vector3<f64>) {
        self.force[b] += force;
        let moment = arm.cross(force);
        if on_carrier {
            self.moment_on_carrier[b] += moment;
        } else {
            self.moment_on_body[b] += moment;
        }
    }

    /// The generalized forces of body b: H^T F + G_boxes^T (A_boxes^T M_boxes) +
    /// G^T (A^T M_body).
    fn generalized(&self, b: usize, body: &Body) -> Vector6<f64> {
        body.h.transpose() * self.force[b]
            + body.carrier_g.transpose() * (body.carrier_rotation.transpose() * self.moment_on_carrier[b])
            + body.g.transpose() * (body.rotation.transpose() * self.moment_on_body[b])
    }
}

/// One evaluation of the equations of motion.
struct Evaluation {
    accelerations: [f64; COORDINATES],
    /// The constraint values (4 wheels, then the drive).
    constraints: [f64; CONSTRAINTS],
    /// The largest pull a knife edge exerts to hold its wheel on the rail (a negative
    /// multiplier), and which wheel: (N, wheelset, side).
    pull: (f64, usize, usize),
    snapshot: Option<Snapshot>,
}

/// A knife edge that must pull its wheel down by more than this to keep it on the rail
/// means the wheel lifts off: the contact cannot hold a wheel down, and the run is then
/// not one the model describes. A tenth of a static wheel load (about 60 N), above the
/// rounding of the multipliers.
const LIFT_OFF_PULL_N: f64 = 5.0;
/// How far the pull must last to count as a lift-off: 0.1 m, half the shortest
/// vertical transition the fit makes. The twin's rails (joint dips and kinks) at 2.5 to
/// 3 m/s unload a wheel by pulls of 10 to 20 N over 25 to 31 mm (seeds 6, 7, 13, 15,
/// 23): a hop off a joint, which the knife edge smooths and the curve means do not feel.
const LIFT_OFF_DISTANCE_M: f64 = 0.1;

const WHEEL_SIDES: [&str; 2] = ["left", "right"];

pub struct Vehicle3d<'a> {
    pub params: VehicleParams,
    pub track: &'a RunTrack,
    pub speed: Motion,
    pub stabilisation: Stabilisation,
    half_gauge: f64,
    elements: Vec<Element>,
    creep: CreepLaw,
    polach: PolachParams,
    profile: EquivalentProfile,
    masses: [f64; BODIES],
    /// Principal inertias in body axes; a spinning wheelset is axisymmetric, its two
    /// transverse inertias taken as the mean of Table 5.4's Ixx and Izz (0.3 % apart for
    /// the front wheelset, 1.6 % for the rear one).
    inertias: [Vector3<f64>; BODIES],
    /// Height of each body frame above its track frame at r_z = 0, and its offset along.
    heights: [f64; BODIES],
    offsets: [f64; 3],
    pub last: Snapshot,
    /// The last evaluation's constraint values, and where it was (time and state).
    pub last_constraints: [f64; CONSTRAINTS],
    /// The knife edges' largest pull at the last evaluation (`Evaluation::pull`).
    last_pull: (f64, usize, usize),
    /// Where the accepted states began to need a pull above `LIFT_OFF_PULL_N` without
    /// a break: (sigma, the largest pull since, its wheelset, its side).
    pulling_since: Option<(f64, f64, usize, usize)>,
    last_at: (f64, Vec<f64>),
    pub record: bool,
}

impl<'a> Vehicle3d<'a> {
    pub fn new(params: VehicleParams, track: &'a RunTrack, speed: impl Into<Motion>, gauge_m: f64) -> Vehicle3d<'a> {
        let p = &params;
        let creep = CreepLaw::new(
            p.nominal_radius_m,
            p.rail_head_radius_m,
            p.youngs_modulus_pa,
            p.poisson_ratio,
            p.shear_modulus_pa,
        );
        let profile = EquivalentProfile::new(
            p.nominal_radius_m,
            p.conicity,
            p.flange_clearance_m,
            p.flange_angle_deg,
            p.flange_root_radius_m,
        );
        let wheelset_inertia = |w: usize| {
            let [ixx, iyy, izz] = p.wheelset_inertia_kg_m2[w];
            let transverse = 0.5 * (ixx + izz);
            Vector3::new(transverse, iyy, transverse)
        };
        Vehicle3d {
            elements: suspension::elements(p),
            polach: p.polach(),
            masses: [p.wheelset_mass_kg[0], p.wheelset_mass_kg[1], p.frame_mass_kg],
            inertias: [wheelset_inertia(0), wheelset_inertia(1), Vector3::from(p.frame_inertia_kg_m2)],
            heights: [p.nominal_radius_m, p.nominal_radius_m, p.nominal_radius_m + p.frame_cg_z_m],
            offsets: body_offsets(p),
            creep,
            profile,
            half_gauge: 0.5 * gauge_m,
            track,
            speed: speed.into(),
            stabilisation: Stabilisation::DEFAULT,
            last: Snapshot::default(),
            last_constraints: [0.0; CONSTRAINTS],
            last_pull: (0.0, 0, 0),
            pulling_since: None,
            last_at: (f64::NAN, Vec::new()),
            record: false,
            params,
        }
    }

    /// Body b's kinematics from its coordinates and rates, with the imposed motion
    /// (sigma, v, a) of the rear wheelset, and a wheelset's two knife edges.
    fn body(&self, b: usize, motion: (f64, f64, f64), q: &[f64], qd: &[f64]) -> (Body, Option<[WheelGeometry; 2]>) {
        let (sigma, v, a) = motion;
        let (qb, qdb) = (&q[PER_BODY * b..PER_BODY * (b + 1)], &qd[PER_BODY * b..PER_BODY * (b + 1)]);
        let coordinate = |k: usize| Jet::coordinate(qb[k], k, qdb[k]);
        // s and a wheelset's spin carry the imposed motion: their rates and curvatures
        // along the trajectory include v and a
        let mut s = coordinate(S);
        s.v += sigma + self.offsets[b];
        s.rate += v;
        s.curve = a;
        let mut pitch = coordinate(PITCH);
        let wheelset = b < FRAME;
        if wheelset {
            let r0 = self.params.nominal_radius_m;
            pitch.v += sigma / r0;
            pitch.rate += v / r0;
            pitch.curve = a / r0;
        }
        let (track_position, track_rotation) = self.track.pose_jet(s);
        let local = V3([Jet::constant(0.0), coordinate(Y), coordinate(Z) + self.heights[b]]);
        let position = track_position.add(&track_rotation.apply(&local));
        let columns = |f: &dyn Fn(usize) -> Vector3<f64>| Jacobian::from_fn(|i, k| f(k)[i]);
        let boxes = track_rotation.rotate(2, coordinate(YAW)).rotate(0, coordinate(ROLL));
        // the frame's suspension points turn with all of it; a wheelset's boxes do not spin
        let carrier = if wheelset { boxes } else { boxes.rotate(1, pitch) };
        let (carrier_g, carrier_omega, carrier_alpha_bias) = (
            columns(&|k| carrier.angular_partial(k)),
            carrier.angular_rate(),
            carrier.angular_curve(),
        );
        let (rotation, g, omega, alpha_bias) = if wheelset {
            // the spinning body is the boxes turned by R_y(theta): in its own axes its
            // angular velocity is R_y^T w_boxes + theta' y, so G = R_y^T G_boxes plus y
            // in the spin's column, and g = R_y^T g_boxes - theta' y x (R_y^T w_boxes)
            // plus the imposed spin's acceleration
            let spin = rot_y(pitch.v);
            let back = spin.transpose();
            let mut g = back * carrier_g;
            g[(1, PITCH)] += 1.0;
            let turned = back * carrier_omega;
            let omega = turned + Vector3::y() * pitch.rate;
            let alpha_bias = back * carrier_alpha_bias - Vector3::y().cross(&turned) * pitch.rate + Vector3::y() * pitch.curve;
            (carrier.value() * spin, g, omega, alpha_bias)
        } else {
            (carrier.value(), carrier_g, carrier_omega, carrier_alpha_bias)
        };
        let body = Body {
            position: position.value(),
            velocity: position.rate(),
            accel_bias: position.curve(),
            h: columns(&|k| position.partial(k)),
            rotation,
            g,
            omega,
            alpha_bias,
            carrier_rotation: carrier.value(),
            carrier_g,
            carrier_omega,
            carrier_alpha_bias,
            track_rotation: track_rotation.value(),
            forward_speed: s.rate,
        };
        let wheels = wheelset.then(|| {
            let jets = WheelsetJets {
                rails: self.track.rails_jet(s),
                position,
                carrier,
                track_position,
                track_rotation,
            };
            [self.wheel(&body, &jets, 0), self.wheel(&body, &jets, 1)]
        });
        (body, wheels)
    }

    /// Every body's kinematics and both wheelsets' knife edges.
    fn bodies(&self, motion: (f64, f64, f64), q: &[f64], qd: &[f64]) -> ([Body; BODIES], [[WheelGeometry; 2]; 2]) {
        let (rear, rear_wheels) = self.body(0, motion, q, qd);
        let (front, front_wheels) = self.body(1, motion, q, qd);
        let (frame, _) = self.body(FRAME, motion, q, qd);
        let wheels = [
            rear_wheels.expect("a wheelset's knife edges"),
            front_wheels.expect("a wheelset's knife edges"),
        ];
        ([rear, front, frame], wheels)
    }

    /// The knife edge of wheel `side` (0 left, 1 right) of a wheelset.
    fn wheel(&self, body: &Body, jets: &WheelsetJets, side: usize) -> WheelGeometry {
        let sign = if side == 0 { 1.0 } else { -1.0 };
        let l = self.half_gauge;
        let (rail_y, rail_z) = (jets.rails[side] + sign * l, jets.rails[2 + side]);
        let rail = jets
            .track_position
            .add(&jets.track_rotation.apply(&V3([Jet::constant(0.0), rail_y, rail_z])));
        let u = jets.carrier.apply_transpose(&rail.sub(&jets.position));
        let [ux, uy, uz] = u.0;
        let t = -(uy * sign) + l;
        let (r, dr, d2r) = self.profile.at(t.v);
        let rho = (ux * ux + uz * uz).sqrt();
        let c = t.chain(r, dr, d2r) - rho;
        // grad_u C = (-ux/rho, -sign r', -uz/rho), of norm sqrt(1 + r'^2)
        let grad_norm = (1.0 + dr * dr).sqrt();
        let grad = Vector3::new(-ux.v / rho.v, -sign * dr, -uz.v / rho.v);
        let normal = body.carrier_rotation * grad / grad_norm;
        let point = rail.value();
        let arm = point - body.position;
        let omega = body.rotation * body.omega;
        let slip = body.velocity + omega.cross(&arm);
        let along = body.track_rotation.column(0).into_owned();
        let tangent_x = (along - normal * along.dot(&normal)).normalize();
        let tangent_y = normal.cross(&tangent_x);
        WheelGeometry {
            c,
            t: t.v,
            t_rate: t.rate,
            arm,
            normal,
            grad_norm,
            slip,
            tangent_x,
            tangent_y,
            spin_rate: omega.dot(&normal),
        }
    }

    /// The equations of motion at (t, x): accelerations from the augmented system of
    /// Eq. 5.91 with the stabilised constraint rows, and, when recording, the outputs.
    fn evaluate(&self, t: f64, x: &[f64]) -> Result<Evaluation, String> {
        self.evaluate_moving(t, self.speed.at(t), x)
    }

    /// `evaluate` with the imposed motion (sigma, v, a) given: the equilibrium is
    /// sought at rest where the run starts, whatever speed its first sample has.
    fn evaluate_moving(&self, t: f64, motion: (f64, f64, f64), x: &[f64]) -> Result<Evaluation, String> {
        let p = &self.params;
        let (sigma, v, _) = motion;
        let (q, qd) = (&x[..COORDINATES], &x[COORDINATES..]);
        check_on_track(q)?;
        let (bodies, wheels) = self.bodies(motion, q, qd);
        let gravity = Vector3::new(0.0, 0.0, -GRAVITY_M_S2);

        // mass matrices and the forces that do not hang on the normal forces
        let mass = self.mass_matrices(&bodies);
        let mut forces = [Vector6::<f64>::zeros(); BODIES];
        let mut loads = Loads::zero();
        for (b, body) in bodies.iter().enumerate() {
            let (m, inertia) = (self.masses[b], self.inertias[b]);
            let gyroscopic = body.omega.cross(&inertia.component_mul(&body.omega));
            forces[b] += body.h.transpose() * (gravity * m - body.accel_bias * m)
                - body.g.transpose() * (inertia.component_mul(&body.alpha_bias) + gyroscopic);
        }
        for e in &self.elements {
            let (w, f) = (&bodies[e.wheelset], &bodies[FRAME]);
            let arm_w = w.carrier_rotation * e.on_wheelset;
            let arm_f = f.carrier_rotation * e.on_frame;
            let d = (f.position + arm_f) - (w.position + arm_w);
            let point_velocity = |body: &Body, arm: &Vector3<f64>| body.velocity + (body.carrier_rotation * body.carrier_omega).cross(arm);
            let d_rate = point_velocity(f, &arm_f) - point_velocity(w, &arm_w);
            let force = e.force(p, &d, &d_rate, &f.carrier_rotation);
            loads.add(e.wheelset, true, &arm_w, &force);
            loads.add(FRAME, true, &arm_f, &(-force));
        }

        // the knife edges, the flanges, and the constraint rows
        let beta = p.flange_angle_deg.to_radians();
        let mut flange = [[(0.0f64, Vector3::zeros()); 2]; 2];
        for w in 0..2 {
            for side in 0..2 {
                let g = &wheels[w][side];
                let penetration = g.t - self.profile.clearance_m();
                if penetration <= 0.0 {
                    continue;
                }
                let f_n = (p.flange_stiffness_n_per_m_n * math::powf(penetration, p.flange_exponent)
                    + p.flange_damping_n_s_per_m2 * g.t_rate * penetration)
                    .max(0.0);
                let sign = if side == 0 { 1.0 } else { -1.0 };
                let n_f = bodies[w].carrier_rotation * Vector3::new(0.0, -sign * math::sin(beta), math::cos(beta));
                let sliding = g.slip - n_f * g.slip.dot(&n_f);
                let speed = sliding.norm();
                let friction = if speed > 0.0 {
                    -sliding / speed * (p.friction_coefficient * f_n * math::tanh(speed / FLANGE_SLIP_REGULARISATION_M_S))
                } else {
                    Vector3::zeros()
                };
                let force = n_f * f_n + friction;
                loads.add(w, false, &g.arm, &force);
                flange[w][side] = (f_n, force);
            }
        }
        let constraints = Self::constraints(&wheels, q, qd);
        let rhs = self.stabilised_rhs(&constraints);
        let solver = Solver::new(&mass, &constraints.rows)?;
        let rows = &constraints.rows;
        let values = constraints.values;
        let solve = |forces: &[Vector6<f64>; BODIES]| solver.solve(rows, forces, &rhs);

        // creep forces with the normal forces of the pass before (thesis 5.2.11's scheme)
        let mut creep = [[CreepForces::default(); 2]; 2];
        let mut creep_force = [[Vector3::zeros(); 2]; 2];
        // the suspension and flange loads join the inertial and gravity terms once
        for (b, body) in bodies.iter().enumerate() {
            forces[b] += loads.generalized(b, body);
        }
        let (mut lambda, mut acc) = solve(&forces);
        for _pass in 0..2 {
            let mut creep_loads = Loads::zero();
            for w in 0..2 {
                for side in 0..2 {
                    let g = &wheels[w][side];
                    let normal = lambda[2 * w + side].max(0.0) * g.grad_norm;
                    let speed = bodies[w].forward_speed.abs().max(p.creep_speed_floor_m_s);
                    let (xi_x, xi_y) = (g.slip.dot(&g.tangent_x) / speed, g.slip.dot(&g.tangent_y) / speed);
                    let c = contact::polach_forces(
                        &self.creep,
                        xi_x,
                        xi_y,
                        g.spin_rate / speed,
                        normal,
                        p.friction_coefficient,
                        speed,
                        &self.polach,
                    );
                    let f = g.tangent_x * c.fx_n + g.tangent_y * c.fy_n;
                    creep_loads.add(w, false, &g.arm, &f);
                    creep[w][side] = c;
                    creep_force[w][side] = f;
                }
            }
            let with_creep: [Vector6<f64>; BODIES] = std::array::from_fn(|b| forces[b] + creep_loads.generalized(b, &bodies[b]));
            (lambda, acc) = solve(&with_creep);
        }
        let mut accelerations = [0.0; COORDINATES];
        for b in 0..BODIES {
            accelerations[PER_BODY * b..PER_BODY * (b + 1)].copy_from_slice(acc[b].as_slice());
        }
        let mut pull = (0.0, 0, 0);
        for w in 0..2 {
            for side in 0..2 {
                let n = -lambda[2 * w + side] * wheels[w][side].grad_norm;
                if n > pull.0 {
                    pull = (n, w, side);
                }
            }
        }
        let snapshot = self
            .record
            .then(|| self.outputs(t, (sigma, v), q, &bodies, &acc, &wheels, &lambda, &creep, &creep_force, &flange));
        Ok(Evaluation {
            accelerations,
            constraints: values,
            pull,
            snapshot,
        })
    }

    /// M_b = m H^T H + G^T I G per body (Eqs. 5.84-5.88).
    fn mass_matrices(&self, bodies: &[Body; BODIES]) -> [Matrix6<f64>; BODIES] {
        std::array::from_fn(|b| {
            let i_g = Matrix3::from_diagonal(&self.inertias[b]) * bodies[b].g;
            bodies[b].h.transpose() * bodies[b].h * self.masses[b] + bodies[b].g.transpose() * i_g
        })
    }

    /// The constraint rows: the four knife edges, then the drive, which holds the rear
    /// wheelset's s on sigma(t).
    fn constraints(wheels: &[[WheelGeometry; 2]; 2], q: &[f64], qd: &[f64]) -> Constraints {
        let mut c = Constraints {
            rows: [(0, Vector6::zeros()); CONSTRAINTS],
            values: [0.0; CONSTRAINTS],
            rates: [0.0; CONSTRAINTS],
            curves: [0.0; CONSTRAINTS],
        };
        for w in 0..2 {
            for side in 0..2 {
                let jet = &wheels[w][side].c;
                let k = 2 * w + side;
                c.rows[k] = (w, Vector6::from_column_slice(&jet.d));
                (c.values[k], c.rates[k], c.curves[k]) = (jet.v, jet.rate, jet.curve);
            }
        }
        let mut drive = Vector6::zeros();
        drive[S] = 1.0;
        c.rows[4] = (0, drive);
        (c.values[4], c.rates[4], c.curves[4]) = (q[S], qd[S], 0.0);
        c
    }

    /// The acceleration-level constraints' right-hand side, -C_q' q' with the
    /// stabilisation's terms.
    fn stabilised_rhs(&self, c: &Constraints) -> Vector5<f64> {
        Vector5::from_fn(|k, _| {
            -c.curves[k]
                - match self.stabilisation {
                    Stabilisation::Baumgarte { alpha_1_s, beta_1_s } => 2.0 * alpha_1_s * c.rates[k] + beta_1_s * beta_1_s * c.values[k],
                    Stabilisation::Off => 0.0,
                }
        })
    }

    /// The kinematics and constraints at (t, x), for the projection.
    fn constrained(&self, t: f64, x: &[f64]) -> Result<(Constraints, Solver), String> {
        let motion = self.speed.at(t);
        let (q, qd) = (&x[..COORDINATES], &x[COORDINATES..]);
        let (bodies, wheels) = self.bodies(motion, q, qd);
        let c = Self::constraints(&wheels, q, qd);
        let solver = Solver::new(&self.mass_matrices(&bodies), &c.rows)?;
        Ok((c, solver))
    }

    /// What the output sample shows: every wheel's forces in its wheelset's axes, the
    /// bodies' motion, both IMUs.
    #[allow(clippy::too_many_arguments)]
    fn outputs(
        &self,
        t: f64,
        (sigma, v): (f64, f64),
        q: &[f64],
        bodies: &[Body; BODIES],
        acc: &[Vector6<f64>; BODIES],
        wheels: &[[WheelGeometry; 2]; 2],
        lambda: &Vector5<f64>,
        creep: &[[CreepForces; 2]; 2],
        creep_force: &[[Vector3<f64>; 2]; 2],
        flange: &[[(f64, Vector3<f64>); 2]; 2],
    ) -> Snapshot {
        let p = &self.params;
        let mut out = Snapshot {
            t_s: t,
            sigma_m: sigma,
            speed_m_s: v,
            ..Snapshot::default()
        };
        for w in 0..2 {
            let axes = bodies[w].carrier_rotation.transpose();
            for side in 0..2 {
                let g = &wheels[w][side];
                let sign = if side == 0 { 1.0 } else { -1.0 };
                let normal = lambda[2 * w + side].max(0.0) * g.grad_norm;
                let (flange_n, flange_force) = flange[w][side];
                let total = axes * (g.normal * normal + creep_force[w][side] + flange_force);
                let local_flange = axes * flange_force;
                out.wheels[w][side] = WheelContact {
                    normal_n: normal,
                    flange_n,
                    // towards the track centre: -y on the left wheel, +y on the right one
                    lateral_n: -sign * total.y,
                    lateral_flange_n: -sign * local_flange.y,
                    longitudinal_n: total.x,
                    vertical_n: total.z,
                    tread_position_m: -sign * g.t,
                    tangential_n: math::hypot(creep[w][side].fx_n, creep[w][side].fy_n),
                    saturation: creep[w][side].factor,
                };
            }
        }
        let coordinate = |b: usize, k: usize| q[PER_BODY * b + k];
        out.motion = BodyMotion {
            rear_y_m: coordinate(0, Y),
            rear_yaw_rad: coordinate(0, YAW),
            front_y_m: coordinate(1, Y),
            front_yaw_rad: coordinate(1, YAW),
            front_roll_rad: coordinate(1, ROLL),
            frame_y_m: coordinate(FRAME, Y),
            frame_z_m: coordinate(FRAME, Z),
            frame_roll_rad: coordinate(FRAME, ROLL),
            frame_pitch_rad: coordinate(FRAME, PITCH),
            frame_yaw_rad: coordinate(FRAME, YAW),
        };
        out.front_wheel_angle_rad = sigma / p.nominal_radius_m + coordinate(1, PITCH);
        let gravity = Vector3::new(0.0, 0.0, -GRAVITY_M_S2);
        // the front-left bearing box: on the carrier frame at the springs' lateral offset
        let front = &bodies[1];
        let arm = front.carrier_rotation * Vector3::new(0.0, p.spring_wheelset_point_m[1], 0.0);
        let omega = front.carrier_rotation * front.carrier_omega;
        let alpha = front.carrier_rotation * (front.carrier_g * acc[1] + front.carrier_alpha_bias);
        let accel = front.h * acc[1] + front.accel_bias + alpha.cross(&arm) + omega.cross(&omega.cross(&arm));
        let specific = front.carrier_rotation.transpose() * (accel - gravity);
        out.imu_box = [
            specific.x,
            specific.y,
            specific.z,
            front.carrier_omega.x,
            front.carrier_omega.y,
            front.carrier_omega.z,
        ];
        let frame = &bodies[FRAME];
        let specific = frame.rotation.transpose() * (frame.h * acc[FRAME] + frame.accel_bias - gravity);
        out.imu_frame = [specific.x, specific.y, specific.z, frame.omega.x, frame.omega.y, frame.omega.z];
        out
    }

    /// The largest violation of the four wheels' constraints at the last evaluation (m).
    pub fn contact_violation_m(&self) -> f64 {
        self.last_constraints[..4].iter().fold(0.0f64, |m, c| m.max(c.abs()))
    }

    /// The bogie standing at rest at sigma = 0 on the track as it is there: coordinates
    /// that zero every acceleration and every contact constraint, by Levenberg-Marquardt
    /// (the rear wheelset's s is held by the drive and the wheelsets' spin is free).
    /// As in the reduced model (`vehicle::Vehicle::equilibrium`), the bogie's yaw as a
    /// whole is held only by the conicity's small gravitational stiffness at rest; where
    /// the rails leave a yaw moment it cannot balance, the frame's yaw is held where the
    /// rails put it and the moment left accepted within what friction carries, mu W L.
    pub fn equilibrium(&mut self) -> Result<[f64; STATE], String> {
        let start = self.rest_start();
        let balanced = self.balance(&start, None)?;
        if balanced.1 <= EQUILIBRIUM_TOLERANCE {
            return Ok(balanced.0);
        }
        let held = self.balance(&start, Some(PER_BODY * FRAME + YAW))?;
        let moment = self.params.frame_inertia_kg_m2[2] * held.2[PER_BODY * FRAME + YAW].abs();
        let limit = self.params.friction_coefficient * self.params.weight_n() * self.half_gauge;
        if held.1 <= EQUILIBRIUM_TOLERANCE && moment <= limit {
            return Ok(held.0);
        }
        let worst = (0..COORDINATES)
            .max_by(|&i, &j| balanced.2[i].abs().total_cmp(&balanced.2[j].abs()))
            .unwrap_or(0);
        Err(format!(
            "no static equilibrium at the start: residuals of norm {:.2e} remain, the largest acceleration {:.2e} in the {} {} ({}); with the frame's yaw held, {:.2e} and a yaw moment of {moment:.3} N m against {limit:.3} N m of friction",
            balanced.1,
            balanced.2[worst],
            BODY_NAMES[worst / PER_BODY],
            COORDINATE_NAMES[worst % PER_BODY].0,
            COORDINATE_NAMES[worst % PER_BODY].1,
            held.1
        ))
    }

    /// Levenberg-Marquardt from `start` over every coordinate but the drive's and the
    /// spins (and `held`): the state, the residual norm and the accelerations.
    fn balance(&mut self, start: &[f64; COORDINATES], held: Option<usize>) -> Result<([f64; STATE], f64, [f64; COORDINATES]), String> {
        let fixed = [S, PITCH, PER_BODY + PITCH];
        let free: Vec<usize> = (0..COORDINATES).filter(|k| !fixed.contains(k) && Some(*k) != held).collect();
        let state = |values: &[f64]| {
            let mut x = [0.0; STATE];
            x[..COORDINATES].copy_from_slice(start);
            for (k, v) in free.iter().zip(values) {
                x[*k] = *v;
            }
            x
        };
        let record = std::mem::replace(&mut self.record, false);
        let at_rest = (self.speed.at(0.0).0, 0.0, 0.0);
        // a static state has C = C' = 0 whatever the stabilisation: search with it on
        let stabilisation = std::mem::replace(&mut self.stabilisation, Stabilisation::DEFAULT);
        let report = {
            let this = &*self;
            let residuals = |values: &[f64]| -> Result<Vec<f64>, String> {
                let e = this.evaluate_moving(0.0, at_rest, &state(values))?;
                let mut r: Vec<f64> = free.iter().map(|k| e.accelerations[*k]).collect();
                r.extend(e.constraints[..4].iter().map(|c| c * CONSTRAINT_WEIGHT));
                Ok(r)
            };
            let opts = crate::models::lsq::Options {
                max_iterations: 200,
                gradient_tolerance: 1e-20,
                step_tolerance: 1e-12,
                cost_tolerance: 1e-14,
                ..Default::default()
            };
            let initial: Vec<f64> = free.iter().map(|k| start[*k]).collect();
            crate::models::lsq::minimise(residuals, &initial, &vec![1e-3; free.len()], &opts).map_err(|e| e.to_string())
        };
        self.record = record;
        let report = report?;
        let x = state(&report.params);
        let e = self.evaluate_moving(0.0, at_rest, &x);
        self.stabilisation = stabilisation;
        let e = e?;
        Ok((x, (2.0 * report.cost).sqrt(), e.accelerations))
    }

    /// The bogie centred between the rails under each wheelset at sigma = 0, yawed along
    /// the line through the wheelset centres, each wheelset on its rails (its height and
    /// roll from the rails' level), the frame level.
    fn rest_start(&self) -> [f64; COORDINATES] {
        let sigma = self.speed.at(0.0).0;
        let x = self.offsets;
        let rails = |b: usize| self.track.rails(sigma + x[b]);
        let centre = |b: usize| {
            let r = rails(b);
            0.5 * (r.y_left[0] + r.y_right[0])
        };
        let (y_rear, y_front) = (centre(0), centre(1));
        let yaw = (y_front - y_rear) / (x[1] - x[0]);
        let mut q = [0.0; COORDINATES];
        for (w, y) in [(0, y_rear), (1, y_front)] {
            let r = rails(w);
            q[PER_BODY * w + Y] = y;
            q[PER_BODY * w + YAW] = yaw;
            q[PER_BODY * w + Z] = 0.5 * (r.z_left[0] + r.z_right[0]);
            q[PER_BODY * w + ROLL] = (r.z_left[0] - r.z_right[0]) / (2.0 * self.half_gauge);
        }
        q[PER_BODY * FRAME + Y] = y_rear + yaw * (x[2] - x[0]);
        q[PER_BODY * FRAME + YAW] = yaw;
        q
    }
}

impl System for Vehicle3d<'_> {
    fn dim(&self) -> usize {
        STATE
    }

    fn second_order(&self) -> bool {
        true
    }

    /// Coordinate projection (with Baumgarte on): where a knife edge is more than
    /// `PROJECTION_THRESHOLD_M` off its profile, Gauss-Newton on C(q) = 0 with the
    /// mass-weighted least change of the coordinates, then the rates put on C' = 0.
    fn project(&mut self, t: f64, y: &mut [f64]) -> Result<bool, String> {
        let off = |c: &[f64]| c[..4].iter().fold(0.0f64, |m, v| m.max(v.abs()));
        // the integrator's last evaluation was at the step's end, as a rule: its
        // constraint values say whether there is anything to do
        let known = self.last_at.0 == t && self.last_at.1 == y;
        // accepted states whose knife edge holds a wheel down along LIFT_OFF_DISTANCE_M
        // are a wheel lifting off (a trial state's is a rejected step, as any other
        // model error there; a pull over a shorter way is a wheel's hop off a rail
        // joint, which the knife edge smooths and the means do not feel)
        if known {
            let (pull, w, side) = self.last_pull;
            if pull <= LIFT_OFF_PULL_N {
                self.pulling_since = None;
            } else {
                let (sigma, v, _) = self.speed.at(t);
                let (from, largest, w, side) = match self.pulling_since {
                    Some((from, largest, lw, ls)) if largest >= pull => (from, largest, lw, ls),
                    Some((from, ..)) => (from, pull, w, side),
                    None => (sigma, pull, w, side),
                };
                self.pulling_since = Some((from, largest, w, side));
                if (sigma - from).abs() > LIFT_OFF_DISTANCE_M {
                    return Err(format!(
                        "the {}'s {} wheel lifts off its rail at {v:.2} m/s: holding it on took a pull of up to {largest:.1} N over {:.0} mm, which a wheel resting on its rail cannot exert: a vertical curve too sharp for the speed (over a crest of radius below v^2/g = {:.2} m a wheel leaves the rail even without the suspension's bounce)",
                        BODY_NAMES[w],
                        WHEEL_SIDES[side],
                        1e3 * (sigma - from).abs(),
                        v * v / GRAVITY_M_S2
                    ));
                }
            }
        }
        if self.stabilisation == Stabilisation::Off {
            return Ok(false);
        }
        let violation = if known {
            off(&self.last_constraints)
        } else {
            off(&self.constrained(t, y)?.0.values)
        };
        if violation <= PROJECTION_THRESHOLD_M {
            return Ok(false);
        }
        for _ in 0..4 {
            let (c, solver) = self.constrained(t, y)?;
            if off(&c.values) < 1e-12 {
                break;
            }
            let dq = solver.correction(&Vector5::from_column_slice(&c.values));
            for (b, d) in dq.iter().enumerate() {
                for k in 0..PER_BODY {
                    y[PER_BODY * b + k] += d[k];
                }
            }
        }
        let (c, solver) = self.constrained(t, y)?;
        let dv = solver.correction(&Vector5::from_column_slice(&c.rates));
        for (b, d) in dv.iter().enumerate() {
            for k in 0..PER_BODY {
                y[COORDINATES + PER_BODY * b + k] += d[k];
            }
        }
        Ok(true)
    }

    fn rhs(&mut self, t: f64, x: &[f64], dx: &mut [f64]) -> Result<(), String> {
        let e = self.evaluate(t, x)?;
        dx[..COORDINATES].copy_from_slice(&x[COORDINATES..]);
        dx[COORDINATES..].copy_from_slice(&e.accelerations);
        self.last_constraints = e.constraints;
        self.last_pull = e.pull;
        self.last_at.0 = t;
        self.last_at.1.clear();
        self.last_at.1.extend_from_slice(x);
        if let Some(snapshot) = e.snapshot {
            self.last = snapshot;
        }
        Ok(())
    }
}

/// How far a body may stray from its track frame before the run counts as off the
/// rails (the knife edges cannot lift, so a derailing or diverging run would otherwise
/// go on): along, lateral, vertical (m), roll, pitch, yaw (rad); a wheelset's spin is free.
const TRACK_LIMITS: [f64; PER_BODY] = [0.05, 0.02, 0.02, 0.3, 0.3, 0.3];

fn check_on_track(q: &[f64]) -> Result<(), String> {
    for b in 0..BODIES {
        for k in 0..PER_BODY {
            let v = q[PER_BODY * b + k];
            let spin = b < FRAME && k == PITCH;
            // a NaN counts as off too
            let within = v.abs() <= TRACK_LIMITS[k];
            if !spin && !within {
                let (name, unit) = COORDINATE_NAMES[k];
                return Err(format!(
                    "the {}'s {name} is {v:.4} {unit} off its track frame (at most {} {unit}): the bogie has left the rails or the run diverged",
                    BODY_NAMES[b], TRACK_LIMITS[k]
                ));
            }
        }
    }
    Ok(())
}

/// Integration tolerances: displacements to 1 um and 1 mm/s, angles to 10 urad and 10
/// mrad/s, as the reduced model's; a wheelset's spin, which no force depends on, to
/// 1 mrad (0.06 mm rolled), and its rate to 50 mrad/s (0.2 % of its rolling rate at
/// 1.5 m/s): the stiff spin-creep mode pulls it back within a fraction of a
/// millisecond. At 0.5 rad/s the run takes 15 % fewer steps, but the creep forces
/// jitter by a newton in steady curving (the curving test sees it).
pub fn default_options(h_max_s: f64) -> ode::Options {
    let atol = (0..STATE)
        .map(|k| {
            let (coordinate, body, dof) = (k < COORDINATES, (k % COORDINATES) / PER_BODY, k % PER_BODY);
            let spin = body < FRAME && dof == PITCH;
            match (coordinate, spin, dof >= ROLL) {
                (true, true, _) => 1e-3,
                (false, true, _) => 5e-2,
                (true, false, false) => 1e-6,
                (true, false, true) => 1e-5,
                (false, false, false) => 1e-3,
                (false, false, true) => 1e-2,
            }
        })
        .collect();
    ode::Options {
        method: ode::Method::Ode23s,
        rtol: 1e-4,
        atol,
        h_initial_s: 1e-5,
        h_max_s,
        h_min_s: 1e-12,
        jacobian_max_age: 200,
        max_steps: 20_000_000,
    }
}

/// A run of the 3D model: its output samples, the integrator's statistics and the
/// largest contact constraint violation over the samples (m).
pub struct Run {
    pub samples: Vec<Snapshot>,
    pub states: Vec<[f64; STATE]>,
    pub stats: Stats,
    pub max_constraint_violation_m: f64,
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
    use crate::models::run_sample::{ModelRun, RunFailure};
    let mut model = Vehicle3d::new(params.clone(), track, motion, gauge_m);
    let x0 = model.equilibrium().map_err(RunFailure::Start)?;
    let mut opts = default_options(integration.max_step_s);
    if let Some(rtol) = integration.relative_tolerance {
        opts.rtol = rtol;
    }
    let run = simulate(&mut model, &x0, 0.0, duration_s, integration.output_step_s, &opts).map_err(RunFailure::Integration)?;
    Ok(ModelRun {
        samples: run.samples,
        states: run.states.iter().map(|x| x.to_vec()).collect(),
        stats: run.stats,
        max_constraint_violation_m: run.max_constraint_violation_m,
    })
}

/// The state coordinate of the front wheelset's lateral displacement (m): where an
/// ensemble's members are set apart (simulation_run.rs).
pub const FRONT_LATERAL_STATE: usize = PER_BODY + Y;

/// Runs the model on from `state` at `t0_s` to `t_end_s`: a state another run passed
/// through, perturbed (an ensemble's later members). The state is first put back on
/// the rails' profiles (the knife-edge constraints), as after any step.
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
    use crate::models::run_sample::{ModelRun, RunFailure};
    let mut x: [f64; STATE] = state
        .try_into()
        .map_err(|_| RunFailure::Start(format!("a state of {} values for a model of {STATE}", state.len())))?;
    let mut model = Vehicle3d::new(params.clone(), track, motion, gauge_m);
    model
        .project(t0_s, &mut x)
        .map_err(|m| RunFailure::Start(format!("the state at t = {t0_s:.3} s does not return to the rails: {m}")))?;
    let mut opts = default_options(integration.max_step_s);
    if let Some(rtol) = integration.relative_tolerance {
        opts.rtol = rtol;
    }
    let run = simulate(&mut model, &x, t0_s, t_end_s, integration.output_step_s, &opts).map_err(RunFailure::Integration)?;
    Ok(ModelRun {
        samples: run.samples,
        states: run.states.iter().map(|x| x.to_vec()).collect(),
        stats: run.stats,
        max_constraint_violation_m: run.max_constraint_violation_m,
    })
}

/// Integrates from state x0 at t0 to t_end, sampling every `output_step_s`.
pub fn simulate(
    vehicle: &mut Vehicle3d,
    x0: &[f64; STATE],
    t0: f64,
    t_end: f64,
    output_step_s: f64,
    opts: &ode::Options,
) -> Result<Run, OdeError> {
    let n = ((t_end - t0) / output_step_s).floor() as usize;
    let times: Vec<f64> = (0..=n).map(|i| t0 + i as f64 * output_step_s).collect();
    let mut samples = Vec::with_capacity(times.len());
    let mut states = Vec::with_capacity(times.len());
    let mut worst = 0.0f64;
    let stats = ode::integrate(vehicle, t0, x0, t_end, &times, opts, |v, t, y| {
        let mut dy = [0.0; STATE];
        v.record = true;
        let r = v.rhs(t, y, &mut dy);
        v.record = false;
        r.map_err(|message| OdeError::Model { t_s: t, message })?;
        worst = worst.max(v.contact_violation_m());
        samples.push(v.last);
        states.push(std::array::from_fn(|k| y[k]));
        Ok(())
    })?;
    Ok(Run {
        samples,
        states,
        stats,
        max_constraint_violation_m: worst,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::run_track::Direction;
    use crate::models::test_tracks::{profile, run_track, track, GAUGE};
    use crate::models::track::{HorizontalRow, Track, VerticalRow};

    /// H, G and the velocity-dependent accelerations h and g of every body, from the
    /// jets, against central differences of the positions and rotations themselves, on
    /// a curved, canted, sloped stretch with every coordinate and rate away from zero.
    #[test]
    fn the_velocity_transformation_matrices_match_finite_differences() {
        let k = 1.0 / 6.0;
        let horizontal = HorizontalRow::table(&[(0.0, 0.0, 0.0), (3.0, 0.0, 0.0), (6.0, k, 5.0), (20.0, k, 5.0)]);
        let vertical = VerticalRow::table(&[(0.0, 0.0, 0.0), (2.0, 20.0, 0.02), (20.0, 0.0, 0.02)]);
        let t = Track::new(&horizontal, &vertical, GAUGE).unwrap();
        let rt = RunTrack::new(&t, None, Direction::Forward, 0.5, -0.5, 19.0, 0.005);
        let v = Vehicle3d::new(VehicleParams::default(), &rt, profile(2.0, 1.0, 15.0), GAUGE);
        let q: [f64; COORDINATES] = std::array::from_fn(|i| 1e-3 * ((i * 7 % 11) as f64 - 5.0));
        let qd: [f64; COORDINATES] = std::array::from_fn(|i| 2e-2 * ((i * 5 % 13) as f64 - 6.0));
        // inside one cell of the track's 5 mm grid (its interpolants' second derivatives
        // jump at the nodes, where a difference across them would see the jump)
        let (sigma, speed, accel) = (4.2021, 1.7, 0.6);
        let h = 1e-6;
        for b in 0..BODIES {
            let (body, _) = v.body(b, (sigma, speed, accel), &q, &qd);
            for k in 0..PER_BODY {
                let mut up = q;
                let mut down = q;
                up[PER_BODY * b + k] += h;
                down[PER_BODY * b + k] -= h;
                let (bu, bd) = (
                    v.body(b, (sigma, speed, accel), &up, &qd).0,
                    v.body(b, (sigma, speed, accel), &down, &qd).0,
                );
                let dr = (bu.position - bd.position) / (2.0 * h);
                assert!((body.h.column(k) - dr).norm() < 1e-7 * dr.norm().max(1.0), "body {b} H column {k}");
                let da = (bu.rotation - bd.rotation) / (2.0 * h);
                let g = crate::models::jet::axial(&(body.rotation.transpose() * da));
                assert!(
                    (body.g.column(k) - g).norm() < 1e-7,
                    "body {b} G column {k}: {} vs {g}",
                    body.g.column(k)
                );
            }
            // along the trajectory (q + tau qd, sigma + tau v, v + tau a): the rates move
            // by h and g, the velocity-dependent accelerations
            let along = |tau: f64| {
                let qt: [f64; COORDINATES] = std::array::from_fn(|i| q[i] + tau * qd[i]);
                v.body(b, (sigma + tau * speed, speed + tau * accel, accel), &qt, &qd).0
            };
            let (ahead, behind) = (along(h), along(-h));
            let dv = (ahead.velocity - behind.velocity) / (2.0 * h);
            assert!(
                (body.accel_bias - dv).norm() < 1e-6 * dv.norm().max(1.0),
                "body {b} h: {} vs {dv}",
                body.accel_bias
            );
            let dw = (ahead.omega - behind.omega) / (2.0 * h);
            assert!(
                (body.alpha_bias - dw).norm() < 1e-5 * dw.norm().max(1.0),
                "body {b} g: {} vs {dw}",
                body.alpha_bias
            );
            // and the velocity is the position's rate along the same trajectory
            let dr = (ahead.position - behind.position) / (2.0 * h);
            assert!((body.velocity - dr).norm() < 1e-7 * dr.norm(), "body {b} velocity");
        }
    }

    /// Without the stabilisation the constraints drift: a bogie set off sideways on a
    /// straight, so that its wheelsets sway and roll on their cones, leaves its knife
    /// edges far further off the profile than with Baumgarte and the projection.
    #[test]
    fn without_the_stabilisation_the_constraints_drift() {
        let t = track(&[(0.0, 0.0, 0.0), (40.0, 0.0, 0.0)]);
        let rt = run_track(&t, Direction::Forward, 1.0);
        let violation = |stabilisation: Stabilisation| {
            let mut v = Vehicle3d::new(VehicleParams::default(), &rt, profile(1.5, 1.0, 20.0), GAUGE);
            let mut x = v.equilibrium().unwrap();
            x[PER_BODY + Y] += 1e-3;
            x[PER_BODY * FRAME + Y] += 0.5e-3;
            // on the profile again before the run
            v.project(0.0, &mut x).unwrap();
            v.stabilisation = stabilisation;
            let run = simulate(&mut v, &x, 0.0, 3.0, 5e-3, &default_options(5e-3)).unwrap();
            (run.max_constraint_violation_m, run.stats.projections)
        };
        let (held, projected) = violation(Stabilisation::DEFAULT);
        let (drift, none) = violation(Stabilisation::Off);
        eprintln!("largest constraint violation over 3 s: {held:.2e} m stabilised ({projected} projections), {drift:.2e} m without");
        // Baumgarte's terms alone hold the knife edges here, within the threshold past
        // which a step would be projected (1.0e-8 m today, none projected); without them
        // the edges drift by millimetres
        assert_eq!(none, 0, "the projection runs only with the stabilisation on");
        assert!(
            projected == 0 && held < PROJECTION_THRESHOLD_M,
            "{held} m with {projected} projections"
        );
        assert!(drift > 1e4 * held, "{held} {drift}");
    }

    /// The flange's elastic contact is Eq. 5.50, f = k_f d^n_f + c_f d' |d|, at a given
    /// indentation d past the clearance (at rest, d' = 0), and it starts without a jump:
    /// just either side of the clearance the flange force and every acceleration of the
    /// bogie agree.
    #[test]
    fn the_flange_force_is_eq_5_50_at_its_indentation_and_starts_without_a_jump() {
        let t = track(&[(0.0, 0.0, 0.0), (10.0, 0.0, 0.0)]);
        let rt = run_track(&t, Direction::Forward, 1.0);
        let p = VehicleParams::default();
        let mut v = Vehicle3d::new(p.clone(), &rt, profile(1.0, 0.5, 5.0), GAUGE);
        let rest = v.equilibrium().unwrap();
        // the whole bogie set off towards the left rail by dy, back on the profiles:
        // the front left wheel's contact towards its flange, its flange force and the
        // accelerations there
        let mut at = |dy: f64| {
            let mut x = rest;
            for b in 0..BODIES {
                x[PER_BODY * b + Y] += dy;
            }
            v.project(-1.0, &mut x).unwrap();
            v.record = true;
            let mut dx = [0.0; STATE];
            v.rhs(-1.0, &x, &mut dx).unwrap();
            v.record = false;
            let w = v.last.wheels[1][0];
            (-w.tread_position_m, w.flange_n, dx)
        };
        // the offset whose contact lies at `target` towards the flange (secant steps;
        // the contact moves about 1.1 times the offset)
        let mut reach = |target: f64| {
            let mut dy = target;
            for _ in 0..20 {
                let (t, ..) = at(dy);
                if (t - target).abs() < 1e-12 {
                    break;
                }
                dy += (target - t) / 1.1;
            }
            at(dy)
        };
        let h = p.flange_clearance_m;
        let d = 0.2e-3;
        let (t, f, _) = reach(h + d);
        let expected = p.flange_stiffness_n_per_m_n * math::powf(t - h, p.flange_exponent);
        assert!(
            ((f - expected) / expected).abs() < 1e-9,
            "flange force {f} N at {} mm past the clearance, Eq. 5.50 {expected} N",
            (t - h) * 1e3
        );
        let (earlier, before, after) = (reach(h - 3e-9), reach(h - 1e-9), reach(h + 1e-9));
        assert_eq!(before.1, 0.0, "a flange force before the clearance");
        assert!(
            after.1 > 0.0 && after.1 < 1e-4,
            "the flange force just past the clearance: {} N",
            after.1
        );
        // across the onset the accelerations change no more than over as short a way
        // before it (where the creep at rest of the states' tiny rates moves them too)
        let change = |a: &[f64; STATE], b: &[f64; STATE]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        let (jump, smooth) = (change(&before.2, &after.2), change(&earlier.2, &before.2));
        assert!(
            jump <= 3.0 * smooth + 1e-9,
            "the accelerations jump by {jump} at the flange's onset, against {smooth} before it"
        );
    }

    /// A crest of radius 0.6 m, sharper than v^2/g = 0.92 m, 0.15 m long, lifts a wheel
    /// off at 3 m/s; the run fails naming the wheel and the speed, not a body off its
    /// track frame. The same grades joined by a curve of 10 m run through.
    #[test]
    fn a_crest_too_sharp_for_the_speed_is_a_wheel_lifting_off() {
        let horizontal = HorizontalRow::table(&[(0.0, 0.0, 0.0), (20.0, 0.0, 0.0)]);
        let over = |radius: f64| {
            let vertical = VerticalRow::table(&[(0.0, 0.0, 0.25), (6.0, -radius, 0.0), (20.0, 0.0, 0.0)]);
            let t = Track::new(&horizontal, &vertical, GAUGE).unwrap();
            let rt = RunTrack::new(&t, None, Direction::Forward, 1.0, -0.5, 19.0, 0.005);
            let mut v = Vehicle3d::new(VehicleParams::default(), &rt, profile(3.0, 1.0, 15.0), GAUGE);
            let x = v.equilibrium().unwrap();
            simulate(&mut v, &x, 0.0, 3.5, 5e-3, &default_options(5e-3)).map(|_| ())
        };
        let err = over(0.6).unwrap_err().to_string();
        assert!(
            err.contains("wheelset's") && err.contains("wheel lifts off its rail at 3.00 m/s"),
            "{err}"
        );
        over(10.0).unwrap();
    }
}
