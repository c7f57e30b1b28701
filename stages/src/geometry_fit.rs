//! Stage `geometry_fit` (thesis 2.5, Eq. 2.9): the ideal track that best fits the
//! synchronised centre line, by nonlinear least squares on the distance of each
//! measured point to its closest point on the ideal centre line. Two phases, as in
//! the thesis:
//! 1. horizontal: interior section starts, one curvature per curve, and the placement
//!    of the track in F1 (heading, and the lateral offset of its origin from the first
//!    surveyed point, which fixes s = 0 there); residual = signed lateral distance;
//! 2. vertical: vertex positions, slopes and transition radii, and the placement in
//!    height (offset, and the tilt of F1 against the track's level); residual =
//!    height difference at each point's s.
//!
//! The cant at each row of every curve then follows from the inclinometer by linear
//! least squares: the ideal superelevation is linear in the rows' cant values.
//!
//! Parameters that the data cannot determine stay as given and are marked unfitted:
//! the first and last rows, a joint between two tangents, a final vertical row that
//! changes nothing.

use crate::math;
use serde::{Deserialize, Serialize};

use nalgebra::{DMatrix, Vector3};

use crate::api::{ColumnDecl, InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput, Table};
use crate::models::lsq::{self, Report};
use crate::models::meter;
use crate::models::rigid::{EulerZxy, RigidTransform};
use crate::models::track::{HorizontalRow, Track, VerticalProfile, VerticalRow};
use crate::table::{self, bools, f64s, i64s, optional_f64s, strs};

pub struct GeometryFit;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// Starting horizontal table (Table 2.4 by default).
    pub initial_horizontal: Vec<HorizontalRow>,
    /// Starting vertical table (Table 2.6 by default, see `default_vertical`).
    pub initial_vertical: Vec<VerticalRow>,
    pub max_iterations: usize,
    /// Fewer centre-line points than this is an error.
    pub min_points: usize,
    /// A hole in the centre line wider than this is an error.
    pub max_gap_m: f64,
    /// A fit whose RMS residual stays above this has not found the track: an error.
    pub max_rms_mm: f64,
    /// The shortest vertical transition the fit may make. 50 mm survey steps do not
    /// resolve shorter waves (thesis 2.4.1.1), so the data cannot tell a shorter
    /// transition from a slope break, and the simulations low-pass the rails at this
    /// wavelength: a shorter one would be a kink the vehicle meets whole (seed 33's
    /// 3 mm transition at s 77.16 m stalled the 3D model's step control).
    pub min_vertical_transition_m: f64,
    /// A transition radius counts as identified when its 95 % interval is within this
    /// fraction of its value; otherwise Table 2.7 and the report mark it not
    /// identifiable (docs/conventions.md, section 2).
    pub identifiable_radius_fraction: f64,
}

/// Table 2.4 as the thesis prints it (`HorizontalRow::thesis_print`): the second curve
/// a clothoid, a short circle from 59 m to 62 m and a clothoid, as in Table 2.5, its
/// cant read as the inclinometer measured it (`apply_second_curve_cant_reading`): held
/// from 59 m to the tangent at 74 m and run out by the row at 77 m.
pub fn default_horizontal() -> Vec<HorizontalRow> {
    let mut rows = HorizontalRow::thesis_print(&[
        (0.0, 0.0, 0.0),
        (21.0, 0.0, 0.0),
        (24.0, -0.0385, 1.3),
        (50.0, -0.0385, 0.0),
        (53.0, 0.0, 0.0),
        (59.0, 0.167, 0.0),
        (62.0, 0.167, 5.18),
        (74.0, 0.0, 0.0),
        (77.0, 0.0, 0.0),
        (89.0, 0.0, 0.0),
    ]);
    crate::models::track::apply_second_curve_cant_reading(&mut rows);
    rows
}

/// Table 2.6, plus the two rows of the slight early grade (s 21 and 36) that the
/// optimised Table 2.7 has: this fit does not insert sections by itself.
pub fn default_vertical() -> Vec<VerticalRow> {
    VerticalRow::table(&[
        (0.0, 0.0, 0.0),
        (21.0, 10.0, 0.0005),
        (36.0, 0.0, 0.0),
        (77.0, 200.0, 0.00375),
        (81.0, -200.0, 0.0),
        (84.0, -200.0, -0.005),
        (87.0, 200.0, 0.0),
        (89.0, 0.0, 0.0),
    ])
}

impl Default for Params {
    fn default() -> Self {
        Params {
            initial_horizontal: default_horizontal(),
            initial_vertical: default_vertical(),
            // the early grade's transition (R 10 m over a slope change of 0.00035) is
            // 3.5 mm long, a nearly free parameter: on some campaigns the vertical phase
            // needs about 260 iterations to meet its cost tolerance
            max_iterations: 500,
            min_points: 50,
            max_gap_m: 0.5,
            max_rms_mm: 5.0,
            min_vertical_transition_m: 0.2,
            identifiable_radius_fraction: 0.15,
        }
    }
}

