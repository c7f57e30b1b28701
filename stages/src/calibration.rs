//! Stage `calibration` (thesis 1.1, refs [35], [37]: a model's parameters adjusted
//! from experimental measurements; docs/conventions.md 7): the friction coefficient and
//! the flange clearance, which the thesis gives for neither model, identified for each
//! vehicle model from the measured runs, and from the thesis's own Table 6.2.
//!
//! Targets:
//! - `runs`: every measured run (`track_run@*`) simulated at its measured speed from
//!   where its odometer starts; the residuals are the simulated minus the strain-gauge
//!   lateral force on the instrumented wheel, the simulation interpolated at each
//!   measured sample's s and averaged over bins of `bin_length_m` along both curves
//!   (the bins low-pass what neither the survey nor the model resolves, and keep the
//!   fit's size at a few hundred residuals). The simulation is compared as the gauges
//!   would read it (`read_as_gauges`): through the bench's contact-point sensitivity
//!   at the simulated contact point, since the gauges' coefficients are the design
//!   point's and a contact off it reads up to 2.5 N off (3.3.3) - a bias whose sign
//!   flips with the curve and the direction, which would otherwise pull the friction;
//! - `thesis_table_6_2`: the six runs of the thesis (6.1.2), each simulated at the
//!   measured speed of the campaign's run with its direction and speed where there is
//!   one, else on the ramped profile the simulation stages give a run without a log;
//!   the residuals are the simulated second-curve means minus Table 6.2's strain-gauge
//!   column (21.66 ... 38.20 N).
//!
//! Each simulation covers only the stretch its residuals need, from `lead_in_m` of
//! track before it (the first curve's entry for `runs`, the second curve's core for
//! the thesis; where that lies on a curve, `lead_in_m` before that curve) to just past
//! it: the model starts from its static equilibrium there, at the run's speed.
//!
//! The fit: the project's Levenberg-Marquardt (`models/lsq.rs`) with bounds from
//! physics (projected steps, an active set at a bound), the Jacobian by one-sided
//! differences of whole simulations at fixed steps (above the noise of the
//! integrator's error control), the simulations of one Jacobian or trial run in
//! parallel (`parallel.rs`; results independent of the thread count). At the
//! descent's end, more realisations of the chaotic model give the ensemble's cost
//! (`ensemble_cost`: each residual weighted by its chaos), one Gauss-Newton step on it
//! the identified value, and its Jacobian the 95 % intervals: s^2 (J^T J)^-1 with
//! Student's t, for `runs` the residuals' variance inflated, and their count deflated,
//! by their lag-one autocorrelation (an AR(1) reading of the bins), or the scatter
//! between the runs where that is wider (docs/conventions.md 8).

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::api::{of_experiment, InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput, Table};
pub use crate::identified::{Parameter, Target};
use crate::models::lsq;
use crate::models::motion::{MeasuredSpeed, Motion, SpeedProfile};
use crate::models::run_sample::{Integration, Model};
use crate::models::run_track::{Direction, RailGrid, RunTrack};
use crate::models::signal::resample_linear;
use crate::models::track::Track;
use crate::models::vehicle_models;
use crate::models::vehicle_params::VehicleParams;
use crate::simulation_run::{self, ThesisRun, THESIS_RUNS};
use crate::table::{self, bools, f64s, i64s, optional_f64s, optional_i64s, optional_strs, strs};

pub struct Calibration;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    pub models: Vec<Model>,
    pub parameters: Vec<Parameter>,
    /// `runs` is fitted where the campaign has measured runs.
    pub targets: Vec<Target>,
    /// Bounds from physics: dry to lubricated steel, and a flange between touching and
    /// twice the nominal clearance.
    pub friction_coefficient_bounds: [f64; 2],
    pub flange_clearance_bounds_m: [f64; 2],
    /// Differencing steps: large enough that the 3D model's chaos is a small share of
    /// the differences (J^T J's friction diagonal on twin seed 3: 0.96 at 0.02 and
    /// 0.2 mm with 0.5 m bins, 0.24 at these with 2.5 m bins; docs/conventions.md 8).
    pub friction_coefficient_step: f64,
    pub flange_clearance_step_m: f64,
    /// The vehicle the simulation stages run, the fitted params' start values with it.
    pub vehicle: VehicleParams,
    /// The runs' residuals: one per bin of this length along the curves. Long enough to
    /// average the 3D model's chaos along a curve (its share of the differences' J^T J
    /// on twin seeds 1 and 5: 0.6 and 0.57 at 0.5 m, 0.43 and 0.40 at 1 m, 0.32 and 0.23
    /// at 2.5 m), short enough to keep a curve's entry apart from its body.
    pub bin_length_m: f64,
    /// Straight track simulated before the stretch the residuals cover.
    pub lead_in_m: f64,
    pub lead_out_m: f64,
    pub output_rate_hz: f64,
    pub max_iterations: usize,
    /// Stop when every step is below this fraction of (|value| + its typical scale).
    pub step_tolerance: f64,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub cost_tolerance: f64,
    // the simulations, as the simulation stages run them (simulation_run::Params)
    pub with_irregularities: bool,
    pub shortest_wavelength_m: f64,
    pub forward_run_s_m: [f64; 2],
    pub backward_run_s_m: [f64; 2],
    pub track_step_m: f64,
    pub irregularity_run_in_m: f64,
    pub max_step_s: f64,
    pub relative_tolerance: f64,
    pub second_curve_s_m: Option<[f64; 2]>,
    pub measured_speed_smoothing_s: f64,
    /// The ramps of a thesis run the campaign has no measured run for.
    pub thesis_ramp_m: f64,
    /// Compare the gauges with what they would read of the simulated contact: the
    /// simulated force through the bench's contact-point sensitivity (Fig. 3.28), not
    /// the simulated force itself. The gauges' coefficients are the design point's
    /// (P2); a contact off it reads a few newtons off (+-2.5 N, 3.3.3), on the curves
    /// in a direction that flips with the curve and the direction of travel.
    pub read_as_gauges: bool,
    /// Where the bench's P1, P2, P3 lie across the tread, from its centre, outwards > 0
    /// (thesis Fig. 3.27).
    pub contact_points_tread_mm: [f64; 3],
    /// A grid to tabulate each fit's cost over (`cost_surface`), per fitted param;
    /// a fitted param without values is held at its optimum, none at all: no grid.
    pub cost_surface_friction: Vec<f64>,
    pub cost_surface_flange_clearance_m: Vec<f64>,
    /// The models whose descent starts from the best point of a coarse grid (the
    /// values below inside the bounds, per fitted param) rather than from the stages'
    /// default: a rough cost (the reduced model's, docs/conventions.md 8) has pits a
    /// descent from one point stops in. None by default (the note of issue 38: on the
    /// twin it did not free the reduced fit that kept its start, and on a smooth cost
    /// that flattens at high friction it started the descent where it stalled).
    pub start_grid_models: Vec<Model>,
    pub start_grid_friction: Vec<f64>,
    pub start_grid_flange_clearance_m: Vec<f64>,
    /// Realisations simulated at the descent's end besides its own (docs/conventions.md
    /// 8): with them, the cost the step and the intervals read is the ensemble's, each
    /// residual weighted by its scatter between them. 0: none, the descent's own cost
    /// and intervals as they are.
    pub optimum_members: usize,
    /// Each of them runs at the friction coefficient times 1 + this times its seeded
    /// standard normal draw: far below any physical meaning, enough for the 3D
    /// model's chaos to give another realisation.
    pub optimum_perturbation: f64,
    /// Take one Gauss-Newton step on the ensemble's cost from the descent's end as the
    /// identified value: the descent's end is the optimum of member 0's realisation, and
    /// its accepted steps were those its chaos favoured. Off: the value is the descent's
    /// end, with the ensemble's intervals.
    pub optimum_step: bool,
}

impl Default for Params {
    fn default() -> Self {
        let sim = simulation_run::Params::default();
        Params {
            models: vec![Model::Reduced, Model::Full3d],
            parameters: vec![Parameter::FrictionCoefficient, Parameter::FlangeClearanceM],
            targets: vec![Target::Runs, Target::ThesisTable62],
            friction_coefficient_bounds: [0.1, 0.6],
            flange_clearance_bounds_m: [0.5e-3, 4e-3],
            friction_coefficient_step: 0.05,
            flange_clearance_step_m: 5e-4,
            vehicle: sim.vehicle,
            bin_length_m: 2.5,
            lead_in_m: 8.0,
            lead_out_m: 0.5,
            output_rate_hz: 50.0,
            max_iterations: 15,
            step_tolerance: 5e-3,
            cost_tolerance: 1e-3,
            with_irregularities: sim.with_irregularities,
            shortest_wavelength_m: sim.shortest_wavelength_m,
            forward_run_s_m: sim.forward_run_s_m,
            backward_run_s_m: sim.backward_run_s_m,
            track_step_m: sim.track_step_m,
            irregularity_run_in_m: sim.irregularity_run_in_m,
            max_step_s: sim.max_step_s,
            relative_tolerance: sim.relative_tolerance,
            second_curve_s_m: sim.second_curve_s_m,
            measured_speed_smoothing_s: sim.measured_speed_smoothing_s,
            thesis_ramp_m: sim.experiment.ramp_up_m,
            read_as_gauges: true,
            contact_points_tread_mm: [-5.0, 0.0, 5.0],
            cost_surface_friction: Vec::new(),
            cost_surface_flange_clearance_m: Vec::new(),
            start_grid_models: Vec::new(),
            start_grid_friction: vec![0.2, 0.35, 0.5],
            start_grid_flange_clearance_m: vec![1e-3, 2e-3, 3e-3],
            optimum_members: 5,
            optimum_perturbation: 1e-12,
            optimum_step: true,
        }
    }
}

impl Params {
    fn bounds(&self, p: Parameter) -> [f64; 2] {
        match p {
            Parameter::FrictionCoefficient => self.friction_coefficient_bounds,
            Parameter::FlangeClearanceM => self.flange_clearance_bounds_m,
        }
    }

    fn surface_values(&self, p: Parameter) -> &[f64] {
        match p {
            Parameter::FrictionCoefficient => &self.cost_surface_friction,
            Parameter::FlangeClearanceM => &self.cost_surface_flange_clearance_m,
        }
    }

    fn start_grid_values(&self, p: Parameter) -> &[f64] {
        match p {
            Parameter::FrictionCoefficient => &self.start_grid_friction,
            Parameter::FlangeClearanceM => &self.start_grid_flange_clearance_m,
        }
    }

    fn step(&self, p: Parameter) -> f64 {
        match p {
            Parameter::FrictionCoefficient => self.friction_coefficient_step,
            Parameter::FlangeClearanceM => self.flange_clearance_step_m,
        }
    }

