//! The six runs of the instrumented bogie on the twin's track (thesis 6.1), as the
//! vehicle's logger records them.
//!
//! Each run:
//! 1. the drive: the rear wheelset's motor under a PI loop on the rear encoder's speed
//!    (40 CPR, so the loop sees a coarse, quantised speed and the speed fluctuates as in
//!    Fig. 6.6), a torque limit, rolling and grade resistance, and a braking ramp to the
//!    stop; this gives v(t);
//! 2. the bogie: the full 3D multibody model (stages/src/models/multibody3d.rs, thesis
//!    5.3; `runs.model`, or the reduced one of 5.2 on request) driven at that v(t) over
//!    the twin's *true* track and its full irregularity truth, with the twin's own
//!    vehicle as built (friction, flange clearance, rolling radius, the springs the bench
//!    measured). The pipeline's reduced model then meets a more complete one, so the
//!    comparison of measurement and simulation carries model-form error, as a real
//!    campaign's does;
//! 3. the instruments, from the model's contact forces and motion: both encoders, the
//!    beacon sensors, the six bridges through the plate at the moving contact point and
//!    the bench's gains and offsets, the lateral and vertical lasers, both IMUs, each
//!    quantised as its ADC or counter gives it, on the logger's timestamps.
//!
//! Files, per run `runs/<id>/`: `encoders.parquet`, `beacons.parquet`,
//! `bridges.parquet`, `lasers.parquet`, `imu_box.parquet`, `imu_frame.parquet`; the
//! magnets' surveyed positions in `runs/beacons.csv`; the truth in
//! `truth/runs/<id>.parquet`.

// channels are parallel fixed-size arrays: an index reads best
#![allow(clippy::needless_range_loop)]

use stages::math;
use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use stages::models::motion::{MeasuredSpeed, Motion};
use stages::models::ode;
use stages::models::rails::rail_components;
use stages::models::run_sample::{Integration, Model, Snapshot};
use stages::models::run_track::{Direction, RailGrid, RunTrack};
use stages::models::track::Track;
use stages::models::vehicle_models;
use stages::models::vehicle_params::{VehicleParams, GRAVITY_M_S2};
use stages::table::{f32s, f64s, frame, i32s, i64s, strs};

use crate::config::WheelConfig;
use crate::irregularities::Irregularities;
use crate::rng::Rng;
use crate::wheel::{laser_readings_um, Instruments, Wheel, BRIDGES, SPRINGS_PER_BOX};
use crate::write::{self, CsvColumn};
use crate::TwinError;

/// One run: its id, direction and the speed set on the controller.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    pub id: String,
    pub direction: Direction,
    pub setpoint_m_s: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunsConfig {
    /// The model that drives the runs: the more complete one makes the "measurements".
    pub model: Model,
    pub runs: Vec<RunSpec>,
    /// Track s of the front wheelset at the start and at the stop, per direction.
    pub forward_s_m: [f64; 2],
    pub backward_s_m: [f64; 2],
    // the vehicle as built: what the pipeline's model assumes differently
    pub friction_coefficient: f64,
    pub flange_clearance_mm: f64,
    /// True rolling radius of the wheels (the pipeline's model takes the nominal 63.5).
    pub rolling_radius_mm: f64,
    // the drive (rear wheelset) and its PI loop
    pub vehicle_mass_kg: f64,
    pub motor_torque_limit_n_m: f64,
    pub pi_proportional_n_m_per_m_s: f64,
    pub pi_integral_n_m_per_m: f64,
    /// The loop's speed: rear encoder counts over this window, updated at this rate.
    pub speed_window_s: f64,
    pub control_rate_hz: f64,
    pub rolling_resistance: f64,
    pub ramp_up_m: f64,
    /// The controller brings the setpoint down along the curve of this deceleration
    /// (within what the motor's torque limit can brake), to stop at the run's end.
    pub brake_deceleration_m_s2: f64,
    /// Longitudinal slip of the driven axle per newton of traction.
    pub drive_slip_per_n: f64,
    // the logger
    pub sample_rate_hz: f64,
    pub imu_decimation: usize,
    pub timestamp_jitter_us: f64,
    pub front_encoder_ppr: i64,
    pub rear_encoder_cpr: i64,
    // beacons: magnets along the track, alternately left and right of the centre line
    pub beacon_first_m: f64,
    pub beacon_spacing_m: f64,
    pub beacon_survey_error_mm: f64,
    /// Half the length of track over which a sensor reads a magnet.
    pub beacon_zone_mm: f64,
    pub beacon_miss_probability: f64,
    pub beacon_double_probability: f64,
    // the ADCs
    pub bridge_adc_full_scale_v: f64,
    pub bridge_adc_bits: u32,
    pub bridge_telemetry_noise_ue: f64,
    pub vertical_laser_resolution_um: f64,
    pub vertical_laser_noise_um: f64,
    /// Vibration of the vertical lasers' targets (thesis 6.1.4): spikes per second, and
    /// their size.
    pub vertical_spike_rate_hz: f64,
    pub vertical_spike_mm: [f64; 2],
    pub accel_lsb_m_s2: f64,
    pub gyro_lsb_rad_s: f64,
    pub accel_noise_m_s2: f64,
    pub gyro_noise_rad_s: f64,
    pub accel_bias_m_s2: f64,
    pub gyro_bias_rad_s: f64,
}

