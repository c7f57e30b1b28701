//! Stage `validation`, and the `validate` command's checks: the pipeline's artifacts
//! against a twin campaign's truth wherever truth exists, per quantity the error, the
//! tolerance, pass or fail. The recovery of the twin's truth is the measure of every
//! stage; as a stage its result is an artifact like any other, which the report shows.
//!
//! The command looks artifacts up in the lock by stage kind; the stage by the
//! references bound to its `artifacts` slot (`station_sync.transforms`), so there the
//! pipeline's stage names are the kinds' names. Truth comes from the campaign's
//! `truth/` directory, or from the tables bound to the stage's `truth` slot.

use std::collections::BTreeMap;
use std::path::Path;

use polars_core::prelude::DataFrame;
use serde::{Deserialize, Serialize};

use crate::api::{InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput, Table};
use crate::table::{bool_column, f64_column, i64_column, optional_f64_column, str_column};

pub mod runs;
pub mod wheel;

#[derive(Debug, Clone, Copy, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Bound {
    AtMost,
    AtLeast,
}

#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub quantity: String,
    pub value: f64,
    pub bound: Bound,
    pub tolerance: f64,
    pub unit: &'static str,
    pub pass: bool,
}

impl Check {
    pub(crate) fn new(quantity: impl Into<String>, value: f64, bound: Bound, tolerance: f64, unit: &'static str) -> Check {
        let pass = match bound {
            Bound::AtMost => value <= tolerance,
            Bound::AtLeast => value >= tolerance,
        };
        Check {
            quantity: quantity.into(),
            value,
            bound,
            tolerance,
            unit,
            pass,
        }
    }
}

/// Finds an artifact by (stage kind, output name); None when the stage has not run.
pub type Lookup<'a> = dyn Fn(&str, &str) -> Option<Table> + 'a;