    fn check(&self) -> Result<(), String> {
        if self.models.is_empty() || self.parameters.is_empty() || self.targets.is_empty() {
            return Err("`models`, `parameters` and `targets` must each name at least one".into());
        }
        for (i, p) in self.parameters.iter().enumerate() {
            if self.parameters[..i].contains(p) {
                return Err(format!("`parameters` names {} twice", p.name()));
            }
            let [lo, hi] = self.bounds(*p);
            let start = p.get(&self.vehicle);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(format!(
                    "the bounds of {} must be finite with lower < upper, got [{lo}, {hi}]",
                    p.name()
                ));
            }
            if !(lo <= start && start <= hi) {
                return Err(format!(
                    "the start value of {}, {start}, lies outside its bounds [{lo}, {hi}]",
                    p.name()
                ));
            }
            if let Some(v) = self.surface_values(*p).iter().find(|v| !(lo..=hi).contains(*v)) {
                return Err(format!(
                    "the cost surface's value {v} of {} lies outside its bounds [{lo}, {hi}]",
                    p.name()
                ));
            }
            if !(self.step(*p) > 0.0 && self.step(*p) < hi - lo) {
                return Err(format!(
                    "the differencing step of {} must be positive and inside its bounds",
                    p.name()
                ));
            }
        }
        if self.parameters.contains(&Parameter::FlangeClearanceM) && self.flange_clearance_bounds_m[0] <= 0.0 {
            return Err("the flange clearance's lower bound must be positive".into());
        }
        let positive = [
            ("bin_length_m", self.bin_length_m),
            ("output_rate_hz", self.output_rate_hz),
            ("track_step_m", self.track_step_m),
            ("max_step_s", self.max_step_s),
            ("relative_tolerance", self.relative_tolerance),
            ("shortest_wavelength_m", self.shortest_wavelength_m),
            ("thesis_ramp_m", self.thesis_ramp_m),
        ];
        for (key, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("`{key}` must be positive, got {v}"));
            }
        }
        let [p1, p2, p3] = self.contact_points_tread_mm;
        if !(p1 < p2 && p2 < p3) {
            return Err(format!(
                "`contact_points_tread_mm` must increase from P1 to P3, got [{p1}, {p2}, {p3}]"
            ));
        }
        if !(self.lead_in_m >= 0.0 && self.lead_out_m >= 0.0) {
            return Err("`lead_in_m` and `lead_out_m` must not be negative".into());
        }
        if !(self.optimum_perturbation > 0.0 && self.optimum_perturbation <= 1e-6) {
            return Err(format!(
                "`optimum_perturbation` must lie in (0, 1e-6], a relative change without physical meaning, got {}",
                self.optimum_perturbation
            ));
        }
        Ok(())
    }
}

/// One simulation the residuals need, set up once for every evaluation.
struct Case {
    /// The campaign's run (`exp1`) it simulates, if any.
    experiment: Option<String>,
    thesis: Option<ThesisRun>,
    direction: Direction,
    mean_speed_m_s: f64,
    track: RunTrack,
    motion: Motion,
    duration_s: f64,
    /// `runs`: the measured samples of each bin (s, strain-gauge lateral force).
    bins: Vec<Bin>,
    /// The value the second-curve mean is held to (`thesis_table_6_2`), or compared
    /// with (`runs`: the run's own strain-gauge mean).
    measured_mean_n: Option<f64>,
}

struct Bin {
    s_m: Vec<f64>,
    gauges_n: Vec<f64>,
}

/// A simulation's instrumented-wheel lateral force along s (increasing), and what the
/// strain gauges would read of it.
struct Series {
    s_m: Vec<f64>,
    lateral_n: Vec<f64>,
    read_n: Vec<f64>,
}

/// What the strain gauges read of a contact at a point across the tread: gain times
/// the lateral force plus a share of the normal force, each linear between the bench's
/// P1, P2, P3 and held beyond them. From the bench's contact-point sweeps (a line of
/// the gauges' estimate against the load cell per point, its intercept over the
/// sweep's vertical load).
#[derive(Debug, Clone, PartialEq)]
struct GaugeReading {
    points_mm: [f64; 3],
    gain: [f64; 3],
    per_normal: [f64; 3],
}

impl GaugeReading {
    /// The gauges read the force itself.
    fn exact(points_mm: [f64; 3]) -> GaugeReading {
        GaugeReading {
            points_mm,
            gain: [1.0; 3],
            per_normal: [0.0; 3],
        }
    }

    fn from_bench(table: &Table, points_mm: [f64; 3]) -> Result<GaugeReading, StageError> {
        let point = table::str_column(table, "contact_point")?;
        let lateral = table::f64_column(table, "load_lateral_n")?;
        let vertical = table::f64_column(table, "load_vertical_n")?;
        let read = table::f64_column(table, "fy_gauges_n")?;
        let mut out = GaugeReading::exact(points_mm);
        for (k, name) in ["P1", "P2", "P3"].iter().enumerate() {
            let rows: Vec<usize> = (0..point.len()).filter(|&i| point[i] == *name).collect();
            let n = rows.len() as f64;
            let mean = |v: &[f64]| rows.iter().map(|&i| v[i]).sum::<f64>() / n;
            let (mx, my, mv) = (mean(&lateral), mean(&read), mean(&vertical));
            let sxx: f64 = rows.iter().map(|&i| (lateral[i] - mx).powi(2)).sum();
            let sxy: f64 = rows.iter().map(|&i| (lateral[i] - mx) * (read[i] - my)).sum();
            if rows.len() < 2 || sxx.is_nan() || sxx <= 0.0 || mv.is_nan() || mv.abs() <= 1.0 {
                return Err(StageError::Invalid {
                    artifact: table.source.clone(),
                    message: format!(
                        "contact point {name}: a line of fy_gauges_n against load_lateral_n needs two or more rows at different lateral loads under a vertical load, found {} rows",
                        rows.len()
                    ),
                });
            }
            let gain = sxy / sxx;
            out.gain[k] = gain;
            out.per_normal[k] = (my - gain * mx) / mv;
        }
        Ok(out)
    }

    fn read_n(&self, tread_mm: f64, lateral_n: f64, normal_n: f64) -> f64 {
        let p = &self.points_mm;
        let i = usize::from(tread_mm > p[1]);
        let w = ((tread_mm - p[i]) / (p[i + 1] - p[i])).clamp(0.0, 1.0);
        let at = |v: &[f64; 3]| v[i] * (1.0 - w) + v[i + 1] * w;
        at(&self.gain) * lateral_n + at(&self.per_normal) * normal_n
    }
}

/// Everything the cases share.
struct Setting<'a> {
    params: &'a Params,
    track: Track,
    rails: RailGrid,
    gauge_m: f64,
    core: (f64, f64),
    reading: GaugeReading,
}

const IDENTIFIED_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "model" => "reduced (thesis 5.2) or full_3d (thesis 5.3)",
    "target" => "runs (the campaign's measured runs along both curves) or thesis_table_6_2 (the six strain-gauge means of Table 6.2)",
    "parameter" => "the VehicleParams field fitted",
    "value" => "identified value, in `units`: one Gauss-Newton step from the descent's end on the ensemble's cost of its realisations there (the param optimum_step; without it or without realisations, the descent's end)",
    "ci_low" => "95 % interval (calibration.fit's interval_method), within the bounds from physics (lower, upper); null on a bound, for a singular Jacobian, or for a fit that found no descent from its start (calibration.fit's stop)",
    "ci_high" => "upper end of the interval",
    "units" => "units of value and interval (- for a ratio)",
    "standard_error" => "the interval's standard error, in `units`",
    "start" => "the simulation stages' default value (what an uncalibrated simulation runs at)",
    "descent_start" => "the value the descent started from: the best point of the start grid where the model has one, else the default",
    "descent_end" => "where the descent stopped, on member 0's realisation alone",
    "lower_bound" => "lower bound from physics",
    "upper_bound" => "upper bound from physics",
    "at_bound" => "the optimum lies on a bound: the data ask for a value beyond it",
];
const FIT_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "model" => "reduced or full_3d",
    "target" => "runs or thesis_table_6_2",
    "simulated_runs" => "runs simulated per evaluation",
    "residuals" => "residuals (runs: bins along the curves; thesis: Table 6.2 rows)",
    "cost_before_n2" => "1/2 sum of squared residuals at the start values",
    "cost_after_n2" => "1/2 sum of squared residuals at the descent's end (unweighted: the mean residual of the later half of its realisations, the one the ensemble's cost reads)",
    "rms_before_n" => "RMS residual at the start values",
    "rms_after_n" => "RMS residual at the descent's end (from cost_after_n2)",
    "iterations" => "Levenberg-Marquardt iterations",
    "simulations" => "simulations run (evaluations times runs)",
    "failed_evaluations" => "parameter points whose simulations failed (a trial step there was rejected and the fit went on; a difference there was taken one-sided)",
    "last_failure" => "why the last of them failed; null where none did",
    "residual_autocorrelation" => "lag-one autocorrelation of the residuals at the optimum, within runs",
    "effective_residuals" => "residuals counted for the intervals after the autocorrelation",
    "stop" => "why the fit stopped",
    "converged" => "whether that is convergence",
    "start_grid_points" => "points of the coarse start grid evaluated before the descent (0: the descent started from the stages' default)",
    "gradient_in_noise" => "largest |gradient / its noise| over the free params at the optimum (the noise from the scatter between runs, or rows): the optimum's test",
    "at_optimum" => "whether the gradient is within its noise (|.| <= 2): the point is an optimum to the cost's roughness, whatever the stop",
    "interval_method" => "how the 95 % intervals were formed",
    "optimum_realisations" => "realisations simulated at the descent's end, member 0 included (1: the descent's own alone)",
    "ensemble_step" => "whether the identified value is one Gauss-Newton step from the descent's end on the ensemble's cost, within the differences' span (the param optimum_step): the ensemble's linearised optimum, wherever the descent stopped",
    "chaos_share_of_curvature" => "largest share, over the directions of the free params, of the curvature J^T J that the realisations' chaos puts there (taken off for the intervals, at most 0.75 of any direction); null with one realisation",
];
const SURFACE_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "model" => "reduced or full_3d",
    "target" => "runs or thesis_table_6_2",
    "friction_coefficient" => "the grid point's friction coefficient",
    "flange_clearance_m" => "its flange clearance",
    "cost_n2" => "1/2 sum of squared residuals there; null where its simulations failed",
    "rms_n" => "RMS residual there; null likewise",
    "failure" => "why the point's simulations failed; null where they ran (one failed point does not cost the table)",
    "worst_forward_vs_thesis_simulation" => "largest |simulated / thesis simulation - 1| over the forward runs with a thesis row; null without one",
    "worst_backward_vs_thesis_simulation" => "the same over the backward runs",
];
const FIT_RUN_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "model" => "reduced or full_3d",
    "target" => "runs or thesis_table_6_2",
    "experiment" => "the campaign's run simulated (its measured speed); null where a thesis run has none and runs on the ramped profile",
    "direction" => "forward or backward",
    "mean_speed_m_s" => "the run's speed (measured mean, or the thesis's)",
    "second_curve_before_n" => "simulated second-curve mean lateral force on the instrumented wheel at the start values",
    "second_curve_after_n" => "the same at the optimum",
    "second_curve_read_after_n" => "at the optimum, as the campaign's strain gauges would read it (the bench's contact-point sensitivity; the force itself where read_as_gauges is off or there is no bench)",
    "measured_n" => "what it is held to or compared with: the run's strain-gauge mean (runs), Table 6.2's strain-gauge value (thesis)",
    "thesis_experiment" => "the thesis's run with this direction and speed; null where none matches",
    "thesis_simulation_n" => "its Table 6.2 simulation value",
    "thesis_strain_gauges_n" => "its Table 6.2 strain-gauge value",
];

