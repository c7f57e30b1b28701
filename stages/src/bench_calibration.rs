//! Stage `bench_calibration` (thesis 3.3, 4.3, 4.4; docs/conventions.md): the instrumented
//! wheelset on the static test bench, and its vertical lasers on the track.
//! - zero offsets of the six bridges and three lateral lasers from the balance record;
//! - bridge gains (V per ue) against the FEM under the bench's loads, so the six
//!   bridges read the same strain under the same load (Fig. 3.23, with the fit error);
//! - vertical-load insensitivity of the bridges (Fig. 3.24);
//! - contact-point sensitivity, in N, of one bridge read alone, of the harmonic
//!   estimator and of the lasers (Figs. 3.28, 4.9);
//! - lateral-laser deflection against load, against the FEM and K_FEM (Fig. 4.8);
//! - the lateral force from both methods on the held-out sweeps;
//! - the vertical spring stiffness per side from the weight test (Figs. 4.6, 4.7).
//!
//! Every record's plateaus (a test's load step) are averaged after `settle_samples`;
//! a plateau where a load cell sits at its full scale is flagged and left out.

use crate::math;
use serde::{Deserialize, Serialize};

use crate::api::{ColumnDecl, InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput, Table};
use crate::models::forces::{self, HarmonicCoefficients, LaserGeometry};
use crate::models::signal;
use crate::roughness::{laser_column, LASERS};
use crate::table::{self, bools, f64s, i64s, strs};

pub struct BenchCalibration;

pub const BRIDGES: usize = 6;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// The contact point whose FEM coefficients the estimators use (the tread centre).
    pub design_contact_point: String,
    /// Upper, central, lower laser along the line through the axle, > 0 towards the
    /// contact point (thesis Fig. 4.2).
    pub laser_positions_m: [f64; 3],
    /// Samples dropped at the start of every load step.
    pub settle_samples: usize,
    /// Lateral and vertical load cell capacities.
    pub load_cell_full_scale_n: [f64; 2],
    /// A bridge whose reading never moves by more than this over a record is stuck.
    pub stuck_tolerance_v: f64,
    pub springs_per_box: usize,
    /// Share of a weight centred on the bogie carried by one front bearing box.
    pub weight_share_per_box: f64,
    /// Seconds dropped after every weight change while the bogie settles.
    pub weight_settle_s: f64,
    /// The test machine's spring stiffness (thesis 4.3), for comparison.
    pub spring_test_machine_n_per_mm: f64,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            design_contact_point: "P2".into(),
            laser_positions_m: [-0.05, 0.0, 0.05],
            settle_samples: 2,
            load_cell_full_scale_n: [250.0, 1000.0],
            stuck_tolerance_v: 1e-6,
            springs_per_box: 2,
            weight_share_per_box: 0.25,
            weight_settle_s: 2.0,
            spring_test_machine_n_per_mm: 17.21,
        }
    }
}

const BRIDGE_COLUMNS: &[ColumnDecl] = crate::columns![
    "bridge" => "1..6 at beta_j = (j - 1) 60 deg",
    "offset_v" => "balance reading, unloaded",
    "gain_v_per_ue" => "telemetry gain fitted against the FEM strain",
    "relative_gain" => "gain over the six bridges' mean",
    "fit_rms_ue" => "bench strain minus FEM strain, RMS over the gain sweeps",
];
const LASER_COLUMNS: &[ColumnDecl] = crate::columns![
    "laser" => "upper, central, lower",
    "position_m" => "along the laser line, > 0 towards the contact point",
    "shape_v" => "FEM deflection shape there, 1 at the contact point",
    "zero_um" => "balance reading minus the roughness at the balance angle",
];
const FEM_BENCH_COLUMNS: &[ColumnDecl] = crate::columns![
    "test" => "gain sweep",
    "bridge" => "half-bridge 1-6 at beta_j = (j - 1) 60 deg",
    "wheel_angle_deg" => "alpha",
    "load_lateral_n" => "load cell",
    "strain_bench_ue" => "(volts - offset) / gain",
    "strain_fem_ue" => "FEM influence functions at the bench's loads",
];
const VERTICAL_COLUMNS: &[ColumnDecl] = crate::columns![
    "test" => "bench test number in its record",
    "step" => "load step within the test",
    "load_vertical_n" => "load cell",
    "load_lateral_n" => "load cell",
    "bridge" => "half-bridge 1-6 at beta_j = (j - 1) 60 deg",
    "strain_ue" => "(volts - offset) / gain",
];
const CONTACT_COLUMNS: &[ColumnDecl] = crate::columns![
    "contact_point" => "P1, P2, P3",
    "load_lateral_n" => "load cell",
    "load_vertical_n" => "load cell",
    "bridge" => "the bridge at the load line",
    "strain_ue" => "its strain (Fig. 3.28)",
    "fy_single_bridge_n" => "that strain over the design point's FEM strain per N",
    "fy_gauges_n" => "harmonic estimator",
    "deflection_upper_um" => "upper laser minus zero and roughness (Fig. 4.9)",
    "deflection_lower_um" => "lower laser minus zero and roughness",
    "fy_lasers_n" => "laser estimator",
];
const LASER_DEFLECTION_COLUMNS: &[ColumnDecl] = crate::columns![
    "test" => "gain sweep",
    "load_lateral_n" => "load cell",
    "upper_minus_central_um" => "Fig. 4.8, magenta",
    "lower_minus_central_um" => "Fig. 4.8, green",
    "fem_upper_minus_central_um" => "FEM web deflection difference at the load",
    "fem_lower_minus_central_um" => "FEM web deflection difference, lower laser",
    "deflection_p_um" => "p of Eq. 4.1",
];
const ESTIMATE_COLUMNS: &[ColumnDecl] = crate::columns![
    "file" => "bench record",
    "test" => "bench test number in its record",
    "step" => "load step within the test",
    "contact_point" => "P1, P2 or P3",
    "wheel_angle_deg" => "alpha, the wheel angle",
    "load_lateral_n" => "load cell",
    "load_vertical_n" => "load cell",
    "fy_gauges_n" => "first row of Eq. 3.43 with Fz from the vertical load cell",
    "fy_gauges_eq_3_43_n" => "the full 2x2 of Eq. 3.43",
    "fz_gauges_eq_3_43_n" => "Fz from the full 2x2 of Eq. 3.43 (A^Z is three orders smaller: not trusted)",
    "fy_lasers_n" => "Eqs. 4.1-4.3",
    "play_um" => "bearing play y",
    "roll_urad" => "bearing roll beta",
    "saturated" => "a load cell at full scale: left out of every fit",
];
const SPRING_COLUMNS: &[ColumnDecl] = crate::columns![
    "side" => "left, right",
    "stiffness_per_spring_n_per_mm" => "from the weight test",
    "test_machine_n_per_mm" => "thesis 4.3",
    "difference_percent" => "weight-test stiffness against the test machine",
    "fit_rms_um" => "deflection residual of the linear fit",
];
const SPRING_POINT_COLUMNS: &[ColumnDecl] = crate::columns![
    "side" => "left, right",
    "level" => "weight level in test order",
    "added_weight_n" => "weight added on the frame",
    "box_force_n" => "share of the weight on the bearing box",
    "deflection_mm" => "suspension compression from the unloaded reading",
    "fitted_mm" => "box force over the fitted stiffness",
];
const SUMMARY_COLUMNS: &[ColumnDecl] = crate::columns![
    "quantity" => "what is measured",
    "value" => "its value",
    "unit" => "its unit",
];

