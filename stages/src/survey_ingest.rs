//! Stage `survey_ingest` (thesis 2.4.1.1): each still plateau of each total-station
//! stream becomes one centre-line point. The plate meter is moved in 50 mm steps and
//! held still a few seconds; the 20 Hz stream is a staircase. Wrong points are dropped
//! with a reason, never averaged in.
//!
//! Per stream, in order:
//! 1. gross samples (a range error on one reading) are found with a Hampel filter:
//!    farther than `gross_threshold_mm` from the median of their neighbours;
//! 2. the speed of the remaining samples is a central difference over
//!    `speed_half_window` samples; a sample is still below a threshold that the stream
//!    gives itself (below), or below `still_speed_mm_s` when that is set;
//! 3. runs of still samples with no time gap over `max_gap_s` (reflector lost) are
//!    plateaus; neighbouring plateaus closer than `merge_distance_mm` are one stop
//!    whose reading was interrupted;
//! 4. `settle_trim_s` after the start and `end_trim_s` before the end are discarded
//!    (the plate rocks when set down, and starts to move before the stream shows it);
//! 5. a plateau with fewer than `min_samples` left, or a scatter above
//!    `max_scatter_mm`, is dropped with its reason.
//!
//! The stillness threshold. Most samples of a stream are still (the plate is held
//! seconds and moved in about one), so the median speed is the speed that noise alone
//! gives a still plate. For white noise of the same deviation on each coordinate, the
//! difference of two readings has a chi distribution with 3 degrees of freedom, whose
//! median is 1.538 and whose 99th percentile is 3.368 deviations: the threshold is
//! 3.368 / 1.538 = 2.19 times the median speed, so that 1 % of still samples read as
//! moving (the merge of step 3 joins the pieces again). It follows the stream's own
//! noise, at any range and any step length; a fixed threshold does not: tuned for 50 mm
//! steps it takes the slow ends of 25 mm moves for still plate and joins two stops.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::api::{ColumnDecl, InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput, Table};
use crate::models::signal::median;
use crate::table::{self, f64s, i64s, strs};

pub struct SurveyIngest;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// Neighbours each side in the Hampel filter for gross samples.
    pub hampel_half_window: usize,
    pub gross_threshold_mm: f64,
    pub speed_half_window: usize,
    /// A fixed stillness threshold instead of the one each stream gives itself.
    pub still_speed_mm_s: Option<f64>,
    /// The derived threshold never falls below this (a noise-free stream).
    pub min_still_speed_mm_s: f64,
    pub max_gap_s: f64,
    pub merge_distance_mm: f64,
    pub settle_trim_s: f64,
    pub end_trim_s: f64,
    pub min_samples: usize,
    pub max_scatter_mm: f64,
    /// Coordinates beyond this are refused as a unit mistake (station frames are
    /// centred on the instrument, tens of metres from the track).
    pub max_abs_coordinate_m: f64,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            hampel_half_window: 3,
            gross_threshold_mm: 8.0,
            speed_half_window: 3,
            still_speed_mm_s: None,
            min_still_speed_mm_s: 0.5,
            max_gap_s: 0.3,
            merge_distance_mm: 8.0,
            settle_trim_s: 0.5,
            end_trim_s: 0.2,
            min_samples: 20,
            max_scatter_mm: 2.0,
            max_abs_coordinate_m: 1000.0,
        }
    }
}

const POINT_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "station_id",
        doc: "total-station set-up (1-based, order of the `streams` list)",
    },
    ColumnDecl {
        name: "step_index",
        doc: "ordinal of the plateau in its stream",
    },
    ColumnDecl {
        name: "x_m",
        doc: "mean x of the kept samples, station frame",
    },
    ColumnDecl {
        name: "y_m",
        doc: "mean y, station frame",
    },
    ColumnDecl {
        name: "z_m",
        doc: "mean z, station frame",
    },
    ColumnDecl {
        name: "n_samples",
        doc: "samples averaged",
    },
    ColumnDecl {
        name: "scatter_mm",
        doc: "RMS distance of the samples from their mean",
    },
    ColumnDecl {
        name: "t_start_s",
        doc: "first averaged sample",
    },
    ColumnDecl {
        name: "t_end_s",
        doc: "last averaged sample",
    },
    ColumnDecl {
        name: "first_sample",
        doc: "row of the first averaged sample in the stream",
    },
    ColumnDecl {
        name: "last_sample",
        doc: "row of the last averaged sample",
    },
    ColumnDecl {
        name: "kept",
        doc: "true when the point is a valid centre-line point",
    },
    ColumnDecl {
        name: "drop_reason",
        doc: "empty when kept; short_plateau or high_scatter",
    },
];