impl Stage for Calibration {
    const KIND: &'static str = "calibration";
    const DOC: &'static str = "each model's friction coefficient and flange clearance, fitted to the measured runs and to Table 6.2";
    const MODULE: &'static str = "calibration.rs";
    const INPUTS: &'static [InputDecl] = &[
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
            many: true,
            optional: false,
            doc: "track_run@*.odometry (each run's measured speed)",
        },
        InputDecl {
            slot: "forces",
            many: true,
            optional: false,
            doc: "track_run@*.forces (the strain-gauge lateral force)",
        },
        InputDecl {
            slot: "summary",
            many: true,
            optional: false,
            doc: "track_run@*.summary (direction, speed, second-curve mean)",
        },
        InputDecl {
            slot: "contact_point",
            many: false,
            optional: true,
            doc: "bench_calibration.contact_point? (how the gauges' estimate moves with the contact point across the tread, thesis Fig. 3.28)",
        },
    ];
    const SUMMARY_OUTPUTS: &'static [&'static str] = &["identified", "fit", "fit_runs"];
    const OUTPUTS: &'static [OutputDecl] = &[
        OutputDecl {
            name: "identified",
            doc: "each model's fitted params per target, with 95 % intervals",
            columns: IDENTIFIED_COLUMNS,
        },
        OutputDecl {
            name: "fit",
            doc: "each fit's cost before and after, its iterations and simulations",
            columns: FIT_COLUMNS,
        },
        OutputDecl {
            name: "cost_surface",
            doc: "each fit's cost over the grid of `cost_surface_*` (empty without one)",
            columns: SURFACE_COLUMNS,
        },
        OutputDecl {
            name: "fit_runs",
            doc: "each fit's runs: the simulated second-curve mean before and after, beside what it is held to",
            columns: FIT_RUN_COLUMNS,
        },
    ];
    type Params = Params;

    fn canonicalize(params: Params) -> Result<Params, String> {
        params.check()?;
        Ok(params)
    }

    fn run(params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        params.check().map_err(|message| StageError::Invalid {
            artifact: "params of calibration".into(),
            message,
        })?;
        let (track, rails, gauge_m) = simulation_run::read_track_and_rails(inputs, params.shortest_wavelength_m)?;
        let core = match params.second_curve_s_m {
            Some([a, b]) => (a.min(b), a.max(b)),
            None => crate::track_tables::curve_core(&track, 1.0),
        };
        if !(core.0.is_finite() && core.1.is_finite()) {
            return Err(StageError::Invalid {
                artifact: inputs.one("horizontal")?.source.clone(),
                message: "the track has no left-hand curve: there is no second curve to calibrate on".into(),
            });
        }
        let reading = match inputs.optional("contact_point")? {
            Some(bench) if params.read_as_gauges => GaugeReading::from_bench(bench, params.contact_points_tread_mm)?,
            _ => GaugeReading::exact(params.contact_points_tread_mm),
        };
        let setting = Setting {
            params,
            track,
            rails,
            gauge_m,
            core,
            reading,
        };
        let measured = measured_runs(inputs)?;
        let mut out = StageOutput::default();
        let mut identified = IdentifiedRows::default();
        let mut fits = FitRows::default();
        let mut fit_runs = FitRunRows::default();
        let mut surface = SurfaceRows::default();
        for &target in &params.targets {
            let cases = match target {
                Target::Runs => runs_cases(&setting, &measured)?,
                Target::ThesisTable62 => thesis_cases(&setting, &measured)?,
            };
            if cases.is_empty() {
                out.summary.push(format!("{}: no measured runs to fit", target.name()));
                continue;
            }
            for &model in &params.models {
                let started = Instant::now();
                let fit = fit(&setting, model, target, &cases)?;
                let seconds = started.elapsed().as_secs_f64();
                out.summary.push(fit.line(params, seconds));
                identified.push(params, &fit);
                fits.push(&fit, cases.len());
                fit_runs.push(&fit, &cases);
                cost_surface(&setting, &fit, &cases, &mut surface)?;
            }
        }
        out.tables.insert("identified".into(), identified.frame()?);
        out.tables.insert("fit".into(), fits.frame()?);
        out.tables.insert("fit_runs".into(), fit_runs.frame()?);
        out.tables.insert("cost_surface".into(), surface.frame()?);
        Ok(out)
    }
}

/// A measured run from track_run's tables.
struct MeasuredRun<'a> {
    experiment: String,
    direction: Direction,
    mean_speed_m_s: f64,
    gauges_mean_n: Option<f64>,
    odometry: &'a Table,
    forces: &'a Table,
}

fn measured_runs(inputs: &Inputs) -> Result<Vec<MeasuredRun<'_>>, StageError> {
    let mut runs = Vec::new();
    for summary in inputs.many_or_none("summary") {
        table::require_rows(summary, 1)?;
        let experiment = table::str_column(summary, "experiment")?[0].clone();
        let direction = match table::str_column(summary, "direction")?[0].as_str() {
            "forward" => Direction::Forward,
            "backward" => Direction::Backward,
            other => {
                return Err(table::bad(
                    summary,
                    "direction",
                    0,
                    &format!("`{other}`: expected forward or backward"),
                ))
            }
        };
        let missing = |slot: &str| StageError::Invalid {
            artifact: format!("input slot `{slot}`"),
            message: format!("no table of experiment {experiment} beside its summary ({})", summary.source),
        };
        runs.push(MeasuredRun {
            direction,
            mean_speed_m_s: table::f64_column(summary, "mean_speed_m_s")?[0],
            gauges_mean_n: table::optional_f64_column(summary, "table_6_2_gauges_n")?[0],
            odometry: of_experiment(inputs.many_or_none("odometry"), &experiment).ok_or_else(|| missing("odometry"))?,
            forces: of_experiment(inputs.many_or_none("forces"), &experiment).ok_or_else(|| missing("forces"))?,
            experiment,
        });
    }
    Ok(runs)
}

/// A run on its stretch: the motion from where the front wheelset reaches
/// `entry_s_m` to where it passes `exit_s_m` (in its direction of travel), the track
/// as it sees it from there.
fn stretch(
    setting: &Setting,
    direction: Direction,
    front_start_s_m: f64,
    speed: &MeasuredSpeed,
    entry_s_m: f64,
    exit_s_m: f64,
) -> Option<(RunTrack, Motion, f64)> {
    let sign = direction.sign();
    let wheelbase = setting.params.vehicle.wheelbase_m;
    let from = (sign * (entry_s_m - front_start_s_m)).max(0.0);
    let to = sign * (exit_s_m - front_start_s_m);
    let (part, before) = speed.window(from, to)?;
    let rear_start = front_start_s_m - sign * wheelbase + sign * before;
    let mut track = RunTrack::new(
        &setting.track,
        setting.params.with_irregularities.then_some(&setting.rails),
        direction,
        rear_start,
        -0.05,
        part.distance_m() + wheelbase + 0.05,
        setting.params.track_step_m,
    );
    let duration = part.duration_s();
    let motion = Motion::Measured(std::sync::Arc::new(part));
    track.fade_in_rails(
        simulation_run::start_footprint_m(&motion, &setting.params.vehicle),
        setting.params.irregularity_run_in_m,
    );
    Some((track, motion, duration))
}

/// The stretch's entry and exit along the direction of travel: `lead_out_m` after
/// [from, to], and `lead_in_m` before it or, where that lies on a curve, `lead_in_m`
/// before that curve: a model starts from its static equilibrium at rest, which on a
/// curve's cant and curvature need not exist (seed 1's first curve, 8 m before the
/// second curve's core, left the reduced model's balance 2.4 m/s^2 short).
fn entry_exit(params: &Params, spans: &[(f64, f64, f64)], direction: Direction, from_m: f64, to_m: f64) -> (f64, f64) {
    let mut entry = match direction {
        Direction::Forward => from_m - params.lead_in_m,
        Direction::Backward => to_m + params.lead_in_m,
    };
    // spans are in track order and do not overlap: one pass against the direction of
    // travel (the last span first, going forward) moves the entry past every curve it
    // lands in
    let mut against_travel: Vec<&(f64, f64, f64)> = spans.iter().collect();
    if direction == Direction::Forward {
        against_travel.reverse();
    }
    for (a, b, _) in against_travel {
        if entry > *a && entry < *b {
            entry = match direction {
                Direction::Forward => a - params.lead_in_m,
                Direction::Backward => b + params.lead_in_m,
            };
        }
    }
    let exit = match direction {
        Direction::Forward => to_m + params.lead_out_m,
        Direction::Backward => from_m - params.lead_out_m,
    };
    (entry, exit)
}

fn runs_cases(setting: &Setting, measured: &[MeasuredRun]) -> Result<Vec<Case>, StageError> {
    let p = setting.params;
    let spans = crate::track_tables::curve_spans(&setting.track);
    let (Some(from), Some(to)) = (
        spans.iter().map(|s| s.0).reduce(f64::min),
        spans.iter().map(|s| s.1).reduce(f64::max),
    ) else {
        return Ok(Vec::new());
    };
    let mut cases = Vec::new();
    for run in measured {
        let f = run.forces;
        let s = table::f64_column(f, "s_m")?;
        let gauges = table::optional_f64_column(f, "lateral_gauges_n")?;
        let time = table::f64_column(f, "t_s")?;
        // moving samples only, as track_run's sections take them
        let (odo_t, odo_v) = (
            table::f64_column(run.odometry, "t_s")?,
            table::f64_column(run.odometry, "speed_m_s")?,
        );
        let speed_at = resample_linear(&odo_t, &odo_v, &time);
        let mut bins: Vec<Bin> = Vec::new();
        for &(a, b, _) in &spans {
            let count = ((b - a) / p.bin_length_m).ceil().max(1.0) as usize;
            let first = bins.len();
            bins.extend((0..count).map(|_| Bin {
                s_m: Vec::new(),
                gauges_n: Vec::new(),
            }));
            for i in 0..s.len() {
                if let (Some(g), true) = (gauges[i], s[i] >= a && s[i] < b && speed_at[i] > 0.05) {
                    let k = (((s[i] - a) / p.bin_length_m) as usize).min(count - 1);
                    bins[first + k].s_m.push(s[i]);
                    bins[first + k].gauges_n.push(g);
                }
            }
        }
        // a bin the run barely touched says little
        bins.retain(|b| b.s_m.len() >= 3);
        if bins.is_empty() {
            continue;
        }
        let (front_start, speed) = simulation_run::measured_speed(run.odometry, p.measured_speed_smoothing_s)?;
        let (entry, exit) = entry_exit(p, &spans, run.direction, from, to);
        let Some((track, motion, duration_s)) = stretch(setting, run.direction, front_start, &speed, entry, exit) else {
            continue;
        };
        cases.push(Case {
            experiment: Some(run.experiment.clone()),
            thesis: simulation_run::thesis_run(run.direction, run.mean_speed_m_s),
            direction: run.direction,
            mean_speed_m_s: run.mean_speed_m_s,
            track,
            motion,
            duration_s,
            bins,
            measured_mean_n: run.gauges_mean_n,
        });
    }
    Ok(cases)
}