const RECORDS: [&str; 4] = ["gain_sweeps", "vertical_sweeps", "contact_point_sweeps", "validation_sweeps"];

impl Stage for BenchCalibration {
    const KIND: &'static str = "bench_calibration";
    const DOC: &'static str = "bench calibration of the bridges and lasers, force estimates, suspension spring stiffness";
    const MODULE: &'static str = "bench_calibration.rs";
    const INPUTS: &'static [InputDecl] = &[
        InputDecl {
            slot: "balance",
            many: false,
            optional: false,
            doc: "unloaded bench record",
        },
        InputDecl {
            slot: "gain_sweeps",
            many: false,
            optional: false,
            doc: "lateral sweeps with each bridge at the load line",
        },
        InputDecl {
            slot: "vertical_sweeps",
            many: false,
            optional: false,
            doc: "lateral sweeps at several vertical loads",
        },
        InputDecl {
            slot: "contact_point_sweeps",
            many: false,
            optional: false,
            doc: "lateral sweeps at P1, P2, P3",
        },
        InputDecl {
            slot: "validation_sweeps",
            many: false,
            optional: false,
            doc: "held-out sweeps",
        },
        InputDecl {
            slot: "weight_test",
            many: false,
            optional: false,
            doc: "on-track weight test of the vertical lasers",
        },
        InputDecl {
            slot: "coefficients",
            many: false,
            optional: false,
            doc: "fem_import.coefficients",
        },
        InputDecl {
            slot: "shape",
            many: false,
            optional: false,
            doc: "fem_import.shape",
        },
        InputDecl {
            slot: "points",
            many: false,
            optional: false,
            doc: "fem_import.points",
        },
        InputDecl {
            slot: "roughness",
            many: false,
            optional: false,
            doc: "roughness.pattern",
        },
    ];
    const OUTPUTS: &'static [OutputDecl] = &[
        OutputDecl {
            name: "bridges",
            doc: "offsets and gains of the six bridges",
            columns: BRIDGE_COLUMNS,
        },
        OutputDecl {
            name: "lasers",
            doc: "positions, shape and zeros of the lateral lasers",
            columns: LASER_COLUMNS,
        },
        OutputDecl {
            name: "fem_vs_bench",
            doc: "Fig. 3.23",
            columns: FEM_BENCH_COLUMNS,
        },
        OutputDecl {
            name: "vertical_load",
            doc: "Fig. 3.24",
            columns: VERTICAL_COLUMNS,
        },
        OutputDecl {
            name: "contact_point",
            doc: "Figs. 3.28 and 4.9",
            columns: CONTACT_COLUMNS,
        },
        OutputDecl {
            name: "laser_deflection",
            doc: "Fig. 4.8",
            columns: LASER_DEFLECTION_COLUMNS,
        },
        OutputDecl {
            name: "estimates",
            doc: "lateral force from both methods on every bench plateau",
            columns: ESTIMATE_COLUMNS,
        },
        OutputDecl {
            name: "springs",
            doc: "vertical spring stiffness per side (Figs. 4.6, 4.7)",
            columns: SPRING_COLUMNS,
        },
        OutputDecl {
            name: "spring_points",
            doc: "the weight test's levels",
            columns: SPRING_POINT_COLUMNS,
        },
        OutputDecl {
            name: "summary",
            doc: "the calibration's headline numbers",
            columns: SUMMARY_COLUMNS,
        },
    ];
    type Params = Params;

    fn run(params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        let fem = Fem::read(inputs)?;
        let pattern = crate::wheel_calibration::read_pattern(inputs.one("roughness")?)?;
        let balance = read_plateaus(inputs.one("balance")?, params)?;
        let records: Vec<(&str, Vec<Plateau>)> = RECORDS
            .iter()
            .map(|name| Ok((*name, read_plateaus(inputs.one(name)?, params)?)))
            .collect::<Result<_, StageError>>()?;
        let mut out = StageOutput::default();
        let mut summary: Vec<(String, f64, &str)> = Vec::new();

        // 1. zero offsets (balance, unloaded)
        let usable: Vec<&Plateau> = balance.iter().filter(|p| !p.saturated).collect();
        if usable.is_empty() {
            return Err(StageError::Invalid {
                artifact: inputs.one("balance")?.source.clone(),
                message: "no usable plateau to balance the bridges on".into(),
            });
        }
        let mean_of = |f: &dyn Fn(&Plateau) -> f64| usable.iter().map(|p| f(p)).sum::<f64>() / usable.len() as f64;
        let bridge_offset: [f64; BRIDGES] = std::array::from_fn(|j| mean_of(&|p| p.bridges_v[j]));
        let laser_zero: [f64; 3] = std::array::from_fn(|i| mean_of(&|p| p.lasers_um[i] - pattern.at(i, p.wheel_angle_deg)));

        // 2. gains against the FEM under the gain sweeps' loads
        let gain_plateaus: Vec<&Plateau> = records[0].1.iter().filter(|p| !p.saturated).collect();
        let fem_strain =
            |p: &Plateau, j: usize| fem.strain_ue(&params.design_contact_point, p.alpha_rad() + beta(j), p.lateral_n, p.vertical_n);
        let mut gain = [0.0; BRIDGES];
        for (j, g) in gain.iter_mut().enumerate() {
            let (mut xy, mut yy) = (0.0, 0.0);
            for p in &gain_plateaus {
                let e = fem_strain(p, j);
                xy += (p.bridges_v[j] - bridge_offset[j]) * e;
                yy += e * e;
            }
            if yy <= 0.0 {
                return Err(StageError::Invalid {
                    artifact: inputs.one("gain_sweeps")?.source.clone(),
                    message: format!("bridge {} sees no FEM strain under these loads: no gain can be fitted", j + 1),
                });
            }
            *g = xy / yy;
            if !(g.is_finite() && *g > 0.0) {
                return Err(StageError::Numerical(format!("bridge {} gain came out as {g} V/ue", j + 1)));
            }
        }
        let strain_ue = |p: &Plateau| -> [f64; BRIDGES] { std::array::from_fn(|j| (p.bridges_v[j] - bridge_offset[j]) / gain[j]) };
        let mean_gain = gain.iter().sum::<f64>() / BRIDGES as f64;
        let mut fit_rms = [0.0; BRIDGES];
        let (mut fb_test, mut fb_bridge, mut fb_angle, mut fb_load, mut fb_bench, mut fb_fem) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (j, rms) in fit_rms.iter_mut().enumerate() {
            let mut res = Vec::new();
            for p in &gain_plateaus {
                let (bench, f) = (strain_ue(p)[j], fem_strain(p, j));
                res.push(bench - f);
                fb_test.push(p.test);
                fb_bridge.push(j as i64 + 1);
                fb_angle.push(p.wheel_angle_deg);
                fb_load.push(p.lateral_n);
                fb_bench.push(bench);
                fb_fem.push(f);
            }
            *rms = signal::rms(&res);
        }
        out.tables.insert(
            "bridges".into(),
            table::frame(vec![
                i64s("bridge", (1..=BRIDGES as i64).collect()),
                f64s("offset_v", bridge_offset.to_vec()),
                f64s("gain_v_per_ue", gain.to_vec()),
                f64s("relative_gain", gain.iter().map(|g| g / mean_gain).collect()),
                f64s("fit_rms_ue", fit_rms.to_vec()),
            ])?,
        );
        out.tables.insert(
            "fem_vs_bench".into(),
            table::frame(vec![
                i64s("test", fb_test),
                i64s("bridge", fb_bridge),
                f64s("wheel_angle_deg", fb_angle),
                f64s("load_lateral_n", fb_load),
                f64s("strain_bench_ue", fb_bench),
                f64s("strain_fem_ue", fb_fem),
            ])?,
        );
        summary.push((
            "bridge fit error against the FEM, worst RMS".into(),
            fit_rms.iter().fold(0.0f64, |m, v| m.max(*v)),
            "ue",
        ));

        // 3. the estimators on every plateau
        let coefficients = fem.coefficients(&params.design_contact_point)?;
        let geometry = fem.laser_geometry(params)?;
        out.tables.insert(
            "lasers".into(),
            table::frame(vec![
                strs("laser", LASERS.map(String::from).to_vec()),
                f64s("position_m", params.laser_positions_m.to_vec()),
                f64s("shape_v", geometry.shape.to_vec()),
                f64s("zero_um", laser_zero.to_vec()),
            ])?,
        );
        let estimate = |p: &Plateau| -> Result<Estimate, StageError> {
            let eps = strain_ue(p);
            let sums = forces::harmonic_sums(&eps, p.alpha_rad()).map_err(|e| StageError::Numerical(e.to_string()))?;
            let fy_gauges =
                forces::strain_gauge_lateral_force(&coefficients, &sums, p.vertical_n).map_err(|e| StageError::Numerical(e.to_string()))?;
            let full = forces::strain_gauge_forces(&coefficients, &sums).map_err(|e| StageError::Numerical(e.to_string()))?;
            let readings: [f64; 3] = std::array::from_fn(|i| p.lasers_um[i] * 1e-6);
            let rough: [f64; 3] = std::array::from_fn(|i| (laser_zero[i] + pattern.at(i, p.wheel_angle_deg)) * 1e-6);
            let lasers = forces::laser_force(&geometry, readings, rough).map_err(|e| StageError::Numerical(e.to_string()))?;
            Ok(Estimate {
                strain_ue: eps,
                fy_gauges,
                fy_full: full.fy_n,
                fz_full: full.fz_n,
                lasers,
                deflection_um: std::array::from_fn(|i| (readings[i] - rough[i]) * 1e6),
            })
        };
        let mut est_cols = EstimateColumns::default();
        let mut estimates: Vec<Vec<Estimate>> = Vec::new();
        for (name, plateaus) in &records {
            let mut e = Vec::new();
            for p in plateaus {
                let x = estimate(p)?;
                est_cols.push(name, p, &x);
                e.push(x);
            }
            estimates.push(e);
        }
        // the held-out sweeps (RECORDS[3]), per contact point
        let held_out: Vec<(&Plateau, &Estimate)> = records[3].1.iter().zip(&estimates[3]).filter(|(p, _)| !p.saturated).collect();
        for point in ["P1", "P2", "P3"] {
            let (mut g, mut l) = (Vec::new(), Vec::new());
            for (p, e) in held_out.iter().filter(|(p, _)| p.contact_point == point) {
                g.push(e.fy_gauges - p.lateral_n);
                l.push(e.lasers.fy_n - p.lateral_n);
            }
            if !g.is_empty() {
                summary.push((format!("held-out Fy error at {point}, strain gauges (RMS)"), signal::rms(&g), "N"));
                summary.push((format!("held-out Fy error at {point}, lasers (RMS)"), signal::rms(&l), "N"));
            }
        }
        let saturated = records.iter().flat_map(|(_, p)| p.iter()).filter(|p| p.saturated).count();
        if saturated > 0 {
            out.summary.push(format!(
                "WARNING: {saturated} plateaus with a load cell at full scale were left out"
            ));
        }

        // 4. vertical-load insensitivity (Fig. 3.24)
        let (mut v_test, mut v_step, mut v_vert, mut v_lat, mut v_bridge, mut v_strain) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let vertical = &records[1].1;
        for (p, e) in vertical.iter().zip(&estimates[1]).filter(|(p, _)| !p.saturated) {
            for j in 0..BRIDGES {
                v_test.push(p.test);
                v_step.push(p.step);
                v_vert.push(p.vertical_n);
                v_lat.push(p.lateral_n);
                v_bridge.push(j as i64 + 1);
                v_strain.push(e.strain_ue[j]);
            }
        }
        let mut worst_vertical: f64 = 0.0;
        for (_, rows) in table::group_rows(&vertical.iter().map(|p| p.step).collect::<Vec<_>>()) {
            for j in 0..BRIDGES {
                let s: Vec<f64> = rows
                    .iter()
                    .filter(|&&r| !vertical[r].saturated)
                    .map(|&r| estimates[1][r].strain_ue[j])
                    .collect();
                if s.len() > 1 {
                    let spread = s.iter().fold(f64::MIN, |m, v| m.max(*v)) - s.iter().fold(f64::MAX, |m, v| m.min(*v));
                    worst_vertical = worst_vertical.max(spread);
                }
            }
        }
        summary.push(("largest change of a bridge with the vertical load".into(), worst_vertical, "ue"));
        out.tables.insert(
            "vertical_load".into(),
            table::frame(vec![
                i64s("test", v_test),
                i64s("step", v_step),
                f64s("load_vertical_n", v_vert),
                f64s("load_lateral_n", v_lat),
                i64s("bridge", v_bridge),
                f64s("strain_ue", v_strain),
            ])?,
        );

        // 5. contact-point sensitivity (Figs. 3.28, 4.9)
        let mut cp = ContactColumns::default();
        let mut bias: Vec<(String, [Vec<f64>; 3])> = Vec::new();
        for (p, e) in records[2].1.iter().zip(&estimates[2]).filter(|(p, _)| !p.saturated) {
            // the bridge nearest the load line: gamma_j closest to 0
            let j = (0..BRIDGES)
                .min_by(|&a, &b| wrap(p.alpha_rad() + beta(a)).abs().total_cmp(&wrap(p.alpha_rad() + beta(b)).abs()))
                .unwrap_or(0);
            let per_n = fem.strain_ue(&params.design_contact_point, p.alpha_rad() + beta(j), 1.0, 0.0);
            let single = (e.strain_ue[j] - fem.strain_ue(&params.design_contact_point, p.alpha_rad() + beta(j), 0.0, p.vertical_n)) / per_n;
            cp.push(p, j, e, single);
            if p.lateral_n.abs() > 1.0 {
                let entry = match bias.iter_mut().find(|(n, _)| *n == p.contact_point) {
                    Some(b) => b,
                    None => {
                        bias.push((p.contact_point.clone(), Default::default()));
                        bias.last_mut().unwrap_or_else(|| unreachable!())
                    }
                };
                entry.1[0].push(single - p.lateral_n);
                entry.1[1].push(e.fy_gauges - p.lateral_n);
                entry.1[2].push(e.lasers.fy_n - p.lateral_n);
            }
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        if let Some((_, design)) = bias.iter().find(|(n, _)| *n == params.design_contact_point) {
            let design = design.clone();
            for (label, m) in [("one bridge alone", 0), ("strain gauges", 1), ("lasers", 2)] {
                let worst = bias
                    .iter()
                    .map(|(_, b)| (mean(&b[m]) - mean(&design[m])).abs())
                    .fold(0.0f64, f64::max);
                summary.push((format!("contact-point sensitivity, {label}"), worst, "N"));
            }
        }
        out.tables.insert("contact_point".into(), cp.frame()?);

        // 6. lateral-laser deflection against load (Fig. 4.8) and the bench stiffness
        let (mut ld_test, mut ld_load, mut ld_up, mut ld_low, mut ld_fup, mut ld_flow, mut ld_p) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut pf, mut pp) = (0.0, 0.0);
        let d = fem.deflection_um_per_n(&params.design_contact_point, &params.laser_positions_m)?;
        for (p, e) in records[0].1.iter().zip(&estimates[0]).filter(|(p, _)| !p.saturated) {
            ld_test.push(p.test);
            ld_load.push(p.lateral_n);
            ld_up.push(e.deflection_um[0] - e.deflection_um[1]);
            ld_low.push(e.deflection_um[2] - e.deflection_um[1]);
            ld_fup.push(p.lateral_n * (d[0] - d[1]));
            ld_flow.push(p.lateral_n * (d[2] - d[1]));
            ld_p.push(e.lasers.deflection_m * 1e6);
            pf += p.lateral_n * e.lasers.deflection_m;
            pp += e.lasers.deflection_m * e.lasers.deflection_m;
        }
        if pp > 0.0 {
            summary.push(("lateral stiffness from the bench lasers".into(), pf / pp, "N/m"));
        }
        summary.push(("lateral stiffness K_FEM".into(), geometry.k_fem_n_per_m, "N/m"));
        out.tables.insert(
            "laser_deflection".into(),
            table::frame(vec![
                i64s("test", ld_test),
                f64s("load_lateral_n", ld_load),
                f64s("upper_minus_central_um", ld_up),
                f64s("lower_minus_central_um", ld_low),
                f64s("fem_upper_minus_central_um", ld_fup),
                f64s("fem_lower_minus_central_um", ld_flow),
                f64s("deflection_p_um", ld_p),
            ])?,
        );
        out.tables.insert("estimates".into(), est_cols.frame()?);

        // 7. the vertical springs from the weight test
        let (springs, points) = springs(inputs.one("weight_test")?, params)?;
        for (side, k, _) in &springs.rows {
            summary.push((format!("spring stiffness, {side}"), *k, "N/mm"));
        }
        out.tables.insert("springs".into(), springs.frame(params)?);
        out.tables.insert("spring_points".into(), points);

        for (q, v, u) in &summary {
            out.summary.push(format!("{q}: {v:.4} {u}"));
        }
        out.tables.insert(
            "summary".into(),
            table::frame(vec![
                strs("quantity", summary.iter().map(|s| s.0.clone()).collect()),
                f64s("value", summary.iter().map(|s| s.1).collect()),
                strs("unit", summary.iter().map(|s| s.2.to_owned()).collect()),
            ])?,
        );
        Ok(out)
    }
}

