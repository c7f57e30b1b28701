//! What the two simulation stages share (thesis 5.2-5.4; docs/conventions.md 4, 5):
//! `simulation@<id>` runs the reduced model of 5.2, `simulation_3d@<id>` the full 3D
//! model of 5.3, over the same optimised track with its measured irregularities, once
//! per experiment, at the run's measured speed where it has a log. Both take the same
//! params and write the same three tables, so every consumer reads either.
//!
//! The experiment entry gives the direction, the mean speed and the speed profile
//! (ramp up, cruise, ramp down over the run). Forward runs start with the rear
//! wheelset at s = 0 and stop with the front one at s = 87 m; backward runs, the
//! vehicle turned round, start with the rear wheelset at s = 87 m and stop with the
//! front one near s = 0. A measured run is simulated as it was driven: from where its
//! odometer starts, at its measured speed.
//!
//! Outputs at `output_rate_hz`: every wheel's contact forces (vehicle sides: the
//! instrumented wheel is `front_left`), the bodies' motion and what the two IMUs read,
//! and a summary with the average lateral force on the instrumented wheel in the second
//! curve beside the thesis's Table 6.2.

use serde::{Deserialize, Serialize};

use crate::api::{InputDecl, Inputs, OutputDecl, StageError, StageOutput};
use crate::models::motion::{MeasuredSpeed, Motion, SpeedProfile};
use crate::models::ode::OdeError;
use crate::models::run_sample::{Snapshot, WheelContact};
use crate::models::run_track::{Direction, RailGrid, RunTrack};
use crate::models::track::Track;
use crate::models::vehicle_params::VehicleParams;
use crate::table::{self, f64s, i64s, optional_f64s, optional_i64s, optional_strs, strs};

/// One run of the campaign, as `pipeline.yaml`'s `experiments:` lists it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Experiment {
    pub id: String,
    pub direction: Direction,
    /// Required: an entry (or a matrix) without it is refused when the pipeline loads.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_speed_m_s: Option<f64>,
    pub ramp_up_m: f64,
    pub ramp_down_m: f64,
    /// The run's logger directory under the data root (`runs/exp1`): an experiment with
    /// a log is a measured run (`track_run`), one without is simulation-only.
    pub log: Option<String>,
    /// Overrides of the vehicle and contact params for this experiment alone
    /// (`vehicle: {friction_coefficient: 0.4}`), checked as the stage's own; folded
    /// into `vehicle` by `canonicalize`, so an override equal to the default keys the
    /// same as none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vehicle: Option<serde_yaml_ng::Mapping>,
}

impl Experiment {
    /// The run's mean speed (checked present and positive when the pipeline loads).
    pub fn speed_m_s(&self) -> f64 {
        self.mean_speed_m_s.unwrap_or(f64::NAN)
    }

    /// What an entry must give, in its own terms: every instance of the entry shares
    /// these, so they are checked once, when the pipeline loads.
    pub fn check(&self) -> Result<(), String> {
        let Some(speed) = self.mean_speed_m_s else {
            return Err("`mean_speed_m_s` is missing: every experiment needs its mean speed on the track (m/s)".into());
        };
        for (key, value) in [
            ("mean_speed_m_s", speed),
            ("ramp_up_m", self.ramp_up_m),
            ("ramp_down_m", self.ramp_down_m),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(format!("`{key}: {value}` must be a positive number"));
            }
        }
        Ok(())
    }
}

impl Default for Experiment {
    fn default() -> Self {
        Experiment {
            id: String::new(),
            direction: Direction::Forward,
            mean_speed_m_s: None,
            ramp_up_m: 3.0,
            ramp_down_m: 3.0,
            log: None,
            vehicle: None,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// Filled in by the fan-out from the experiment entry.
    pub experiment: Experiment,
    pub vehicle: VehicleParams,
    pub output_rate_hz: f64,
    /// Off: the ideal track only.
    pub with_irregularities: bool,
    /// The rails are low-passed to this wavelength: the 50 mm survey steps do not resolve
    /// shorter waves reliably (the twin's validation holds the irregularities to their
    /// truth from 0.2 m up), and the interpolated grid would otherwise carry kinks at
    /// every step that act on the wheelsets as spurious impacts.
    pub shortest_wavelength_m: f64,
    /// Track s of the rear wheelset at the start, and of the front one at the stop.
    pub forward_run_s_m: [f64; 2],
    pub backward_run_s_m: [f64; 2],
    /// Sampling of the track the vehicle sees.
    pub track_step_m: f64,
    /// The rail irregularities rise from none under the bogie at the start to their
    /// full size over this length ahead of it (`RunTrack::fade_in_rails`): every run
    /// starts balanced on the ideal track (docs/conventions.md, section 6: the start).
    pub irregularity_run_in_m: f64,
    pub max_step_s: f64,
    pub relative_tolerance: f64,
    /// The second curve, where Table 6.2 averages; by default where the left-hand
    /// curve's curvature exceeds half its largest value.
    pub second_curve_s_m: Option<[f64; 2]>,
    /// A measured speed is averaged over this window first: the odometer's speed
    /// carries the encoder's quantisation, which the model would take as jolts.
    pub measured_speed_smoothing_s: f64,
    /// With a `calibration` input: which of its fits sets the fitted params (the
    /// model's own row of `calibration.identified` for this target).
    pub calibration_target: crate::identified::Target,
    /// Members of the run's ensemble (docs/conventions.md, section 8), member 0 the run
    /// itself; 1 runs it alone.
    pub ensemble_members: usize,
    /// The later members run on from member 0's state this far (m of track) before the
    /// second curve's core, each with its front wheelset set off sideways by this size
    /// times a seeded standard normal draw.
    pub ensemble_lead_m: f64,
    pub ensemble_perturbation_m: f64,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            experiment: Experiment::default(),
            vehicle: VehicleParams::default(),
            output_rate_hz: 200.0,
            with_irregularities: true,
            shortest_wavelength_m: 0.2,
            forward_run_s_m: [0.0, 87.0],
            backward_run_s_m: [87.0, 0.2],
            track_step_m: 0.005,
            irregularity_run_in_m: 1.0,
            max_step_s: 5e-3,
            relative_tolerance: 1e-3,
            second_curve_s_m: None,
            measured_speed_smoothing_s: 0.1,
            calibration_target: crate::identified::Target::Runs,
            ensemble_members: ENSEMBLE_MEMBERS,
            ensemble_lead_m: 2.0,
            ensemble_perturbation_m: 1e-9,
        }
    }
}