/// The thesis's six runs: at the measured speed of the campaign's run closest in speed
/// with the same direction (within 0.1 m/s), else on the ramped profile.
fn thesis_cases(setting: &Setting, measured: &[MeasuredRun]) -> Result<Vec<Case>, StageError> {
    let p = setting.params;
    let spans = crate::track_tables::curve_spans(&setting.track);
    let mut cases = Vec::new();
    for thesis in THESIS_RUNS {
        let (entry, exit) = entry_exit(p, &spans, thesis.direction, setting.core.0, setting.core.1);
        let closest = measured
            .iter()
            .filter(|r| r.direction == thesis.direction && (r.mean_speed_m_s - thesis.mean_speed_m_s).abs() <= 0.1)
            .min_by(|a, b| {
                let d = |r: &MeasuredRun| (r.mean_speed_m_s - thesis.mean_speed_m_s).abs();
                d(a).total_cmp(&d(b))
            });
        let sign = thesis.direction.sign();
        let (experiment, front_start, speed) = match closest {
            Some(run) => {
                let (front_start, speed) = simulation_run::measured_speed(run.odometry, p.measured_speed_smoothing_s)?;
                (Some(run.experiment.clone()), front_start, speed)
            }
            None => {
                let [start, stop] = match thesis.direction {
                    Direction::Forward => p.forward_run_s_m,
                    Direction::Backward => p.backward_run_s_m,
                };
                let profile = SpeedProfile {
                    cruise_m_s: thesis.mean_speed_m_s,
                    ramp_up_m: p.thesis_ramp_m,
                    ramp_down_m: p.thesis_ramp_m,
                    distance_m: sign * (stop - start) - p.vehicle.wheelbase_m,
                };
                profile.check().map_err(|m| StageError::Invalid {
                    artifact: "params of calibration".into(),
                    message: format!("thesis experiment {}: {m}", thesis.experiment),
                })?;
                let speed = MeasuredSpeed::sampled(&profile, 1e-3).map_err(|m| StageError::Invalid {
                    artifact: "params of calibration".into(),
                    message: m,
                })?;
                (None, start + sign * p.vehicle.wheelbase_m, speed)
            }
        };
        let Some((track, motion, duration_s)) = stretch(setting, thesis.direction, front_start, &speed, entry, exit) else {
            return Err(StageError::Invalid {
                artifact: "params of calibration".into(),
                message: format!(
                    "thesis experiment {}: the run does not reach the second curve (s {:.2}..{:.2} m)",
                    thesis.experiment, setting.core.0, setting.core.1
                ),
            });
        };
        cases.push(Case {
            experiment,
            thesis: Some(thesis),
            direction: thesis.direction,
            mean_speed_m_s: thesis.mean_speed_m_s,
            track,
            motion,
            duration_s,
            bins: Vec::new(),
            measured_mean_n: Some(thesis.strain_gauges_n),
        });
    }
    Ok(cases)
}

fn simulate(setting: &Setting, model: Model, vehicle: &VehicleParams, case: &Case) -> Result<Series, String> {
    let integration = Integration {
        max_step_s: setting.params.max_step_s,
        relative_tolerance: Some(setting.params.relative_tolerance),
        output_step_s: 1.0 / setting.params.output_rate_hz,
    };
    let run = vehicle_models::run(
        model,
        vehicle,
        &case.track,
        case.motion.clone(),
        setting.gauge_m,
        case.duration_s,
        &integration,
    )
    .map_err(|e| e.to_string())?;
    let wheelbase = vehicle.wheelbase_m;
    // the instrumented wheel: front wheelset, vehicle left
    let mut rows: Vec<(f64, f64, f64)> = run
        .samples
        .iter()
        .map(|s| {
            let w = &s.wheels[1][0];
            (
                case.track.s_track(s.sigma_m + wheelbase),
                w.lateral_n,
                setting.reading.read_n(w.tread_position_m * 1e3, w.lateral_n, w.normal_n),
            )
        })
        .collect();
    if case.direction == Direction::Backward {
        rows.reverse();
    }
    Ok(Series {
        s_m: rows.iter().map(|r| r.0).collect(),
        lateral_n: rows.iter().map(|r| r.1).collect(),
        read_n: rows.iter().map(|r| r.2).collect(),
    })
}

impl Series {
    /// The mean of the force and of its reading over s in [from, to].
    fn means_between(&self, (from, to): (f64, f64)) -> Option<[f64; 2]> {
        let inside: Vec<usize> = (0..self.s_m.len()).filter(|&i| self.s_m[i] >= from && self.s_m[i] <= to).collect();
        let mean = |v: &[f64]| inside.iter().map(|&i| v[i]).sum::<f64>() / inside.len() as f64;
        (!inside.is_empty()).then(|| [mean(&self.lateral_n), mean(&self.read_n)])
    }
}

/// Per case, the second-curve mean of the force and of its reading.
type CaseMeans = Vec<Option<[f64; 2]>>;

/// One fit's result.
struct Fit {
    model: Model,
    target: Target,
    report: lsq::Report,
    /// Per case: the second-curve mean (the force, and as the gauges read it) at the
    /// start values and at the optimum.
    before_n: CaseMeans,
    after_n: CaseMeans,
    simulations: usize,
    autocorrelation: f64,
    effective_residuals: f64,
    /// Per parameter: (standard error, 95 % half-width), NaN where the Jacobian is
    /// singular.
    intervals: Vec<(f64, f64)>,
    /// How the intervals were formed (the larger of the two ways, for the runs).
    interval_method: String,
    /// Per free parameter, the cost's gradient at the optimum over its noise.
    gradient_z: Vec<f64>,
    at_optimum: bool,
    /// The stages' default params and the cost there: the descent may start elsewhere
    /// (`start_grid_models`).
    default_start: Vec<f64>,
    default_cost: f64,
    descent_start_point: Vec<f64>,
    /// Points of the start grid evaluated (0 without one).
    grid_points: usize,
    /// Where the descent stopped, and the identified value: with `optimum_step` one
    /// Gauss-Newton step from there on the ensemble's cost, else the same.
    descent_end: Vec<f64>,
    identified: Vec<f64>,
    /// Realisations at the descent's end behind the residuals, member 0 included.
    realisations: usize,
    /// The largest share, over the directions of the free params, of the cost's
    /// curvature J^T J that is the realisations' chaos; None with one realisation.
    chaos_share: Option<f64>,
    /// Whether `identified` is the step on the ensemble's cost, within the span.
    stepped: bool,
}

/// The vehicle at a point of the fitted params.
fn vehicle_at(params: &Params, point: &[f64]) -> VehicleParams {
    let mut v = params.vehicle.clone();
    for (param, value) in params.parameters.iter().zip(point) {
        param.set(&mut v, *value);
    }
    v
}

/// The residuals, and each case's second-curve means, at each of `points`: every
/// (point, case) simulation in parallel, the longest runs first so that the last
/// task of a batch is a short one.
fn evaluate(
    setting: &Setting,
    model: Model,
    target: Target,
    cases: &[Case],
    points: &[Vec<f64>],
) -> Vec<Result<(Vec<f64>, CaseMeans), String>> {
    let vehicles: Vec<VehicleParams> = points.iter().map(|x| vehicle_at(setting.params, x)).collect();
    evaluate_vehicles(setting, model, target, cases, &vehicles)
}

/// `evaluate` for vehicles given whole (the members at an optimum).
fn evaluate_vehicles(
    setting: &Setting,
    model: Model,
    target: Target,
    cases: &[Case],
    vehicles: &[VehicleParams],
) -> Vec<Result<(Vec<f64>, CaseMeans), String>> {
    let mut order: Vec<usize> = (0..cases.len()).collect();
    order.sort_by(|a, b| cases[*b].duration_s.total_cmp(&cases[*a].duration_s));
    let tasks: Vec<(usize, usize)> = (0..vehicles.len()).flat_map(|k| order.iter().map(move |&c| (k, c))).collect();
    let series = crate::parallel::map(&tasks, |&(k, c)| simulate(setting, model, &vehicles[k], &cases[c]));
    let mut per_point: Vec<Vec<Option<Result<Series, String>>>> =
        vehicles.iter().map(|_| (0..cases.len()).map(|_| None).collect()).collect();
    for (&(k, c), s) in tasks.iter().zip(series) {
        per_point[k][c] = Some(s);
    }
    per_point
        .into_iter()
        .map(|runs| {
            let mut r = Vec::new();
            let mut means = Vec::new();
            for (case, series) in cases.iter().zip(runs) {
                let series = series
                    .unwrap_or_else(|| Err("not simulated".into()))
                    .map_err(|e| format!("{}: {e}", case.experiment.as_deref().unwrap_or("a thesis run")))?;
                let mean = series.means_between(setting.core);
                means.push(mean);
                match target {
                    Target::Runs => {
                        for bin in &case.bins {
                            let sim = resample_linear(&series.s_m, &series.read_n, &bin.s_m);
                            let d: f64 = sim.iter().zip(&bin.gauges_n).map(|(a, b)| a - b).sum::<f64>();
                            r.push(d / bin.s_m.len() as f64);
                        }
                    }
                    // the force itself: the thesis's gauges, on their own bench, are
                    // not the campaign's
                    Target::ThesisTable62 => {
                        let [force, _] = mean.ok_or("the simulation does not reach the second curve")?;
                        r.push(force - case.measured_mean_n.unwrap_or(f64::NAN));
                    }
                }
            }
            Ok((r, means))
        })
        .collect()
}

/// Every combination of per-param values: a param without values takes `otherwise`'s.
fn grid_points(params: &Params, values: impl Fn(Parameter) -> Vec<f64>, otherwise: &[f64]) -> Vec<Vec<f64>> {
    let mut points: Vec<Vec<f64>> = vec![Vec::new()];
    for (j, x) in params.parameters.iter().enumerate() {
        let values = match values(*x) {
            v if v.is_empty() => vec![otherwise[j]],
            v => v,
        };
        points = points
            .into_iter()
            .flat_map(|point| {
                values.iter().map(move |v| {
                    let mut q = point.clone();
                    q.push(*v);
                    q
                })
            })
            .collect();
    }
    points
}

