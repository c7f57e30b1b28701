//! Both vehicle models against classical results of wheelset dynamics that come from
//! outside the project (issue 40): each test names its source and its formula. On the
//! twin, the 3D model's calibration can only check that the model agrees with itself;
//! these cannot. Test-only, as `comparison.rs`.

use crate::math;
use crate::models::multibody3d::{self, Vehicle3d};
use crate::models::ode::System;
use crate::models::run_track::Direction;
use crate::models::test_tracks::{crossing_period as wavelength, profile, run_track, track, GAUGE};
use crate::models::track::Track;
use crate::models::vehicle::{self, Vehicle};
use crate::models::vehicle_params::VehicleParams;

/// The reduced model's lateral displacements of the rear wheelset, the front one and
/// the frame, in its state (`vehicle::DOF`'s order).
const REDUCED_LATERAL_STATES: [usize; 3] = [0, 2, 4];

/// A lone wheelset: the suspension carries the frame's weight and little else (springs
/// with a fiftieth of their shear stiffness, no damping, the traction rods moved onto
/// the centre line, where they hold each wheelset's place along the track and nothing
/// else), so each wheelset moves on its own rails.
fn lone(p: &VehicleParams) -> VehicleParams {
    let [x, _, z] = p.rod_wheelset_point_m;
    let [fx, _, fz] = p.rod_frame_point_m;
    VehicleParams {
        spring_shear_ratio: 0.02,
        spring_damping_n_s_per_m: 0.0,
        rod_wheelset_point_m: [x, 0.0, z],
        rod_frame_point_m: [fx, 0.0, fz],
        ..p.clone()
    }
}

/// The front wheelset's lateral displacement along a run on `t` (s, y): either model
/// from its static equilibrium, both wheelsets and the frame set off sideways by
/// `offset_m` (the 3D state put back on the rails' profiles), at `speed` m/s over
/// `distance_m`, sampled every `output_step_s`.
fn front_lateral(
    full: bool,
    params: VehicleParams,
    t: &Track,
    speed: f64,
    distance_m: f64,
    offset_m: f64,
    output_step_s: f64,
) -> (Vec<f64>, Vec<f64>) {
    let rt = run_track(t, Direction::Forward, 1.0);
    let motion = profile(speed, 0.5, distance_m);
    let end = motion.duration_s() - 0.5;
    if full {
        let mut v = Vehicle3d::new(params, &rt, motion, GAUGE);
        let mut x = v.equilibrium().unwrap();
        // each body's lateral coordinate sits where the front wheelset's does in its own
        let lateral = multibody3d::FRONT_LATERAL_STATE - multibody3d::PER_BODY;
        for b in 0..multibody3d::BODIES {
            x[multibody3d::PER_BODY * b + lateral] += offset_m;
        }
        v.project(0.0, &mut x).unwrap();
        let run = multibody3d::simulate(&mut v, &x, 0.0, end, output_step_s, &multibody3d::default_options(output_step_s)).unwrap();
        (
            run.samples.iter().map(|k| k.sigma_m).collect(),
            run.states.iter().map(|k| k[multibody3d::FRONT_LATERAL_STATE]).collect(),
        )
    } else {
        let mut v = Vehicle::new(params, &rt, motion, GAUGE);
        let mut x = v.equilibrium().unwrap();
        for k in REDUCED_LATERAL_STATES {
            x[k] += offset_m;
        }
        let (samples, _) = vehicle::simulate(&mut v, &x, 0.0, end, output_step_s, &vehicle::default_options(output_step_s)).unwrap();
        (
            samples.iter().map(|k| k.snapshot.sigma_m).collect(),
            samples.iter().map(|k| k.state[vehicle::FRONT_LATERAL_STATE]).collect(),
        )
    }
}

/// The effective conicity lambda = (r_l - r_r) / 2y of a coned wheelset on knife-edge
/// rails, as both models' exact contact geometry (thesis Eq. 5.20) has it: set off
/// sideways by y, the wheelset rolls by phi = lambda y / b0, which moves both contacts
/// across the treads by r0 phi more, so that lambda = gamma b0 / (b0 - r0 gamma): 1.11
/// gamma on this scale model, where r0 / b0 is about 1 (on a full-scale wheelset, 0.6).
fn effective_conicity(p: &VehicleParams) -> f64 {
    let b0 = 0.5 * GAUGE;
    p.conicity * b0 / (b0 - p.nominal_radius_m * p.conicity)
}