const SAMPLE_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "station_id",
        doc: "set-up",
    },
    ColumnDecl {
        name: "sample",
        doc: "row in the stream",
    },
    ColumnDecl {
        name: "t_s",
        doc: "time stamp",
    },
    ColumnDecl {
        name: "step_index",
        doc: "plateau the sample belongs to, -1 for none",
    },
    ColumnDecl {
        name: "role",
        doc: "used, gross, moving, trimmed, or dropped (in a dropped plateau)",
    },
];

impl Stage for SurveyIngest {
    const KIND: &'static str = "survey_ingest";
    const DOC: &'static str = "still plateaus of the total-station streams as centre-line points";
    const MODULE: &'static str = "survey_ingest.rs";
    const INPUTS: &'static [InputDecl] = &[InputDecl {
        slot: "streams",
        many: true,
        optional: false,
        doc: "one 20 Hz stream per set-up: t_s, x_m, y_m, z_m",
    }];
    const OUTPUTS: &'static [OutputDecl] = &[
        OutputDecl {
            name: "points",
            doc: "one row per plateau, kept or dropped with a reason",
            columns: POINT_COLUMNS,
        },
        OutputDecl {
            name: "samples",
            doc: "the role of every sample of every stream",
            columns: SAMPLE_COLUMNS,
        },
    ];
    type Params = Params;

    fn run(params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        check_params(params)?;
        let mut points = PointRows::default();
        let mut samples = SampleRows::default();
        let mut summary = Vec::new();
        for (index, stream) in inputs.many("streams")?.iter().enumerate() {
            let station = index as i64 + 1;
            let s = Stream::read(stream, params)?;
            let result = detect(&s, params);
            let kept = result.plateaus.iter().filter(|p| p.drop_reason.is_empty()).count();
            let gross = result.roles.iter().filter(|r| **r == Role::Gross).count();
            summary.push(format!(
                "station {station}: {} samples, {} plateaus, {kept} kept, {} dropped, {gross} gross samples; still below {:.2} mm/s ({})",
                s.t.len(),
                result.plateaus.len(),
                result.plateaus.len() - kept,
                result.still_speed_mm_s,
                if params.still_speed_mm_s.is_some() {
                    "fixed by the params"
                } else {
                    "from the stream's median speed"
                }
            ));
            points.push(station, &result);
            samples.push(station, &s, &result);
        }
        let mut out = StageOutput {
            summary,
            ..Default::default()
        };
        out.tables.insert("points".into(), points.into_frame()?);
        out.tables.insert("samples".into(), samples.into_frame()?);
        Ok(out)
    }
}

fn check_params(p: &Params) -> Result<(), StageError> {
    let positive = [
        ("gross_threshold_mm", p.gross_threshold_mm),
        ("still_speed_mm_s", p.still_speed_mm_s.unwrap_or(1.0)),
        ("min_still_speed_mm_s", p.min_still_speed_mm_s),
        ("max_gap_s", p.max_gap_s),
        ("merge_distance_mm", p.merge_distance_mm),
        ("max_scatter_mm", p.max_scatter_mm),
        ("max_abs_coordinate_m", p.max_abs_coordinate_m),
    ];
    for (name, v) in positive {
        if v.is_nan() || v <= 0.0 {
            return Err(StageError::Invalid {
                artifact: "params of survey_ingest".into(),
                message: format!("`{name}` must be positive, got {v}"),
            });
        }
    }
    if p.speed_half_window == 0 || p.min_samples == 0 {
        return Err(StageError::Invalid {
            artifact: "params of survey_ingest".into(),
            message: "`speed_half_window` and `min_samples` must be at least 1".into(),
        });
    }
    Ok(())
}

struct Stream {
    t: Vec<f64>,
    p: Vec<Vector3<f64>>,
}