fn fit(setting: &Setting, model: Model, target: Target, cases: &[Case]) -> Result<Fit, StageError> {
    let p = setting.params;
    let parameters = &p.parameters;
    // per evaluated point, each case's second-curve mean: read back for the start
    // and the optimum
    let mut means: Vec<(Vec<f64>, CaseMeans)> = Vec::new();
    let mut simulations = 0usize;
    let default_start: Vec<f64> = parameters.iter().map(|x| x.get(&p.vehicle)).collect();
    // a coarse grid first where asked: the descent starts from its best point (the
    // default start among the grid's points, so that it can win)
    let mut grid_costs: Vec<(Vec<f64>, f64)> = Vec::new();
    let start = if p.start_grid_models.contains(&model) {
        // the grid's values inside the bounds only (the bounds may be narrowed alone)
        let inside = |x: Parameter| {
            let [lo, hi] = p.bounds(x);
            p.start_grid_values(x).iter().copied().filter(|v| (lo..=hi).contains(v)).collect()
        };
        let mut points = grid_points(p, inside, &default_start);
        if !points.contains(&default_start) {
            points.push(default_start.clone());
        }
        simulations += points.len() * cases.len();
        for (point, result) in points.iter().zip(evaluate(setting, model, target, cases, &points)) {
            if let Ok((r, m)) = result {
                means.push((point.clone(), m));
                grid_costs.push((point.clone(), 0.5 * r.iter().map(|x| x * x).sum::<f64>()));
            }
        }
        grid_costs
            .iter()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or_else(|| default_start.clone(), |(q, _)| q.clone())
    } else {
        default_start.clone()
    };
    let residuals = |points: &[Vec<f64>]| -> Vec<Result<Vec<f64>, String>> {
        simulations += points.len() * cases.len();
        evaluate(setting, model, target, cases, points)
            .into_iter()
            .zip(points)
            .map(|(result, point)| {
                result.map(|(r, m)| {
                    means.push((point.clone(), m));
                    r
                })
            })
            .collect()
    };
    let typical: Vec<f64> = parameters.iter().map(|x| x.typical()).collect();
    let opts = lsq::Options {
        max_iterations: p.max_iterations,
        gradient_tolerance: 1e-12,
        step_tolerance: p.step_tolerance,
        cost_tolerance: p.cost_tolerance,
        bounds: Some(parameters.iter().map(|x| p.bounds(*x)).collect()),
        difference_steps: Some(parameters.iter().map(|x| p.step(*x)).collect()),
        one_sided_differences: true,
        jacobian_at_solution: true,
    };
    let mut report = lsq::minimise_batched(residuals, &start, &typical, &opts)
        .map_err(|e| StageError::Numerical(format!("calibration of the {} model on {}: {e}", model.name(), target.name())))?;
    let means_at = |x: &[f64]| {
        means
            .iter()
            .find(|(q, _)| q.as_slice() == x)
            .map_or_else(|| vec![None; cases.len()], |(_, m)| m.clone())
    };
    let before_n = means_at(&default_start);
    let mut after_n = means_at(&report.params);
    // the descent's end in other realisations: the ensemble's cost there, each residual
    // weighted by its chaos (docs/conventions.md 8)
    let descent_end = report.params.clone();
    let at_end = optimum_members(setting, model, target, cases, &report, &after_n);
    simulations += at_end.simulated;
    let realisations = at_end.residuals.len();
    let steps: Vec<f64> = parameters.iter().map(|x| p.step(*x)).collect();
    if realisations > 1 {
        ensemble_cost(&mut report, &at_end.residuals, &steps);
        after_n = at_end.mean_case_means.clone();
    }
    let default_cost = grid_costs
        .iter()
        .find(|(q, _)| *q == default_start)
        .map_or(report.initial_cost, |(_, c)| *c);
    // the residuals' lag-one autocorrelation within runs (the thesis's six rows are
    // independent runs)
    let autocorrelation = match target {
        Target::Runs => {
            let (mut num, mut den, mut at) = (0.0, 0.0, 0usize);
            for case in cases {
                let r = &report.residuals[at..at + case.bins.len()];
                num += r.windows(2).map(|w| w[0] * w[1]).sum::<f64>();
                den += r.iter().map(|x| x * x).sum::<f64>();
                at += case.bins.len();
            }
            if den > 0.0 {
                (num / den).clamp(0.0, 0.95)
            } else {
                0.0
            }
        }
        Target::ThesisTable62 => 0.0,
    };
    let inflation = (1.0 + autocorrelation) / (1.0 - autocorrelation);
    let m = report.residual_count as f64;
    let effective_residuals = m / inflation;
    // a parameter on its bound has no interval: the data ask for a value beyond it
    let free: Vec<usize> = (0..parameters.len())
        .filter(|&j| {
            let [lo, hi] = p.bounds(parameters[j]);
            let v = report.params[j];
            v > lo && v < hi
        })
        .collect();
    // each residual's run: the runs are the independent units (each its own chaotic
    // realisation, its own speed and direction); the bins of one run are not
    let cluster: Vec<usize> = cases
        .iter()
        .enumerate()
        .flat_map(|(c, case)| {
            let count = match target {
                Target::Runs => case.bins.len(),
                Target::ThesisTable62 => 1,
            };
            std::iter::repeat_n(c, count)
        })
        .collect();
    // the chaos's largest share of the curvature the differences show
    let chaos_share = report.noise_share(&free);
    let gradient_z = report.gradient_in_noise(&cluster, &free).unwrap_or_default();
    // the optimum's test at the descent's end: the cost's gradient within its noise (a
    // rough cost's pit included); a fit that stopped at its start and fails it has an
    // optimum only through the step below
    let at_optimum = !gradient_z.is_empty() && gradient_z.iter().all(|z| z.abs() <= OPTIMUM_GRADIENT_Z);
    // with `optimum_step`, one Gauss-Newton step on the ensemble's cost from the
    // descent's end, within the differences' span: beyond it the Jacobian
    // extrapolates (the whole step shortened alike, and the point no optimum)
    let step = (p.optimum_step && realisations > 1)
        .then(|| report.gauss_newton_step(&report.residuals, &free))
        .flatten()
        .map(|d| {
            let reach = free.iter().enumerate().map(|(k, &j)| d[k].abs() / steps[j]).fold(0.0, f64::max);
            (d, reach)
        });
    let mut identified = descent_end.clone();
    if let Some((d, reach)) = &step {
        let scale = if *reach > 1.0 { 1.0 / reach } else { 1.0 };
        for (k, &j) in free.iter().enumerate() {
            let [lo, hi] = p.bounds(parameters[j]);
            identified[j] = (descent_end[j] + scale * d[k]).clamp(lo, hi);
        }
    }
    // a step within the span reaches the linearised optimum, wherever the descent
    // stopped; a descent that never left its start and fails the optimum's test has
    // found none otherwise
    let stepped_to_optimum = step.as_ref().is_some_and(|(_, reach)| *reach <= 1.0);
    let covariance = match (report.stop, at_optimum || stepped_to_optimum) {
        (lsq::Stop::NoDescent, false) => None,
        _ => report.covariance_of(&free, inflation),
    };
    // the runs' intervals: the larger of the bins' AR(1) variance and the scatter
    // between the runs (cluster-robust, Student's t on runs - 1), which holds the
    // chaotic realisation of each run and the biases that differ from run to run
    let clustered = match (target, &covariance) {
        (Target::Runs, Some(_)) => report.covariance_clustered(&cluster, &free),
        _ => None,
    };
    let runs = cases.len();
    let dof = (effective_residuals.floor() as usize).saturating_sub(free.len()).max(1);
    let t = lsq::student_t_quantile(0.95, dof);
    let t_runs = lsq::student_t_quantile(0.95, runs.saturating_sub(1).max(1));
    let mut interval_method = match (&covariance, target) {
        (None, _) => "none".to_owned(),
        (Some(_), Target::ThesisTable62) => "Jacobian, s^2 (J^T J)^-1, Student's t on rows - params".to_owned(),
        (Some(_), Target::Runs) => "Jacobian with the bins' AR(1) autocorrelation".to_owned(),
    };
    let intervals: Vec<(f64, f64)> = (0..parameters.len())
        .map(|j| match (&covariance, free.iter().position(|&f| f == j)) {
            (Some(c), Some(k)) => {
                let se = c[(k, k)].sqrt();
                match &clustered {
                    Some(cr) if cr[(k, k)].sqrt() * t_runs > se * t => {
                        interval_method = format!(
                            "between the {runs} runs (cluster-robust, Student's t on {} degrees of freedom)",
                            runs - 1
                        );
                        let se = cr[(k, k)].sqrt();
                        (se, t_runs * se)
                    }
                    _ => (se, t * se),
                }
            }
            _ => (f64::NAN, f64::NAN),
        })
        .collect();
    if covariance.is_some() && realisations > 1 {
        interval_method = format!(
            "{interval_method}, on the ensemble's cost of {realisations} realisations at the descent's end (each residual weighted by its chaos)"
        );
    }
    Ok(Fit {
        model,
        target,
        report,
        before_n,
        after_n,
        simulations,
        autocorrelation,
        effective_residuals,
        intervals,
        interval_method,
        gradient_z,
        at_optimum,
        default_start,
        default_cost,
        descent_start_point: start,
        grid_points: grid_costs.len(),
        descent_end,
        identified,
        realisations,
        chaos_share,
        stepped: stepped_to_optimum,
    })
}

/// The realisations at a descent's end: member 0 (the descent's own residuals and
/// means) and `optimum_members` more, each at the friction times 1 + the perturbation
/// times its seeded draw. A member whose simulations fail is left out.
struct AtOptimum {
    residuals: Vec<Vec<f64>>,
    mean_case_means: CaseMeans,
    simulated: usize,
}

fn optimum_members(
    setting: &Setting,
    model: Model,
    target: Target,
    cases: &[Case],
    report: &lsq::Report,
    own_means: &CaseMeans,
) -> AtOptimum {
    let p = setting.params;
    let id = format!("calibration {} {}", model.name(), target.name());
    let vehicles: Vec<VehicleParams> = (1..=p.optimum_members)
        .map(|k| {
            let mut v = vehicle_at(p, &report.params);
            v.friction_coefficient *= 1.0 + p.optimum_perturbation * crate::models::ensemble::member_draw(&id, k);
            v
        })
        .collect();
    let mut residuals = vec![report.residuals.clone()];
    let mut means = vec![own_means.clone()];
    for (r, m) in evaluate_vehicles(setting, model, target, cases, &vehicles).into_iter().flatten() {
        if r.len() == report.residuals.len() {
            residuals.push(r);
            means.push(m);
        }
    }
    // a case's mean over the members that reached the second curve
    let mean_case_means = (0..cases.len())
        .map(|c| {
            let reached: Vec<[f64; 2]> = means.iter().filter_map(|m| m.get(c).copied().flatten()).collect();
            (!reached.is_empty()).then(|| {
                let k = reached.len() as f64;
                [
                    reached.iter().map(|v| v[0]).sum::<f64>() / k,
                    reached.iter().map(|v| v[1]).sum::<f64>() / k,
                ]
            })
        })
        .collect();
    AtOptimum {
        residuals,
        mean_case_means,
        simulated: vehicles.len() * cases.len(),
    }
}