/// The default ensemble (docs/conventions.md, section 8 says why this many).
pub const ENSEMBLE_MEMBERS: usize = 6;

const WHEELS: [(&str, usize, usize); 4] = [
    ("rear_left", 0, 0),
    ("rear_right", 0, 1),
    ("front_left", 1, 0),
    ("front_right", 1, 1),
];

/// One of the thesis's six runs (6.1.2) with its row of Table 6.2: the average lateral
/// force on the instrumented wheel in the second curve, N.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThesisRun {
    pub experiment: u8,
    pub direction: Direction,
    pub mean_speed_m_s: f64,
    pub simulation_n: f64,
    pub lasers_n: f64,
    pub strain_gauges_n: f64,
}

/// The runs as 6.1.2 gives their speeds. Table 6.2 labels experiment 1's row 1.5 m/s;
/// 6.1.2 says experiment 1 ran at 1.7 m/s, and the row belongs to it.
pub const THESIS_RUNS: [ThesisRun; 6] = [
    ThesisRun {
        experiment: 1,
        direction: Direction::Forward,
        mean_speed_m_s: 1.7,
        simulation_n: 24.16,
        lasers_n: 21.84,
        strain_gauges_n: 21.66,
    },
    ThesisRun {
        experiment: 2,
        direction: Direction::Forward,
        mean_speed_m_s: 2.0,
        simulation_n: 23.92,
        lasers_n: 20.56,
        strain_gauges_n: 20.16,
    },
    ThesisRun {
        experiment: 3,
        direction: Direction::Forward,
        mean_speed_m_s: 2.5,
        simulation_n: 22.06,
        lasers_n: 19.10,
        strain_gauges_n: 18.60,
    },
    ThesisRun {
        experiment: 4,
        direction: Direction::Backward,
        mean_speed_m_s: 1.5,
        simulation_n: 32.29,
        lasers_n: 33.44,
        strain_gauges_n: 33.56,
    },
    ThesisRun {
        experiment: 5,
        direction: Direction::Backward,
        mean_speed_m_s: 2.0,
        simulation_n: 34.03,
        lasers_n: 36.81,
        strain_gauges_n: 37.02,
    },
    ThesisRun {
        experiment: 6,
        direction: Direction::Backward,
        mean_speed_m_s: 2.5,
        simulation_n: 35.73,
        lasers_n: 37.23,
        strain_gauges_n: 38.20,
    },
];

/// The thesis's run with this direction and mean speed (within 0.05 m/s), if any: an
/// experiment that matches none has no thesis value to stand beside.
pub fn thesis_run(direction: Direction, mean_speed_m_s: f64) -> Option<ThesisRun> {
    THESIS_RUNS
        .iter()
        .find(|r| r.direction == direction && (r.mean_speed_m_s - mean_speed_m_s).abs() <= 0.05)
        .copied()
}

/// The vehicle params with an experiment's overrides: every key must be a param of the
/// model, and the result must read as the model's params (types, array lengths).
pub fn with_overrides(base: &VehicleParams, overrides: &serde_yaml_ng::Mapping) -> Result<VehicleParams, String> {
    let serde_yaml_ng::Value::Mapping(mut merged) = serde_yaml_ng::to_value(base).map_err(|e| e.to_string())? else {
        return Err("the vehicle params are not a mapping".into());
    };
    for (key, value) in overrides {
        let name = key.as_str().unwrap_or("?");
        if !merged.contains_key(key) {
            let known: Vec<&str> = merged.keys().filter_map(|k| k.as_str()).collect();
            return Err(format!(
                "`vehicle.{name}` is not a param of the vehicle model; its params: {}",
                known.join(", ")
            ));
        }
        merged.insert(key.clone(), value.clone());
    }
    serde_yaml_ng::from_value(serde_yaml_ng::Value::Mapping(merged)).map_err(|e| format!("`vehicle`: {e}"))
}