fn beta(j: usize) -> f64 {
    std::f64::consts::TAU * j as f64 / BRIDGES as f64
}

/// An angle wrapped to (-pi, pi].
fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = a.rem_euclid(t);
    if r > std::f64::consts::PI {
        r - t
    } else {
        r
    }
}

/// One load step of a bench test, averaged.
#[derive(Debug, Clone)]
struct Plateau {
    test: i64,
    step: i64,
    contact_point: String,
    wheel_angle_deg: f64,
    lateral_n: f64,
    vertical_n: f64,
    bridges_v: [f64; BRIDGES],
    lasers_um: [f64; 3],
    saturated: bool,
}

impl Plateau {
    fn alpha_rad(&self) -> f64 {
        self.wheel_angle_deg.to_radians()
    }
}

fn bridge_column(j: usize) -> String {
    format!("bridge_{}_v", j + 1)
}

fn read_plateaus(t: &Table, params: &Params) -> Result<Vec<Plateau>, StageError> {
    table::require_rows(t, 1)?;
    let test = table::i64_column(t, "test")?;
    let step = table::i64_column(t, "step")?;
    let point = table::str_column(t, "contact_point")?;
    let angle = table::f64_column(t, "wheel_angle_deg")?;
    let lateral = table::f64_column(t, "load_lateral_n")?;
    let vertical = table::f64_column(t, "load_vertical_n")?;
    let bridges: Vec<Vec<f64>> = (0..BRIDGES)
        .map(|j| table::f64_column(t, &bridge_column(j)))
        .collect::<Result<_, _>>()?;
    let lasers: Vec<Vec<f64>> = LASERS
        .iter()
        .map(|l| table::f64_column(t, &laser_column(l)))
        .collect::<Result<_, _>>()?;
    if t.frame.height() > 1 {
        for (j, b) in bridges.iter().enumerate() {
            let (lo, hi) = b.iter().fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(*v), hi.max(*v)));
            if hi - lo <= params.stuck_tolerance_v {
                return Err(StageError::Invalid {
                    artifact: t.source.clone(),
                    message: format!(
                        "column `{}` reads {lo} V on every one of its {} rows: the bridge or its telemetry channel is stuck",
                        bridge_column(j),
                        b.len()
                    ),
                });
            }
        }
    }
    let keys: Vec<(i64, i64)> = test.iter().copied().zip(step.iter().copied()).collect();
    let mut out = Vec::new();
    for ((tt, ss), rows) in table::group_rows(&keys) {
        if let Some(&r) = rows.iter().find(|&&r| point[r] != point[rows[0]] || angle[r] != angle[rows[0]]) {
            return Err(table::bad(
                t,
                "contact_point, wheel_angle_deg",
                r,
                &format!("test {tt} step {ss} changes its contact point or wheel angle mid-step"),
            ));
        }
        let kept: Vec<usize> = rows.iter().skip(params.settle_samples).copied().collect();
        if kept.is_empty() {
            return Err(table::bad(
                t,
                "step",
                rows[0],
                &format!("test {tt} step {ss} has {} samples, all within `settle_samples`", rows.len()),
            ));
        }
        let saturated = rows.iter().any(|&r| {
            lateral[r].abs() >= params.load_cell_full_scale_n[0] * (1.0 - 1e-9)
                || vertical[r].abs() >= params.load_cell_full_scale_n[1] * (1.0 - 1e-9)
        });
        let avg = |v: &[f64]| kept.iter().map(|&r| v[r]).sum::<f64>() / kept.len() as f64;
        out.push(Plateau {
            test: tt,
            step: ss,
            contact_point: point[rows[0]].clone(),
            wheel_angle_deg: angle[rows[0]],
            lateral_n: avg(&lateral),
            vertical_n: avg(&vertical),
            bridges_v: std::array::from_fn(|j| avg(&bridges[j])),
            lasers_um: std::array::from_fn(|i| avg(&lasers[i])),
            saturated,
        });
    }
    Ok(out)
}