/// The ensemble's cost at a descent's end, from its realisations there (member 0 the
/// descent's own, the base of the Jacobian's differences): `report`'s Jacobian and
/// residuals become those of the cost
///   1/2 sum_i w_i rbar_i^2,   w_i = 1 / (s^2 + var_i (1 + 1/n)),
/// and its `jacobian_noise` the chaos the differences still carry (docs/conventions.md 8).
/// The realisations are split in two halves, so that the chaos of the one does not bias
/// the other: the first half's mean is the differences' base (each column rebased from
/// member 0 onto it), the second half's mean (n realisations) is rbar. var_i is the
/// residual's variance between all the realisations: a bin where a flange contact
/// starts or ends scatters by several newtons from one realisation to the next, in the
/// model as in the measured run (one realisation of the same flange), and says little
/// about the params; s^2 is what the residuals scatter beyond the chaos (at least a tenth
/// of their mean square). `report.cost` stays the unweighted cost of rbar. The weights
/// and D come from the same few realisations, so D is a little short (a bin whose
/// variance they overestimate weighs less), and the step with it: by a few % of its
/// length (the unit test below).
fn ensemble_cost(report: &mut lsq::Report, realisations: &[Vec<f64>], steps: &[f64]) {
    let count = realisations.len();
    let m = report.residuals.len();
    if count < 2 || !report.jacobian_at_params || report.jacobian.nrows() != m || steps.len() != report.jacobian.ncols() {
        return;
    }
    let mean_of = |members: &[Vec<f64>]| -> Vec<f64> {
        let n = members.len() as f64;
        (0..m).map(|i| members.iter().map(|r| r[i]).sum::<f64>() / n).collect()
    };
    let (base_half, later_half) = realisations.split_at(count / 2);
    let (base, later) = (mean_of(base_half), mean_of(later_half));
    let all = mean_of(realisations);
    let variances: Vec<f64> = (0..m)
        .map(|i| realisations.iter().map(|r| (r[i] - all[i]).powi(2)).sum::<f64>() / (count - 1) as f64)
        .collect();
    let later_count = later_half.len() as f64;
    let chaos: Vec<f64> = variances.iter().map(|v| v * (1.0 + 1.0 / later_count)).collect();
    let mean_square = later.iter().map(|r| r * r).sum::<f64>() / m as f64;
    let beyond = (mean_square - chaos.iter().sum::<f64>() / m as f64).max(0.1 * mean_square);
    let raw: Vec<f64> = chaos
        .iter()
        .map(|c| if beyond + c > 0.0 { 1.0 / (beyond + c) } else { 1.0 })
        .collect();
    // weights of mean 1: the residuals keep their units' scale
    let scale = m as f64 / raw.iter().sum::<f64>();
    let weights: Vec<f64> = raw.iter().map(|w| w * scale).collect();
    let member_0 = &realisations[0];
    for i in 0..m {
        let root = weights[i].sqrt();
        for (k, h) in steps.iter().enumerate() {
            report.jacobian[(i, k)] = root * (report.jacobian[(i, k)] + (member_0[i] - base[i]) / h);
        }
    }
    report.cost = 0.5 * later.iter().map(|r| r * r).sum::<f64>();
    report.residuals = later.iter().zip(&weights).map(|(r, w)| r * w.sqrt()).collect();
    let weighted: Vec<f64> = variances.iter().zip(&weights).map(|(v, w)| v * w).collect();
    report.jacobian_noise = Some(lsq::Report::difference_noise(&weighted, steps, base_half.len()));
}

/// The gradient of a fit's cost counts as within its noise up to this many of its
/// standard deviations (about 95 %).
const OPTIMUM_GRADIENT_Z: f64 = 2.0;

/// The fit's cost over the grid of `cost_surface_*`, and how far each direction's
/// runs lie from the thesis's simulation there.
fn cost_surface(setting: &Setting, fit: &Fit, cases: &[Case], rows: &mut SurfaceRows) -> Result<(), StageError> {
    let p = setting.params;
    if p.parameters.iter().all(|x| p.surface_values(*x).is_empty()) {
        return Ok(());
    }
    // a fitted param without values is held at its optimum
    let points = grid_points(p, |x| p.surface_values(x).to_vec(), &fit.identified);
    let results = evaluate(setting, fit.model, fit.target, cases, &points);
    for (point, result) in points.iter().zip(results) {
        let v = vehicle_at(p, point);
        rows.model.push(fit.model.name().into());
        rows.target.push(fit.target.name().into());
        rows.friction.push(v.friction_coefficient);
        rows.clearance.push(v.flange_clearance_m);
        let (r, means) = match result {
            Ok(ok) => ok,
            // a grid point the model cannot run (a wheel lifting at a corner of the grid)
            // is a row that says so; the rest of the surface stands
            Err(e) => {
                rows.cost.push(None);
                rows.rms.push(None);
                rows.worst[0].push(None);
                rows.worst[1].push(None);
                rows.failure.push(Some(e));
                continue;
            }
        };
        let cost = 0.5 * r.iter().map(|x| x * x).sum::<f64>();
        let worst = |direction: Direction| {
            cases
                .iter()
                .zip(&means)
                .filter(|(c, _)| c.direction == direction)
                .filter_map(|(c, m)| Some((m.as_ref()?[0] / c.thesis?.simulation_n - 1.0).abs()))
                .reduce(f64::max)
        };
        rows.cost.push(Some(cost));
        rows.rms.push(Some((2.0 * cost / r.len().max(1) as f64).sqrt()));
        rows.worst[0].push(worst(Direction::Forward));
        rows.worst[1].push(worst(Direction::Backward));
        rows.failure.push(None);
    }
    Ok(())
}

#[derive(Default)]
struct SurfaceRows {
    model: Vec<String>,
    target: Vec<String>,
    friction: Vec<f64>,
    clearance: Vec<f64>,
    cost: Vec<Option<f64>>,
    rms: Vec<Option<f64>>,
    worst: [Vec<Option<f64>>; 2],
    failure: Vec<Option<String>>,
}

impl SurfaceRows {
    fn frame(self) -> Result<polars_core::prelude::DataFrame, StageError> {
        let [forward, backward] = self.worst;
        table::frame(vec![
            strs("model", self.model),
            strs("target", self.target),
            f64s("friction_coefficient", self.friction),
            f64s("flange_clearance_m", self.clearance),
            optional_f64s("cost_n2", self.cost),
            optional_f64s("rms_n", self.rms),
            optional_f64s("worst_forward_vs_thesis_simulation", forward),
            optional_f64s("worst_backward_vs_thesis_simulation", backward),
            optional_strs("failure", self.failure),
        ])
    }
}

impl Fit {
    /// Where the descent of parameter `j` started.
    fn descent_start(&self, j: usize) -> f64 {
        // the report keeps no start; the grid's best is the lowest-cost grid point
        self.descent_start_point.get(j).copied().unwrap_or(self.default_start[j])
    }

    fn rms(&self, cost: f64) -> f64 {
        (2.0 * cost / self.report.residual_count.max(1) as f64).sqrt()
    }

    fn line(&self, params: &Params, seconds: f64) -> String {
        let values: Vec<String> = params
            .parameters
            .iter()
            .zip(&self.identified)
            .zip(&self.intervals)
            .map(|((param, v), (_, half))| match param {
                Parameter::FrictionCoefficient => format!("mu {v:.3} +- {half:.3}"),
                Parameter::FlangeClearanceM => format!("flange clearance {:.2} +- {:.2} mm", v * 1e3, half * 1e3),
            })
            .collect();
        let grid = if self.grid_points > 0 {
            format!("from the best of a start grid of {} points, ", self.grid_points)
        } else {
            String::new()
        };
        format!(
            "{} model on {}: {}; RMS {:.2} -> {:.2} N; {grid}{} iterations, {} simulations in {seconds:.1} s ({:.2} s each over the threads; {} realisations at the end{}; {}; {}; intervals {})",
            self.model.name(),
            self.target.name(),
            values.join(", "),
            self.rms(self.default_cost),
            self.rms(self.report.cost),
            self.report.iterations,
            self.simulations,
            seconds / self.simulations.max(1) as f64,
            self.realisations,
            self.chaos_share.map_or_else(String::new, |c| format!(", chaos {:.0} % of the curvature", 100.0 * c)),
            self.report.stop.name(),
            if self.at_optimum {
                "gradient within its noise"
            } else {
                "gradient beyond its noise: the runs push one way"
            },
            self.interval_method
        )
    }
}

/// Null where a value is unknown (the interval of a param on its bound, of a singular
/// Jacobian, or of a fit that found no descent).
fn finite(v: Vec<f64>) -> Vec<Option<f64>> {
    v.into_iter().map(|x| x.is_finite().then_some(x)).collect()
}

#[derive(Default)]
struct IdentifiedRows {
    model: Vec<String>,
    target: Vec<String>,
    parameter: Vec<String>,
    value: Vec<f64>,
    ci_low: Vec<f64>,
    ci_high: Vec<f64>,
    units: Vec<String>,
    standard_error: Vec<f64>,
    start: Vec<f64>,
    descent_start: Vec<f64>,
    descent_end: Vec<f64>,
    lower: Vec<f64>,
    upper: Vec<f64>,
    at_bound: Vec<bool>,
}

impl IdentifiedRows {
    fn push(&mut self, params: &Params, fit: &Fit) {
        for (j, param) in params.parameters.iter().enumerate() {
            let v = fit.identified[j];
            let (se, half) = fit.intervals[j];
            let [lo, hi] = params.bounds(*param);
            self.model.push(fit.model.name().into());
            self.target.push(fit.target.name().into());
            self.parameter.push(param.name().into());
            self.value.push(v);
            // the interval stays inside the bounds from physics: a flat cost can stretch
            // it past them (the reduced model's Table 6.2 clearance reached -1 mm), where
            // no value is possible
            let (low, high) = if half.is_finite() {
                ((v - half).max(lo), (v + half).min(hi))
            } else {
                (f64::NAN, f64::NAN)
            };
            self.ci_low.push(low);
            self.ci_high.push(high);
            self.units.push(param.units().into());
            self.standard_error.push(se);
            self.start.push(param.get(&params.vehicle));
            self.descent_start.push(fit.descent_start(j));
            self.descent_end.push(fit.descent_end[j]);
            self.lower.push(lo);
            self.upper.push(hi);
            self.at_bound.push(v <= lo || v >= hi);
        }
    }

    fn frame(self) -> Result<polars_core::prelude::DataFrame, StageError> {
        table::frame(vec![
            strs("model", self.model),
            strs("target", self.target),
            strs("parameter", self.parameter),
            f64s("value", self.value),
            optional_f64s("ci_low", finite(self.ci_low)),
            optional_f64s("ci_high", finite(self.ci_high)),
            strs("units", self.units),
            optional_f64s("standard_error", finite(self.standard_error)),
            f64s("start", self.start),
            f64s("descent_start", self.descent_start),
            f64s("descent_end", self.descent_end),
            f64s("lower_bound", self.lower),
            f64s("upper_bound", self.upper),
            bools("at_bound", self.at_bound),
        ])
    }
}