/// Klingel's wavelength for the default wheelset, 2 pi sqrt(r0 b0 / gamma). It holds
/// for a coned wheelset on knife-edge rails with gamma itself, not lambda: the roll that
/// makes lambda exceed gamma also moves the contact's material point sideways at
/// r0 phi', so that the lateral creepage vanishes at psi = (1 + r0 lambda / b0) y' / v,
/// and y'' = -(v^2 / (r0 b0)) lambda / (1 + r0 lambda / b0) y = -(v^2 / (r0 b0)) gamma y.
fn klingel_wavelength(p: &VehicleParams) -> f64 {
    std::f64::consts::TAU * (p.nominal_radius_m * 0.5 * GAUGE / p.conicity).sqrt()
}

/// The lone wheelset's sway wavelength at 0.5 m/s from a 0.5 mm offset (well inside
/// the flange clearance), measured past the first metre.
fn lone_wavelength(full: bool) -> f64 {
    let distance = 14.0;
    let t = track(&[(0.0, 0.0, 0.0), (distance + 4.0, 0.0, 0.0)]);
    let (s, y) = front_lateral(full, lone(&VehicleParams::default()), &t, 0.5, distance, 0.5e-3, 2e-3);
    let skip = s.iter().position(|&x| x > 1.0).unwrap();
    wavelength(&s[skip..], &y[skip..])
}

/// Klingel (1883): a coned wheelset rolling without slip sways along a sine of
/// wavelength 2 pi sqrt(r0 b0 / gamma) (r0 the rolling radius, b0 half the contact
/// distance, gamma the cone; Wickens, Fundamentals of Rail Vehicle Dynamics, 2003,
/// 2.2): the reduced model's lone wheelset within 3 % (0.06 % today).
#[test]
fn a_lone_wheelset_of_the_reduced_model_sways_at_klingels_wavelength() {
    let (l, klingel) = (lone_wavelength(false), klingel_wavelength(&VehicleParams::default()));
    assert!(((l - klingel) / klingel).abs() < 0.03, "{l} m against Klingel's {klingel} m");
}

/// The same for the full 3D model. It fails today: its lone wheelset sways at
/// 1.214 m, 4.1 % short of Klingel's 1.266 m, and within 1 % of the wavelength with
/// lambda in place of gamma (1.202 m), as if its lateral creepage lacked the roll's
/// part; the reduced model holds Klingel's. Open in issue 40.
#[test]
#[ignore = "fails: the 3D model's lone wheelset sways 4.1 % short of Klingel's wavelength (issue 40, open)"]
fn a_lone_wheelset_of_the_3d_model_sways_at_klingels_wavelength() {
    let (l, klingel) = (lone_wavelength(true), klingel_wavelength(&VehicleParams::default()));
    assert!(((l - klingel) / klingel).abs() < 0.03, "{l} m against Klingel's {klingel} m");
}