/// What fem_import gave.
struct Fem {
    source: String,
    /// (contact point, k, A^Y, A^Z, B^X)
    coefficients: Vec<(String, i64, f64, f64, f64)>,
    coefficient_table: Table,
    shape: Table,
    k_fem_n_per_m: Vec<(String, f64)>,
}

impl Fem {
    fn read(inputs: &Inputs) -> Result<Fem, StageError> {
        let c = inputs.one("coefficients")?;
        let point = table::str_column(c, "contact_point")?;
        let k = table::i64_column(c, "k")?;
        let y = table::f64_column(c, "a_y_ue_per_n")?;
        let z = table::f64_column(c, "a_z_ue_per_n")?;
        let x = table::f64_column(c, "b_x_ue_per_n")?;
        let coefficients = (0..point.len()).map(|r| (point[r].clone(), k[r], y[r], z[r], x[r])).collect();
        let pts = inputs.one("points")?;
        let names = table::str_column(pts, "contact_point")?;
        let kf = table::f64_column(pts, "k_fem_n_per_m")?;
        Ok(Fem {
            source: c.source.clone(),
            coefficients,
            coefficient_table: c.clone(),
            shape: inputs.one("shape")?.clone(),
            k_fem_n_per_m: names.into_iter().zip(kf).collect(),
        })
    }