impl Default for RunsConfig {
    fn default() -> Self {
        let run = |id: &str, direction, setpoint_m_s| RunSpec {
            id: id.into(),
            direction,
            setpoint_m_s,
        };
        RunsConfig {
            model: Model::Full3d,
            // DOMAIN 6 / thesis 6.1.2: forward 1.7, 2.0, 2.5 m/s; backward 1.5, 2.0, 2.5
            runs: vec![
                run("exp1", Direction::Forward, 1.7),
                run("exp2", Direction::Forward, 2.0),
                run("exp3", Direction::Forward, 2.5),
                run("exp4", Direction::Backward, 1.5),
                run("exp5", Direction::Backward, 2.0),
                run("exp6", Direction::Backward, 2.5),
            ],
            forward_s_m: [0.4, 87.0],
            backward_s_m: [87.0, 0.4],
            friction_coefficient: 0.33,
            flange_clearance_mm: 2.1,
            rolling_radius_mm: 63.38,
            vehicle_mass_kg: 24.0,
            motor_torque_limit_n_m: 2.0,
            pi_proportional_n_m_per_m_s: 1.5,
            pi_integral_n_m_per_m: 2.0,
            speed_window_s: 0.1,
            control_rate_hz: 50.0,
            rolling_resistance: 0.004,
            ramp_up_m: 3.0,
            brake_deceleration_m_s2: 0.4,
            drive_slip_per_n: 4e-4,
            sample_rate_hz: 500.0,
            imu_decimation: 2,
            timestamp_jitter_us: 40.0,
            front_encoder_ppr: 360,
            rear_encoder_cpr: 40,
            beacon_first_m: 2.5,
            beacon_spacing_m: 5.0,
            beacon_survey_error_mm: 1.5,
            beacon_zone_mm: 6.0,
            beacon_miss_probability: 0.04,
            beacon_double_probability: 0.04,
            bridge_adc_full_scale_v: 5.0,
            bridge_adc_bits: 16,
            bridge_telemetry_noise_ue: 1.5,
            vertical_laser_resolution_um: 1.0,
            vertical_laser_noise_um: 3.0,
            vertical_spike_rate_hz: 1.5,
            vertical_spike_mm: [0.3, 2.0],
            accel_lsb_m_s2: 0.0012,
            gyro_lsb_rad_s: 1.3e-4,
            accel_noise_m_s2: 0.05,
            gyro_noise_rad_s: 0.004,
            accel_bias_m_s2: 0.08,
            gyro_bias_rad_s: 0.01,
        }
    }
}

impl RunsConfig {
    pub fn check(&self) -> Result<(), String> {
        let positive = [
            ("sample_rate_hz", self.sample_rate_hz),
            ("control_rate_hz", self.control_rate_hz),
            ("speed_window_s", self.speed_window_s),
            ("vehicle_mass_kg", self.vehicle_mass_kg),
            ("motor_torque_limit_n_m", self.motor_torque_limit_n_m),
            ("rolling_radius_mm", self.rolling_radius_mm),
            ("beacon_spacing_m", self.beacon_spacing_m),
            ("beacon_zone_mm", self.beacon_zone_mm),
            ("brake_deceleration_m_s2", self.brake_deceleration_m_s2),
            ("ramp_up_m", self.ramp_up_m),
        ];
        for (key, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("runs.{key} must be positive, got {v}"));
            }
        }
        for r in &self.runs {
            if !(r.setpoint_m_s.is_finite() && r.setpoint_m_s > 0.0 && r.setpoint_m_s < 5.0) {
                return Err(format!(
                    "runs: run `{}`: setpoint_m_s {} must lie in (0, 5) m/s",
                    r.id, r.setpoint_m_s
                ));
            }
        }
        if self.imu_decimation == 0 || self.front_encoder_ppr <= 0 || self.rear_encoder_cpr <= 0 {
            return Err("runs: imu_decimation and the encoder resolutions must be at least 1".into());
        }
        Ok(())
    }
}

/// A magnet along the track: its true and its surveyed position, and its side.
#[derive(Debug, Clone)]
struct Magnet {
    id: i64,
    s_true_m: f64,
    s_surveyed_m: f64,
    /// +1 left of the centre line, -1 right.
    side: f64,
}