const FORCE_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "time_s" => "simulated time from the start",
    "s_front_m" => "track s of the front (instrumented) wheelset",
    "speed_m_s" => "imposed forward speed",
    "*_lateral_flange_n" => "the flange's part of the lateral force",
    "*_normal_n" => "tread normal force of the wheel the prefix names (front_left is the instrumented wheel)",
    "*_flange_n" => "flange normal force",
    "*_lateral_n" => "along the axle, > 0 from the rail towards the track centre (docs/conventions.md 1): tread and flange",
    "*_longitudinal_n" => "creep and flange friction along the wheelset's x",
    "*_tread_position_mm" => "contact coordinate on the tread (s of Eq. 5.15)",
];
const MOTION_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "time_s" => "simulated time from the start",
    "s_front_m" => "track s of the front (instrumented) wheelset",
    "front_roll_mrad" => "front wheelset roll, from the contact constraints",
    "*_y_mm" => "lateral displacement of the body (rear, front wheelset, frame) in its track frame",
    "*_yaw_mrad" => "yaw of the body relative to its track frame",
    "frame_z_mm" => "frame vertical displacement from the reference geometry",
    "frame_roll_mrad" => "frame roll relative to the track",
    "frame_pitch_mrad" => "frame pitch relative to the track",
    "imu_box_*" => "front-left bearing box IMU: specific force a (m/s^2) and angular velocity w (rad/s), in the body's x, y, z",
    "imu_frame_*" => "frame-centre IMU, likewise",
];
const SUMMARY_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "experiment" => "id of the experiments: entry",
    "model" => "the model that ran: reduced (thesis 5.2) or full_3d (thesis 5.3)",
    "direction" => "forward (from s = 0) or backward (from the far end)",
    "mean_speed_m_s" => "cruise speed of the run",
    "speed_source" => "measured (the run's odometry) or the entry's ramped profile",
    "simulated_s" => "duration of the run",
    "steps" => "accepted integrator steps",
    "rejected_steps" => "steps the error control refused",
    "rhs_evaluations" => "evaluations of the equations of motion",
    "jacobians" => "Jacobians formed",
    "max_constraint_violation_m" => "the largest wheel-rail contact constraint violation over the output samples (0 where the model solves its constraints exactly at every evaluation, as the reduced one does)",
    "second_curve_from_m" => "where the average is taken (front wheelset's s)",
    "second_curve_to_m" => "end of the averaging window",
    "mean_lateral_instrumented_n" => "average lateral force on the front-left wheel there",
    "max_flange_instrumented_n" => "largest flange normal force on the front-left wheel there",
    "mean_lateral_single_run_se_n" => "standard error of member 0's mean from its own samples (autocorrelation-corrected, as for a measured run)",
    "ensemble_members" => "members whose statistics count (member 0 and those that ran)",
    "mean_lateral_ensemble_n" => "the members' average of mean_lateral_instrumented_n",
    "mean_lateral_sd_n" => "the members' standard deviation of it (the chaotic scatter of one run); null for one member",
    "mean_lateral_se_n" => "standard error of the ensemble's average: sd / sqrt(members)",
    "max_flange_ensemble_n" => "the members' average of max_flange_instrumented_n",
    "max_flange_sd_n" => "the members' standard deviation of it",
    "max_flange_se_n" => "standard error of its average",
    "friction_coefficient" => "the wheel-rail friction coefficient of this run (a param the thesis leaves open)",
    "flange_clearance_mm" => "the flange clearance of this run, wheelset centred",
    "rail_head_radius_mm" => "the rail head's transverse radius of this run",
    "calibration_target" => "the calibration fit whose identified params the run took (runs or thesis_table_6_2); null for the params of the YAML",
    "thesis_experiment" => "the thesis's run with this direction and speed (6.1.2); null where none matches",
    "thesis_simulation_n" => "its Table 6.2 simulation value; null where no run matches",
    "thesis_lasers_n" => "its Table 6.2 lasers value",
    "thesis_strain_gauges_n" => "its Table 6.2 strain gauges value",
];

const MEMBER_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "member" => "0 is the run itself; 1.. run on from its state before the second curve",
    "perturbation_m" => "how far the member's front wheelset was set off sideways at its start (a seeded draw times ensemble_perturbation_m)",
    "start_time_s" => "the member's start",
    "start_s_front_m" => "the front wheelset's s there",
    "mean_lateral_instrumented_n" => "the member's second-curve mean lateral force on the instrumented wheel; null where it failed",
    "max_flange_instrumented_n" => "its largest flange force there",
    "mean_lateral_single_run_se_n" => "standard error of its mean from its own samples",
    "steps" => "accepted integrator steps",
    "failure" => "why the member failed; null where it ran",
];
const BAND_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "time_s" => "member 0's output time",
    "s_front_m" => "member 0's front wheelset s",
    "front_left_lateral_min_n" => "least lateral force on the instrumented wheel over the members",
    "front_left_lateral_max_n" => "largest",
    "members" => "members at the sample",
];

/// The stages' inputs.
pub const INPUTS: &[InputDecl] = &[
    InputDecl {
        slot: "horizontal",
        many: false,
        optional: false,
        doc: "geometry_fit.horizontal",
    },
    InputDecl {
        slot: "vertical",
        many: false,
        optional: false,
        doc: "geometry_fit.vertical",
    },
    InputDecl {
        slot: "rails",
        many: false,
        optional: false,
        doc: "irregularities.rails",
    },
    InputDecl {
        slot: "odometry",
        many: false,
        optional: false,
        doc: "track_run@{id}.odometry? (the run's measured speed, where it has a log)",
    },
    InputDecl {
        slot: "calibration",
        many: false,
        optional: true,
        doc: "calibration.identified? (the model run at its identified params, target `calibration_target`)",
    },
];

/// The stages' outputs.
pub const OUTPUTS: &[OutputDecl] = &[
    OutputDecl {
        name: "forces",
        doc: "contact forces of every wheel",
        columns: FORCE_COLUMNS,
    },
    OutputDecl {
        name: "motion",
        doc: "wheelset and frame motion, IMU readings",
        columns: MOTION_COLUMNS,
    },
    OutputDecl {
        name: "summary",
        doc: "the run, its integrator statistics and the second-curve average with its ensemble's spread",
        columns: SUMMARY_COLUMNS,
    },
    OutputDecl {
        name: "members",
        doc: "the run's ensemble, one row per member (member 0 is the run of forces and motion)",
        columns: MEMBER_COLUMNS,
    },
    OutputDecl {
        name: "ensemble_band",
        doc: "the least and largest lateral force on the instrumented wheel over the members' stretch, at member 0's samples",
        columns: BAND_COLUMNS,
    },
];

/// Folds an experiment's vehicle overrides into the vehicle, so that an override equal
/// to the default keys the same as none.
pub fn canonicalize(mut params: Params) -> Result<Params, String> {
    params.experiment.check()?;
    if let Some(overrides) = params.experiment.vehicle.take() {
        params.vehicle = with_overrides(&params.vehicle, &overrides)?;
    }
    Ok(params)
}

pub use crate::models::run_sample::{Model, ModelRun, RunFailure};

/// One experiment as a model runs it: the track as the vehicle sees it, the forward
/// motion imposed on the rear wheelset, the gauge, and the run's duration.
pub struct RunSetup<'a> {
    pub params: &'a Params,
    /// The stage's vehicle, at the calibration's identified params where it has one.
    pub vehicle: VehicleParams,
    pub run: RunTrack,
    pub speed: Motion,
    pub gauge_m: f64,
    pub duration_s: f64,
}

impl RunSetup<'_> {
    /// The stage's integration settings.
    pub fn integration(&self) -> crate::models::run_sample::Integration {
        crate::models::run_sample::Integration {
            max_step_s: self.params.max_step_s,
            relative_tolerance: Some(self.params.relative_tolerance),
            output_step_s: 1.0 / self.params.output_rate_hz,
        }
    }
}