impl Stream {
    fn read(table: &Table, params: &Params) -> Result<Stream, StageError> {
        table::require_rows(table, 2)?;
        let t = table::f64_column(table, "t_s")?;
        table::require_increasing(table, "t_s", &t)?;
        let mut cols = Vec::new();
        for name in ["x_m", "y_m", "z_m"] {
            let v = table::f64_column(table, name)?;
            table::require_magnitude(table, name, &v, params.max_abs_coordinate_m, "metres")?;
            cols.push(v);
        }
        let p = (0..t.len()).map(|i| Vector3::new(cols[0][i], cols[1][i], cols[2][i])).collect();
        Ok(Stream { t, p })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Used,
    Gross,
    Moving,
    Trimmed,
    Dropped,
}

impl Role {
    fn name(self) -> &'static str {
        match self {
            Role::Used => "used",
            Role::Gross => "gross",
            Role::Moving => "moving",
            Role::Trimmed => "trimmed",
            Role::Dropped => "dropped",
        }
    }
}

struct Plateau {
    mean: Vector3<f64>,
    samples: Vec<usize>,
    scatter_mm: f64,
    t_start_s: f64,
    t_end_s: f64,
    drop_reason: &'static str,
}

struct Detection {
    /// The stillness threshold used.
    still_speed_mm_s: f64,
    plateaus: Vec<Plateau>,
    roles: Vec<Role>,
    /// plateau of each sample, if any
    owner: Vec<Option<usize>>,
}

/// The 99th percentile of a chi distribution with 3 degrees of freedom over its median
/// (see the module doc).
const STILL_SPEED_PER_MEDIAN: f64 = 3.368 / 1.538;

fn detect(s: &Stream, params: &Params) -> Detection {
    let n = s.t.len();
    let mut roles = vec![Role::Moving; n];
    // 1. Hampel filter on each coordinate
    let h = params.hampel_half_window;
    let gross_m = params.gross_threshold_mm * 1e-3;
    let mut clean = Vec::with_capacity(n);
    #[allow(clippy::needless_range_loop)] // i indexes the stream and the roles alike
    for i in 0..n {
        let lo = i.saturating_sub(h);
        let hi = (i + h + 1).min(n);
        let med = Vector3::from_fn(|k, _| median((lo..hi).filter(|&j| j != i).map(|j| s.p[j][k]).collect()));
        if hi - lo > 2 && (s.p[i] - med).norm() > gross_m {
            roles[i] = Role::Gross;
        } else {
            clean.push(i);
        }
    }
    // 2. speed of the clean samples, and the threshold of stillness
    let w = params.speed_half_window;
    let speed_mm_s: Vec<f64> = (0..clean.len())
        .map(|k| {
            let a = clean[k.saturating_sub(w)];
            let b = clean[(k + w).min(clean.len() - 1)];
            let dt = s.t[b] - s.t[a];
            if dt > 0.0 {
                (s.p[b] - s.p[a]).norm() * 1e3 / dt
            } else {
                f64::INFINITY
            }
        })
        .collect();
    let still_speed_mm_s = params.still_speed_mm_s.unwrap_or_else(|| {
        let finite: Vec<f64> = speed_mm_s.iter().copied().filter(|v| v.is_finite()).collect();
        let typical = if finite.is_empty() { 0.0 } else { median(finite) };
        (STILL_SPEED_PER_MEDIAN * typical).max(params.min_still_speed_mm_s)
    });
    let still: Vec<bool> = speed_mm_s.iter().map(|v| *v < still_speed_mm_s).collect();
    // 3. runs of still samples without time gaps
    let mut runs: Vec<Vec<usize>> = Vec::new();
    let mut current: Vec<usize> = Vec::new();
    let mut last_clean: Option<usize> = None;
    for (k, &i) in clean.iter().enumerate() {
        let gap = last_clean.is_some_and(|j| s.t[i] - s.t[j] > params.max_gap_s);
        if (!still[k] || gap) && !current.is_empty() {
            runs.push(std::mem::take(&mut current));
        }
        if still[k] {
            current.push(i);
        }
        last_clean = Some(i);
    }
    if !current.is_empty() {
        runs.push(current);
    }
    // merge neighbours that are the same stop, read twice around a lost reflector
    let mean = |idx: &[usize]| idx.iter().fold(Vector3::zeros(), |a, &i| a + s.p[i]) / idx.len() as f64;
    let mut merged: Vec<Vec<usize>> = Vec::new();
    for run in runs {
        if let Some(prev) = merged.last_mut() {
            if (mean(prev) - mean(&run)).norm() * 1e3 < params.merge_distance_mm {
                prev.extend(run);
                continue;
            }
        }
        merged.push(run);
    }
    // 4. trims and 5. checks
    let mut owner = vec![None; n];
    let mut plateaus = Vec::with_capacity(merged.len());
    for run in merged {
        let t0 = s.t[run[0]] + params.settle_trim_s;
        let t1 = s.t[*run.last().unwrap()] - params.end_trim_s;
        let index = plateaus.len();
        let kept: Vec<usize> = run.iter().copied().filter(|&i| s.t[i] >= t0 && s.t[i] <= t1).collect();
        for &i in &run {
            roles[i] = Role::Trimmed;
            owner[i] = Some(index);
        }
        let (m, scatter_mm) = if kept.is_empty() {
            (mean(&run), f64::NAN)
        } else {
            let m = mean(&kept);
            let ss = kept.iter().map(|&i| (s.p[i] - m).norm_squared()).sum::<f64>();
            (m, (ss / kept.len() as f64).sqrt() * 1e3)
        };
        let drop_reason = if kept.len() < params.min_samples {
            "short_plateau"
        } else if scatter_mm > params.max_scatter_mm {
            "high_scatter"
        } else {
            ""
        };
        let role = if drop_reason.is_empty() { Role::Used } else { Role::Dropped };
        for &i in &kept {
            roles[i] = role;
        }
        let span = if kept.is_empty() { &run } else { &kept };
        let (t_start_s, t_end_s) = (s.t[span[0]], s.t[span[span.len() - 1]]);
        plateaus.push(Plateau {
            mean: m,
            samples: kept,
            scatter_mm,
            t_start_s,
            t_end_s,
            drop_reason,
        });
    }
    Detection {
        still_speed_mm_s,
        plateaus,
        roles,
        owner,
    }
}