const HORIZONTAL_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "s_m",
        doc: "start of the section (Table 2.5)",
    },
    ColumnDecl {
        name: "curvature_1_m",
        doc: "curvature at the row, > 0 turning left",
    },
    ColumnDecl {
        name: "cant_mm",
        doc: "cant at the row (linear between rows), from the inclinometer",
    },
    ColumnDecl {
        name: "fitted",
        doc: "false where the data cannot determine the row's s",
    },
    ColumnDecl {
        name: "curvature_fitted",
        doc: "the row's curvature is a fitted parameter (one per curve)",
    },
    ColumnDecl {
        name: "s_from_cant",
        doc: "the row's s was placed by the inclinometer (it ends a cant run-out on a straight), not by the plan",
    },
    ColumnDecl {
        name: "cant_fitted",
        doc: "the row's cant was fitted to the inclinometer",
    },
    ColumnDecl {
        name: "initial_s_m",
        doc: "the row's initial estimate (Table 2.4, the fit's start)",
    },
    ColumnDecl {
        name: "initial_curvature_1_m",
        doc: "the row's initial curvature (Table 2.4)",
    },
    ColumnDecl {
        name: "initial_cant_mm",
        doc: "the row's initial cant (Table 2.4)",
    },
];
const VERTICAL_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "s_m",
        doc: "vertex: start of the constant-slope section (Table 2.7)",
    },
    ColumnDecl {
        name: "radius_m",
        doc: "transition radius, signed as the slope change; 0 a slope break",
    },
    ColumnDecl {
        name: "slope_rad",
        doc: "slope of the section, > 0 ascending",
    },
    ColumnDecl {
        name: "fitted",
        doc: "false where the row was held as given",
    },
    ColumnDecl {
        name: "middle_m",
        doc: "where the two grade lines meet, the transition's middle (what the survey places best)",
    },
    ColumnDecl {
        name: "transition_m",
        doc: "length of the row's transition, |R (slope change)|",
    },
    ColumnDecl {
        name: "middle_se_m",
        doc: "standard error of the middle, the irregularities' correlation along s included (docs/conventions.md 2)",
    },
    ColumnDecl {
        name: "transition_se_m",
        doc: "standard error of the transition's length, likewise",
    },
    ColumnDecl {
        name: "radius_se_m",
        doc: "standard error of the radius, likewise",
    },
    ColumnDecl {
        name: "slope_se_rad",
        doc: "standard error of the slope, likewise",
    },
    ColumnDecl {
        name: "radius_identifiable",
        doc: "the radius's 95 % interval is within `identifiable_radius_fraction` of it; false: the survey cannot tell it from the rail's own waviness",
    },
    ColumnDecl {
        name: "at_min_transition",
        doc: "the transition is at the shortest the fit may make (`min_vertical_transition_m`): it is at most that long",
    },
    ColumnDecl {
        name: "initial_s_m",
        doc: "the row's initial estimate (Table 2.6, the fit's start)",
    },
    ColumnDecl {
        name: "initial_radius_m",
        doc: "the row's initial transition radius (Table 2.6)",
    },
    ColumnDecl {
        name: "initial_slope_rad",
        doc: "the row's initial slope (Table 2.6)",
    },
];
const PLACEMENT_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "tx_m",
        doc: "track origin (s = 0) in F1",
    },
    ColumnDecl {
        name: "ty_m",
        doc: "track origin in F1, y",
    },
    ColumnDecl {
        name: "tz_m",
        doc: "track origin in F1, z",
    },
    ColumnDecl {
        name: "yaw_deg",
        doc: "initial heading of the track in F1",
    },
    ColumnDecl {
        name: "roll_deg",
        doc: "tilt of F1 against the track's level, about X",
    },
    ColumnDecl {
        name: "pitch_deg",
        doc: "about Y",
    },
];
const RESIDUAL_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "order_index",
        doc: "centre-line point",
    },
    ColumnDecl {
        name: "s_m",
        doc: "arc length of its closest point on the fitted track",
    },
    ColumnDecl {
        name: "lateral_mm",
        doc: "horizontal residual, > 0 left of the fitted track",
    },
    ColumnDecl {
        name: "vertical_mm",
        doc: "vertical residual, > 0 above",
    },
];
const STATS_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "phase",
        doc: "horizontal or vertical",
    },
    ColumnDecl {
        name: "points",
        doc: "centre-line points in the fit",
    },
    ColumnDecl {
        name: "parameters",
        doc: "free parameters",
    },
    ColumnDecl {
        name: "rms_initial_mm",
        doc: "RMS residual at the start",
    },
    ColumnDecl {
        name: "rms_final_mm",
        doc: "RMS residual at the solution; MSE of Eq. 2.9 is its square",
    },
    ColumnDecl {
        name: "iterations",
        doc: "Levenberg-Marquardt iterations",
    },
    ColumnDecl {
        name: "evaluations",
        doc: "residual evaluations",
    },
    ColumnDecl {
        name: "gradient_norm",
        doc: "scaled gradient at the solution",
    },
    ColumnDecl {
        name: "converged",
        doc: "the phase stopped on a convergence test",
    },
    ColumnDecl {
        name: "stop_reason",
        doc: "why Levenberg-Marquardt stopped",
    },
];