    fn missing(&self, point: &str) -> StageError {
        StageError::Invalid {
            artifact: self.source.clone(),
            message: format!("no coefficients for the design contact point {point}"),
        }
    }

    /// FEM strain (ue) at angle gamma from the load line under Fy and Fz.
    fn strain_ue(&self, point: &str, gamma: f64, fy: f64, fz: f64) -> f64 {
        self.coefficients
            .iter()
            .filter(|c| c.0 == point)
            .map(|(_, k, y, z, _)| (y * fy + z * fz) * math::cos(*k as f64 * gamma))
            .sum()
    }

    fn coefficients(&self, point: &str) -> Result<HarmonicCoefficients, StageError> {
        crate::wheel_calibration::harmonic_coefficients(&self.coefficient_table, point)
    }

    fn shape_rows(&self, point: &str) -> Result<ShapeRows, StageError> {
        let names = table::str_column(&self.shape, "contact_point")?;
        let pos = table::f64_column(&self.shape, "position_m")?;
        let v = table::f64_column(&self.shape, "shape_v")?;
        let d = table::f64_column(&self.shape, "deflection_fy_um_per_n")?;
        let rows: Vec<usize> = (0..names.len()).filter(|&r| names[r] == point).collect();
        if rows.is_empty() {
            return Err(self.missing(point));
        }
        Ok(ShapeRows {
            position_m: rows.iter().map(|&r| pos[r]).collect(),
            shape_v: rows.iter().map(|&r| v[r]).collect(),
            deflection_um_per_n: rows.iter().map(|&r| d[r]).collect(),
        })
    }