#[derive(Debug, thiserror::Error)]
pub enum ValidateError {
    #[error("truth file {0}: {1}")]
    Truth(String, String),
    #[error(transparent)]
    Table(#[from] StageError),
}

/// Where the truth comes from.
pub enum Truth<'a> {
    /// A campaign's `truth/` directory (the `validate` command).
    Dir(&'a Path),
    /// Tables read by the engine, labelled `data/truth/<name>` (the stage).
    Tables(&'a [Table]),
}

impl Truth<'_> {
    /// A truth file by its path under `truth/` (`station_transforms.parquet`,
    /// `track_horizontal.csv`); None where the campaign has none.
    pub fn table(&self, name: &str) -> Result<Option<Table>, ValidateError> {
        match self {
            Truth::Tables(tables) => Ok(tables.iter().find(|t| t.source.ends_with(&format!("truth/{name}"))).cloned()),
            Truth::Dir(dir) => {
                let path = dir.join(name);
                if !path.exists() {
                    return Ok(None);
                }
                if name.ends_with(".csv") {
                    return csv_table(&path).map(Some);
                }
                let bytes = std::fs::read(&path).map_err(|e| ValidateError::Truth(path.display().to_string(), e.to_string()))?;
                let frame: DataFrame =
                    crate::table::read_parquet(bytes).map_err(|e| ValidateError::Truth(path.display().to_string(), e.to_string()))?;
                Ok(Some(Table {
                    source: path.display().to_string(),
                    frame,
                }))
            }
        }
    }

    /// The ids of the runs whose truth the twin wrote (`runs/<id>.parquet`), sorted.
    pub fn run_ids(&self) -> Vec<String> {
        let mut ids: Vec<String> = match self {
            Truth::Tables(tables) => tables
                .iter()
                .filter_map(|t| t.source.rsplit_once("truth/runs/").map(|(_, f)| f.to_owned()))
                .filter_map(|f| f.strip_suffix(".parquet").map(str::to_owned))
                .collect(),
            Truth::Dir(dir) => std::fs::read_dir(dir.join("runs"))
                .map(|entries| {
                    entries
                        .filter_map(|e| e.ok())
                        .filter_map(|e| e.file_name().to_str().and_then(|n| n.strip_suffix(".parquet")).map(str::to_owned))
                        .collect()
                })
                .unwrap_or_default(),
        };
        ids.retain(|id| id != "vehicle");
        ids.sort();
        ids
    }
}

/// Every check for which both the artifact and the truth exist.
pub fn validate(lookup: &Lookup, truth: &Truth) -> Result<Vec<Check>, ValidateError> {
    let mut checks = Vec::new();
    if let (Some(art), Some(truth)) = (lookup("station_sync", "transforms"), truth.table("station_transforms.parquet")?) {
        transforms(&art, &truth, &mut checks)?;
    }
    let stops = truth.table("survey_stops.parquet")?;
    if let (Some(points), Some(stops)) = (lookup("survey_ingest", "points"), stops.as_ref()) {
        let matched = match_points(&points, stops)?;
        recovery(&matched, stops, &mut checks)?;
        if let (Some(samples), Some(labels)) = (lookup("survey_ingest", "samples"), truth.table("survey_samples.parquet")?) {
            fault_samples(&samples, &labels, &mut checks)?;
        }
        if let Some(centre) = lookup("station_sync", "centre_line") {
            centre_line(&centre, &matched, stops, &mut checks)?;
        }
    }
    if let (Some(h), Some(v), Some(th), Some(tv)) = (
        lookup("geometry_fit", "horizontal"),
        lookup("geometry_fit", "vertical"),
        truth.table("track_horizontal.csv")?,
        truth.table("track_vertical.csv")?,
    ) {
        geometry(&h, &v, &th, &tv, &mut checks)?;
    }
    if let (Some(rails), Some(truth)) = (lookup("irregularities", "rails"), truth.table("irregularities.parquet")?) {
        irregularities(&rails, &truth, &mut checks)?;
    }
    if let (Some(art), Some(truth)) = (lookup("fem_import", "coefficients"), truth.table("wheel_influence.parquet")?) {
        wheel::coefficients(&art, &truth, &mut checks)?;
    }
    if let (Some(art), Some(truth)) = (lookup("bench_calibration", "bridges"), truth.table("wheel_bridges.parquet")?) {
        wheel::gains(&art, &truth, &mut checks)?;
    }
    if let (Some(art), Some(truth)) = (lookup("bench_calibration", "estimates"), truth.table("bench_loads.parquet")?) {
        wheel::held_out_forces(&art, &truth, &mut checks)?;
    }
    if let (Some(art), Some(truth)) = (lookup("bench_calibration", "springs"), truth.table("wheel_springs.parquet")?) {
        wheel::springs(&art, &truth, &mut checks)?;
    }
    if let (Some(check), Some(pattern), Some(truth)) = (
        lookup("roughness", "check"),
        lookup("roughness", "pattern"),
        truth.table("wheel_roughness.parquet")?,
    ) {
        wheel::roughness(&check, &pattern, &truth, &mut checks)?;
    }
    runs::runs(lookup, truth, &mut checks)?;
    if let (Some(identified), Some(vehicle)) = (lookup("calibration", "identified"), truth.table("runs/vehicle.parquet")?) {
        calibration(&identified, &vehicle, &mut checks)?;
    }
    Ok(checks)
}

/// The full 3D model, the model that drove the twin's runs, fitted to the runs: the
/// vehicle as built. The reduced model's values are reported, not checked: their
/// offset is its form error.
fn calibration(identified: &Table, vehicle: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    let quantity = str_column(vehicle, "quantity")?;
    let value = f64_column(vehicle, "value")?;
    let truth_of = |name: &str| quantity.iter().position(|q| q == name).map(|i| value[i]);
    let model = str_column(identified, "model")?;
    let target = str_column(identified, "target")?;
    let parameter = str_column(identified, "parameter")?;
    let fitted = f64_column(identified, "value")?;
    for i in 0..model.len() {
        if model[i] != "full_3d" || target[i] != "runs" {
            continue;
        }
        let (label, error, tolerance, unit) = match (
            parameter[i].as_str(),
            truth_of("friction_coefficient"),
            truth_of("flange_clearance_mm"),
        ) {
            ("friction_coefficient", Some(t), _) => ("friction coefficient", (fitted[i] - t).abs(), 0.02, "-"),
            ("flange_clearance_m", _, Some(t)) => ("flange clearance", (fitted[i] * 1e3 - t).abs(), 0.3, "mm"),
            _ => continue,
        };
        checks.push(Check::new(
            format!("calibration: full 3D model's {label} from the runs, error"),
            error,
            Bound::AtMost,
            tolerance,
            unit,
        ));
    }
    Ok(())
}

/// The twin's own CSV (plain numbers, a header row).
fn csv_table(path: &Path) -> Result<Table, ValidateError> {
    let err = |m: String| ValidateError::Truth(path.display().to_string(), m);
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().ok_or_else(|| err("empty".into()))?.split(',').collect();
    let mut cols: Vec<Vec<f64>> = vec![Vec::new(); header.len()];
    for line in lines.filter(|l| !l.trim().is_empty()) {
        for (c, f) in cols.iter_mut().zip(line.split(',')) {
            c.push(f.trim().parse().map_err(|_| err(format!("not a number: {f}")))?);
        }
    }
    let frame =
        crate::table::frame(header.iter().zip(cols).map(|(h, c)| crate::table::f64s(h, c)).collect()).map_err(ValidateError::Table)?;
    Ok(Table {
        source: path.display().to_string(),
        frame,
    })
}

fn geometry(h: &Table, v: &Table, th: &Table, tv: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    let (s, k, cant) = (f64_column(h, "s_m")?, f64_column(h, "curvature_1_m")?, f64_column(h, "cant_mm")?);
    let fitted = bool_column(h, "fitted")?;
    let from_cant = bool_column(h, "s_from_cant")?;
    let curvature_fitted = bool_column(h, "curvature_fitted")?;
    let cant_fitted = bool_column(h, "cant_fitted")?;
    let (ts, tk, tc) = (f64_column(th, "s_m")?, f64_column(th, "curvature_1_m")?, f64_column(th, "cant_mm")?);
    if s.len() != ts.len() {
        checks.push(Check::new(
            "horizontal table has the truth's rows",
            s.len() as f64,
            Bound::AtLeast,
            ts.len() as f64,
            "count",
        ));
        return Ok(());
    }
    for i in 0..s.len() {
        // a row the inclinometer places (the end of a cant run-out, 5 mm over 2 m read
        // through 0.25 mm of cross level) is placed more loosely than a row of the plan:
        // over twin seeds 1-30, 33, 39, 45 and 53 its error is 0.14 m RMS and 0.30 m at
        // worst (seed 45), so a limit of 0.3 m failed one campaign in thirty by chance
        if fitted[i] {
            let (how, tolerance) = if from_cant[i] {
                (", placed by the inclinometer", 0.5)
            } else {
                ("", 0.15)
            };
            checks.push(Check::new(
                format!("horizontal row {i} section start error (truth s {:.3} m{how})", ts[i]),
                (s[i] - ts[i]).abs(),
                Bound::AtMost,
                tolerance,
                "m",
            ));
        }
        // every fitted curvature and cant, and any the truth has that the fit left out
        if curvature_fitted[i] || tk[i] != 0.0 {
            checks.push(Check::new(
                format!("horizontal row {i} curvature error (truth {} 1/m)", tk[i]),
                100.0 * ((k[i] - tk[i]) / tk[i]).abs(),
                Bound::AtMost,
                1.5,
                "%",
            ));
        }
        // 0.4 mm: over 29 twin seeds the second curve's circle row errs by 0.118 mm
        // RMS (the rails' cross level against the inclinometer's 0.01 deg), at most
        // 0.301 mm (seed 14); 0.3 mm was 2.5 sigma, which one seed in 30 exceeds
        if cant_fitted[i] || tc[i] != 0.0 || cant[i] != 0.0 {
            checks.push(Check::new(
                format!("horizontal row {i} cant error (truth {} mm)", tc[i]),
                (cant[i] - tc[i]).abs(),
                Bound::AtMost,
                0.4,
                "mm",
            ));
        }
    }
    mean_cant(h, v, th, tv, checks)?;
    let slope = f64_column(v, "slope_rad")?;
    let tslope = f64_column(tv, "slope_rad")?;
    if slope.len() != tslope.len() {
        checks.push(Check::new(
            "vertical table has the truth's rows",
            slope.len() as f64,
            Bound::AtLeast,
            tslope.len() as f64,
            "count",
        ));
        return Ok(());
    }
    for i in 1..slope.len() {
        let tol = (0.05 * tslope[i].abs()).max(0.002);
        // reported as a fraction of the tolerance: 5 % of the slope or 0.002 rad
        checks.push(Check::new(
            format!("vertical row {i} slope error / max(5 %, 0.002 rad) (truth {} rad)", tslope[i]),
            (slope[i] - tslope[i]).abs() / tol,
            Bound::AtMost,
            1.0,
            "ratio",
        ));
    }
    vertical_transitions(v, tv, checks)
}

/// Errors of a fitted transition against its own standard errors allowed before a check
/// fails: the irregularities' rail joints every 3 m make the errors heavier-tailed than
/// a Gaussian's (3.7 standard errors at worst over seeds 1-30, 33, 39, 45 and 53).
const TRANSITION_SIGMAS: f64 = 4.0;

/// Each vertical transition of the truth against the fit: where its grades meet, within
/// its standard error; its radius within 15 % where the fit calls it identifiable, and
/// otherwise its length within its standard error (the survey does not pin the radius
/// down, and the check holds the fit's claim of how far it may be off). A transition at
/// the shortest the fit makes is at most that long.
fn vertical_transitions(v: &Table, tv: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    let radius = f64_column(v, "radius_m")?;
    // a row the fit gave no standard error (its covariance singular) fails its checks:
    // an error over a missing error bar is not a pass
    let missing_as_zero = |c: Vec<Option<f64>>| c.into_iter().map(|x| x.unwrap_or(0.0)).collect::<Vec<f64>>();
    let (middle, middle_se) = (f64_column(v, "middle_m")?, missing_as_zero(optional_f64_column(v, "middle_se_m")?));
    let (length, length_se) = (
        f64_column(v, "transition_m")?,
        missing_as_zero(optional_f64_column(v, "transition_se_m")?),
    );
    let (identifiable, at_min) = (bool_column(v, "radius_identifiable")?, bool_column(v, "at_min_transition")?);
    let fitted = bool_column(v, "fitted")?;
    let (ts, tr, tslope) = (f64_column(tv, "s_m")?, f64_column(tv, "radius_m")?, f64_column(tv, "slope_rad")?);
    for i in 1..radius.len().min(tr.len()) {
        if tr[i] == 0.0 || !fitted[i] {
            continue;
        }
        let true_length = (tr[i] * (tslope[i] - tslope[i - 1])).abs();
        let true_middle = ts[i] + 0.5 * true_length;
        checks.push(Check::new(
            format!("vertical row {i} grades' meeting point error / {TRANSITION_SIGMAS} standard errors (truth s {true_middle:.3} m)"),
            (middle[i] - true_middle).abs() / (TRANSITION_SIGMAS * middle_se[i]),
            Bound::AtMost,
            1.0,
            "ratio",
        ));
        let (label, value, limit, unit) = if identifiable[i] {
            (
                format!("vertical row {i} radius error (truth {} m, identified)", tr[i]),
                100.0 * ((radius[i] - tr[i]) / tr[i]).abs(),
                15.0,
                "%",
            )
        } else if at_min[i] {
            (
                format!(
                    "vertical row {i} transition longer than the fit's shortest {:.2} m / {TRANSITION_SIGMAS} standard errors (truth {true_length:.3} m, radius {} m; not identifiable)",
                    length[i], tr[i]
                ),
                (true_length - length[i]).max(0.0) / (TRANSITION_SIGMAS * length_se[i]),
                1.0,
                "ratio",
            )
        } else {
            (
                format!(
                    "vertical row {i} transition length error / {TRANSITION_SIGMAS} standard errors (truth {true_length:.3} m, radius {} m against fitted {:.2} m; not identifiable)",
                    tr[i], radius[i]
                ),
                (length[i] - true_length).abs() / (TRANSITION_SIGMAS * length_se[i]),
                1.0,
                "ratio",
            )
        };
        checks.push(Check::new(label, value, Bound::AtMost, limit, unit));
    }
    Ok(())
}

/// The fitted track's mean cant over each stretch the thesis's inclinometer averaged
/// (2.4.2) against the truth's, both on the measured mean gauge (127.9 mm, thesis 2.6).
fn mean_cant(h: &Table, v: &Table, th: &Table, tv: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    const GAUGE_M: f64 = 0.1279;
    let fitted = crate::track_tables::read_track(h, v, GAUGE_M)?;
    let truth = crate::track_tables::read_track(th, tv, GAUGE_M)?;
    for (from, to, thesis) in crate::models::track::INCLINOMETER_MEAN_CANT_DEG {
        let t = truth.mean_cant_deg(from, to);
        checks.push(Check::new(
            format!("mean cant over s {from}-{to} m error (truth {t:.3} deg, thesis 2.4.2 {thesis} deg)"),
            (fitted.mean_cant_deg(from, to) - t).abs(),
            Bound::AtMost,
            0.1,
            "deg",
        ));
    }
    Ok(())
}

const LAST_STRETCH_M: f64 = 15.0;

/// Irregularity channels against truth for the wavelengths the 50 mm steps resolve:
/// both low-passed at 0.2 m (twice the Nyquist wavelength), away from the track ends.
fn irregularities(rails: &Table, truth: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    use crate::models::signal;
    let s = f64_column(rails, "s_m")?;
    let ts = f64_column(truth, "s_m")?;
    if s.len() < 3 {
        return Ok(());
    }
    let step = s[1] - s[0];
    let cutoff_m = 0.2;
    let margin = (1.0 / step) as usize;
    for (name, tol) in [
        ("alignment_mm", 0.4),
        ("vertical_mm", 0.4),
        ("gauge_mm", 0.1),
        ("cross_level_mm", 0.2),
    ] {
        let measured = signal::band_pass(&f64_column(rails, name)?, step, cutoff_m, f64::INFINITY);
        let truth_on_grid = signal::resample_linear(&ts, &f64_column(truth, name)?, &s);
        let expected = signal::band_pass(&truth_on_grid, step, cutoff_m, f64::INFINITY);
        let inner = margin..s.len().saturating_sub(margin);
        let diff: Vec<f64> = inner.clone().map(|i| measured[i] - expected[i]).collect();
        checks.push(Check::new(
            format!(
                "{} irregularity RMS error (wavelengths > {cutoff_m} m)",
                name.trim_end_matches("_mm")
            ),
            signal::rms(&diff),
            Bound::AtMost,
            tol,
            "mm",
        ));
        // the last straight, where backward runs start: a misfit of the track's end
        // would gather there as a growing alignment error
        if name == "alignment_mm" {
            let end_s = s[inner.end.saturating_sub(1)];
            let tail: Vec<f64> = inner
                .filter(|&i| s[i] >= end_s - LAST_STRETCH_M)
                .map(|i| measured[i] - expected[i])
                .collect();
            checks.push(Check::new(
                format!("alignment irregularity RMS error over the last {LAST_STRETCH_M} m (wavelengths > {cutoff_m} m)"),
                signal::rms(&tail),
                Bound::AtMost,
                tol,
                "mm",
            ));
        }
    }
    Ok(())
}

fn transforms(art: &Table, truth: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    type Key = (i64, i64, String);
    let read = |t: &Table| -> Result<BTreeMap<Key, [f64; 7]>, StageError> {
        let from = i64_column(t, "from_station")?;
        let to = i64_column(t, "to_station")?;
        let kind = str_column(t, "kind")?;
        let cols: Vec<Vec<f64>> = ["tx_m", "ty_m", "tz_m", "yaw_deg", "roll_deg", "pitch_deg"]
            .iter()
            .map(|c| f64_column(t, c))
            .collect::<Result<_, _>>()?;
        let rms = f64_column(t, "residual_rms_mm").unwrap_or_else(|_| vec![f64::NAN; from.len()]);
        Ok((0..from.len())
            .map(|i| {
                (
                    (from[i], to[i], kind[i].clone()),
                    [cols[0][i], cols[1][i], cols[2][i], cols[3][i], cols[4][i], cols[5][i], rms[i]],
                )
            })
            .collect())
    };
    let a = read(art)?;
    let t = read(truth)?;
    for ((from, to, kind), tv) in &t {
        if from == to || kind == "global" {
            continue;
        }
        let Some(av) = a.get(&(*from, *to, kind.clone())) else {
            checks.push(Check::new(
                format!("transform F{from}->F{to} ({kind}) present"),
                0.0,
                Bound::AtLeast,
                1.0,
                "count",
            ));
            continue;
        };
        let dt = ((av[0] - tv[0]).powi(2) + (av[1] - tv[1]).powi(2) + (av[2] - tv[2]).powi(2)).sqrt() * 1e3;
        checks.push(Check::new(
            format!("F{from}->F{to} ({kind}) translation error"),
            dt,
            Bound::AtMost,
            1.0,
            "mm",
        ));
        let wrap = |d: f64| (d + 180.0).rem_euclid(360.0) - 180.0;
        let da = (3..6).map(|k| wrap(av[k] - tv[k]).abs()).fold(0.0, f64::max);
        checks.push(Check::new(
            format!("F{from}->F{to} ({kind}) largest Euler angle error"),
            da,
            Bound::AtMost,
            0.01,
            "deg",
        ));
        if kind == "pair" {
            checks.push(Check::new(
                format!("F{from}->F{to} sync residual RMS"),
                av[6],
                Bound::AtMost,
                0.6,
                "mm",
            ));
        }
    }
    Ok(())
}

/// For every plateau in `points`: the true stop whose still period contains it.
struct Matched {
    /// (station, step_index) -> (truth row, kept)
    by_step: BTreeMap<(i64, i64), (Option<usize>, bool)>,
}

fn match_points(points: &Table, stops: &Table) -> Result<Matched, ValidateError> {
    let st = i64_column(points, "station_id")?;
    let step = i64_column(points, "step_index")?;
    let t0 = f64_column(points, "t_start_s")?;
    let t1 = f64_column(points, "t_end_s")?;
    let kept = bool_column(points, "kept")?;
    let ts = i64_column(stops, "station_id")?;
    let ta = f64_column(stops, "t_arrive_s")?;
    let tl = f64_column(stops, "t_leave_s")?;
    let mut by_station: BTreeMap<i64, Vec<usize>> = BTreeMap::new();
    for (row, s) in ts.iter().enumerate() {
        by_station.entry(*s).or_default().push(row);
    }
    let mut by_step = BTreeMap::new();
    for i in 0..st.len() {
        let truth = by_station
            .get(&st[i])
            .and_then(|rows| rows.iter().copied().find(|&r| ta[r] <= t0[i] + 1e-9 && t1[i] <= tl[r] + 1e-9));
        by_step.insert((st[i], step[i]), (truth, kept[i]));
    }
    Ok(Matched { by_step })
}

fn recovery(m: &Matched, stops: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    let valid = bool_column(stops, "valid")?;
    let n_valid = valid.iter().filter(|v| **v).count();
    let mut recovered = vec![false; valid.len()];
    let mut invalid_kept = 0usize;
    let mut unmatched_kept = 0usize;
    for (truth, kept) in m.by_step.values() {
        match (truth, kept) {
            (Some(r), true) if valid[*r] => recovered[*r] = true,
            (Some(_), true) => invalid_kept += 1,
            (None, true) => unmatched_kept += 1,
            (_, false) => {}
        }
    }
    let n_rec = recovered.iter().filter(|v| **v).count();
    checks.push(Check::new(
        "true stops recovered",
        100.0 * n_rec as f64 / n_valid.max(1) as f64,
        Bound::AtLeast,
        99.0,
        "%",
    ));
    checks.push(Check::new(
        "kept points of stops left before the reading settled",
        invalid_kept as f64,
        Bound::AtMost,
        0.0,
        "count",
    ));
    checks.push(Check::new(
        "kept points spanning more than one true stop",
        unmatched_kept as f64,
        Bound::AtMost,
        0.0,
        "count",
    ));
    Ok(())
}

fn fault_samples(samples: &Table, labels: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    let st = i64_column(samples, "station_id")?;
    let row = i64_column(samples, "sample")?;
    let role = str_column(samples, "role")?;
    let lst = i64_column(labels, "station_id")?;
    let lrow = i64_column(labels, "sample")?;
    let label = str_column(labels, "label")?;
    let truth: BTreeMap<(i64, i64), &str> = (0..lst.len()).map(|i| ((lst[i], lrow[i]), label[i].as_str())).collect();
    let faults = (0..st.len())
        .filter(|&i| role[i] == "used" && truth.get(&(st[i], row[i])).is_none_or(|l| *l != "still"))
        .count();
    checks.push(Check::new(
        "fault samples inside kept points",
        faults as f64,
        Bound::AtMost,
        0.0,
        "count",
    ));
    Ok(())
}

fn centre_line(centre: &Table, m: &Matched, stops: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    let st = i64_column(centre, "station_id")?;
    let step = i64_column(centre, "step_index")?;
    let x = f64_column(centre, "x_m")?;
    let y = f64_column(centre, "y_m")?;
    let z = f64_column(centre, "z_m")?;
    let s_true = f64_column(stops, "s_m")?;
    let tx = f64_column(stops, "x_f1_m")?;
    let ty = f64_column(stops, "y_f1_m")?;
    let tz = f64_column(stops, "z_f1_m")?;
    let mut sum_sq = 0.0;
    let mut n = 0usize;
    let mut max_mm: f64 = 0.0;
    let mut previous_s: Option<f64> = None;
    let mut out_of_order = 0usize;
    // the survey's pitch, from the truth: the median step between consecutive stops
    let mut steps: Vec<f64> = s_true.windows(2).map(|w| w[1] - w[0]).filter(|d| *d > 0.0).collect();
    steps.sort_by(f64::total_cmp);
    let pitch = steps.get(steps.len() / 2).copied().unwrap_or(0.05);
    for i in 0..st.len() {
        let Some((Some(r), _)) = m.by_step.get(&(st[i], step[i])) else {
            continue;
        };
        let e = ((x[i] - tx[*r]).powi(2) + (y[i] - ty[*r]).powi(2) + (z[i] - tz[*r]).powi(2)).sqrt() * 1e3;
        sum_sq += e * e;
        max_mm = max_mm.max(e);
        n += 1;
        // a stop measured from two set-ups and kept twice shows as a step back or a
        // step much shorter than the pitch
        if previous_s.is_some_and(|p| s_true[*r] - p < 0.5 * pitch) {
            out_of_order += 1;
        }
        previous_s = Some(s_true[*r]);
    }
    checks.push(Check::new(
        "centre-line points matched to a true stop",
        100.0 * n as f64 / st.len().max(1) as f64,
        Bound::AtLeast,
        100.0,
        "%",
    ));
    checks.push(Check::new(
        "centre-line point error RMS (F1)",
        (sum_sq / n.max(1) as f64).sqrt(),
        Bound::AtMost,
        0.5,
        "mm",
    ));
    checks.push(Check::new("centre-line point error max (F1)", max_mm, Bound::AtMost, 2.0, "mm"));
    checks.push(Check::new(
        "centre-line points doubled or out of order",
        out_of_order as f64,
        Bound::AtMost,
        0.0,
        "count",
    ));
    Ok(())
}

/// Stage `validation`: every check of [`validate`] as a table, so that it is keyed,
/// audited and reported like any result. On a campaign without truth it has no rows.
pub struct Validation;

#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Params {}

const CHECK_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "quantity" => "what is compared with the twin's truth, and over what",
    "value" => "the error (or the recovered share) measured; in `unit`",
    "bound" => "at_most or at_least: which side of the tolerance passes",
    "tolerance" => "the bound the value must keep; in `unit`",
    "unit" => "unit of value and tolerance",
    "pass" => "whether the value keeps its tolerance",
];