fn magnets(seed: u64, cfg: &RunsConfig, track_end_m: f64) -> Vec<Magnet> {
    let mut rng = Rng::fork(seed, "beacon magnets");
    let mut out = Vec::new();
    let mut s = cfg.beacon_first_m;
    while s < track_end_m - 0.5 {
        let id = out.len() as i64 + 1;
        out.push(Magnet {
            id,
            s_true_m: s,
            s_surveyed_m: s + cfg.beacon_survey_error_mm * 1e-3 * rng.normal(),
            side: if id % 2 == 1 { 1.0 } else { -1.0 },
        });
        s += cfg.beacon_spacing_m;
    }
    out
}

/// The drive: v(t) every logger sample, under the PI loop on the rear encoder.
struct Drive {
    speed_m_s: Vec<f64>,
    /// Traction force on the rails (N), for the driven axle's slip.
    traction_n: Vec<f64>,
}

fn drive(track: &Track, cfg: &RunsConfig, run: &RunSpec, start_m: f64, distance_m: f64, rng: &mut Rng) -> Drive {
    let dt = 1.0 / cfg.sample_rate_hz;
    let radius = cfg.rolling_radius_mm * 1e-3;
    let sign = run.direction.sign();
    let control_every = (cfg.sample_rate_hz / cfg.control_rate_hz).round().max(1.0) as usize;
    let window = (cfg.speed_window_s * cfg.sample_rate_hz).round().max(1.0) as usize;
    let counts_per_m = cfg.rear_encoder_cpr as f64 / (std::f64::consts::TAU * radius);
    let (mut v, mut sigma, mut integral, mut torque) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let mut counts: Vec<f64> = vec![0.0];
    let (mut speed_m_s, mut traction_n) = (vec![0.0], vec![0.0]);
    // torque ripple of the motor: two slow components with random phases
    let ripple: [(f64, f64); 2] = [
        (rng.range(0.3, 0.6), rng.range(0.0, 6.3)),
        (rng.range(1.5, 2.5), rng.range(0.0, 6.3)),
    ];
    let mut k = 0usize;
    loop {
        let left = distance_m - sigma;
        // setpoint: the run's speed, brought down along the braking distance
        let braking = (2.0 * cfg.brake_deceleration_m_s2 * left.max(0.0)).sqrt();
        let setpoint = run.setpoint_m_s.min(braking);
        if k.is_multiple_of(control_every) {
            let n = counts.len();
            let back = window.min(n - 1);
            let measured = if back == 0 {
                0.0
            } else {
                (counts[n - 1].floor() - counts[n - 1 - back].floor()) / counts_per_m / (back as f64 * dt)
            };
            let error = setpoint - measured;
            // ramp up gently: the setpoint the loop follows rises over the first metres
            let ramp = (sigma / cfg.ramp_up_m).clamp(0.05, 1.0).sqrt();
            let error = if braking >= run.setpoint_m_s {
                (ramp * setpoint - measured).min(error)
            } else {
                error
            };
            integral += error * control_every as f64 * dt;
            let raw = cfg.pi_proportional_n_m_per_m_s * error + cfg.pi_integral_n_m_per_m * integral;
            torque = raw.clamp(-cfg.motor_torque_limit_n_m, cfg.motor_torque_limit_n_m);
            // anti-windup: hold the integral while the torque is limited
            if raw != torque {
                integral -= error * control_every as f64 * dt;
            }
        }
        let t = k as f64 * dt;
        let ripple_n_m = ripple
            .iter()
            .map(|(f, ph)| 0.04 * math::sin(std::f64::consts::TAU * f * t + ph))
            .sum::<f64>();
        let s = start_m + sign * sigma;
        let grade = track.slope(s) * sign;
        let resist = cfg.vehicle_mass_kg * GRAVITY_M_S2 * (cfg.rolling_resistance * v.signum().max(0.0) + grade);
        let traction = (torque + ripple_n_m) / radius;
        let a = (traction - resist) / cfg.vehicle_mass_kg;
        let v_next = (v + a * dt).max(0.0);
        sigma += 0.5 * (v + v_next) * dt;
        v = v_next;
        k += 1;
        let slip = 1.0 + cfg.drive_slip_per_n * traction;
        counts.push(counts[counts.len() - 1] + v * dt * counts_per_m * slip);
        speed_m_s.push(v);
        traction_n.push(traction);
        // a run ends when the bogie stands still (past its end, the setpoint is 0 and
        // the loop brakes), never by stopping it dead
        let stopped = sigma > 0.5 * distance_m && v < 1e-3;
        if stopped || k as f64 * dt > 600.0 {
            break;
        }
    }
    // the last samples: at rest
    for _ in 0..(0.3 * cfg.sample_rate_hz) as usize {
        speed_m_s.push(0.0);
        traction_n.push(0.0);
    }
    Drive { speed_m_s, traction_n }
}