#[derive(Default)]
struct PointRows {
    station: Vec<i64>,
    step: Vec<i64>,
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    n: Vec<i64>,
    scatter: Vec<f64>,
    t0: Vec<f64>,
    t1: Vec<f64>,
    first: Vec<i64>,
    last: Vec<i64>,
    kept: Vec<bool>,
    reason: Vec<String>,
}

impl PointRows {
    fn push(&mut self, station: i64, d: &Detection) {
        for (k, p) in d.plateaus.iter().enumerate() {
            self.station.push(station);
            self.step.push(k as i64);
            self.x.push(p.mean.x);
            self.y.push(p.mean.y);
            self.z.push(p.mean.z);
            self.n.push(p.samples.len() as i64);
            self.scatter.push(if p.scatter_mm.is_finite() { p.scatter_mm } else { 0.0 });
            self.t0.push(p.t_start_s);
            self.t1.push(p.t_end_s);
            self.first.push(p.samples.first().map_or(-1, |&i| i as i64));
            self.last.push(p.samples.last().map_or(-1, |&i| i as i64));
            self.kept.push(p.drop_reason.is_empty());
            self.reason.push(p.drop_reason.to_owned());
        }
    }
    fn into_frame(self) -> Result<polars_core::prelude::DataFrame, StageError> {
        table::frame(vec![
            i64s("station_id", self.station),
            i64s("step_index", self.step),
            f64s("x_m", self.x),
            f64s("y_m", self.y),
            f64s("z_m", self.z),
            i64s("n_samples", self.n),
            f64s("scatter_mm", self.scatter),
            f64s("t_start_s", self.t0),
            f64s("t_end_s", self.t1),
            i64s("first_sample", self.first),
            i64s("last_sample", self.last),
            table::bools("kept", self.kept),
            strs("drop_reason", self.reason),
        ])
    }
}

#[derive(Default)]
struct SampleRows {
    station: Vec<i64>,
    sample: Vec<i64>,
    t: Vec<f64>,
    step: Vec<i64>,
    role: Vec<String>,
}