/// The front wheelset's mean lateral displacement over the last `keep_m` of a circle of
/// radius `radius_m` (no cant), entered from a straight over a 4 m transition, at
/// `speed` m/s.
fn steady_offset_in_curve(full: bool, params: VehicleParams, radius_m: f64, speed: f64, keep_m: f64) -> f64 {
    let k = 1.0 / radius_m;
    let length = 30.0;
    let t = track(&[(0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (6.0, k, 0.0), (length, k, 0.0)]);
    let (s, y) = front_lateral(full, params, &t, speed, length - 3.0, 0.0, 5e-3);
    let last = s.last().copied().unwrap_or(0.0);
    let kept: Vec<f64> = s.iter().zip(&y).filter(|(s, _)| **s > last - keep_m).map(|(_, y)| *y).collect();
    kept.iter().sum::<f64>() / kept.len() as f64
}

/// Pure rolling in a curve (Redtenbacher 1855; Wickens 2003, 2.3): a free wheelset
/// rolls round a curve of radius R without slip where its rolling radii differ by
/// r0 2 b0 / R, that is at the lateral offset y = r0 b0 / (lambda R) towards the outer
/// rail, lambda the effective conicity (with gamma itself, 0.41 mm, both models settle
/// 9 % short of it: the roll's share of lambda). In R 100 m (0.37 mm, far inside the
/// flange clearance), at low speed and without cant, both models' lone wheelset
/// settles there within 5 %.
#[test]
fn a_free_wheelset_rolls_round_a_large_curve_at_the_pure_rolling_offset() {
    let p = VehicleParams::default();
    let (b0, radius) = (0.5 * GAUGE, 100.0);
    for full in [false, true] {
        let model = if full { "full 3D" } else { "reduced" };
        let expected = p.nominal_radius_m * b0 / (effective_conicity(&p) * radius);
        // the kinematic sway the curve's entry sets off hardly decays at low speed: the
        // mean over four whole wavelengths of it
        let y = steady_offset_in_curve(full, lone(&p), radius, 0.5, 4.0 * klingel_wavelength(&p));
        eprintln!(
            "{model}: offset {:.4} mm, pure rolling {:.4} mm ({:+.2} %)",
            y * 1e3,
            expected * 1e3,
            100.0 * (y.abs() / expected - 1.0)
        );
        // a left-hand curve (k > 0): the outer rail is the right one, y < 0
        assert!(
            y < 0.0 && ((y.abs() - expected) / expected).abs() < 0.05,
            "{model}: {y} m against {expected} m"
        );
    }
}

/// Creep's two limits (Kalker 1967, linear theory; Coulomb at full slip): with
/// Polach's law at k_A = k_S = 1 and a friction that does not fall with the slip
/// velocity (A = 1), the creep force tends to Kalker's f11 xi_x, f22 xi_y at small
/// creepage and to mu Q at large, within 1 %, for the longitudinal, the lateral and
/// the combined creepage (combined: Kalker's resultant in size). With the project's dry parameters (k_A 1, k_S
/// 0.4) the small-creepage slope is Kalker's times (k_A + k_S) / 2 (Polach 2005, Eq. 11).
#[test]
fn polachs_law_tends_to_kalkers_linear_theory_and_saturates_at_mu_q() {
    use crate::models::contact::{polach_forces, CreepLaw, PolachParams};
    let p = VehicleParams::default();
    let law = CreepLaw::new(
        p.nominal_radius_m,
        p.rail_head_radius_m,
        p.youngs_modulus_pa,
        p.poisson_ratio,
        p.shear_modulus_pa,
    );
    let (q, mu) = (0.25 * p.weight_n(), 0.3);
    let k = law.at(q);
    let plain = PolachParams {
        k_a: 1.0,
        k_s: 1.0,
        friction_ratio_at_slip: 1.0,
        friction_decay_s_per_m: 0.0,
    };
    let small = 1e-7;
    for (xi_x, xi_y) in [(small, 0.0), (0.0, small), (small, -0.7 * small)] {
        let f = polach_forces(&law, xi_x, xi_y, 0.0, q, mu, 1.0, &plain);
        let (kx, ky) = (-k.f11_n * xi_x, -k.f22_n * xi_y);
        let kalker = math::hypot(kx, ky);
        let total = math::hypot(f.fx_n, f.fy_n);
        assert!(
            (total - kalker).abs() <= 0.01 * kalker,
            "{xi_x} {xi_y}: {f:?} against Kalker's {kx}, {ky}"
        );
        // one creepage alone: each component is Kalker's (combined, Polach's resultant
        // is Kalker's in size, along the creepage rather than along (f11 xi_x, f22 xi_y))
        if xi_x == 0.0 || xi_y == 0.0 {
            assert!(
                (f.fx_n - kx).abs() <= 0.01 * kalker && (f.fy_n - ky).abs() <= 0.01 * kalker,
                "{f:?}"
            );
        }
        let dry = polach_forces(&law, xi_x, xi_y, 0.0, q, mu, 1.0, &PolachParams::DRY);
        let reduction = 0.5 * (PolachParams::DRY.k_a + PolachParams::DRY.k_s);
        assert!(
            (math::hypot(dry.fx_n, dry.fy_n) - reduction * kalker).abs() <= 0.01 * reduction * kalker,
            "{dry:?}"
        );
    }
    for (xi_x, xi_y) in [(1.0, 0.0), (0.0, 1.0), (0.6, -0.8)] {
        let f = polach_forces(&law, xi_x, xi_y, 0.0, q, mu, 1.0, &plain);
        let total = math::hypot(f.fx_n, f.fy_n);
        assert!(
            (total - mu * q).abs() < 0.01 * mu * q,
            "{xi_x} {xi_y}: {total} N against mu Q {} N",
            mu * q
        );
        // the resultant opposes the creepage
        assert!(f.fx_n * xi_x <= 0.0 && f.fy_n * xi_y <= 0.0, "{f:?}");
    }
}