/// A model as the simulation stages call it: a run from its static start, a run on
/// from a given state (the ensemble's later members), and the state coordinate of
/// the front wheelset's lateral displacement, which sets the members apart.
pub struct ModelCalls<R, S> {
    pub model: Model,
    pub run: R,
    pub resume: S,
    pub front_lateral_state: usize,
}

/// Sets the experiment up from the stage's inputs, runs the model's ensemble on it and
/// writes the tables.
pub fn run_experiment<R, S>(params: &Params, inputs: &Inputs, calls: ModelCalls<R, S>) -> Result<StageOutput, StageError>
where
    R: FnOnce(&RunSetup) -> Result<ModelRun, RunFailure>,
    S: Fn(&RunSetup, &[f64], f64, f64) -> Result<ModelRun, RunFailure> + Sync,
{
    let model = calls.model;
    let invalid = |m: String| StageError::Invalid {
        artifact: "params of simulation".into(),
        message: m,
    };
    let e = &params.experiment;
    if e.id.is_empty() {
        return Err(invalid("no experiment: run the stage with `foreach: experiments`".into()));
    }
    if !(params.output_rate_hz > 0.0 && params.track_step_m > 0.0 && params.max_step_s > 0.0 && params.shortest_wavelength_m > 0.0) {
        return Err(invalid(
            "`output_rate_hz`, `track_step_m`, `max_step_s` and `shortest_wavelength_m` must be positive".into(),
        ));
    }
    if params.ensemble_members == 0
        || params.ensemble_lead_m.is_nan()
        || params.ensemble_lead_m < 0.0
        || !(params.ensemble_perturbation_m.is_finite() && params.ensemble_perturbation_m > 0.0)
    {
        return Err(invalid(format!(
            "`ensemble_members` ({}) must be 1 or more, `ensemble_lead_m` ({}) not negative and `ensemble_perturbation_m` ({}) positive",
            params.ensemble_members, params.ensemble_lead_m, params.ensemble_perturbation_m
        )));
    }
    let (track, rails, gauge_m) = read_track_and_rails(inputs, params.shortest_wavelength_m)?;
    let (vehicle, calibrated) = match inputs.optional("calibration")? {
        Some(identified) => (
            crate::identified::identified_vehicle(identified, model, params.calibration_target, &params.vehicle)?,
            Some(params.calibration_target.name().to_owned()),
        ),
        None => (params.vehicle.clone(), None),
    };
    let p = &vehicle;
    let [start, stop] = match e.direction {
        Direction::Forward => params.forward_run_s_m,
        Direction::Backward => params.backward_run_s_m,
    };
    let sign = e.direction.sign();
    // a measured run is simulated as it was driven: from where its odometer starts,
    // at its measured speed; otherwise the front wheelset stops at `stop`, running
    // the wheelbase ahead of the rear one
    // the entry's own profile is checked either way: a measured run's entry is
    // still an entry of the YAML
    let ramped = SpeedProfile {
        cruise_m_s: e.speed_m_s(),
        ramp_up_m: e.ramp_up_m,
        ramp_down_m: e.ramp_down_m,
        distance_m: sign * (stop - start) - p.wheelbase_m,
    };
    ramped.check().map_err(|m| invalid(format!("experiments: entry `{}`: {m}", e.id)))?;
    let (start, speed, distance) = match inputs.optional("odometry")? {
        Some(odometry) => {
            let (front_start, measured) = measured_speed(odometry, params.measured_speed_smoothing_s)?;
            let distance = measured.distance_m();
            (
                front_start - sign * p.wheelbase_m,
                Motion::Measured(std::sync::Arc::new(measured)),
                distance,
            )
        }
        None => (start, Motion::Ramped(ramped), ramped.distance_m),
    };
    let speed_source = match speed {
        Motion::Measured(_) => "measured",
        Motion::Ramped(_) => "ramped profile of the entry",
    };
    let mut run = RunTrack::new(
        &track,
        params.with_irregularities.then_some(&rails),
        e.direction,
        start,
        -0.05,
        distance + p.wheelbase_m + 0.05,
        params.track_step_m,
    );
    run.fade_in_rails(start_footprint_m(&speed, p), params.irregularity_run_in_m);
    let duration = speed.duration_s();
    let setup = RunSetup {
        params,
        vehicle: vehicle.clone(),
        run,
        speed,
        gauge_m,
        duration_s: duration,
    };
    let ModelRun {
        samples,
        states,
        stats,
        max_constraint_violation_m,
    } = (calls.run)(&setup).map_err(|failure| match failure {
        RunFailure::Start(m) => StageError::Numerical(format!("experiment {}: {m}", e.id)),
        RunFailure::Integration(err) => {
            let at = |t: f64| setup.run.s_track(setup.speed.at(t).0 + p.wheelbase_m);
            let t = match &err {
                OdeError::NotFinite { t_s, .. } | OdeError::StepTooSmall { t_s, .. } | OdeError::Model { t_s, .. } => *t_s,
                OdeError::TooManySteps(_) => f64::NAN,
            };
            StageError::Numerical(format!("experiment {}: {err} (front wheelset at s = {:.3} m)", e.id, at(t)))
        }
    })?;
    let run = &setup.run;

    // forces and motion
    let s_front: Vec<f64> = samples.iter().map(|s| run.s_track(s.sigma_m + p.wheelbase_m)).collect();
    let time: Vec<f64> = samples.iter().map(|s| s.t_s).collect();
    let mut force_cols = vec![
        f64s("time_s", time.clone()),
        f64s("s_front_m", s_front.clone()),
        f64s("speed_m_s", samples.iter().map(|s| s.speed_m_s).collect()),
    ];
    for (name, w, side) in WHEELS {
        let get = |f: &dyn Fn(&WheelContact) -> f64| samples.iter().map(|s| f(&s.wheels[w][side])).collect::<Vec<_>>();
        force_cols.push(f64s(&format!("{name}_normal_n"), get(&|c| c.normal_n)));
        force_cols.push(f64s(&format!("{name}_flange_n"), get(&|c| c.flange_n)));
        force_cols.push(f64s(&format!("{name}_lateral_n"), get(&|c| c.lateral_n)));
        force_cols.push(f64s(&format!("{name}_lateral_flange_n"), get(&|c| c.lateral_flange_n)));
        force_cols.push(f64s(&format!("{name}_longitudinal_n"), get(&|c| c.longitudinal_n)));
        force_cols.push(f64s(&format!("{name}_tread_position_mm"), get(&|c| c.tread_position_m * 1e3)));
    }
    let motion = |f: fn(&crate::models::run_sample::BodyMotion) -> f64| samples.iter().map(|s| f(&s.motion) * 1e3).collect::<Vec<_>>();
    let mut motion_cols = vec![
        f64s("time_s", time),
        f64s("s_front_m", s_front.clone()),
        f64s("rear_y_mm", motion(|m| m.rear_y_m)),
        f64s("rear_yaw_mrad", motion(|m| m.rear_yaw_rad)),
        f64s("front_y_mm", motion(|m| m.front_y_m)),
        f64s("front_yaw_mrad", motion(|m| m.front_yaw_rad)),
        f64s("front_roll_mrad", motion(|m| m.front_roll_rad)),
        f64s("frame_y_mm", motion(|m| m.frame_y_m)),
        f64s("frame_z_mm", motion(|m| m.frame_z_m)),
        f64s("frame_roll_mrad", motion(|m| m.frame_roll_rad)),
        f64s("frame_pitch_mrad", motion(|m| m.frame_pitch_rad)),
        f64s("frame_yaw_mrad", motion(|m| m.frame_yaw_rad)),
    ];
    for (imu, pick) in [
        ("box", (|s: &Snapshot| s.imu_box) as fn(&Snapshot) -> [f64; 6]),
        ("frame", |s: &Snapshot| s.imu_frame),
    ] {
        for (k, q) in ["ax_m_s2", "ay_m_s2", "az_m_s2", "wx_rad_s", "wy_rad_s", "wz_rad_s"]
            .iter()
            .enumerate()
        {
            motion_cols.push(f64s(&format!("imu_{imu}_{q}"), samples.iter().map(|s| pick(s)[k]).collect()));
        }
    }

    // the second curve and Table 6.2, by every member of the ensemble
    let (from, to) = match params.second_curve_s_m {
        Some([a, b]) => (a.min(b), a.max(b)),
        None => crate::track_tables::curve_core(&track, 1.0),
    };
    let first = CoreStats::of(&samples, &s_front, (from, to));
    let (mean_lateral, max_flange) = (first.mean_lateral_n, first.max_flange_n);
    let ensemble = run_members(
        &setup,
        (&calls.resume, calls.front_lateral_state),
        &samples,
        &states,
        &s_front,
        (from, to),
    );
    let ensemble_tables = ensemble.tables(&samples, &s_front, &first, stats.steps)?;
    let members_ran: Vec<&CoreStats> = std::iter::once(&first)
        .chain(ensemble.members.iter().filter_map(|m| m.outcome.as_ref().ok().map(|(c, _, _)| c)))
        .collect();
    let spread = |f: fn(&CoreStats) -> f64| {
        let values: Vec<f64> = members_ran.iter().map(|c| f(c)).filter(|v| v.is_finite()).collect();
        crate::models::ensemble::Spread::of(&values)
    };
    let (lateral_spread, flange_spread) = (spread(|c| c.mean_lateral_n), spread(|c| c.max_flange_n));
    let thesis = thesis_run(e.direction, e.speed_m_s());
    let direction = e.direction.name();
    let mut out = StageOutput::default();
    out.summary.push(format!(
        "{} {direction} at {} m/s, {} model: {duration:.1} s simulated in {} steps ({} rejected, {} evaluations, {} Jacobians), largest constraint violation {max_constraint_violation_m:.1e} m",
        e.id,
        e.speed_m_s(),
        model.name(),
        stats.steps,
        stats.rejected,
        stats.rhs_evaluations,
        stats.jacobians
    ));
    out.summary.push(format!(
        "second curve s {from:.2}..{to:.2} m: mean lateral force on the instrumented wheel {mean_lateral:.2} N (Table 6.2 simulation {})",
        thesis.map_or("-: no run of the thesis at this direction and speed".into(), |t| format!(
            "{:.2} N, experiment {}",
            t.simulation_n, t.experiment
        ))
    ));
    out.summary.push(ensemble.line(lateral_spread.as_ref(), params));
    out.tables.insert("forces".into(), table::frame(force_cols)?);
    out.tables.insert("motion".into(), table::frame(motion_cols)?);
    out.tables.insert(
        "summary".into(),
        table::frame(vec![
            strs("experiment", vec![e.id.clone()]),
            strs("model", vec![model.name().into()]),
            strs("direction", vec![direction.into()]),
            f64s("mean_speed_m_s", vec![e.speed_m_s()]),
            strs("speed_source", vec![speed_source.into()]),
            f64s("simulated_s", vec![duration]),
            i64s("steps", vec![stats.steps as i64]),
            i64s("rejected_steps", vec![stats.rejected as i64]),
            i64s("rhs_evaluations", vec![stats.rhs_evaluations as i64]),
            i64s("jacobians", vec![stats.jacobians as i64]),
            f64s("max_constraint_violation_m", vec![max_constraint_violation_m]),
            f64s("second_curve_from_m", vec![from]),
            f64s("second_curve_to_m", vec![to]),
            f64s("mean_lateral_instrumented_n", vec![mean_lateral]),
            f64s("max_flange_instrumented_n", vec![max_flange]),
            optional_f64s("mean_lateral_single_run_se_n", vec![first.single_run_se_n]),
            i64s("ensemble_members", vec![members_ran.len() as i64]),
            optional_f64s("mean_lateral_ensemble_n", vec![lateral_spread.map(|s| s.mean)]),
            optional_f64s("mean_lateral_sd_n", vec![lateral_spread.and_then(|s| s.sd)]),
            optional_f64s("mean_lateral_se_n", vec![lateral_spread.and_then(|s| s.se)]),
            optional_f64s("max_flange_ensemble_n", vec![flange_spread.map(|s| s.mean)]),
            optional_f64s("max_flange_sd_n", vec![flange_spread.and_then(|s| s.sd)]),
            optional_f64s("max_flange_se_n", vec![flange_spread.and_then(|s| s.se)]),
            // the params the thesis leaves open, for sweeps over them (sensitivity)
            f64s("friction_coefficient", vec![vehicle.friction_coefficient]),
            f64s("flange_clearance_mm", vec![vehicle.flange_clearance_m * 1e3]),
            f64s("rail_head_radius_mm", vec![vehicle.rail_head_radius_m * 1e3]),
            optional_strs("calibration_target", vec![calibrated]),
            optional_i64s("thesis_experiment", vec![thesis.map(|t| i64::from(t.experiment))]),
            optional_f64s("thesis_simulation_n", vec![thesis.map(|t| t.simulation_n)]),
            optional_f64s("thesis_lasers_n", vec![thesis.map(|t| t.lasers_n)]),
            optional_f64s("thesis_strain_gauges_n", vec![thesis.map(|t| t.strain_gauges_n)]),
        ])?,
    );
    let [members, band] = ensemble_tables;
    out.tables.insert("members".into(), members);
    out.tables.insert("ensemble_band".into(), band);
    Ok(out)
}