impl Stage for GeometryFit {
    const KIND: &'static str = "geometry_fit";
    const DOC: &'static str = "ideal track tables fitted to the centre line (Eq. 2.9), cant from the inclinometer";
    const MODULE: &'static str = "geometry_fit.rs";
    const INPUTS: &'static [InputDecl] = &[
        InputDecl {
            slot: "centre_line",
            many: false,
            optional: false,
            doc: "station_sync.centre_line",
        },
        InputDecl {
            slot: "meter",
            many: false,
            optional: false,
            doc: "gauge and cant meter readings: step, s_m, lvdt_mm, tilt_deg",
        },
        InputDecl {
            slot: "calliper",
            many: false,
            optional: false,
            doc: "the first gauge read with a vernier calliper: gauge_mm",
        },
    ];
    const OUTPUTS: &'static [OutputDecl] = &[
        OutputDecl {
            name: "horizontal",
            doc: "optimised horizontal table (Table 2.5)",
            columns: HORIZONTAL_COLUMNS,
        },
        OutputDecl {
            name: "vertical",
            doc: "optimised vertical table (Table 2.7)",
            columns: VERTICAL_COLUMNS,
        },
        OutputDecl {
            name: "placement",
            doc: "the ideal track's frame in F1",
            columns: PLACEMENT_COLUMNS,
        },
        OutputDecl {
            name: "residuals",
            doc: "per-point residuals of the fit",
            columns: RESIDUAL_COLUMNS,
        },
        OutputDecl {
            name: "fit_stats",
            doc: "convergence of each phase",
            columns: STATS_COLUMNS,
        },
    ];
    type Params = Params;

    fn run(params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        let centre = inputs.one("centre_line")?;
        let points = read_centre_line(centre, params)?;
        let meter_table = inputs.one("meter")?;
        let meter = meter::read(meter_table, inputs.one("calliper")?)?;
        let gauge_m = meter.mean_gauge_mm() * 1e-3;
        let invalid = |m: String| StageError::Invalid {
            artifact: "params of geometry_fit".into(),
            message: m,
        };
        Track::new(&params.initial_horizontal, &params.initial_vertical, gauge_m).map_err(|e| invalid(format!("initial tables: {e}")))?;

        // wall times go to the summary only, never into an artifact
        let started = std::time::Instant::now();
        let h = fit_horizontal(&points, params, gauge_m)?;
        let horizontal_s = started.elapsed().as_secs_f64();
        let v = fit_vertical(&points, &h, params, gauge_m)?;
        let vertical_s = started.elapsed().as_secs_f64() - horizontal_s;
        let mut horizontal = h.table.clone();
        meter.require_cover(&meter_table.source, 0.0, h.s.iter().copied().fold(0.0, f64::max), 1.0)?;
        let mut s_fitted = h.fitted.clone();
        let cant_fitted = fit_cant_and_run_outs(&mut horizontal, &mut s_fitted, &v.table, gauge_m, &meter)?;
        let s_from_cant: Vec<bool> = s_fitted.iter().zip(&h.fitted).map(|(now, plan)| *now && !*plan).collect();
        let curvature_fitted: Vec<bool> = horizontal.iter().map(|r| r.curvature_1_m != 0.0).collect();

        let track = Track::new(&horizontal, &v.table, gauge_m).map_err(|e| StageError::Numerical(format!("fitted tables: {e}")))?;
        let placement = v.placement;
        let to_track = placement.inverse();
        let mut summary = vec![format!(
            "horizontal: RMS {:.3} -> {:.3} mm in {} iterations ({}); vertical: RMS {:.3} -> {:.3} mm in {} iterations ({})",
            rms_mm(h.report.initial_cost, h.report.residual_count),
            rms_mm(h.report.cost, h.report.residual_count),
            h.report.iterations,
            h.report.stop.name(),
            rms_mm(v.report.initial_cost, v.report.residual_count),
            rms_mm(v.report.cost, v.report.residual_count),
            v.report.iterations,
            v.report.stop.name()
        )];
        summary.push(format!(
            "{} points; time: horizontal {horizontal_s:.2} s ({} residual evaluations), vertical {vertical_s:.2} s ({})",
            points.p.len(),
            h.report.evaluations,
            v.report.evaluations
        ));
        summary.push("horizontal (fitted | thesis Table 2.5):".into());
        let thesis_h = crate::models::track::thesis_optimised_horizontal();
        for (i, row) in horizontal.iter().enumerate() {
            let t = thesis_h.get(i);
            summary.push(format!(
                "  s {:>8.3} k {:>8.5} cant {:>5.2} | s {:>8.3} k {:>8.5} cant {:>5.2}",
                row.s_m,
                row.curvature_1_m,
                row.cant_mm,
                t.map_or(f64::NAN, |t| t.s_m),
                t.map_or(f64::NAN, |t| t.curvature_1_m),
                t.map_or(f64::NAN, |t| t.cant_mm)
            ));
        }
        summary.push("vertical (fitted | thesis Table 2.7):".into());
        let thesis_v = crate::models::track::thesis_optimised_vertical();
        for (i, row) in v.table.iter().enumerate() {
            let t = thesis_v.get(i);
            summary.push(format!(
                "  s {:>7.3} R {:>8.2} slope {:>9.5} | s {:>7.3} R {:>8.2} slope {:>9.5}",
                row.s_m,
                row.radius_m,
                row.slope_rad,
                t.map_or(f64::NAN, |t| t.s_m),
                t.map_or(f64::NAN, |t| t.radius_m),
                t.map_or(f64::NAN, |t| t.slope_rad)
            ));
        }

        // final residuals in 3D against the fitted track
        let (mut order, mut s_out, mut lat, mut vert) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut hint = None;
        for (k, p) in points.p.iter().enumerate() {
            let q = track.project(&to_track.apply(p), hint);
            hint = Some(q.s_m);
            order.push(points.order[k]);
            s_out.push(q.s_m);
            lat.push(q.local.y * 1e3);
            vert.push(q.local.z * 1e3);
        }

        let mut out = StageOutput {
            summary,
            ..Default::default()
        };
        out.tables.insert(
            "horizontal".into(),
            table::frame(vec![
                f64s("s_m", horizontal.iter().map(|r| r.s_m).collect()),
                f64s("curvature_1_m", horizontal.iter().map(|r| r.curvature_1_m).collect()),
                f64s("cant_mm", horizontal.iter().map(|r| r.cant_mm).collect()),
                bools("fitted", s_fitted),
                bools("s_from_cant", s_from_cant),
                bools("curvature_fitted", curvature_fitted),
                bools("cant_fitted", cant_fitted),
                // the fit keeps the rows of its start, so the start goes beside them
                f64s("initial_s_m", params.initial_horizontal.iter().map(|r| r.s_m).collect()),
                f64s(
                    "initial_curvature_1_m",
                    params.initial_horizontal.iter().map(|r| r.curvature_1_m).collect(),
                ),
                f64s("initial_cant_mm", params.initial_horizontal.iter().map(|r| r.cant_mm).collect()),
            ])?,
        );
        out.tables.insert(
            "vertical".into(),
            table::frame(vec![
                f64s("s_m", v.table.iter().map(|r| r.s_m).collect()),
                f64s("radius_m", v.table.iter().map(|r| r.radius_m).collect()),
                f64s("slope_rad", v.table.iter().map(|r| r.slope_rad).collect()),
                bools("fitted", v.fitted.clone()),
                f64s("middle_m", v.uncertainty.iter().map(|u| u.middle_m).collect()),
                f64s("transition_m", v.uncertainty.iter().map(|u| u.transition_m).collect()),
                optional_f64s("middle_se_m", v.uncertainty.iter().map(|u| u.middle_se_m).collect()),
                optional_f64s("transition_se_m", v.uncertainty.iter().map(|u| u.transition_se_m).collect()),
                optional_f64s("radius_se_m", v.uncertainty.iter().map(|u| u.radius_se_m).collect()),
                optional_f64s("slope_se_rad", v.uncertainty.iter().map(|u| u.slope_se_rad).collect()),
                bools("radius_identifiable", v.uncertainty.iter().map(|u| u.radius_identifiable).collect()),
                bools("at_min_transition", v.uncertainty.iter().map(|u| u.at_min_transition).collect()),
                f64s("initial_s_m", params.initial_vertical.iter().map(|r| r.s_m).collect()),
                f64s("initial_radius_m", params.initial_vertical.iter().map(|r| r.radius_m).collect()),
                f64s("initial_slope_rad", params.initial_vertical.iter().map(|r| r.slope_rad).collect()),
            ])?,
        );
        let e = placement.euler();
        out.tables.insert(
            "placement".into(),
            table::frame(vec![
                f64s("tx_m", vec![placement.translation.x]),
                f64s("ty_m", vec![placement.translation.y]),
                f64s("tz_m", vec![placement.translation.z]),
                f64s("yaw_deg", vec![e.yaw.to_degrees()]),
                f64s("roll_deg", vec![e.roll.to_degrees()]),
                f64s("pitch_deg", vec![e.pitch.to_degrees()]),
            ])?,
        );
        out.tables.insert(
            "residuals".into(),
            table::frame(vec![
                i64s("order_index", order),
                f64s("s_m", s_out),
                f64s("lateral_mm", lat),
                f64s("vertical_mm", vert),
            ])?,
        );
        let reports = [("horizontal", &h.report), ("vertical", &v.report)];
        out.tables.insert(
            "fit_stats".into(),
            table::frame(vec![
                strs("phase", reports.iter().map(|r| r.0.to_owned()).collect()),
                i64s("points", reports.iter().map(|r| r.1.residual_count as i64).collect()),
                i64s("parameters", vec![h.free as i64, v.free as i64]),
                f64s(
                    "rms_initial_mm",
                    reports.iter().map(|r| rms_mm(r.1.initial_cost, r.1.residual_count)).collect(),
                ),
                f64s(
                    "rms_final_mm",
                    reports.iter().map(|r| rms_mm(r.1.cost, r.1.residual_count)).collect(),
                ),
                i64s("iterations", reports.iter().map(|r| r.1.iterations as i64).collect()),
                i64s("evaluations", reports.iter().map(|r| r.1.evaluations as i64).collect()),
                f64s("gradient_norm", reports.iter().map(|r| r.1.gradient_norm).collect()),
                bools("converged", reports.iter().map(|r| r.1.stop.converged()).collect()),
                strs("stop_reason", reports.iter().map(|r| r.1.stop.name().to_owned()).collect()),
            ])?,
        );
        Ok(out)
    }
}

fn rms_mm(cost: f64, n: usize) -> f64 {
    (2.0 * cost / n.max(1) as f64).sqrt() * 1e3
}

#[derive(Debug)]
pub struct CentrePoints {
    pub order: Vec<i64>,
    pub p: Vec<Vector3<f64>>,
}