impl Stage for Validation {
    const KIND: &'static str = "validation";
    const DOC: &'static str = "every stage's recovery of a twin campaign's truth: error, tolerance, pass or fail";
    const MODULE: &'static str = "validation.rs";
    const INPUTS: &'static [InputDecl] = &[
        InputDecl {
            slot: "artifacts",
            many: true,
            optional: false,
            doc: "the outputs the checks read, referenced by the stage kinds' names (`station_sync.transforms`)",
        },
        InputDecl {
            slot: "truth",
            many: true,
            optional: false,
            doc: "the campaign's truth files (`data/truth/...?`), each optional",
        },
    ];
    const SUMMARY_OUTPUTS: &'static [&'static str] = &["checks"];
    /// It summarises what succeeded: a failed run leaves its rows out.
    const PARTIAL: bool = true;
    const OUTPUTS: &'static [OutputDecl] = &[OutputDecl {
        name: "checks",
        doc: "one row per check, in the order `wheelrail validate` prints them",
        columns: CHECK_COLUMNS,
    }];
    type Params = Params;

    fn run(_params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        let artifacts = inputs.many_or_none("artifacts");
        let lookup = |kind: &str, output: &str| -> Option<Table> {
            let label = format!("{kind}.{output}");
            artifacts.iter().find(|t| t.source == label).cloned()
        };
        let truth = Truth::Tables(inputs.many_or_none("truth"));
        let checks = validate(&lookup, &truth).map_err(|e| match e {
            ValidateError::Table(e) => e,
            ValidateError::Truth(artifact, message) => StageError::Invalid { artifact, message },
        })?;
        let failed = checks.iter().filter(|c| !c.pass).count();
        let bound = |b: Bound| match b {
            Bound::AtMost => "at_most".to_owned(),
            Bound::AtLeast => "at_least".to_owned(),
        };
        let frame = crate::table::frame(vec![
            crate::table::strs("quantity", checks.iter().map(|c| c.quantity.clone()).collect()),
            crate::table::f64s("value", checks.iter().map(|c| c.value).collect()),
            crate::table::strs("bound", checks.iter().map(|c| bound(c.bound)).collect()),
            crate::table::f64s("tolerance", checks.iter().map(|c| c.tolerance).collect()),
            crate::table::strs("unit", checks.iter().map(|c| c.unit.to_owned()).collect()),
            crate::table::bools("pass", checks.iter().map(|c| c.pass).collect()),
        ])?;
        let summary = if checks.is_empty() {
            vec!["no truth in this campaign: nothing to check".to_owned()]
        } else {
            vec![format!("{} checks against the twin's truth, {failed} failed", checks.len())]
        };
        Ok(StageOutput {
            tables: [("checks".to_owned(), frame)].into(),
            summary,
            ..Default::default()
        })
    }
}