/// The bridges' strains for a contact at `tread_mm` across the tread, between the
/// plate's three points at `points_mm`.
fn bridge_strains(wheel: &Wheel, points_mm: &[f64; 3], tread_mm: f64, alpha: f64, f: [f64; 3]) -> [f64; BRIDGES] {
    let (i, w) = between(points_mm, tread_mm);
    let a = wheel.bridge_strains_ue_tabled(i, alpha, f);
    let b = wheel.bridge_strains_ue_tabled(i + 1, alpha, f);
    std::array::from_fn(|j| a[j] * (1.0 - w) + b[j] * w)
}

/// The interval of the three contact points holding `x` and the weight of its upper end
/// (clamped at the outer points: the load stays on the tread).
fn between(points: &[f64; 3], x: f64) -> (usize, f64) {
    let i = if x <= points[1] { 0 } else { 1 };
    let w = ((x - points[i]) / (points[i + 1] - points[i])).clamp(0.0, 1.0);
    (i, w)
}

/// The front wheels' normal forces with the bogie at rest on level, straight track, as
/// in the weight test that zeroes the vertical lasers, by the model that makes the runs.
fn level_rest_loads(model: Model, params: &VehicleParams, gauge_m: f64) -> Result<[f64; 2], TwinError> {
    let flat = Track::new(
        &stages::models::track::HorizontalRow::table(&[(0.0, 0.0, 0.0), (5.0, 0.0, 0.0)]),
        &stages::models::track::VerticalRow::table(&[(0.0, 0.0, 0.0)]),
        gauge_m,
    )
    .map_err(|e| TwinError::Config("level track".into(), e.to_string()))?;
    let rt = RunTrack::new(&flat, None, Direction::Forward, 1.0, -0.5, 2.0, 0.005);
    let still = MeasuredSpeed::new(0.01, vec![0.0, 0.0]).map_err(|m| TwinError::Config("level track".into(), m))?;
    let (samples, _) = run_model(model, params, &rt, Motion::Measured(Arc::new(still)), gauge_m, 0.0, 0.01)
        .map_err(|m| TwinError::Config("level track".into(), m))?;
    let rest = samples
        .first()
        .ok_or_else(|| TwinError::Config("level track".into(), "no sample".into()))?;
    Ok([rest.wheels[1][0].normal_n, rest.wheels[1][1].normal_n])
}

/// Runs `model` from its static start for `duration_s`, sampling every `step_s`.
fn run_model(
    model: Model,
    params: &VehicleParams,
    track: &RunTrack,
    motion: Motion,
    gauge_m: f64,
    duration_s: f64,
    step_s: f64,
) -> Result<(Vec<Snapshot>, ode::Stats), String> {
    let integration = Integration {
        max_step_s: 2e-3,
        relative_tolerance: None,
        output_step_s: step_s,
    };
    let run = vehicle_models::run(model, params, track, motion, gauge_m, duration_s, &integration).map_err(|e| e.to_string())?;
    Ok((run.samples, run.stats))
}

fn quantise_counts(v: f64, lsb: f64) -> i32 {
    (v / lsb).round().clamp(i32::MIN as f64, i32::MAX as f64) as i32
}

pub struct RunsOutput {
    pub files: Vec<std::path::PathBuf>,
    pub lines: Vec<String>,
}

