//! wheelrail's digital twin of the Seville 1:10 track: from a config (the truth) it
//! writes a complete raw campaign in instrument formats, and beside it, in `truth/`,
//! what the pipeline should recover. Deterministic for a seed.
//!
//! Files written (paths relative to the output directory):
//! - `survey/station{k}.csv`: total-station stream of set-up k, 20 Hz: t_s, x_m, y_m, z_m
//!   in the station's own frame;
//! - `survey/sync_{P,Q,..}.csv`: sync points of each linked pair read from both set-ups;
//! - `truth/`: campaign config, track tables, irregularities, station transforms, the
//!   true centre point of every stop and the label of every sample.

pub mod config;
pub mod irregularities;
pub mod meter;
pub mod plate;
pub mod rng;
pub mod runs;
pub mod survey;
pub mod wheel;
pub mod write;

use std::path::{Path, PathBuf};

use stages::models::rigid::RigidTransform;
use stages::models::track::Track;
use stages::table::{bools, f64s, frame, i64s, strs};

use config::TwinConfig;
use irregularities::Irregularities;
use write::CsvColumn;

#[derive(Debug, thiserror::Error)]
pub enum TwinError {
    #[error("{0}: {1}")]
    Io(String, #[source] std::io::Error),
    #[error("{0}: {1}")]
    Config(String, String),
    #[error("{0}: {1}")]
    Table(String, String),
}

/// What `generate` wrote, for the CLI to print.
pub struct Summary {
    pub files: Vec<PathBuf>,
    pub lines: Vec<String>,
}

pub fn load_config(path: &Path) -> Result<TwinConfig, TwinError> {
    let text = std::fs::read_to_string(path).map_err(|e| TwinError::Io(path.display().to_string(), e))?;
    serde_yaml_ng::from_str(&text).map_err(|e| TwinError::Config(path.display().to_string(), e.to_string()))
}

/// Refuses configs the simulation cannot honour, naming the key.
pub fn check_config(cfg: &TwinConfig) -> Result<(), TwinError> {
    let bad = |key: &str, why: &str| Err(TwinError::Config("twin config".into(), format!("`{key}`: {why}")));
    let s = &cfg.survey;
    if s.setup_ranges_m.is_empty() {
        return bad("survey.setup_ranges_m", "at least one total-station set-up is needed");
    }
    for (k, r) in s.setup_ranges_m.iter().enumerate() {
        if r[0].is_nan() || r[1].is_nan() || r[0] >= r[1] {
            return bad("survey.setup_ranges_m", &format!("range {k} does not run forward: {r:?}"));
        }
        if k > 0 && r[0] >= s.setup_ranges_m[k - 1][1] {
            return bad(
                "survey.setup_ranges_m",
                &format!("range {k} must overlap the one before, for the sync points"),
            );
        }
    }
    for (key, v) in [
        ("survey.step_m", s.step_m),
        ("survey.sample_rate_hz", s.sample_rate_hz),
        ("meter.step_m", cfg.meter.step_m),
        ("irregularities.grid_step_m", cfg.irregularities.grid_step_m),
        ("irregularities.shortest_wavelength_m", cfg.irregularities.shortest_wavelength_m),
        ("irregularities.joint_spacing_m", cfg.irregularities.joint_spacing_m),
        ("irregularities.joint_width_m", cfg.irregularities.joint_width_m),
        ("mean_gauge_mm", cfg.mean_gauge_mm),
    ] {
        if v.is_nan() || v <= 0.0 {
            return bad(key, &format!("must be positive, got {v}"));
        }
    }
    let w = &cfg.wheel;
    for (key, v) in [
        ("wheel.youngs_modulus_gpa", w.youngs_modulus_gpa),
        ("wheel.web_thickness_mm", w.web_thickness_mm),
        ("wheel.hub_radius_mm", w.hub_radius_mm),
        ("wheel.fem_deflection_step_mm", w.fem_deflection_step_mm),
        ("wheel.bridge_nominal_v_per_ue", w.bridge_nominal_v_per_ue),
        ("wheel.bench_sample_rate_hz", w.bench_sample_rate_hz),
        ("wheel.weight_sample_rate_hz", w.weight_sample_rate_hz),
        ("wheel.spring_nominal_n_per_mm", w.spring_nominal_n_per_mm),
        ("wheel.bearing_play_force_n", w.bearing_play_force_n),
    ] {
        if v.is_nan() || v <= 0.0 {
            return bad(key, &format!("must be positive, got {v}"));
        }
    }
    if !(w.hub_radius_mm < w.gauge_radius_mm && w.gauge_radius_mm < w.rim_radius_mm) {
        return bad(
            "wheel.gauge_radius_mm",
            "the bridges must sit on the web, between the hub and the rim radius",
        );
    }
    if !(0.0..0.5).contains(&w.poisson_ratio) {
        return bad("wheel.poisson_ratio", "must lie in [0, 0.5)");
    }
    if w.harmonics < 40 {
        return bad(
            "wheel.harmonics",
            "at least 40 harmonics are needed for the rim deflection to converge",
        );
    }
    if let Some(x) = w.laser_positions_mm.iter().find(|x| x.abs() > w.rim_radius_mm) {
        return bad("wheel.laser_positions_mm", &format!("{x} mm is beyond the rim"));
    }
    if w.spin_turns == 0 || w.validation_spin_turns == 0 || w.bench_samples_per_step == 0 {
        return bad("wheel.spin_turns", "spins and bench steps need at least one turn and one sample");
    }
    if s.bar_offsets_m.len() * s.bar_seat_heights_m.len() < 3 {
        return bad("survey.bar_offsets_m", "at least three sync points per pair are needed");
    }
    Ok(())
}

pub fn generate(cfg: &TwinConfig, out: &Path) -> Result<Summary, TwinError> {
    check_config(cfg)?;
    let track = Track::new(&cfg.horizontal, &cfg.vertical, cfg.mean_gauge_mm * 1e-3)
        .map_err(|e| TwinError::Config("twin config".into(), e.to_string()))?;
    let irr = Irregularities::generate(cfg.seed, &cfg.irregularities, track.s_start(), track.s_end());
    let survey = survey::simulate(cfg.seed, &track, &irr, &cfg.survey);
    let mut files = Vec::new();
    let mut lines = Vec::new();
    let table_err = |p: &Path, e: stages::api::StageError| TwinError::Table(p.display().to_string(), e.to_string());

    // raw: total-station streams
    for setup in &survey.setups {
        let path = out.join(format!("survey/station{}.csv", setup.station_id));
        let x: Vec<f64> = setup.readings.iter().map(|p| p.x).collect();
        let y: Vec<f64> = setup.readings.iter().map(|p| p.y).collect();
        let z: Vec<f64> = setup.readings.iter().map(|p| p.z).collect();
        let text = write::csv(&[
            CsvColumn::Float("t_s", &setup.t_s, 3),
            CsvColumn::Float("x_m", &x, 5),
            CsvColumn::Float("y_m", &y, 5),
            CsvColumn::Float("z_m", &z, 5),
        ]);
        write::atomic_write(&path, text.as_bytes())?;
        lines.push(format!(
            "set-up {}: {} stops over s {:.2}..{:.2} m, {} samples",
            setup.station_id,
            setup.stops.len(),
            setup.stops.first().map_or(0.0, |s| s.s_m),
            setup.stops.last().map_or(0.0, |s| s.s_m),
            setup.t_s.len()
        ));
        files.push(path);
    }
    // raw: sync points
    for (k, readings) in survey.sync.iter().enumerate() {
        let letter = (b'P' + k as u8) as char;
        let path = out.join(format!("survey/sync_{letter}.csv"));
        let ids: Vec<String> = readings.iter().map(|r| r.point_id.clone()).collect();
        let bars: Vec<String> = readings.iter().map(|r| r.bar_id.clone()).collect();
        let setup: Vec<i64> = readings.iter().map(|r| r.setup).collect();
        let x: Vec<f64> = readings.iter().map(|r| r.reading.x).collect();
        let y: Vec<f64> = readings.iter().map(|r| r.reading.y).collect();
        let z: Vec<f64> = readings.iter().map(|r| r.reading.z).collect();
        let text = write::csv(&[
            CsvColumn::Text("point_id", &ids),
            CsvColumn::Text("bar_id", &bars),
            CsvColumn::Int("setup", &setup),
            CsvColumn::Float("x_m", &x, 5),
            CsvColumn::Float("y_m", &y, 5),
            CsvColumn::Float("z_m", &z, 5),
        ]);
        write::atomic_write(&path, text.as_bytes())?;
        files.push(path);
    }

    // raw: gauge and cant meter, and the calliper's first gauge
    let meter = meter::simulate(cfg.seed, &track, &irr, cfg.mean_gauge_mm, &cfg.meter);
    let path = out.join("survey/gauge_cant_meter.csv");
    let text = write::csv(&[
        CsvColumn::Int("step", &meter.step),
        CsvColumn::Float("s_m", &meter.s_mark_m, 3),
        CsvColumn::Float("lvdt_mm", &meter.lvdt_mm, 3),
        CsvColumn::Float("tilt_deg", &meter.tilt_deg, 2),
    ]);
    write::atomic_write(&path, text.as_bytes())?;
    files.push(path);
    let path = out.join("survey/gauge_calliper.csv");
    let text = write::csv(&[
        CsvColumn::Int("step", &[0]),
        CsvColumn::Float("gauge_mm", &[meter.calliper_gauge_mm], 2),
    ]);
    write::atomic_write(&path, text.as_bytes())?;
    files.push(path);
    lines.push(format!(
        "gauge and cant meter: {} readings, first gauge {:.2} mm",
        meter.step.len(),
        meter.calliper_gauge_mm
    ));

    // truth
    let truth = out.join("truth");
    let path = truth.join("meter_points.parquet");
    let df = frame(vec![
        i64s("step", meter.step.clone()),
        f64s("s_m", meter.s_true_m.clone()),
        f64s("gauge_mm", meter.gauge_true_mm.clone()),
        f64s("superelevation_mm", meter.superelevation_true_mm.clone()),
    ])
    .map_err(|e| table_err(&path, e))?;
    write::parquet(&path, &df)?;
    files.push(path);
    let path = truth.join("campaign.yaml");
    let yaml = serde_yaml_ng::to_string(cfg).map_err(|e| TwinError::Config("twin config".into(), e.to_string()))?;
    write::atomic_write(&path, yaml.as_bytes())?;
    files.push(path);

    let path = truth.join("track_horizontal.csv");
    let h = &cfg.horizontal;
    write::atomic_write(
        &path,
        write::csv(&[
            CsvColumn::Float("s_m", &h.iter().map(|r| r.s_m).collect::<Vec<_>>(), 4),
            CsvColumn::Float("curvature_1_m", &h.iter().map(|r| r.curvature_1_m).collect::<Vec<_>>(), 6),
            CsvColumn::Float("cant_mm", &h.iter().map(|r| r.cant_mm).collect::<Vec<_>>(), 3),
        ])
        .as_bytes(),
    )?;
    files.push(path);
    let path = truth.join("track_vertical.csv");
    let v = &cfg.vertical;
    write::atomic_write(
        &path,
        write::csv(&[
            CsvColumn::Float("s_m", &v.iter().map(|r| r.s_m).collect::<Vec<_>>(), 4),
            CsvColumn::Float("radius_m", &v.iter().map(|r| r.radius_m).collect::<Vec<_>>(), 3),
            CsvColumn::Float("slope_rad", &v.iter().map(|r| r.slope_rad).collect::<Vec<_>>(), 6),
        ])
        .as_bytes(),
    )?;
    files.push(path);

    let path = truth.join("irregularities.parquet");
    let s: Vec<f64> = (0..irr.len()).map(|i| irr.s(i)).collect();
    let rails = stages::models::rails::rail_components(&irr.alignment_mm, &irr.vertical_mm, &irr.gauge_mm, &irr.cross_level_mm);
    let df = frame(vec![
        f64s("s_m", s),
        f64s("alignment_mm", irr.alignment_mm.clone()),
        f64s("vertical_mm", irr.vertical_mm.clone()),
        f64s("gauge_mm", irr.gauge_mm.clone()),
        f64s("cross_level_mm", irr.cross_level_mm.clone()),
        // Eq. 5.6
        f64s("y_left_mm", rails.y_left_mm),
        f64s("y_right_mm", rails.y_right_mm),
        f64s("z_left_mm", rails.z_left_mm),
        f64s("z_right_mm", rails.z_right_mm),
    ])
    .map_err(|e| table_err(&path, e))?;
    write::parquet(&path, &df)?;
    files.push(path);

    // station transforms: pose of each frame in the global frame, pairs, chained to F1
    let path = truth.join("station_transforms.parquet");
    let f1 = survey.setups[0].pose;
    let mut rows: Vec<(i64, i64, &str, RigidTransform)> = Vec::new();
    for s in &survey.setups {
        rows.push((s.station_id, 0, "global", s.pose));
    }
    for w in survey.setups.windows(2) {
        rows.push((w[1].station_id, w[0].station_id, "pair", w[0].pose.inverse().compose(&w[1].pose)));
    }
    for s in &survey.setups {
        rows.push((s.station_id, survey.setups[0].station_id, "chained", f1.inverse().compose(&s.pose)));
    }
    let euler: Vec<_> = rows.iter().map(|r| r.3.euler()).collect();
    let df = frame(vec![
        i64s("from_station", rows.iter().map(|r| r.0).collect()),
        i64s("to_station", rows.iter().map(|r| r.1).collect()),
        strs("kind", rows.iter().map(|r| r.2.to_owned()).collect()),
        f64s("tx_m", rows.iter().map(|r| r.3.translation.x).collect()),
        f64s("ty_m", rows.iter().map(|r| r.3.translation.y).collect()),
        f64s("tz_m", rows.iter().map(|r| r.3.translation.z).collect()),
        f64s("yaw_deg", euler.iter().map(|e| e.yaw.to_degrees()).collect()),
        f64s("roll_deg", euler.iter().map(|e| e.roll.to_degrees()).collect()),
        f64s("pitch_deg", euler.iter().map(|e| e.pitch.to_degrees()).collect()),
    ])
    .map_err(|e| table_err(&path, e))?;
    write::parquet(&path, &df)?;
    files.push(path);

    // every stop, with its true centre point in the global frame, F1 and its own frame
    let path = truth.join("survey_stops.parquet");
    let to_f1 = f1.inverse();
    let mut cols: [Vec<f64>; 12] = Default::default();
    let (mut station, mut index, mut valid) = (Vec::new(), Vec::new(), Vec::new());
    for setup in &survey.setups {
        let own = setup.pose.inverse();
        for (k, stop) in setup.stops.iter().enumerate() {
            station.push(setup.station_id);
            index.push(k as i64);
            valid.push(stop.valid);
            let (pf1, pown) = (to_f1.apply(&stop.centre), own.apply(&stop.centre));
            let vals = [
                stop.s_m,
                stop.t_arrive_s,
                stop.t_leave_s,
                stop.centre.x,
                stop.centre.y,
                stop.centre.z,
                pf1.x,
                pf1.y,
                pf1.z,
                pown.x,
                pown.y,
                pown.z,
            ];
            for (c, v) in cols.iter_mut().zip(vals) {
                c.push(v);
            }
        }
    }
    let names = [
        "s_m",
        "t_arrive_s",
        "t_leave_s",
        "x_global_m",
        "y_global_m",
        "z_global_m",
        "x_f1_m",
        "y_f1_m",
        "z_f1_m",
        "x_station_m",
        "y_station_m",
        "z_station_m",
    ];
    let mut columns = vec![i64s("station_id", station), i64s("stop_index", index), bools("valid", valid)];
    columns.extend(names.iter().zip(cols).map(|(n, c)| f64s(n, c)));
    write::parquet(&path, &frame(columns).map_err(|e| table_err(&path, e))?)?;
    files.push(path);

    let path = truth.join("survey_samples.parquet");
    let (mut station, mut sample, mut stop, mut label) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for setup in &survey.setups {
        for i in 0..setup.t_s.len() {
            station.push(setup.station_id);
            sample.push(i as i64);
            stop.push(setup.stop_of_sample[i].map_or(-1, |k| k as i64));
            label.push(setup.labels[i].name().to_owned());
        }
    }
    let df = frame(vec![
        i64s("station_id", station),
        i64s("sample", sample),
        i64s("stop_index", stop),
        strs("label", label),
    ])
    .map_err(|e| table_err(&path, e))?;
    write::parquet(&path, &df)?;
    files.push(path);

    let wheel = wheel::write_campaign(cfg.seed, &cfg.wheel, out)?;
    files.extend(wheel.files);
    lines.extend(wheel.lines);

    let runs = runs::write_runs(cfg.seed, &cfg.runs, &cfg.wheel, &track, &irr, out)?;
    files.extend(runs.files);
    lines.extend(runs.lines);

    Ok(Summary { files, lines })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_the_twin_cannot_honour_are_refused_by_key() {
        let mut cfg = TwinConfig::default();
        assert!(check_config(&cfg).is_ok());
        cfg.survey.setup_ranges_m.clear();
        assert!(check_config(&cfg).unwrap_err().to_string().contains("survey.setup_ranges_m"));
        let mut cfg = TwinConfig::default();
        cfg.survey.setup_ranges_m[1] = [40.0, 61.0];
        assert!(check_config(&cfg).unwrap_err().to_string().contains("overlap"));
        let mut cfg = TwinConfig::default();
        cfg.meter.step_m = 0.0;
        assert!(check_config(&cfg).unwrap_err().to_string().contains("meter.step_m"));
        let mut cfg = TwinConfig::default();
        cfg.wheel.gauge_radius_mm = 20.0;
        assert!(check_config(&cfg).unwrap_err().to_string().contains("wheel.gauge_radius_mm"));
        let e = serde_yaml_ng::from_str::<TwinConfig>("survey: {stepm: 0.1}")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field `stepm`"), "{e}");
    }
}