    /// The web deflection per unit Fy (um/N) at the laser positions; 0 on the axle.
    fn deflection_um_per_n(&self, point: &str, at: &[f64; 3]) -> Result<[f64; 3], StageError> {
        let rows = self.shape_rows(point)?;
        Ok(at.map(|x| interpolate_web(&rows.position_m, &rows.deflection_um_per_n, x)))
    }

    fn laser_geometry(&self, params: &Params) -> Result<LaserGeometry, StageError> {
        let point = &params.design_contact_point;
        let rows = self.shape_rows(point)?;
        let k = self
            .k_fem_n_per_m
            .iter()
            .find(|(n, _)| n == point)
            .ok_or_else(|| self.missing(point))?
            .1;
        Ok(LaserGeometry {
            radius_m: params.laser_positions_m,
            shape: params
                .laser_positions_m
                .map(|x| interpolate_web(&rows.position_m, &rows.shape_v, x)),
            k_fem_n_per_m: k,
        })
    }
}

/// One contact point's rows of the shape table.
struct ShapeRows {
    position_m: Vec<f64>,
    shape_v: Vec<f64>,
    deflection_um_per_n: Vec<f64>,
}

/// Interpolates along the laser line; inside the hub (between the table's two halves)
/// the web does not bend, so 0.
fn interpolate_web(pos: &[f64], v: &[f64], x: f64) -> f64 {
    match pos.windows(2).position(|w| w[0] <= x && x <= w[1]) {
        Some(i) if pos[i + 1] - pos[i] < 0.01 => {
            let f = (x - pos[i]) / (pos[i + 1] - pos[i]);
            v[i] * (1.0 - f) + v[i + 1] * f
        }
        _ => 0.0,
    }
}