pub fn read_centre_line(t: &Table, params: &Params) -> Result<CentrePoints, StageError> {
    // whatever the param says, a fit needs more points than parameters
    table::require_rows(t, params.min_points.max(30))?;
    let order = table::i64_column(t, "order_index")?;
    let x = table::f64_column(t, "x_m")?;
    let y = table::f64_column(t, "y_m")?;
    let z = table::f64_column(t, "z_m")?;
    let p: Vec<Vector3<f64>> = (0..x.len()).map(|i| Vector3::new(x[i], y[i], z[i])).collect();
    for (i, w) in p.windows(2).enumerate() {
        let gap = (w[1] - w[0]).norm();
        if gap > params.max_gap_m {
            return Err(table::bad(
                t,
                "x_m, y_m, z_m",
                i + 1,
                &format!(
                    "a gap of {gap:.2} m in the centre line after the previous point (at most {} m allowed)",
                    params.max_gap_m
                ),
            ));
        }
    }
    Ok(CentrePoints { order, p })
}

/// Curves of a horizontal table: runs of consecutive rows with non-zero curvature.
fn curve_groups(rows: &[HorizontalRow]) -> Vec<Vec<usize>> {
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let mut open = false;
    for (i, r) in rows.iter().enumerate() {
        if r.curvature_1_m != 0.0 {
            if !open {
                groups.push(Vec::new());
            }
            groups.last_mut().expect("group opened").push(i);
            open = true;
        } else {
            open = false;
        }
    }
    groups
}

pub struct HorizontalFit {
    pub table: Vec<HorizontalRow>,
    pub fitted: Vec<bool>,
    pub free: usize,
    pub report: Report,
    /// Origin of the track in F1 and its initial heading.
    pub origin: Vector3<f64>,
    pub heading: f64,
    /// s of each point on the fitted track.
    pub s: Vec<f64>,
}

/// Points per task when a residual or Jacobian is spread over the cores.
const POINTS_PER_BLOCK: usize = 256;

fn lsq_options(params: &Params) -> lsq::Options {
    lsq::Options {
        max_iterations: params.max_iterations,
        ..Default::default()
    }
}

fn fit_error(phase: &str, report: &Report, params: &Params) -> Option<StageError> {
    let rms = rms_mm(report.cost, report.residual_count);
    if !report.stop.converged() || rms > params.max_rms_mm {
        Some(StageError::Numerical(format!(
            "geometry_fit, {phase} phase: the fit did not converge ({}, {} iterations, RMS residual {rms:.2} mm, limit {} mm); check the initial tables",
            report.stop.name(),
            report.iterations,
            params.max_rms_mm
        )))
    } else {
        None
    }
}

pub fn fit_horizontal(points: &CentrePoints, params: &Params, gauge_m: f64) -> Result<HorizontalFit, StageError> {
    let rows = &params.initial_horizontal;
    let n = rows.len();
    let tangent = |i: usize| rows[i].curvature_1_m == 0.0 && rows[i + 1].curvature_1_m == 0.0;
    // interior rows whose s shapes the track: not a joint between two tangents
    let free_s: Vec<usize> = (1..n - 1).filter(|&i| !(tangent(i - 1) && tangent(i))).collect();
    let groups = curve_groups(rows);
    let first = points.p[0];
    let ahead = points.p[points.p.len().min(20) - 1];
    let heading0 = math::atan2(ahead.y - first.y, ahead.x - first.x);
    let flat = [VerticalRow {
        s_m: 0.0,
        radius_m: 0.0,
        slope_rad: 0.0,
    }];

    let build = |p: &[f64]| -> Result<(Track, Vector3<f64>, f64), String> {
        let mut table = rows.clone();
        for (k, &i) in free_s.iter().enumerate() {
            table[i].s_m = p[2 + k];
        }
        for (g, group) in groups.iter().enumerate() {
            for &i in group {
                table[i].curvature_1_m = p[2 + free_s.len() + g];
            }
        }
        let track = Track::new(&table, &flat, gauge_m).map_err(|e| e.to_string())?;
        let heading = p[1];
        let origin = first + Vector3::new(-math::sin(heading), math::cos(heading), 0.0) * p[0];
        Ok((track, origin, heading))
    };
    let to_track = |origin: &Vector3<f64>, heading: f64, q: &Vector3<f64>| {
        let d = q - origin;
        let (s, c) = math::sin_cos(heading);
        (c * d.x + s * d.y, -s * d.x + c * d.y)
    };
    let mut start = vec![0.0, heading0];
    start.extend(free_s.iter().map(|&i| rows[i].s_m));
    start.extend(groups.iter().map(|g| rows[g[0]].curvature_1_m));
    let mut typical = vec![0.01, 0.01];
    typical.extend(free_s.iter().map(|_| 1.0));
    typical.extend(groups.iter().map(|g| rows[g[0]].curvature_1_m.abs().max(1e-3)));
    // hints: each point's s on the starting track
    let hints: Vec<f64> = {
        let (track, origin, heading) =
            build(&start).map_err(|e| StageError::Numerical(format!("geometry_fit: initial horizontal table: {e}")))?;
        let mut hint = None;
        points
            .p
            .iter()
            .map(|q| {
                let (x, y) = to_track(&origin, heading, q);
                let (s, _) = track.project_plan(x, y, hint);
                hint = Some(s);
                s
            })
            .collect()
    };
    // the points in blocks over the cores; each point's arithmetic is the same on any
    // number of them
    let blocks: Vec<std::ops::Range<usize>> = (0..points.p.len())
        .step_by(POINTS_PER_BLOCK)
        .map(|a| a..(a + POINTS_PER_BLOCK).min(points.p.len()))
        .collect();
    let residuals = |p: &[f64]| -> Result<Vec<f64>, String> {
        let (track, origin, heading) = build(p)?;
        let block = |range: &std::ops::Range<usize>| -> Vec<f64> {
            range
                .clone()
                .map(|i| {
                    let (x, y) = to_track(&origin, heading, &points.p[i]);
                    track.project_plan(x, y, Some(hints[i])).1
                })
                .collect()
        };
        Ok(crate::parallel::map(&blocks, block).concat())
    };
    // In closed form: a residual is r = n(s) . (Q - C(s)) at the closest point s, where
    // d/ds vanishes, so dr = n . (dQ - dC(s)): dQ from the placement, dC(s) at fixed s
    // from the table (Track::plan_derivatives). One evaluation instead of 2n.
    let jacobian = |p: &[f64]| -> Result<DMatrix<f64>, String> {
        let (track, origin, heading) = build(p)?;
        let derivatives = track.plan_derivatives();
        let block = |range: &std::ops::Range<usize>| -> Vec<Vec<f64>> {
            range
                .clone()
                .map(|i| {
                    let (x, y) = to_track(&origin, heading, &points.p[i]);
                    let at = derivatives.at(track.project_plan(x, y, Some(hints[i])).0);
                    let (sin, cos) = math::sin_cos(at.heading_rad);
                    let along_normal = |v: [f64; 2]| -sin * v[0] + cos * v[1];
                    // Q = R(heading)^T (q - origin), origin = first + p0 (-sin, cos)(heading)
                    let mut row = vec![along_normal([0.0, -1.0]), along_normal([y + p[0], -x])];
                    row.extend(free_s.iter().map(|&j| -along_normal(at.rows[j].d_ds)));
                    row.extend(
                        groups
                            .iter()
                            .map(|group| -group.iter().map(|&j| along_normal(at.rows[j].d_dcurvature)).sum::<f64>()),
                    );
                    row
                })
                .collect()
        };
        let rows = crate::parallel::map(&blocks, block).concat();
        Ok(DMatrix::from_fn(rows.len(), p.len(), |i, j| rows[i][j]))
    };
    let report = lsq::minimise_with_jacobian(residuals, jacobian, &start, &typical, &lsq_options(params))
        .map_err(|e| StageError::Numerical(format!("geometry_fit, horizontal phase: {e}")))?;
    if let Some(e) = fit_error("horizontal", &report, params) {
        return Err(e);
    }
    let (track, origin, heading) = build(&report.params).map_err(StageError::Numerical)?;
    let mut hint = None;
    let s: Vec<f64> = points
        .p
        .iter()
        .map(|q| {
            let (x, y) = to_track(&origin, heading, q);
            let (s, _) = track.project_plan(x, y, hint);
            hint = Some(s);
            s
        })
        .collect();
    let mut table = track.horizontal().to_vec();
    // the end row: as far as the survey reaches
    let reach = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if reach > table[n - 2].s_m {
        table[n - 1].s_m = (reach * 1e3).round() / 1e3;
    }
    let mut fitted = vec![false; n];
    for &i in &free_s {
        fitted[i] = true;
    }
    Ok(HorizontalFit {
        table,
        fitted,
        free: start.len(),
        report,
        origin,
        heading,
        s,
    })
}