/// What Table 6.2 and the report read of one member's run over the second curve's
/// core: the instrumented wheel's mean lateral force, its largest flange force and,
/// from the run's own samples, the mean's standard error (`mean_standard_error`, as
/// for a measured run).
#[derive(Debug, Clone, Copy)]
struct CoreStats {
    mean_lateral_n: f64,
    max_flange_n: f64,
    single_run_se_n: Option<f64>,
}

impl CoreStats {
    fn of(samples: &[Snapshot], s_front: &[f64], (from, to): (f64, f64)) -> CoreStats {
        let inside: Vec<usize> = (0..samples.len().min(s_front.len()))
            .filter(|&i| s_front[i] >= from && s_front[i] <= to)
            .collect();
        let lateral: Vec<f64> = inside.iter().map(|&i| samples[i].wheels[1][0].lateral_n).collect();
        CoreStats {
            mean_lateral_n: lateral.iter().sum::<f64>() / lateral.len().max(1) as f64,
            max_flange_n: inside.iter().map(|&i| samples[i].wheels[1][0].flange_n).fold(0.0f64, f64::max),
            single_run_se_n: crate::models::signal::mean_standard_error(&lateral),
        }
    }
}

/// One of the ensemble's later members.
struct Member {
    index: usize,
    perturbation_m: f64,
    /// Its statistics and its instrumented wheel's lateral force at each output sample
    /// from its start, or why it failed.
    outcome: Result<(CoreStats, Vec<f64>, u64), String>,
}