/// Writes every run's log under `runs/` and its truth under `truth/runs/`.
pub fn write_runs(
    seed: u64,
    cfg: &RunsConfig,
    wheel_cfg: &WheelConfig,
    track: &Track,
    irr: &Irregularities,
    out: &Path,
) -> Result<RunsOutput, TwinError> {
    cfg.check().map_err(|m| TwinError::Config("twin config".into(), m))?;
    let table_err = |p: &Path, e: stages::api::StageError| TwinError::Table(p.display().to_string(), e.to_string());
    let wheel = Wheel::new(wheel_cfg);
    let inst = Instruments::draw(seed, wheel_cfg);
    let mut files = Vec::new();
    let mut lines = Vec::new();

    // the rails as the bogie meets them: the full truth, every wave
    let rails = {
        let c = rail_components(&irr.alignment_mm, &irr.vertical_mm, &irr.gauge_mm, &irr.cross_level_mm);
        let m = |v: Vec<f64>| v.into_iter().map(|x| x * 1e-3).collect::<Vec<_>>();
        RailGrid {
            s0_m: irr.s0_m,
            step_m: irr.step_m,
            y_left_m: m(c.y_left_mm),
            y_right_m: m(c.y_right_mm),
            z_left_m: m(c.z_left_mm),
            z_right_m: m(c.z_right_mm),
        }
    };
    let magnets = magnets(seed, cfg, track.s_end());
    let path = out.join("runs/beacons.csv");
    write::atomic_write(
        &path,
        write::csv(&[
            CsvColumn::Int("magnet", &magnets.iter().map(|m| m.id).collect::<Vec<_>>()),
            CsvColumn::Text(
                "side",
                &magnets
                    .iter()
                    .map(|m| if m.side > 0.0 { "left".to_owned() } else { "right".to_owned() })
                    .collect::<Vec<_>>(),
            ),
            CsvColumn::Float("s_m", &magnets.iter().map(|m| m.s_surveyed_m).collect::<Vec<_>>(), 4),
        ])
        .as_bytes(),
    )?;
    files.push(path);

    let params = VehicleParams {
        friction_coefficient: cfg.friction_coefficient,
        flange_clearance_m: cfg.flange_clearance_mm * 1e-3,
        nominal_radius_m: cfg.rolling_radius_mm * 1e-3,
        spring_stiffness_n_per_m: 0.5 * (inst.spring_n_per_mm[0] + inst.spring_n_per_mm[1]) * 1e3,
        ..VehicleParams::default()
    };
    let gauge_m = track.gauge_m();
    let level_rest_normal_n = level_rest_loads(cfg.model, &params, gauge_m)?;
    let dt = 1.0 / cfg.sample_rate_hz;
    let radius = cfg.rolling_radius_mm * 1e-3;
    let lsb_v = 2.0 * cfg.bridge_adc_full_scale_v / (1u64 << cfg.bridge_adc_bits) as f64;
    for run in &cfg.runs {
        let mut rng = Rng::fork(seed, &format!("run {}", run.id));
        let [start, stop] = match run.direction {
            Direction::Forward => cfg.forward_s_m,
            Direction::Backward => cfg.backward_s_m,
        };
        let sign = run.direction.sign();
        // the rear wheelset starts a wheelbase behind the front one
        let rear_start = start - sign * params.wheelbase_m;
        let distance = sign * (stop - start);
        let d = drive(track, cfg, run, rear_start, distance, &mut rng);
        let motion = MeasuredSpeed::new(dt, d.speed_m_s.clone()).map_err(|m| TwinError::Config(format!("run {}", run.id), m))?;
        let travelled = motion.distance_m();
        let mut run_track = RunTrack::new(
            track,
            Some(&rails),
            run.direction,
            rear_start,
            -0.05,
            travelled + params.wheelbase_m + 0.05,
            0.005,
        );
        let motion = Motion::Measured(Arc::new(motion));
        // as the pipeline's simulations start (docs/conventions.md, section 6)
        run_track.fade_in_rails(
            stages::simulation_run::start_footprint_m(&motion, &params),
            stages::simulation_run::Params::default().irregularity_run_in_m,
        );
        let duration = motion.duration_s();
        let (samples, stats) = run_model(cfg.model, &params, &run_track, motion, gauge_m, duration, dt)
            .map_err(|m| TwinError::Config(format!("run {}", run.id), m))?;
        let n = samples.len();

        // truth and instruments, sample by sample
        let mut t_us = Vec::with_capacity(n);
        let (mut s_front, mut v_true, mut angle_deg) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
        let (mut normal, mut lateral, mut longitudinal, mut lateral_flange, mut contact_mm) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut front_count, mut front_index, mut rear_count) = (Vec::new(), Vec::new(), Vec::new());
        let (mut beacon_left, mut beacon_right) = (Vec::new(), Vec::new());
        let mut bridges: [Vec<i32>; BRIDGES] = Default::default();
        let mut lasers: [Vec<i32>; 3] = Default::default();
        let mut vertical: [Vec<i32>; 2] = Default::default();
        let mut imu: [[Vec<i32>; 6]; 2] = Default::default();
        let mut imu_t_us = Vec::new();
        let imu_bias: [[f64; 6]; 2] =
            std::array::from_fn(|_| std::array::from_fn(|k| if k < 3 { cfg.accel_bias_m_s2 } else { cfg.gyro_bias_rad_s } * rng.normal()));
        let missed: Vec<bool> = magnets.iter().map(|_| rng.chance(cfg.beacon_miss_probability)).collect();
        let doubled: Vec<bool> = magnets.iter().map(|_| rng.chance(cfg.beacon_double_probability)).collect();
        // the wheel stands at a random angle; the counters start at 0 and the front
        // one latches its count at each index mark (alpha = 0)
        let theta0 = rng.range(0.0, std::f64::consts::TAU);
        let (mut theta_front, mut theta_rear) = (theta0, 0.0f64);
        let front_per_rev = 4 * cfg.front_encoder_ppr;
        let counts_of = |theta: f64| ((theta - theta0) / std::f64::consts::TAU * front_per_rev as f64).floor() as i64;
        let mut previous_front_rev = (theta_front / std::f64::consts::TAU).floor();
        let mut latched: i64 = -1;
        let mut spike_left = [0usize; 2];
        let mut spike_mm = [0.0f64; 2];
        // the vertical lasers read the springs' length: their zero (the weight test's
        // unloaded reading) is the bogie standing on level, straight track
        let rest_normal_n = level_rest_normal_n;
        // the front axle's own rolling angle where the model has one (its creep in it),
        // else the speed over the effective rolling radius
        let front_angle_0 = samples[0].front_wheel_angle_rad;
        for (i, snap) in samples.iter().enumerate() {
            let t = i as f64 * dt;
            t_us.push((t * 1e6 + cfg.timestamp_jitter_us * rng.uniform()).round() as i64);
            let front_sigma = snap.sigma_m + params.wheelbase_m;
            let s = run_track.s_track(front_sigma);
            let rear_s = run_track.s_track(snap.sigma_m);
            s_front.push(s);
            v_true.push(snap.speed_m_s);
            // the axles turn at the speed over their effective rolling radius: the
            // mean of both wheels' radii at their contact points (conicity), the rear
            // one slipping under traction
            let tread = |w: usize| snap.wheels[w][0].tread_position_m - snap.wheels[w][1].tread_position_m;
            let r_front = radius - 0.5 * params.conicity * tread(1);
            let r_rear = radius - 0.5 * params.conicity * tread(0);
            if i > 0 {
                theta_front = if snap.front_wheel_angle_rad.is_finite() {
                    theta0 + snap.front_wheel_angle_rad - front_angle_0
                } else {
                    theta_front + snap.speed_m_s * dt / r_front
                };
                theta_rear += snap.speed_m_s * dt / r_rear * (1.0 + cfg.drive_slip_per_n * d.traction_n[i.min(d.traction_n.len() - 1)]);
            }
            let rev = (theta_front / std::f64::consts::TAU).floor();
            if rev > previous_front_rev {
                latched = counts_of(rev * std::f64::consts::TAU);
            }
            previous_front_rev = rev;
            front_index.push(latched);
            front_count.push(counts_of(theta_front));
            rear_count.push((theta_rear / std::f64::consts::TAU * cfg.rear_encoder_cpr as f64).floor() as i64);
            // the wheel angle alpha of the bench: 0 at the index mark
            let alpha = theta_front.rem_euclid(std::f64::consts::TAU);
            angle_deg.push(alpha.to_degrees());
            // beacons: the sensors under the rear bearing boxes, vehicle left and right;
            // turned round, the vehicle's left runs over the track's right
            let mut seen = [0i32; 2];
            for (k, m) in magnets.iter().enumerate() {
                if missed[k] {
                    continue;
                }
                let u = (rear_s - m.s_true_m) * 1e3;
                let zone = cfg.beacon_zone_mm;
                let inside = u.abs() < zone && !(doubled[k] && u.abs() < 0.25 * zone);
                if inside {
                    let vehicle_side = m.side * sign;
                    seen[if vehicle_side > 0.0 { 0 } else { 1 }] = 1;
                }
            }
            beacon_left.push(seen[0]);
            beacon_right.push(seen[1]);
            // the instrumented wheel: front wheelset, vehicle left
            let w = &snap.wheels[1][0];
            normal.push(w.normal_n);
            lateral.push(w.lateral_n);
            longitudinal.push(w.longitudinal_n);
            lateral_flange.push(w.lateral_flange_n);
            contact_mm.push(w.tread_position_m * 1e3);
            // the contact point across the tread, between the plate's points P1..P3
            let tread_mm = w.tread_position_m * 1e3;
            let strains = bridge_strains(
                &wheel,
                &wheel_cfg.contact_points_tread_mm,
                tread_mm,
                alpha,
                [w.longitudinal_n, w.lateral_n, w.normal_n],
            );
            for j in 0..BRIDGES {
                let e = strains[j] + cfg.bridge_telemetry_noise_ue * rng.normal();
                let volts = inst.bridge_offset_v[j] + inst.bridge_gain_v_per_ue[j] * e;
                bridges[j].push(quantise_counts(
                    volts.clamp(-cfg.bridge_adc_full_scale_v, cfg.bridge_adc_full_scale_v),
                    lsb_v,
                ));
            }
            // lateral lasers: the laser geometry of the bench at the nearest contact point
            let (pi, pw) = between(&wheel_cfg.contact_points_tread_mm, tread_mm);
            let la = laser_readings_um(&wheel, &inst, wheel_cfg, pi, alpha, w.lateral_n, w.normal_n);
            let lb = laser_readings_um(&wheel, &inst, wheel_cfg, pi + 1, alpha, w.lateral_n, w.normal_n);
            for l in 0..3 {
                let um = la[l] * (1.0 - pw) + lb[l] * pw + wheel_cfg.laser_noise_um * rng.normal();
                lasers[l].push(quantise_counts(um, wheel_cfg.laser_resolution_um));
            }
            // vertical lasers at the front bearing boxes: the springs' compression, read
            // as in the weight test, with the spikes of the targets' vibration
            for side in 0..2 {
                let n_side = snap.wheels[1][side].normal_n;
                let deflection_mm = (n_side - rest_normal_n[side]) / (SPRINGS_PER_BOX as f64 * inst.spring_n_per_mm[side]);
                if spike_left[side] == 0 && rng.chance(cfg.vertical_spike_rate_hz * dt) {
                    spike_left[side] = 1 + (rng.uniform() * 3.0) as usize;
                    spike_mm[side] =
                        rng.range(cfg.vertical_spike_mm[0], cfg.vertical_spike_mm[1]) * if rng.chance(0.5) { 1.0 } else { -1.0 };
                }
                let spike = if spike_left[side] > 0 {
                    spike_left[side] -= 1;
                    spike_mm[side]
                } else {
                    0.0
                };
                let mm = inst.vertical_laser_zero_mm[side] - deflection_mm + spike + cfg.vertical_laser_noise_um * 1e-3 * rng.normal();
                vertical[side].push(quantise_counts(mm * 1e3, cfg.vertical_laser_resolution_um));
            }
            // IMUs at their own rate
            if i.is_multiple_of(cfg.imu_decimation) {
                imu_t_us.push(t_us[i]);
                for (u, values) in [snap.imu_box, snap.imu_frame].iter().enumerate() {
                    for k in 0..6 {
                        let (noise, lsb) = if k < 3 {
                            (cfg.accel_noise_m_s2, cfg.accel_lsb_m_s2)
                        } else {
                            (cfg.gyro_noise_rad_s, cfg.gyro_lsb_rad_s)
                        };
                        imu[u][k].push(quantise_counts(values[k] + imu_bias[u][k] + noise * rng.normal(), lsb));
                    }
                }
            }
        }

        let dir = out.join(format!("runs/{}", run.id));
        let mut put = |name: &str, columns: Vec<polars_core::prelude::Column>| -> Result<(), TwinError> {
            let path = dir.join(name);
            let df = frame(columns).map_err(|e| table_err(&path, e))?;
            write::parquet(&path, &df)?;
            files.push(path);
            Ok(())
        };
        put(
            "encoders.parquet",
            vec![
                i64s("t_us", t_us.clone()),
                i64s("front_count", front_count),
                i64s("front_index_count", front_index),
                i64s("rear_count", rear_count),
            ],
        )?;
        put(
            "beacons.parquet",
            vec![i64s("t_us", t_us.clone()), i32s("left", beacon_left), i32s("right", beacon_right)],
        )?;
        let mut cols = vec![i64s("t_us", t_us.clone())];
        for (j, b) in bridges.into_iter().enumerate() {
            cols.push(i32s(&format!("bridge_{}_counts", j + 1), b));
        }
        put("bridges.parquet", cols)?;
        let [upper, central, lower] = lasers;
        let [vl, vr] = vertical;
        put(
            "lasers.parquet",
            vec![
                i64s("t_us", t_us.clone()),
                i32s("upper_counts", upper),
                i32s("central_counts", central),
                i32s("lower_counts", lower),
                i32s("vertical_left_counts", vl),
                i32s("vertical_right_counts", vr),
            ],
        )?;
        for (u, name) in ["imu_box.parquet", "imu_frame.parquet"].iter().enumerate() {
            let mut cols = vec![i64s("t_us", imu_t_us.clone())];
            for (k, q) in ["ax", "ay", "az", "wx", "wy", "wz"].iter().enumerate() {
                cols.push(i32s(&format!("{q}_counts"), std::mem::take(&mut imu[u][k])));
            }
            put(name, cols)?;
        }
        let path = out.join(format!("truth/runs/{}.parquet", run.id));
        let time_s: Vec<f64> = (0..n).map(|i| i as f64 * dt).collect();
        let df = frame(vec![
            f64s("t_s", time_s),
            f64s("s_front_m", s_front.clone()),
            f32s("speed_m_s", v_true),
            f32s("wheel_angle_deg", angle_deg),
            f32s("normal_n", normal),
            f32s("lateral_n", lateral),
            f32s("longitudinal_n", longitudinal),
            f32s("lateral_flange_n", lateral_flange),
            f32s("contact_position_mm", contact_mm),
        ])
        .map_err(|e| table_err(&path, e))?;
        write::parquet(&path, &df)?;
        files.push(path);
        lines.push(format!(
            "run {} {:?} at {} m/s: s {:.2} -> {:.2} m in {:.1} s, {n} samples ({} steps, {} rejected); beacons missed {}, doubled {}",
            run.id,
            run.direction,
            run.setpoint_m_s,
            s_front[0],
            s_front[n - 1],
            duration,
            stats.steps,
            stats.rejected,
            missed.iter().filter(|m| **m).count(),
            doubled.iter().filter(|m| **m).count()
        ));
    }
    // the runs' truth beside the campaign's: which vehicle the twin drove
    let path = out.join("truth/runs/vehicle.parquet");
    let df = frame(vec![
        strs(
            "quantity",
            vec![
                "friction_coefficient".into(),
                "flange_clearance_mm".into(),
                "rolling_radius_mm".into(),
                "spring_n_per_mm".into(),
            ],
        ),
        f64s(
            "value",
            vec![
                cfg.friction_coefficient,
                cfg.flange_clearance_mm,
                cfg.rolling_radius_mm,
                params.spring_stiffness_n_per_m * 1e-3,
            ],
        ),
    ])
    .map_err(|e| table_err(&path, e))?;
    write::parquet(&path, &df)?;
    files.push(path);
    Ok(RunsOutput { files, lines })
}