impl SampleRows {
    fn push(&mut self, station: i64, s: &Stream, d: &Detection) {
        for i in 0..s.t.len() {
            self.station.push(station);
            self.sample.push(i as i64);
            self.t.push(s.t[i]);
            self.step.push(d.owner[i].map_or(-1, |k| k as i64));
            self.role.push(d.roles[i].name().to_owned());
        }
    }
    fn into_frame(self) -> Result<polars_core::prelude::DataFrame, StageError> {
        table::frame(vec![
            i64s("station_id", self.station),
            i64s("sample", self.sample),
            f64s("t_s", self.t),
            i64s("step_index", self.step),
            strs("role", self.role),
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math;
    use crate::table::{f64_column, str_column};

    /// A staircase of 8 stops 50 mm apart along x, 3 s holds, 1 s smooth moves, with
    /// a gross spike inside stop 2, a reflector loss splitting stop 4, and stop 6 held
    /// only 0.6 s. Deterministic small noise.
    fn staircase() -> Table {
        let (mut t, mut x, mut y, mut z) = (vec![], vec![], vec![], vec![]);
        let mut noise = 12345u64;
        let mut next = || {
            noise = noise.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((noise >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 0.0004
        };
        let mut time: f64 = 0.0;
        let dt = 0.05;
        for stop in 0..8 {
            let hold = if stop == 6 { 0.6 } else { 3.0 };
            let x0 = stop as f64 * 0.05;
            let mut u: f64 = 0.0;
            while u < hold {
                let lost = stop == 4 && (1.0..1.8).contains(&u);
                if !lost {
                    let spike = if stop == 2 && (u - 1.5).abs() < 1e-9 { 0.3 } else { 0.0 };
                    t.push(time);
                    x.push(10.0 + x0 + next() + spike);
                    y.push(5.0 + next());
                    z.push(-1.0 + next());
                }
                u = ((u + dt) * 1e6).round() / 1e6;
                time = ((time + dt) * 1e6).round() / 1e6;
            }
            if stop < 7 {
                let mut u: f64 = 0.0;
                while u < 1.0 {
                    let f = 0.5 * (1.0 - math::cos(std::f64::consts::PI * u));
                    t.push(time);
                    x.push(10.0 + x0 + 0.05 * f);
                    y.push(5.0);
                    z.push(-1.0);
                    u = ((u + dt) * 1e6).round() / 1e6;
                    time = ((time + dt) * 1e6).round() / 1e6;
                }
            }
        }
        let frame = table::frame(vec![f64s("t_s", t), f64s("x_m", x), f64s("y_m", y), f64s("z_m", z)]).unwrap();
        Table {
            source: "staircase".into(),
            frame,
        }
    }

    fn run_on(stream: Table, params: &Params) -> StageOutput {
        let mut inputs = Inputs::default();
        inputs.slots.insert("streams".into(), vec![stream]);
        SurveyIngest::run(params, &inputs).unwrap()
    }

    #[test]
    fn each_stop_becomes_one_point_and_faults_stay_out() {
        let out = run_on(staircase(), &Params::default());
        let points = Table {
            source: "points".into(),
            frame: out.tables["points"].clone(),
        };
        let x = f64_column(&points, "x_m").unwrap();
        let reasons = str_column(&points, "drop_reason").unwrap();
        assert_eq!(x.len(), 8, "one plateau per stop, the split one merged: {reasons:?}");
        for (k, xk) in x.iter().enumerate() {
            if k == 6 {
                assert_eq!(reasons[k], "short_plateau");
            } else {
                assert_eq!(reasons[k], "", "stop {k}");
                assert!((xk - (10.0 + 0.05 * k as f64)).abs() < 1e-4, "stop {k}: {xk}");
            }
        }
        let samples = Table {
            source: "samples".into(),
            frame: out.tables["samples"].clone(),
        };
        let roles = str_column(&samples, "role").unwrap();
        assert_eq!(roles.iter().filter(|r| *r == "gross").count(), 1);
        let t = f64_column(&samples, "t_s").unwrap();
        // no sample of a move is ever used
        let x_all = f64_column(
            &Table {
                source: "s".into(),
                frame: staircase().frame,
            },
            "x_m",
        )
        .unwrap();
        for (i, r) in roles.iter().enumerate() {
            if r == "used" {
                let off = ((x_all[i] - 10.0) / 0.05 - ((x_all[i] - 10.0) / 0.05).round()).abs() * 50.0;
                assert!(off < 1.0, "used sample at t {} is {off} mm off a stop", t[i]);
            }
        }
    }

    #[test]
    fn stricter_rules_drop_more_and_say_why() {
        let params = Params {
            max_scatter_mm: 0.01,
            ..Params::default()
        };
        let out = run_on(staircase(), &params);
        let points = Table {
            source: "points".into(),
            frame: out.tables["points"].clone(),
        };
        let reasons = str_column(&points, "drop_reason").unwrap();
        assert!(reasons.iter().filter(|r| *r == "high_scatter").count() >= 6, "{reasons:?}");
    }
}