/// The ensemble's later members, all started at member 0's output sample `start`
/// and run to its sample `end` (none where the run does not reach the core).
struct Ensemble {
    stretch: Option<(usize, usize)>,
    members: Vec<Member>,
    /// Why the members after the first did not run (an ensemble of one, a run that
    /// does not reach the second curve).
    none_because: Option<String>,
}

/// The members after the first, each from member 0's state `ensemble_lead_m` before the
/// second curve's core (along the direction of travel), its front wheelset set off
/// sideways by `ensemble_perturbation_m` times its seeded draw, run to where member 0
/// leaves the core: in parallel, each member's result its own whatever the threads.
fn run_members<S>(
    setup: &RunSetup,
    (resume, front_lateral_state): (&S, usize),
    samples: &[Snapshot],
    states: &[Vec<f64>],
    s_front: &[f64],
    (from, to): (f64, f64),
) -> Ensemble
where
    S: Fn(&RunSetup, &[f64], f64, f64) -> Result<ModelRun, RunFailure> + Sync,
{
    let params = setup.params;
    let lead = params.ensemble_lead_m;
    let forward = params.experiment.direction == Direction::Forward;
    let reached = |s: f64| if forward { s >= from - lead } else { s <= to + lead };
    let left = |s: f64| if forward { s > to } else { s < from };
    let start = s_front.iter().position(|s| reached(*s));
    let none = |why: &str, stretch: Option<(usize, usize)>| Ensemble {
        stretch,
        members: Vec::new(),
        none_because: Some(why.to_owned()),
    };
    let Some(start) = start.filter(|&i| i < states.len() && i < samples.len()) else {
        return none("the run does not reach the second curve", None);
    };
    let end = s_front
        .iter()
        .skip(start)
        .position(|s| left(*s))
        .map_or(samples.len() - 1, |k| start + k);
    if params.ensemble_members <= 1 {
        return none("an ensemble of one member", Some((start, end)));
    }
    let (t0, t_end) = (samples[start].t_s, samples[end].t_s);
    let indices: Vec<usize> = (1..params.ensemble_members).collect();
    let outcomes = crate::parallel::map(&indices, |&k| {
        let perturbation = params.ensemble_perturbation_m * crate::models::ensemble::member_draw(&params.experiment.id, k);
        let mut x = states[start].clone();
        x[front_lateral_state] += perturbation;
        let outcome = resume(setup, &x, t0, t_end).map_err(|e| e.to_string()).map(|run| {
            let s: Vec<f64> = run
                .samples
                .iter()
                .map(|q| setup.run.s_track(q.sigma_m + setup.vehicle.wheelbase_m))
                .collect();
            let lateral = run.samples.iter().map(|q| q.wheels[1][0].lateral_n).collect();
            (CoreStats::of(&run.samples, &s, (from, to)), lateral, run.stats.steps as u64)
        });
        Member {
            index: k,
            perturbation_m: perturbation,
            outcome,
        }
    });
    Ensemble {
        stretch: Some((start, end)),
        members: outcomes,
        none_because: None,
    }
}