pub struct VerticalFit {
    pub table: Vec<VerticalRow>,
    pub fitted: Vec<bool>,
    /// Per row: how well the survey pins it down.
    pub uncertainty: Vec<RowUncertainty>,
    pub free: usize,
    pub report: Report,
    /// The ideal track's frame in F1: p_F1 = placement(p_track).
    pub placement: RigidTransform,
}

/// How well the survey pins a vertical row down: standard errors from the fit's
/// Jacobian with the residuals' correlation along s (`Report::covariance_correlated`),
/// NaN where the row was not fitted or the covariance cannot be formed.
#[derive(Debug, Clone, Copy)]
pub struct RowUncertainty {
    pub middle_m: f64,
    pub transition_m: f64,
    pub middle_se_m: Option<f64>,
    pub transition_se_m: Option<f64>,
    pub radius_se_m: Option<f64>,
    pub slope_se_rad: Option<f64>,
    pub radius_identifiable: bool,
    pub at_min_transition: bool,
}

/// The residuals' autocovariance is pooled in bins of this lag, up to this distance:
/// the irregularities' waves reach 8 m, but a row's parameters are read from a few
/// metres around it.
const CORRELATION_BIN_M: f64 = 0.025;
const CORRELATION_BANDWIDTH_M: f64 = 4.0;

/// Free parameters of the vertical phase. The table's (vertex, radius, slope) is
/// fitted through the middle of each transition c, where the two grade lines meet, and
/// its length as l^2: then s = c - L/2 and R = L / (slope change), signed by
/// construction. The thesis's own parameters couple strongly (a new radius moves the
/// kink by L/2, a steeper grade at a fixed radius lengthens the transition into the
/// next one); these do not, and map onto them exactly.
#[derive(Clone, Copy)]
enum VParam {
    Middle(usize),
    RootLength(usize),
    Slope(usize),
}

pub fn fit_vertical(points: &CentrePoints, h: &HorizontalFit, params: &Params, gauge_m: f64) -> Result<VerticalFit, StageError> {
    let rows = &params.initial_vertical;
    let n = rows.len();
    let last_is_marker = n > 1 && rows[n - 1].radius_m == 0.0 && rows[n - 1].slope_rad == rows[n - 2].slope_rad;
    let plan = Track::new(
        &h.table,
        &[VerticalRow {
            s_m: 0.0,
            radius_m: 0.0,
            slope_rad: 0.0,
        }],
        gauge_m,
    )
    .map_err(|e| StageError::Numerical(e.to_string()))?;
    // each point's plan position on the track, fixed by the horizontal phase
    let plan_xy: Vec<(f64, f64)> = h.s.iter().map(|&s| plan.position(s)).map(|p| (p.x, p.y)).collect();
    let length = |i: usize| {
        if i == 0 {
            0.0
        } else {
            (rows[i].radius_m * (rows[i].slope_rad - rows[i - 1].slope_rad)).abs()
        }
    };

    let mut layout = Vec::new();
    let mut start = vec![points.p[0].z, 0.0, 0.0];
    let mut typical = vec![0.01, 1e-4, 1e-4];
    #[allow(clippy::needless_range_loop)] // i is the row and its predecessor i - 1
    for i in 1..n {
        if i == n - 1 && last_is_marker {
            continue;
        }
        layout.push(VParam::Middle(i));
        start.push(rows[i].s_m + 0.5 * length(i));
        typical.push(1.0);
        if rows[i].radius_m != 0.0 {
            layout.push(VParam::RootLength(i));
            start.push(length(i).sqrt());
            typical.push(0.1);
        }
        layout.push(VParam::Slope(i));
        start.push(rows[i].slope_rad);
        typical.push(1e-3);
    }
    let table_of = |p: &[f64]| {
        let mut t = rows.clone();
        let mut middle = vec![0.0; n];
        let mut len = vec![0.0; n];
        for (k, v) in layout.iter().enumerate() {
            match *v {
                VParam::Middle(i) => middle[i] = p[3 + k],
                VParam::RootLength(i) => len[i] = p[3 + k] * p[3 + k],
                VParam::Slope(i) => t[i].slope_rad = p[3 + k],
            }
        }
        for v in &layout {
            if let VParam::Middle(i) = *v {
                let change = t[i].slope_rad - t[i - 1].slope_rad;
                t[i].s_m = middle[i] - 0.5 * len[i];
                t[i].radius_m = if len[i] > 0.0 && change != 0.0 { len[i] / change } else { 0.0 };
            }
        }
        t
    };
    let placement_of = |p: &[f64]| {
        RigidTransform::from_euler(
            EulerZxy {
                yaw: h.heading,
                roll: p[1],
                pitch: p[2],
            },
            Vector3::new(h.origin.x, h.origin.y, p[0]),
        )
    };
    let residuals = |p: &[f64]| -> Result<Vec<f64>, String> {
        let profile = VerticalProfile::new(&table_of(p)).map_err(|e| e.to_string())?;
        let place = placement_of(p);
        Ok(points
            .p
            .iter()
            .zip(&h.s)
            .zip(&plan_xy)
            .map(|((q, &s), &(x, y))| q.z - place.apply(&Vector3::new(x, y, profile.elevation(s))).z)
            .collect())
    };
    // first the placement and the slopes alone: linear in them, and no transition can
    // run into the next while its length and middle are held
    let slopes_only: Vec<usize> = (0..start.len())
        .filter(|&k| k < 3 || matches!(layout[k - 3], VParam::Slope(_)))
        .collect();
    let sub = |q: &[f64]| {
        let mut p = start.clone();
        for (j, &k) in slopes_only.iter().enumerate() {
            p[k] = q[j];
        }
        p
    };
    let pre = lsq::minimise_parallel(
        |q: &[f64]| residuals(&sub(q)),
        &slopes_only.iter().map(|&k| start[k]).collect::<Vec<_>>(),
        &slopes_only.iter().map(|&k| typical[k]).collect::<Vec<_>>(),
        &lsq_options(params),
    )
    .map_err(|e| StageError::Numerical(format!("geometry_fit, vertical phase: {e}")))?;
    let start = sub(&pre.params);
    // no transition shorter than the survey resolves; the others free
    let root_floor = params.min_vertical_transition_m.max(0.0).sqrt();
    let bounds: Vec<[f64; 2]> = (0..start.len())
        .map(|k| match k.checked_sub(3).map(|k| layout[k]) {
            Some(VParam::RootLength(_)) => [root_floor, f64::INFINITY],
            _ => [f64::NEG_INFINITY, f64::INFINITY],
        })
        .collect();
    let start: Vec<f64> = start.iter().zip(&bounds).map(|(v, [lo, hi])| v.clamp(*lo, *hi)).collect();
    let opts = lsq::Options {
        bounds: Some(bounds),
        jacobian_at_solution: true,
        ..lsq_options(params)
    };
    let mut report = lsq::minimise_parallel(residuals, &start, &typical, &opts)
        .map_err(|e| StageError::Numerical(format!("geometry_fit, vertical phase: {e}")))?;
    report.initial_cost = pre.initial_cost;
    report.iterations += pre.iterations;
    report.evaluations += pre.evaluations;
    if let Some(e) = fit_error("vertical", &report, params) {
        return Err(e);
    }
    let mut table = table_of(&report.params);
    if last_is_marker {
        table[n - 1].s_m = table[n - 1].s_m.max(table[n - 2].s_m);
    }
    let mut fitted = vec![false; n];
    for v in &layout {
        if let VParam::Middle(i) = v {
            fitted[*i] = true;
        }
    }
    let uncertainty = vertical_uncertainty(&report, &layout, &table, &h.s, root_floor, params);
    Ok(VerticalFit {
        table,
        fitted,
        uncertainty,
        free: start.len(),
        placement: placement_of(&report.params),
        report,
    })
}