#[derive(Default)]
struct FitRows {
    model: Vec<String>,
    target: Vec<String>,
    runs: Vec<i64>,
    residuals: Vec<i64>,
    cost: [Vec<f64>; 2],
    rms: [Vec<f64>; 2],
    iterations: Vec<i64>,
    simulations: Vec<i64>,
    failed: Vec<i64>,
    last_failure: Vec<Option<String>>,
    autocorrelation: Vec<f64>,
    effective: Vec<f64>,
    stop: Vec<String>,
    converged: Vec<bool>,
    grid_points: Vec<i64>,
    gradient_z: Vec<Option<f64>>,
    at_optimum: Vec<bool>,
    interval_method: Vec<String>,
    realisations: Vec<i64>,
    stepped: Vec<bool>,
    chaos_share: Vec<Option<f64>>,
}

impl FitRows {
    fn push(&mut self, fit: &Fit, runs: usize) {
        self.model.push(fit.model.name().into());
        self.target.push(fit.target.name().into());
        self.runs.push(runs as i64);
        self.residuals.push(fit.report.residual_count as i64);
        self.cost[0].push(fit.default_cost);
        self.cost[1].push(fit.report.cost);
        self.rms[0].push(fit.rms(fit.default_cost));
        self.rms[1].push(fit.rms(fit.report.cost));
        self.iterations.push(fit.report.iterations as i64);
        self.simulations.push(fit.simulations as i64);
        self.failed.push(fit.report.failed_evaluations as i64);
        self.last_failure.push(fit.report.last_failure.clone());
        self.autocorrelation.push(fit.autocorrelation);
        self.effective.push(fit.effective_residuals);
        self.stop.push(fit.report.stop.name().into());
        self.converged.push(fit.report.stop.converged());
        self.grid_points.push(fit.grid_points as i64);
        self.gradient_z.push(fit.gradient_z.iter().map(|z| z.abs()).reduce(f64::max));
        self.at_optimum.push(fit.at_optimum);
        self.interval_method.push(fit.interval_method.clone());
        self.realisations.push(fit.realisations as i64);
        self.stepped.push(fit.stepped);
        self.chaos_share.push(fit.chaos_share);
    }

    fn frame(self) -> Result<polars_core::prelude::DataFrame, StageError> {
        let [cost_before, cost_after] = self.cost;
        let [rms_before, rms_after] = self.rms;
        table::frame(vec![
            strs("model", self.model),
            strs("target", self.target),
            i64s("simulated_runs", self.runs),
            i64s("residuals", self.residuals),
            f64s("cost_before_n2", cost_before),
            f64s("cost_after_n2", cost_after),
            f64s("rms_before_n", rms_before),
            f64s("rms_after_n", rms_after),
            i64s("iterations", self.iterations),
            i64s("simulations", self.simulations),
            i64s("failed_evaluations", self.failed),
            optional_strs("last_failure", self.last_failure),
            f64s("residual_autocorrelation", self.autocorrelation),
            f64s("effective_residuals", self.effective),
            strs("stop", self.stop),
            bools("converged", self.converged),
            i64s("start_grid_points", self.grid_points),
            optional_f64s("gradient_in_noise", self.gradient_z),
            bools("at_optimum", self.at_optimum),
            strs("interval_method", self.interval_method),
            i64s("optimum_realisations", self.realisations),
            bools("ensemble_step", self.stepped),
            optional_f64s("chaos_share_of_curvature", self.chaos_share),
        ])
    }
}

#[derive(Default)]
struct FitRunRows {
    model: Vec<String>,
    target: Vec<String>,
    experiment: Vec<Option<String>>,
    direction: Vec<String>,
    speed: Vec<f64>,
    before: Vec<Option<f64>>,
    after: Vec<Option<f64>>,
    read_after: Vec<Option<f64>>,
    measured: Vec<Option<f64>>,
    thesis_experiment: Vec<Option<i64>>,
    thesis_simulation: Vec<Option<f64>>,
    thesis_gauges: Vec<Option<f64>>,
}

impl FitRunRows {
    fn push(&mut self, fit: &Fit, cases: &[Case]) {
        for (c, case) in cases.iter().enumerate() {
            self.model.push(fit.model.name().into());
            self.target.push(fit.target.name().into());
            self.experiment.push(case.experiment.clone());
            self.direction.push(case.direction.name().into());
            self.speed.push(case.mean_speed_m_s);
            self.before.push(fit.before_n[c].map(|m| m[0]));
            self.after.push(fit.after_n[c].map(|m| m[0]));
            self.read_after.push(fit.after_n[c].map(|m| m[1]));
            self.measured.push(case.measured_mean_n);
            self.thesis_experiment.push(case.thesis.map(|t| i64::from(t.experiment)));
            self.thesis_simulation.push(case.thesis.map(|t| t.simulation_n));
            self.thesis_gauges.push(case.thesis.map(|t| t.strain_gauges_n));
        }
    }