impl Ensemble {
    fn line(&self, spread: Option<&crate::models::ensemble::Spread>, params: &Params) -> String {
        let failed: Vec<String> = self
            .members
            .iter()
            .filter_map(|m| m.outcome.as_ref().err().map(|e| format!("member {}: {e}", m.index)))
            .collect();
        let mut line = match (spread, &self.none_because) {
            (_, Some(why)) => format!("ensemble: member 0 only ({why})"),
            (Some(s), None) => format!(
                "ensemble of {} members (from {:.1} m before the core, set apart by {:.0e} m): mean lateral force {:.2} N, members' sd {} N, standard error {} N",
                s.members,
                params.ensemble_lead_m,
                params.ensemble_perturbation_m,
                s.mean,
                s.sd.map_or("-".into(), |v| format!("{v:.3}")),
                s.se.map_or("-".into(), |v| format!("{v:.3}"))
            ),
            (None, None) => "ensemble: no member reached the core".into(),
        };
        if !failed.is_empty() {
            line.push_str(&format!("; {} failed and are left out ({})", failed.len(), failed.join("; ")));
        }
        line
    }

    /// The `members` table (one row per member, member 0 first) and the band of the
    /// instrumented wheel's lateral force over the members' stretch.
    fn tables(
        &self,
        samples: &[Snapshot],
        s_front: &[f64],
        first: &CoreStats,
        first_steps: usize,
    ) -> Result<[polars_core::prelude::DataFrame; 2], StageError> {
        let start = self.stretch.map_or(0, |(a, _)| a);
        let mut index = vec![0i64];
        let mut perturbation = vec![0.0];
        let mut from_t = vec![0.0];
        let mut from_s = vec![s_front.first().copied().unwrap_or(f64::NAN)];
        let mut mean = vec![Some(first.mean_lateral_n)];
        let mut flange = vec![Some(first.max_flange_n)];
        let mut se = vec![first.single_run_se_n];
        let mut steps = vec![Some(first_steps as i64)];
        let mut failure: Vec<Option<String>> = vec![None];
        for m in &self.members {
            index.push(m.index as i64);
            perturbation.push(m.perturbation_m);
            from_t.push(samples[start].t_s);
            from_s.push(s_front[start]);
            let ok = m.outcome.as_ref().ok();
            mean.push(ok.map(|o| o.0.mean_lateral_n));
            flange.push(ok.map(|o| o.0.max_flange_n));
            se.push(ok.and_then(|o| o.0.single_run_se_n));
            steps.push(ok.map(|o| o.2 as i64));
            failure.push(m.outcome.as_ref().err().cloned());
        }
        let members = table::frame(vec![
            i64s("member", index),
            f64s("perturbation_m", perturbation),
            f64s("start_time_s", from_t),
            f64s("start_s_front_m", from_s),
            optional_f64s("mean_lateral_instrumented_n", mean),
            optional_f64s("max_flange_instrumented_n", flange),
            optional_f64s("mean_lateral_single_run_se_n", se),
            optional_i64s("steps", steps),
            optional_strs("failure", failure),
        ])?;
        // the band: at each of member 0's samples over the stretch, the least and the
        // largest lateral force of the members that ran
        let runs: Vec<&Vec<f64>> = self.members.iter().filter_map(|m| m.outcome.as_ref().ok().map(|o| &o.1)).collect();
        let rows: Vec<usize> = self.stretch.map_or_else(Vec::new, |(a, b)| (a..=b).collect());
        let mut low = Vec::with_capacity(rows.len());
        let mut high = Vec::with_capacity(rows.len());
        let mut count = Vec::with_capacity(rows.len());
        for &i in &rows {
            let j = i - start;
            let values: Vec<f64> = std::iter::once(samples[i].wheels[1][0].lateral_n)
                .chain(runs.iter().filter_map(|r| r.get(j).copied()))
                .collect();
            low.push(values.iter().copied().fold(f64::INFINITY, f64::min));
            high.push(values.iter().copied().fold(f64::NEG_INFINITY, f64::max));
            count.push(values.len() as i64);
        }
        let band = table::frame(vec![
            f64s("time_s", rows.iter().map(|&i| samples[i].t_s).collect()),
            f64s("s_front_m", rows.iter().map(|&i| s_front[i]).collect()),
            f64s("front_left_lateral_min_n", low),
            f64s("front_left_lateral_max_n", high),
            i64s("members", count),
        ])?;
        Ok([members, band])
    }
}

/// Where a run's bogie reaches at its start, as the distance the rear wheelset has run
/// (the front wheelset a wheelbase ahead, and a margin): the rail irregularities begin
/// beyond it (`RunTrack::fade_in_rails`).
pub fn start_footprint_m(speed: &Motion, vehicle: &VehicleParams) -> f64 {
    speed.at(0.0).0 + vehicle.wheelbase_m + 0.05
}

/// The optimised track (slots `horizontal`, `vertical`), its rails as the vehicle meets
/// them (`rails`, low-passed to `shortest_wavelength_m`) and the nominal gauge (m).
pub fn read_track_and_rails(inputs: &Inputs, shortest_wavelength_m: f64) -> Result<(Track, RailGrid, f64), StageError> {
    let rails_table = inputs.one("rails")?;
    let gauge_mm = table::f64_column(rails_table, "nominal_gauge_mm")?;
    let gauge_m = gauge_mm.first().copied().ok_or_else(|| StageError::Empty {
        artifact: rails_table.source.clone(),
    })? * 1e-3;
    let track = crate::track_tables::read_track(inputs.one("horizontal")?, inputs.one("vertical")?, gauge_m)?;
    let mut rails = read_rails(rails_table)?;
    for c in [&mut rails.y_left_m, &mut rails.y_right_m, &mut rails.z_left_m, &mut rails.z_right_m] {
        *c = crate::models::signal::band_pass(c, rails.step_m, shortest_wavelength_m, f64::INFINITY);
    }
    Ok((track, rails, gauge_m))
}