/// Each row's standard errors from the vertical fit, through the parameters it was fitted
/// in (middle, root of the length, slopes) by the delta method: L = l^2, R = L / (slope_i
/// - slope_i-1), s = middle - L / 2.
fn vertical_uncertainty(
    report: &Report,
    layout: &[VParam],
    table: &[VerticalRow],
    s_of_points: &[f64],
    root_floor: f64,
    params: &Params,
) -> Vec<RowUncertainty> {
    let n = table.len();
    let free: Vec<usize> = (0..report.params.len()).collect();
    let cov = report.covariance_correlated(s_of_points, CORRELATION_BIN_M, CORRELATION_BANDWIDTH_M, &free);
    let index = |want: &dyn Fn(&VParam) -> bool| layout.iter().position(want).map(|k| k + 3);
    (0..n)
        .map(|i| {
            let length = if i == 0 {
                0.0
            } else {
                (table[i].radius_m * (table[i].slope_rad - table[i - 1].slope_rad)).abs()
            };
            let middle_k = index(&|v| matches!(v, VParam::Middle(r) if *r == i));
            let root_k = index(&|v| matches!(v, VParam::RootLength(r) if *r == i));
            let slope_k = index(&|v| matches!(v, VParam::Slope(r) if *r == i));
            let before_k = if i > 0 {
                index(&|v| matches!(v, VParam::Slope(r) if *r == i - 1))
            } else {
                None
            };
            let mut u = RowUncertainty {
                middle_m: table[i].s_m + 0.5 * length,
                transition_m: length,
                middle_se_m: None,
                transition_se_m: None,
                radius_se_m: None,
                slope_se_rad: None,
                radius_identifiable: false,
                at_min_transition: root_k.is_some_and(|k| report.params[k] <= root_floor * (1.0 + 1e-9)),
            };
            let Some(c) = &cov else { return u };
            // the variance of a linear combination of the parameters (k, weight)
            let var = |terms: &[(Option<usize>, f64)]| {
                let mut v = 0.0;
                for (a, wa) in terms {
                    for (b, wb) in terms {
                        if let (Some(a), Some(b)) = (a, b) {
                            v += wa * wb * c[(*a, *b)];
                        }
                    }
                }
                v.max(0.0).sqrt()
            };
            u.middle_se_m = middle_k.map(|k| var(&[(Some(k), 1.0)]));
            u.slope_se_rad = slope_k.map(|k| var(&[(Some(k), 1.0)]));
            if let Some(k) = root_k {
                let root = report.params[k];
                let change = table[i].slope_rad - table[i - 1].slope_rad;
                u.transition_se_m = Some(var(&[(Some(k), 2.0 * root)]));
                // R = l^2 / (slope_i - slope_i-1): its partials in l and both slopes
                let radius = table[i].radius_m;
                let radius_se = var(&[
                    (Some(k), 2.0 * root / change),
                    (slope_k, -radius / change),
                    (before_k, radius / change),
                ]);
                u.radius_se_m = Some(radius_se);
                u.radius_identifiable = !u.at_min_transition && 1.96 * radius_se <= params.identifiable_radius_fraction * radius.abs();
            }
            u
        })
        .collect()
}

/// The cant rows (`fit_cant`), and the s of every row that ends a cant run-out on a
/// straight: a joint between two tangents, which the plan cannot place, next to a
/// row of zero curvature that carries cant. The inclinometer places it: the s that
/// leaves the least squared superelevation residual once the cants are fitted for it
/// (Levenberg-Marquardt over those rows' s, the linear cant fit inside). A placed row
/// is marked fitted in `s_fitted`. Returns, per row, whether its cant was fitted.
pub fn fit_cant_and_run_outs(
    horizontal: &mut [HorizontalRow],
    s_fitted: &mut [bool],
    vertical: &[VerticalRow],
    gauge_m: f64,
    meter: &meter::MeterPoints,
) -> Result<Vec<bool>, StageError> {
    let n = horizontal.len();
    let run_outs: Vec<usize> = (1..n.saturating_sub(1))
        .filter(|&i| {
            let (before, row, after) = (horizontal[i - 1], horizontal[i], horizontal[i + 1]);
            !s_fitted[i] && row.curvature_1_m == 0.0 && after.curvature_1_m == 0.0 && before.curvature_1_m == 0.0 && before.cant_mm != 0.0
        })
        .collect();
    if !run_outs.is_empty() {
        let start: Vec<f64> = run_outs.iter().map(|&i| horizontal[i].s_m).collect();
        let bounds: Vec<(f64, f64)> = run_outs
            .iter()
            .map(|&i| (horizontal[i - 1].s_m + 0.05, horizontal[i + 1].s_m - 0.05))
            .collect();
        let base = horizontal.to_vec();
        let residuals = |p: &[f64]| -> Result<Vec<f64>, String> {
            let mut rows = base.clone();
            for ((&i, &s), &(lo, hi)) in run_outs.iter().zip(p).zip(&bounds) {
                if !(lo..=hi).contains(&s) {
                    return Err(format!("row {i} at s {s} m leaves its tangents"));
                }
                rows[i].s_m = s;
            }
            fit_cant(&mut rows, vertical, gauge_m, meter).map_err(|e| e.to_string())?;
            let track = Track::new(&rows, vertical, gauge_m).map_err(|e| e.to_string())?;
            Ok(meter
                .s_m
                .iter()
                .zip(&meter.superelevation_mm)
                .map(|(s, h)| math::sin(track.roll(*s)) * gauge_m * 1e3 - h)
                .collect())
        };
        let opts = lsq::Options {
            max_iterations: 50,
            ..lsq::Options::default()
        };
        let report = lsq::minimise(residuals, &start, &vec![1.0; start.len()], &opts)
            .map_err(|e| StageError::Numerical(format!("geometry_fit: the cant run-outs: {e}")))?;
        for (&i, &s) in run_outs.iter().zip(&report.params) {
            // to the millimetre, as the cants to the micrometre: the bytes then do not
            // hang on the last bits of the search
            horizontal[i].s_m = (s * 1e3).round() / 1e3;
            s_fitted[i] = true;
        }
    }
    fit_cant(horizontal, vertical, gauge_m, meter)
}