struct Estimate {
    strain_ue: [f64; BRIDGES],
    fy_gauges: f64,
    fy_full: f64,
    fz_full: f64,
    lasers: forces::LaserSolution,
    deflection_um: [f64; 3],
}

#[derive(Default)]
struct EstimateColumns {
    file: Vec<String>,
    test: Vec<i64>,
    step: Vec<i64>,
    point: Vec<String>,
    angle: Vec<f64>,
    lateral: Vec<f64>,
    vertical: Vec<f64>,
    fy_gauges: Vec<f64>,
    fy_full: Vec<f64>,
    fz_full: Vec<f64>,
    fy_lasers: Vec<f64>,
    play: Vec<f64>,
    roll: Vec<f64>,
    saturated: Vec<bool>,
}

impl EstimateColumns {
    fn push(&mut self, file: &str, p: &Plateau, e: &Estimate) {
        self.file.push(file.to_owned());
        self.test.push(p.test);
        self.step.push(p.step);
        self.point.push(p.contact_point.clone());
        self.angle.push(p.wheel_angle_deg);
        self.lateral.push(p.lateral_n);
        self.vertical.push(p.vertical_n);
        self.fy_gauges.push(e.fy_gauges);
        self.fy_full.push(e.fy_full);
        self.fz_full.push(e.fz_full);
        self.fy_lasers.push(e.lasers.fy_n);
        self.play.push(e.lasers.play_m * 1e6);
        self.roll.push(e.lasers.roll_rad * 1e6);
        self.saturated.push(p.saturated);
    }

    fn frame(self) -> Result<polars_core::prelude::DataFrame, StageError> {
        table::frame(vec![
            strs("file", self.file),
            i64s("test", self.test),
            i64s("step", self.step),
            strs("contact_point", self.point),
            f64s("wheel_angle_deg", self.angle),
            f64s("load_lateral_n", self.lateral),
            f64s("load_vertical_n", self.vertical),
            f64s("fy_gauges_n", self.fy_gauges),
            f64s("fy_gauges_eq_3_43_n", self.fy_full),
            f64s("fz_gauges_eq_3_43_n", self.fz_full),
            f64s("fy_lasers_n", self.fy_lasers),
            f64s("play_um", self.play),
            f64s("roll_urad", self.roll),
            bools("saturated", self.saturated),
        ])
    }
}

#[derive(Default)]
struct ContactColumns {
    point: Vec<String>,
    lateral: Vec<f64>,
    vertical: Vec<f64>,
    bridge: Vec<i64>,
    strain: Vec<f64>,
    single: Vec<f64>,
    gauges: Vec<f64>,
    upper: Vec<f64>,
    lower: Vec<f64>,
    lasers: Vec<f64>,
}

impl ContactColumns {
    fn push(&mut self, p: &Plateau, j: usize, e: &Estimate, single: f64) {
        self.point.push(p.contact_point.clone());
        self.lateral.push(p.lateral_n);
        self.vertical.push(p.vertical_n);
        self.bridge.push(j as i64 + 1);
        self.strain.push(e.strain_ue[j]);
        self.single.push(single);
        self.gauges.push(e.fy_gauges);
        self.upper.push(e.deflection_um[0] - e.deflection_um[1]);
        self.lower.push(e.deflection_um[2] - e.deflection_um[1]);
        self.lasers.push(e.lasers.fy_n);
    }