/// The front wheelset's s at the start and the speed history of a run's odometry,
/// resampled on the logger's nominal period and averaged over `smoothing_s`.
pub fn measured_speed(t: &crate::api::Table, smoothing_s: f64) -> Result<(f64, MeasuredSpeed), StageError> {
    table::require_rows(t, 10)?;
    let time = table::f64_column(t, "t_s")?;
    table::require_increasing(t, "t_s", &time)?;
    let s = table::f64_column(t, "s_m")?;
    let v = table::f64_column(t, "speed_m_s")?;
    let step = (time[time.len() - 1] - time[0]) / (time.len() - 1) as f64;
    let grid: Vec<f64> = (0..time.len()).map(|i| time[0] + i as f64 * step).collect();
    let on_grid = crate::models::signal::resample_linear(&time, &v, &grid);
    let half = ((smoothing_s / step) / 2.0).round() as usize;
    let n = on_grid.len();
    let smooth: Vec<f64> = (0..n)
        .map(|i| {
            let (a, b) = (i.saturating_sub(half), (i + half + 1).min(n));
            (on_grid[a..b].iter().sum::<f64>() / (b - a) as f64).max(0.0)
        })
        .collect();
    let measured = MeasuredSpeed::new(step, smooth).map_err(|m| StageError::Invalid {
        artifact: t.source.clone(),
        message: m,
    })?;
    Ok((s[0], measured))
}

pub fn read_rails(t: &crate::api::Table) -> Result<RailGrid, StageError> {
    table::require_rows(t, 4)?;
    let s = table::f64_column(t, "s_m")?;
    table::require_increasing(t, "s_m", &s)?;
    let step = (s[s.len() - 1] - s[0]) / (s.len() - 1) as f64;
    if let Some(i) = s
        .windows(2)
        .position(|w| ((w[1] - w[0]) - step).abs() > 1e-6 * step.max(1e-9) + 1e-9)
    {
        return Err(table::bad(t, "s_m", i + 1, "the rails must come on a uniform grid"));
    }
    let mm = |c: &str| -> Result<Vec<f64>, StageError> { Ok(table::f64_column(t, c)?.into_iter().map(|v| v * 1e-3).collect()) };
    Ok(RailGrid {
        s0_m: s[0],
        step_m: step,
        y_left_m: mm("y_left_mm")?,
        y_right_m: mm("y_right_mm")?,
        z_left_m: mm("z_left_mm")?,
        z_right_m: mm("z_right_mm")?,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::api::Table;
    use crate::math;

    /// A 30 m track with a canted circle and a rail wave, for the stages' tests.
    pub(crate) fn inputs() -> Inputs {
        let h = table::frame(vec![
            f64s("s_m", vec![0.0, 10.0, 15.0, 30.0]),
            f64s("curvature_1_m", vec![0.0, 0.0, 0.1, 0.1]),
            f64s("cant_mm", vec![0.0, 0.0, 2.0, 2.0]),
        ])
        .unwrap();
        let v = table::frame(vec![
            f64s("s_m", vec![0.0, 30.0]),
            f64s("radius_m", vec![0.0, 0.0]),
            f64s("slope_rad", vec![0.0, 0.0]),
        ])
        .unwrap();
        let n = 3001;
        let s: Vec<f64> = (0..n).map(|i| 0.01 * i as f64).collect();
        let wave: Vec<f64> = s.iter().map(|x| 0.3 * math::sin(x * 2.0)).collect();
        let rails = table::frame(vec![
            f64s("s_m", s),
            f64s("y_left_mm", wave.clone()),
            f64s("y_right_mm", wave.clone()),
            f64s("z_left_mm", wave.iter().map(|w| -w).collect()),
            f64s("z_right_mm", wave),
            f64s("nominal_gauge_mm", vec![127.9; n]),
        ])
        .unwrap();
        let mut i = Inputs::default();
        for (slot, frame) in [("horizontal", h), ("vertical", v), ("rails", rails)] {
            i.slots.insert(
                slot.into(),
                vec![Table {
                    source: slot.into(),
                    frame,
                }],
            );
        }
        i
    }

    /// A short experiment on `inputs()`.
    pub(crate) fn params(direction: Direction) -> Params {
        Params {
            experiment: Experiment {
                id: "t".into(),
                direction,
                mean_speed_m_s: Some(2.0),
                ramp_up_m: 1.0,
                ramp_down_m: 1.0,
                log: None,
                vehicle: None,
            },
            forward_run_s_m: [0.5, 25.0],
            backward_run_s_m: [25.0, 0.5],
            output_rate_hz: 100.0,
            ..Params::default()
        }
    }

    #[test]
    fn an_experiment_s_vehicle_overrides_are_checked_and_folded_into_the_vehicle() {
        // an entry as the pipeline hands it: with its speed (required; see below)
        let entry = || {
            let mut p = Params::default();
            p.experiment.mean_speed_m_s = Some(2.0);
            p
        };
        let e = canonicalize(Params::default()).unwrap_err();
        assert!(e.contains("`mean_speed_m_s` is missing"), "{e}");
        let mut p = entry();
        let mut over = serde_yaml_ng::Mapping::new();
        over.insert("friction_coefficient".into(), 0.4.into());
        p.experiment.vehicle = Some(over.clone());
        let c = canonicalize(p).unwrap();
        assert_eq!(c.vehicle.friction_coefficient, 0.4);
        assert!(c.experiment.vehicle.is_none(), "folded in, so that it keys once");
        // an override equal to the default keys as none
        let mut same = entry();
        let mut default_mu = serde_yaml_ng::Mapping::new();
        default_mu.insert("friction_coefficient".into(), 0.3.into());
        same.experiment.vehicle = Some(default_mu);
        assert_eq!(canonicalize(same).unwrap(), entry());
        let mut typo = serde_yaml_ng::Mapping::new();
        typo.insert("friction".into(), 0.4.into());
        let e = with_overrides(&VehicleParams::default(), &typo).unwrap_err();
        assert!(
            e.contains("`vehicle.friction` is not a param") && e.contains("friction_coefficient"),
            "{e}"
        );
        let mut wrong = serde_yaml_ng::Mapping::new();
        wrong.insert("wheelbase_m".into(), "long".into());
        assert!(with_overrides(&VehicleParams::default(), &wrong).is_err());
    }
}