/// The cant at every row of non-zero curvature, and at every row of zero curvature
/// that the start gives a cant (where a curve's cant runs out on a straight), by linear
/// least squares on the measured superelevation. The cant runs linearly between rows, and the signed
/// superelevation sin(roll) d is the cant with the side of the curve, so it is linear
/// in the row values: column j of the design matrix is the superelevation of the track
/// with 1 mm on row j alone. Cant is never negative (it raises the outer rail): a row
/// that comes out negative is held at 0 and the rest solved again (active set). A row
/// that no reading sees stays as given. Returns, per row, whether its cant was fitted.
pub fn fit_cant(
    horizontal: &mut [HorizontalRow],
    vertical: &[VerticalRow],
    gauge_m: f64,
    meter: &meter::MeterPoints,
) -> Result<Vec<bool>, StageError> {
    let candidates: Vec<usize> = (0..horizontal.len())
        .filter(|&i| horizontal[i].curvature_1_m != 0.0 || horizontal[i].cant_mm != 0.0)
        .collect();
    let mut columns: Vec<Vec<f64>> = Vec::with_capacity(candidates.len());
    for &j in &candidates {
        let mut unit: Vec<HorizontalRow> = horizontal.to_vec();
        for (i, r) in unit.iter_mut().enumerate() {
            r.cant_mm = if i == j { 1.0 } else { 0.0 };
        }
        let track = Track::new(&unit, vertical, gauge_m).map_err(|e| StageError::Numerical(e.to_string()))?;
        columns.push(meter.s_m.iter().map(|s| math::sin(track.roll(*s)) * gauge_m * 1e3).collect());
    }
    // rows that no reading sees (the meter ends before them) are left as given
    let seen = |c: usize| columns[c].iter().map(|b| b * b).sum::<f64>() > 1e-9;
    let mut active: Vec<usize> = (0..candidates.len()).filter(|&c| seen(c)).collect();
    let solved = loop {
        let n = active.len();
        let mut ata = nalgebra::DMatrix::<f64>::zeros(n, n);
        let mut aty = nalgebra::DVector::<f64>::zeros(n);
        for (a, &ca) in active.iter().enumerate() {
            aty[a] = columns[ca].iter().zip(&meter.superelevation_mm).map(|(b, h)| b * h).sum();
            for (b, &cb) in active.iter().enumerate() {
                ata[(a, b)] = columns[ca].iter().zip(&columns[cb]).map(|(x, y)| x * y).sum();
            }
        }
        let cant = ata
            .cholesky()
            .ok_or_else(|| StageError::Numerical("geometry_fit: the cant rows are not separable by the inclinometer readings".into()))?
            .solve(&aty);
        match (0..n).filter(|&a| cant[a] < 0.0).min_by(|&a, &b| cant[a].total_cmp(&cant[b])) {
            Some(worst) => {
                active.remove(worst);
            }
            None => break active.iter().copied().zip(cant.iter().copied()).collect::<Vec<_>>(),
        }
    };
    // a seen row held at 0 by the active set is fitted too: 0 is its estimate
    let mut fitted = vec![false; horizontal.len()];
    for (c, &row) in candidates.iter().enumerate() {
        if seen(c) {
            horizontal[row].cant_mm = 0.0;
            fitted[row] = true;
        }
    }
    for (c, cant) in solved {
        horizontal[candidates[c]].cant_mm = (cant * 1e3).round() / 1e3;
    }
    Ok(fitted)
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)] // the tests walk fitted and true tables row by row
mod tests {
    use super::*;
    use crate::models::track::{thesis_optimised_horizontal, thesis_optimised_vertical};

    const GAUGE_M: f64 = 0.1279;