    fn frame(self) -> Result<polars_core::prelude::DataFrame, StageError> {
        table::frame(vec![
            strs("contact_point", self.point),
            f64s("load_lateral_n", self.lateral),
            f64s("load_vertical_n", self.vertical),
            i64s("bridge", self.bridge),
            f64s("strain_ue", self.strain),
            f64s("fy_single_bridge_n", self.single),
            f64s("fy_gauges_n", self.gauges),
            f64s("deflection_upper_um", self.upper),
            f64s("deflection_lower_um", self.lower),
            f64s("fy_lasers_n", self.lasers),
        ])
    }
}

struct Springs {
    /// (side, stiffness per spring N/mm, fit RMS um)
    rows: Vec<(String, f64, f64)>,
}

impl Springs {
    fn frame(&self, params: &Params) -> Result<polars_core::prelude::DataFrame, StageError> {
        let nominal = params.spring_test_machine_n_per_mm;
        table::frame(vec![
            strs("side", self.rows.iter().map(|r| r.0.clone()).collect()),
            f64s("stiffness_per_spring_n_per_mm", self.rows.iter().map(|r| r.1).collect()),
            f64s("test_machine_n_per_mm", vec![nominal; self.rows.len()]),
            f64s(
                "difference_percent",
                self.rows.iter().map(|r| 100.0 * (r.1 / nominal - 1.0)).collect(),
            ),
            f64s("fit_rms_um", self.rows.iter().map(|r| r.2).collect()),
        ])
    }
}

/// Spring stiffness per side: each weight level's settled reading against the box's
/// share of the weight, fitted by a line; its slope is -1 / (springs per box x k).
fn springs(t: &Table, params: &Params) -> Result<(Springs, polars_core::prelude::DataFrame), StageError> {
    table::require_rows(t, 2)?;
    let time = table::f64_column(t, "time_s")?;
    table::require_increasing(t, "time_s", &time)?;
    let weight = table::f64_column(t, "added_weight_n")?;
    if let Some(row) = weight.iter().position(|w| *w < 0.0) {
        return Err(table::bad(t, "added_weight_n", row, "a weight cannot be negative"));
    }
    // contiguous levels: a new level starts wherever the logged weight changes
    let mut levels: Vec<(f64, Vec<usize>)> = Vec::new();
    for (r, w) in weight.iter().enumerate() {
        match levels.last_mut() {
            Some((lw, rows)) if lw == w => rows.push(r),
            _ => levels.push((*w, vec![r])),
        }
    }
    let distinct: Vec<f64> = levels.iter().map(|l| l.0).fold(Vec::new(), |mut d, w| {
        if !d.contains(&w) {
            d.push(w);
        }
        d
    });
    if distinct.len() < 2 {
        return Err(StageError::Invalid {
            artifact: t.source.clone(),
            message: "the weight test needs at least two different weights".into(),
        });
    }
    let mut rows = Vec::new();
    let (mut sp_side, mut sp_level, mut sp_w, mut sp_f, mut sp_d, mut sp_fit) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for side in ["left", "right"] {
        let reading = table::f64_column(t, &format!("laser_{side}_mm"))?;
        let mut pts = Vec::new();
        for (w, r) in &levels {
            let settled: Vec<f64> = r
                .iter()
                .filter(|&&i| time[i] - time[r[0]] >= params.weight_settle_s)
                .map(|&i| reading[i])
                .collect();
            if settled.is_empty() {
                return Err(table::bad(
                    t,
                    "added_weight_n",
                    r[0],
                    &format!("the {w} N level lasts less than `weight_settle_s` ({} s)", params.weight_settle_s),
                ));
            }
            pts.push((
                params.weight_share_per_box * w,
                settled.iter().sum::<f64>() / settled.len() as f64,
                *w,
            ));
        }
        let n = pts.len() as f64;
        let (mf, mr) = (pts.iter().map(|p| p.0).sum::<f64>() / n, pts.iter().map(|p| p.1).sum::<f64>() / n);
        let sff: f64 = pts.iter().map(|p| (p.0 - mf).powi(2)).sum();
        let sfr: f64 = pts.iter().map(|p| (p.0 - mf) * (p.1 - mr)).sum();
        let slope = sfr / sff;
        if slope.is_nan() || slope >= 0.0 {
            return Err(StageError::Invalid {
                artifact: t.source.clone(),
                message: format!("laser_{side}_mm does not shorten as weight is added (slope {slope} mm/N): check the sign or the laser"),
            });
        }
        let k = -1.0 / (params.springs_per_box as f64 * slope);
        let intercept = mr - slope * mf;
        let res: Vec<f64> = pts.iter().map(|p| (p.1 - (intercept + slope * p.0)) * 1e3).collect();
        for (i, p) in pts.iter().enumerate() {
            sp_side.push(side.to_owned());
            sp_level.push(i as i64);
            sp_w.push(p.2);
            sp_f.push(p.0);
            sp_d.push(intercept - p.1);
            sp_fit.push(-slope * p.0);
        }
        rows.push((side.to_owned(), k, signal::rms(&res)));
    }
    let points = table::frame(vec![
        strs("side", sp_side),
        i64s("level", sp_level),
        f64s("added_weight_n", sp_w),
        f64s("box_force_n", sp_f),
        f64s("deflection_mm", sp_d),
        f64s("fitted_mm", sp_fit),
    ])?;
    Ok((Springs { rows }, points))
}