#[cfg(test)]
mod tests {
    use super::*;
    use stages::models::forces::{self, HarmonicCoefficients, LaserGeometry};

    /// The pipeline's estimators on the twin's own wheel signals, with the contact point
    /// moving across the tread as it does on a run: exact at the design point P2, within
    /// the thesis's +-2.5 N (3.3.3, 4.2) between P1 and P3.
    #[test]
    fn the_estimators_read_the_twin_s_wheel_within_the_thesis_s_band_as_the_contact_moves() {
        let cfg = WheelConfig::default();
        let wheel = Wheel::new(&cfg);
        let inst = Instruments::draw(7, &cfg);
        let c = wheel.strain_coefficients(1, 2);
        let ue = |v: f64| v * 1e6;
        let coefficients = HarmonicCoefficients {
            a1_y: ue(c[1][0]),
            a1_z: ue(c[1][1]),
            a2_y: ue(c[2][0]),
            a2_z: ue(c[2][1]),
            b1_x: ue(c[1][2]),
            b2_x: ue(c[2][2]),
        };
        let rim = wheel.plate.rim_radius_m;
        let positions: [f64; 3] = std::array::from_fn(|i| cfg.laser_positions_mm[i] * 1e-3);
        let geometry = LaserGeometry {
            radius_m: positions,
            shape: positions.map(|x| wheel.deflection_per_n(1, x)[0] / wheel.deflection_per_n(1, rim)[0]),
            k_fem_n_per_m: wheel.lateral_stiffness_n_per_m(),
        };
        let (fx, fy, fz) = (4.0, 30.0, 60.0);
        for tread_mm in [-5.0, -3.0, -1.0, 0.0, 1.5, 3.0, 5.0] {
            for alpha_deg in [0.0, 37.0, 151.0, 290.0] {
                let alpha = f64::to_radians(alpha_deg);
                let strains = bridge_strains(&wheel, &cfg.contact_points_tread_mm, tread_mm, alpha, [fx, fy, fz]);
                let sums = forces::harmonic_sums(&strains, alpha).unwrap();
                let gauges = forces::strain_gauge_lateral_force(&coefficients, &sums, fz).unwrap();
                let (p, w) = between(&cfg.contact_points_tread_mm, tread_mm);
                let a = laser_readings_um(&wheel, &inst, &cfg, p, alpha, fy, fz);
                let b = laser_readings_um(&wheel, &inst, &cfg, p + 1, alpha, fy, fz);
                let readings: [f64; 3] = std::array::from_fn(|l| (a[l] * (1.0 - w) + b[l] * w) * 1e-6);
                let rough: [f64; 3] = std::array::from_fn(|l| (inst.laser_zero_um[l] + inst.roughness_um(l, alpha)) * 1e-6);
                let lasers = forces::laser_force(&geometry, readings, rough).unwrap().fy_n;
                let band = if tread_mm == 0.0 { 0.5 } else { 2.5 };
                assert!(
                    (gauges - fy).abs() < band,
                    "gauges at {tread_mm} mm, {alpha_deg} deg: {gauges:.3} N"
                );
                assert!(
                    (lasers - fy).abs() < band,
                    "lasers at {tread_mm} mm, {alpha_deg} deg: {lasers:.3} N"
                );
            }
        }
    }
}