    /// The thesis track every 50 mm, placed in a survey frame by a known rigid
    /// transform, with a 0.5 mm alignment wave and +-0.2 mm of deterministic noise.
    fn survey(step_m: f64) -> (CentrePoints, RigidTransform) {
        let track = Track::new(&thesis_optimised_horizontal(), &thesis_optimised_vertical(), GAUGE_M).unwrap();
        let place = RigidTransform::from_euler(
            EulerZxy {
                yaw: 2.1,
                roll: 1e-4,
                pitch: -5e-5,
            },
            Vector3::new(-11.0, -18.5, -0.6),
        );
        let mut noise = 7u64;
        let mut next = || {
            noise = noise.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((noise >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 4e-4
        };
        let n = (89.95 / step_m) as usize;
        let p = (0..=n)
            .map(|k| {
                let s = k as f64 * step_m;
                let off = Vector3::new(0.0, 5e-4 * math::sin(s / 1.7) + next(), next());
                place.apply(&(track.position(s) + track.frame(s) * off))
            })
            .collect();
        (
            CentrePoints {
                order: (0..=n as i64).collect(),
                p,
            },
            place,
        )
    }

    fn fit(points: &CentrePoints, params: &Params) -> (HorizontalFit, VerticalFit) {
        let h = fit_horizontal(points, params, GAUGE_M).unwrap();
        let v = fit_vertical(points, &h, params, GAUGE_M).unwrap();
        (h, v)
    }

    #[test]
    fn recovers_the_thesis_tables_and_the_placement_from_the_initial_estimates() {
        let (points, place) = survey(0.05);
        let (h, v) = fit(&points, &Params::default());
        let truth = thesis_optimised_horizontal();
        for i in 1..truth.len() - 1 {
            if h.fitted[i] {
                // the start of the 1.36 m clothoid into the first curve is the least
                // determined: the alignment wave moves it by centimetres
                assert!(
                    (h.table[i].s_m - truth[i].s_m).abs() < 0.1,
                    "row {i}: {} vs {}",
                    h.table[i].s_m,
                    truth[i].s_m
                );
            }
            if truth[i].curvature_1_m != 0.0 {
                // the alignment wave's own curvature, 0.5 mm / 1.7^2 m^2 = 1.7e-4 1/m, is
                // 0.1 % of the second curve's, whose circle is only 2.77 m long
                assert!(
                    (h.table[i].curvature_1_m / truth[i].curvature_1_m - 1.0).abs() < 3e-3,
                    "row {i} curvature {} vs {}",
                    h.table[i].curvature_1_m,
                    truth[i].curvature_1_m
                );
            }
        }
        let tv = thesis_optimised_vertical();
        for i in 1..tv.len() - 1 {
            assert!(
                (v.table[i].slope_rad - tv[i].slope_rad).abs() < 1e-3,
                "vertical row {i}: {} vs {}",
                v.table[i].slope_rad,
                tv[i].slope_rad
            );
        }
        assert!((v.placement.translation - place.translation).norm() < 2e-3);
        assert!((v.placement.euler().yaw - 2.1).abs() < 1e-4);
        assert!(rms_mm(v.report.cost, v.report.residual_count) < 0.5);
    }

    #[test]
    fn converges_from_starts_perturbed_by_a_metre_and_ten_percent() {
        let (points, _) = survey(0.05);
        let base = fit(&points, &Params::default());
        for (k, (ds, dk)) in [(1.0, 1.1), (-1.0, 0.9), (1.0, 0.9), (-1.0, 1.1)].into_iter().enumerate() {
            let mut params = Params::default();
            for (i, row) in params.initial_horizontal.iter_mut().enumerate() {
                if i > 0 && i + 1 < default_horizontal().len() {
                    row.s_m += if (i + k) % 2 == 0 { ds } else { -ds };
                }
                row.curvature_1_m *= dk;
            }
            let (h, v) = fit(&points, &params);
            for i in 0..h.table.len() {
                if h.fitted[i] {
                    assert!(
                        (h.table[i].s_m - base.0.table[i].s_m).abs() < 0.02,
                        "start {k}, row {i}: {} vs {}",
                        h.table[i].s_m,
                        base.0.table[i].s_m
                    );
                }
                assert!(
                    (h.table[i].curvature_1_m - base.0.table[i].curvature_1_m).abs() < 1e-5,
                    "start {k}, row {i} curvature"
                );
            }
            assert!(
                (v.report.cost - base.1.report.cost).abs() < 0.05 * base.1.report.cost,
                "start {k}: vertical cost"
            );
        }
    }

    /// Meter readings of a track every 50 mm, with a deterministic +-0.05 mm ripple.
    fn meter_of(track: &Track) -> meter::MeterPoints {
        let n = (track.length_m() / 0.05) as usize;
        let s_m: Vec<f64> = (0..=n).map(|k| k as f64 * 0.05).collect();
        let superelevation_mm = s_m
            .iter()
            .map(|&s| math::sin(track.roll(s)) * GAUGE_M * 1e3 + 0.05 * math::sin(s * 7.3))
            .collect();
        meter::MeterPoints {
            gauge_mm: vec![GAUGE_M * 1e3; s_m.len()],
            s_m,
            superelevation_mm,
        }
    }

    #[test]
    fn the_cant_is_fitted_row_by_row_whatever_the_rows_and_never_negative() {
        let truth = thesis_optimised_horizontal();
        let vertical = thesis_optimised_vertical();
        let track = Track::new(&truth, &vertical, GAUGE_M).unwrap();
        let meter = meter_of(&track);
        let mut start = truth.clone();
        for r in start.iter_mut() {
            r.cant_mm = if r.curvature_1_m != 0.0 || r.cant_mm != 0.0 { 3.0 } else { 0.0 };
        }
        let fitted = fit_cant(&mut start, &vertical, GAUGE_M, &meter).unwrap();
        for (i, row) in start.iter().enumerate() {
            assert_eq!(fitted[i], truth[i].curvature_1_m != 0.0 || truth[i].cant_mm != 0.0, "row {i}");
            // the first curve's circle at 1.3 mm on both its rows; the second curve's
            // 5.18 mm from its circle to the tangent where it runs out
            assert!(
                (row.cant_mm - truth[i].cant_mm).abs() < 0.02,
                "row {i}: {} vs {}",
                row.cant_mm,
                truth[i].cant_mm
            );
        }
        // a curve whose cant rises along the circle and another whose circle holds it:
        // four curve rows, each its own value
        let rows = HorizontalRow::table(&[
            (0.0, 0.0, 0.0),
            (5.0, 0.05, 1.0),
            (15.0, 0.05, 3.0),
            (20.0, 0.0, 0.0),
            (30.0, -0.1, 2.0),
            (40.0, -0.1, 2.0),
            (45.0, 0.0, 0.0),
            (50.0, 0.0, 0.0),
        ]);
        let flat = VerticalRow::table(&[(0.0, 0.0, 0.0)]);
        let meter = meter_of(&Track::new(&rows, &flat, GAUGE_M).unwrap());
        let mut guess = rows.clone();
        for r in guess.iter_mut() {
            r.cant_mm = 0.0;
        }
        fit_cant(&mut guess, &flat, GAUGE_M, &meter).unwrap();
        for (g, t) in guess.iter().zip(&rows) {
            assert!((g.cant_mm - t.cant_mm).abs() < 0.02, "{g:?} vs {t:?}");
        }
        // readings that lean the wrong way: the cant is held at 0, not made negative
        let mut wrong = meter.clone();
        for h in wrong.superelevation_mm.iter_mut() {
            *h = -*h;
        }
        let mut held = rows.clone();
        fit_cant(&mut held, &flat, GAUGE_M, &wrong).unwrap();
        assert!(held.iter().all(|r| r.cant_mm == 0.0), "{held:?}");
    }

    #[test]
    fn too_few_points_a_gap_and_a_hopeless_start_are_errors() {
        let (points, _) = survey(0.05);
        let frame = |pts: &CentrePoints| {
            let t = table::frame(vec![
                i64s("order_index", pts.order.clone()),
                f64s("x_m", pts.p.iter().map(|p| p.x).collect()),
                f64s("y_m", pts.p.iter().map(|p| p.y).collect()),
                f64s("z_m", pts.p.iter().map(|p| p.z).collect()),
            ])
            .unwrap();
            Table {
                source: "centre_line".into(),
                frame: t,
            }
        };
        let few = CentrePoints {
            order: points.order[..20].to_vec(),
            p: points.p[..20].to_vec(),
        };
        let e = read_centre_line(&frame(&few), &Params::default()).unwrap_err().to_string();
        assert!(e.contains("20 rows, at least 50"), "{e}");
        let mut gap = CentrePoints {
            order: points.order.clone(),
            p: points.p.clone(),
        };
        gap.p.drain(600..640);
        gap.order.drain(600..640);
        let e = read_centre_line(&frame(&gap), &Params::default()).unwrap_err().to_string();
        assert!(e.contains("row 600") && e.contains("gap of 2.0"), "{e}");
        let mut hopeless = Params::default();
        for row in hopeless.initial_horizontal.iter_mut() {
            row.curvature_1_m *= -1.0;
        }
        hopeless.max_iterations = 15;
        let e = fit_horizontal(&points, &hopeless, GAUGE_M).map(|_| ()).unwrap_err().to_string();
        assert!(e.contains("did not converge"), "{e}");
    }
}