    fn frame(self) -> Result<polars_core::prelude::DataFrame, StageError> {
        table::frame(vec![
            strs("model", self.model),
            strs("target", self.target),
            optional_strs("experiment", self.experiment),
            strs("direction", self.direction),
            f64s("mean_speed_m_s", self.speed),
            optional_f64s("second_curve_before_n", self.before),
            optional_f64s("second_curve_after_n", self.after),
            optional_f64s("second_curve_read_after_n", self.read_after),
            optional_f64s("measured_n", self.measured),
            optional_i64s("thesis_experiment", self.thesis_experiment),
            optional_f64s("thesis_simulation_n", self.thesis_simulation),
            optional_f64s("thesis_strain_gauges_n", self.thesis_gauges),
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::Table;
    use crate::simulation_run::tests::{inputs, params as run_params};

    /// A run "measured" by the reduced model itself at `friction`: the test track's
    /// odometry, gauges and summary as track_run writes them.
    fn measured_inputs(friction: f64) -> Inputs {
        let mut inputs = inputs();
        let mut run = run_params(Direction::Forward);
        run.vehicle.friction_coefficient = friction;
        run.output_rate_hz = 200.0;
        run.ensemble_members = 1;
        let out = <crate::simulation::Simulation as Stage>::run(&run, &inputs).unwrap();
        let f = &out.tables["forces"];
        let t = Table {
            source: "simulation@t.forces".into(),
            frame: f.clone(),
        };
        let (time, s, v, lateral) = (
            table::f64_column(&t, "time_s").unwrap(),
            table::f64_column(&t, "s_front_m").unwrap(),
            table::f64_column(&t, "speed_m_s").unwrap(),
            table::f64_column(&t, "front_left_lateral_n").unwrap(),
        );
        let odometry = table::frame(vec![f64s("t_s", time.clone()), f64s("s_m", s.clone()), f64s("speed_m_s", v)]).unwrap();
        let forces = table::frame(vec![
            f64s("t_s", time),
            f64s("s_m", s),
            optional_f64s("lateral_gauges_n", lateral.into_iter().map(Some).collect()),
        ])
        .unwrap();
        let summary = table::frame(vec![
            strs("experiment", vec!["t".into()]),
            strs("direction", vec!["forward".into()]),
            f64s("mean_speed_m_s", vec![2.0]),
            optional_f64s("table_6_2_gauges_n", vec![None]),
        ])
        .unwrap();
        for (slot, frame) in [("odometry", odometry), ("forces", forces), ("summary", summary)] {
            inputs.slots.insert(
                slot.into(),
                vec![Table {
                    source: format!("track_run@t.{slot}"),
                    frame,
                }],
            );
        }
        inputs
    }

    fn reduced_on_runs() -> Params {
        Params {
            models: vec![Model::Reduced],
            parameters: vec![Parameter::FrictionCoefficient],
            targets: vec![Target::Runs],
            lead_in_m: 3.0,
            output_rate_hz: 100.0,
            forward_run_s_m: [0.5, 25.0],
            backward_run_s_m: [25.0, 0.5],
            ..Params::default()
        }
    }

    fn identified(out: &StageOutput, parameter: &str) -> (f64, Option<f64>, Option<f64>) {
        let t = Table {
            source: "calibration.identified".into(),
            frame: out.tables["identified"].clone(),
        };
        let p = table::str_column(&t, "parameter").unwrap();
        let i = p.iter().position(|x| x == parameter).unwrap();
        (
            table::f64_column(&t, "value").unwrap()[i],
            table::optional_f64_column(&t, "ci_low").unwrap()[i],
            table::optional_f64_column(&t, "ci_high").unwrap()[i],
        )
    }

    #[test]
    fn the_friction_a_run_was_made_with_is_found_again_from_the_run() {
        let inputs = measured_inputs(0.42);
        let out = Calibration::run(&reduced_on_runs(), &inputs).unwrap();
        let (mu, low, high) = identified(&out, "friction_coefficient");
        assert!((mu - 0.42).abs() < 0.01, "identified {mu} for 0.42; {:?}", out.summary);
        let (low, high) = (low.unwrap(), high.unwrap());
        assert!(low < mu && mu < high, "{low} {mu} {high}");
        let fit = Table {
            source: "calibration.fit".into(),
            frame: out.tables["fit"].clone(),
        };
        let (before, after) = (
            table::f64_column(&fit, "rms_before_n").unwrap()[0],
            table::f64_column(&fit, "rms_after_n").unwrap()[0],
        );
        assert!(after < 0.2 * before, "RMS {before} -> {after}");
        assert!(table::i64_column(&fit, "simulations").unwrap()[0] >= 4);
    }

    /// The reduced model is not chaotic: its realisations at the optimum agree, so the
    /// step on their mean barely moves the value and their share of the curvature is
    /// nil; without members the value is the descent's end itself.
    #[test]
    fn realisations_of_a_model_without_chaos_agree_at_the_optimum() {
        let inputs = measured_inputs(0.42);
        let fit = |out: &StageOutput| Table {
            source: "calibration.fit".into(),
            frame: out.tables["fit"].clone(),
        };
        let realisations = |out: &StageOutput| table::i64_column(&fit(out), "optimum_realisations").unwrap()[0];
        let chaos_share = |out: &StageOutput| table::optional_f64_column(&fit(out), "chaos_share_of_curvature").unwrap()[0];
        let descent_end = |out: &StageOutput| {
            let t = Table {
                source: "calibration.identified".into(),
                frame: out.tables["identified"].clone(),
            };
            table::f64_column(&t, "descent_end").unwrap()[0]
        };
        let with = Calibration::run(
            &Params {
                optimum_members: 3,
                ..reduced_on_runs()
            },
            &inputs,
        )
        .unwrap();
        let (mu, _, _) = identified(&with, "friction_coefficient");
        assert_eq!(realisations(&with), 4);
        assert!((mu - descent_end(&with)).abs() < 2e-3, "{mu} from {}", descent_end(&with));
        let share = chaos_share(&with).unwrap();
        assert!(share < 0.05, "chaos share {share}");
        let without = Calibration::run(
            &Params {
                optimum_members: 0,
                ..reduced_on_runs()
            },
            &inputs,
        )
        .unwrap();
        let (mu0, _, _) = identified(&without, "friction_coefficient");
        assert_eq!(mu0, descent_end(&without));
        assert_eq!(realisations(&without), 1);
        assert_eq!(chaos_share(&without), None);
    }

    #[test]
    fn a_bound_the_data_ask_to_pass_holds_and_leaves_the_param_without_an_interval() {
        let inputs = measured_inputs(0.42);
        let params = Params {
            friction_coefficient_bounds: [0.1, 0.35],
            ..reduced_on_runs()
        };
        let out = Calibration::run(&params, &inputs).unwrap();
        let (mu, low, high) = identified(&out, "friction_coefficient");
        assert_eq!(mu, 0.35);
        assert_eq!((low, high), (None, None));
        let t = Table {
            source: "calibration.identified".into(),
            frame: out.tables["identified"].clone(),
        };
        assert!(table::bool_column(&t, "at_bound").unwrap()[0]);
    }

    #[test]
    fn the_gauges_read_a_contact_off_the_design_point_through_the_bench_s_lines() {
        // P1 reads 1.6 N high at 60 N vertical, P3 1.7 N low, P2 true; gains 1
        let mut point = Vec::new();
        let (mut lateral, mut vertical, mut read) = (Vec::new(), Vec::new(), Vec::new());
        for (name, offset) in [("P1", 1.6), ("P2", 0.0), ("P3", -1.7)] {
            for q in [0.0, 50.0, 100.0] {
                point.push(name.to_owned());
                lateral.push(q);
                vertical.push(60.0);
                read.push(q + offset);
            }
        }
        let bench = Table {
            source: "bench_calibration.contact_point".into(),
            frame: table::frame(vec![
                strs("contact_point", point),
                f64s("load_lateral_n", lateral),
                f64s("load_vertical_n", vertical),
                f64s("fy_gauges_n", read),
            ])
            .unwrap(),
        };
        let r = GaugeReading::from_bench(&bench, [-5.0, 0.0, 5.0]).unwrap();
        assert!((r.read_n(0.0, 20.0, 60.0) - 20.0).abs() < 1e-9);
        assert!((r.read_n(-5.0, 20.0, 60.0) - 21.6).abs() < 1e-9);
        assert!((r.read_n(2.5, 20.0, 60.0) - (20.0 - 0.85)).abs() < 1e-9);
        // held beyond P3, and proportional to the normal force
        assert!((r.read_n(9.0, 20.0, 30.0) - (20.0 - 0.85)).abs() < 1e-9);
        // a point missing from the bench is named
        let only_p1 = Table {
            source: "bench_calibration.contact_point".into(),
            frame: bench.frame.head(Some(3)),
        };
        let e = GaugeReading::from_bench(&only_p1, [-5.0, 0.0, 5.0]).unwrap_err().to_string();
        assert!(e.contains("P2") && e.contains("bench_calibration.contact_point"), "{e}");
    }

    #[test]
    fn a_calibration_s_identified_params_are_what_the_simulation_runs_with() {
        let identified = Table {
            source: "calibration.identified".into(),
            frame: table::frame(vec![
                strs("model", vec!["reduced".into(), "full_3d".into()]),
                strs("target", vec!["runs".into(), "runs".into()]),
                strs("parameter", vec!["friction_coefficient".into(), "friction_coefficient".into()]),
                f64s("value", vec![0.37, 0.31]),
            ])
            .unwrap(),
        };
        let v = VehicleParams::default();
        let reduced = crate::identified::identified_vehicle(&identified, Model::Reduced, Target::Runs, &v).unwrap();
        assert_eq!(reduced.friction_coefficient, 0.37);
        assert_eq!(reduced.flange_clearance_m, v.flange_clearance_m);
        let e = crate::identified::identified_vehicle(&identified, Model::Full3d, Target::ThesisTable62, &v)
            .unwrap_err()
            .to_string();
        assert!(e.contains("full_3d") && e.contains("thesis_table_6_2"), "{e}");
    }

    #[test]
    fn a_campaign_without_runs_fits_the_thesis_target_alone() {
        let params = Params {
            targets: vec![Target::Runs, Target::ThesisTable62],
            thesis_ramp_m: 1.0,
            max_iterations: 3,
            ..reduced_on_runs()
        };
        let out = Calibration::run(&params, &inputs()).unwrap();
        let t = Table {
            source: "calibration.identified".into(),
            frame: out.tables["identified"].clone(),
        };
        assert_eq!(table::str_column(&t, "target").unwrap(), vec!["thesis_table_6_2".to_owned()]);
        assert!(
            out.summary.iter().any(|l| l.contains("runs: no measured runs")),
            "{:?}",
            out.summary
        );
        let runs = Table {
            source: "calibration.fit_runs".into(),
            frame: out.tables["fit_runs"].clone(),
        };
        // the six runs of the thesis, on the ramped profile (no measured run to borrow)
        assert_eq!(table::optional_i64_column(&runs, "thesis_experiment").unwrap().len(), 6);
        assert_eq!(runs.frame.column("experiment").unwrap().null_count(), 6);
    }

    /// A linear model whose residuals carry chaos of uneven size (a few bins, as where a
    /// flange contact starts, about 180 times the variance of the rest), measured once
    /// and simulated in six realisations at a descent's end off the optimum: the step
    /// on the ensemble's cost lands on the optimum within a tenth of the descent's
    /// offset on average, and closer than the
    /// unweighted step on the fresh members' mean from member 0's base (biased by
    /// 0.0034 here: the chaos in its differences shortens it); with D taken off,
    /// J^T W J is the exact curvature on average.
    #[test]
    fn the_ensemble_cost_weighs_the_chaotic_bins_down_and_its_step_finds_the_optimum() {
        let (truth, end, h) = (0.33, 0.345, 0.02);
        let bins = 132;
        let slope = |i: usize| 20.0 + 40.0 * (i % 7) as f64 / 6.0;
        let chaos_sd = |i: usize| if i % 13 == 5 { 4.0 } else { 0.3 };
        let draw = |trial: usize, what: &str, i: usize, k: usize| crate::models::ensemble::member_draw(&format!("{trial} {what} {i}"), k);
        let trials = 300;
        let (mut weighted, mut plain, mut curvature) = (Vec::new(), Vec::new(), Vec::new());
        for trial in 0..trials {
            let measured: Vec<f64> = (0..bins)
                .map(|i| slope(i) * truth + chaos_sd(i) * draw(trial, "measured", i, 0) + 0.2 * draw(trial, "bias", i, 0))
                .collect();
            let realisation = |theta: f64, k: usize| -> Vec<f64> {
                (0..bins)
                    .map(|i| slope(i) * theta + chaos_sd(i) * draw(trial, "model", i, k) - measured[i])
                    .collect()
            };
            let members: Vec<Vec<f64>> = (0..6).map(|k| realisation(end, k)).collect();
            let shifted = realisation(end + h, 99);
            let jacobian = nalgebra::DMatrix::from_fn(bins, 1, |i, _| (shifted[i] - members[0][i]) / h);
            let report = lsq::Report {
                params: vec![end],
                initial_cost: 0.0,
                cost: 0.0,
                residual_count: bins,
                iterations: 1,
                evaluations: 2,
                failed_evaluations: 0,
                last_failure: None,
                gradient_norm: 0.0,
                stop: lsq::Stop::Step,
                residuals: members[0].clone(),
                jacobian: jacobian.clone(),
                jacobian_at_params: true,
                jacobian_noise: None,
            };
            // the unweighted step on the fresh members' mean from member 0's base
            let fresh: Vec<f64> = (0..bins).map(|i| members[1..].iter().map(|r| r[i]).sum::<f64>() / 5.0).collect();
            let jtj: f64 = jacobian.iter().map(|j| j * j).sum();
            let jtr: f64 = jacobian.iter().zip(&fresh).map(|(j, r)| j * r).sum();
            plain.push(end - jtr / jtj - truth);
            let mut ensemble = report;
            ensemble_cost(&mut ensemble, &members, &[h]);
            let step = ensemble.gauss_newton_step(&ensemble.residuals, &[0]).unwrap();
            weighted.push(end + step[0] - truth);
            // the curvature with D taken off, against the exact sum_i w_i a_i^2 (each
            // weight read back from how the column was scaled from its rebased value)
            let noise = ensemble.jacobian_noise.as_ref().unwrap()[(0, 0)];
            let seen: f64 = ensemble.jacobian.iter().map(|j| j * j).sum();
            let exact: f64 = (0..bins)
                .map(|i| {
                    let base = members[..3].iter().map(|r| r[i]).sum::<f64>() / 3.0;
                    let weight = (ensemble.jacobian[(i, 0)] / ((shifted[i] - base) / h)).powi(2);
                    weight * slope(i) * slope(i)
                })
                .sum();
            curvature.push((seen - noise, seen, exact));
        }
        let rms = |e: &[f64]| (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt();
        let mean = weighted.iter().sum::<f64>() / trials as f64;
        let (rms_weighted, rms_plain) = (rms(&weighted), rms(&plain));
        // the weights and D come from the same six realisations: a bin whose variance
        // they overestimate weighs less, so D is a little short and so is the step (by
        // 6 % here, where the chaos is a fifth of the differences' curvature; on the
        // twin it is a tenth)
        assert!(
            mean.abs() < 0.1 * (end - truth),
            "the weighted step's mean error {mean} against its RMS {rms_weighted}"
        );
        assert!(
            rms_weighted < 0.7 * rms_plain,
            "RMS error weighted {rms_weighted}, unweighted {rms_plain}"
        );
        assert!(rms_weighted < 0.004, "RMS error {rms_weighted}");
        // what the differences show is the curvature plus D: on average, D off it
        // leaves nearly the exact one (D short by the weights' bias above: 6 % over
        // here, against 19 % over without D off)
        let average = |f: fn(&(f64, f64, f64)) -> f64| curvature.iter().map(f).sum::<f64>() / trials as f64;
        let (kept, seen, exact) = (average(|c| c.0), average(|c| c.1), average(|c| c.2));
        assert!(
            ((kept - exact) / exact).abs() < 0.1,
            "curvature {kept} with D off, {seen} without, exact {exact}"
        );
        assert!(
            seen > 1.05 * exact,
            "the differences' chaos {seen} against {exact}: the test has no noise to take off"
        );
    }

    #[test]
    fn params_out_of_their_bounds_or_unordered_contact_points_are_refused() {
        let mut p = Params::default();
        p.vehicle.friction_coefficient = 0.8;
        assert!(p.check().unwrap_err().contains("outside its bounds"));
        let p = Params {
            contact_points_tread_mm: [0.0, -5.0, 5.0],
            ..Params::default()
        };
        assert!(p.check().unwrap_err().contains("contact_points_tread_mm"));
        let p = Params {
            parameters: vec![Parameter::FrictionCoefficient, Parameter::FrictionCoefficient],
            ..Params::default()
        };
        assert!(p.check().unwrap_err().contains("twice"));
    }
}
