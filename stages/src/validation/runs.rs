//! The track runs against the twin's truth (issue: the six track runs): the odometer,
//! the three force measurements of the instrumented wheel sample by sample, the
//! second-curve means of Table 6.2, and the table's shape on the measured columns.

use crate::models::signal::rms;
use crate::table::{f64_column, optional_f64_column, str_column};
use crate::validation::{Bound, Check, Lookup, Truth, ValidateError};

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Second-curve core means of one run: (true, gauges, lasers), over the samples where
/// every method has a value and the vehicle moves.
type CurveMeans = (f64, f64, f64);

/// A run's row of Table 6.2 for the shape: (direction, id, speed, means, the gauges'
/// and the lasers' standard errors).
type ShapeRow = (String, String, f64, CurveMeans, [Option<f64>; 2]);

pub fn runs(lookup: &Lookup, truth: &Truth, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    let mut table_6_2: Vec<ShapeRow> = Vec::new();
    for id in truth.run_ids() {
        let Some(truth) = truth.table(&format!("runs/{id}.parquet"))? else {
            continue;
        };
        let kind = format!("track_run@{id}");
        let (Some(odo), Some(forces), Some(sections), Some(summary)) = (
            lookup(&kind, "odometry"),
            lookup(&kind, "forces"),
            lookup(&kind, "sections"),
            lookup(&kind, "summary"),
        ) else {
            continue;
        };
        let s_true = f64_column(&truth, "s_front_m")?;
        let v_true = f64_column(&truth, "speed_m_s")?;
        let s = f64_column(&odo, "s_m")?;
        let v = f64_column(&odo, "speed_m_s")?;
        if s.len() != s_true.len() {
            checks.push(Check::new(
                format!("{id}: odometry has a row per logger sample"),
                s.len() as f64,
                Bound::AtLeast,
                s_true.len() as f64,
                "count",
            ));
            continue;
        }
        let moving: Vec<usize> = (0..s.len()).filter(|&i| v_true[i] > 0.05).collect();
        let ds: Vec<f64> = moving.iter().map(|&i| (s[i] - s_true[i]) * 1e3).collect();
        let dv: Vec<f64> = moving.iter().map(|&i| v[i] - v_true[i]).collect();
        checks.push(Check::new(
            format!("{id}: odometer s error RMS"),
            rms(&ds),
            Bound::AtMost,
            10.0,
            "mm",
        ));
        checks.push(Check::new(
            format!("{id}: odometer s error max"),
            ds.iter().fold(0.0f64, |m, x| m.max(x.abs())),
            Bound::AtMost,
            30.0,
            "mm",
        ));
        checks.push(Check::new(
            format!("{id}: odometer speed error RMS"),
            rms(&dv),
            Bound::AtMost,
            0.02,
            "m/s",
        ));

        let normal_true = f64_column(&truth, "normal_n")?;
        let lateral_true = f64_column(&truth, "lateral_n")?;
        let gauges = optional_f64_column(&forces, "lateral_gauges_n")?;
        let lasers = optional_f64_column(&forces, "lateral_lasers_n")?;
        let normal = f64_column(&forces, "normal_suspension_n")?;
        let both: Vec<usize> = moving
            .iter()
            .copied()
            .filter(|&i| gauges[i].is_some() && lasers[i].is_some())
            .collect();
        let err = |est: &[Option<f64>], rows: &[usize]| -> Vec<f64> {
            rows.iter().map(|&i| est[i].unwrap_or(f64::NAN) - lateral_true[i]).collect()
        };
        checks.push(Check::new(
            format!("{id}: lateral force from the strain gauges, RMS error"),
            rms(&err(&gauges, &both)),
            Bound::AtMost,
            2.5,
            "N",
        ));
        checks.push(Check::new(
            format!("{id}: lateral force from the lasers, RMS error"),
            rms(&err(&lasers, &both)),
            Bound::AtMost,
            2.5,
            "N",
        ));
        let dn: Vec<f64> = moving.iter().map(|&i| normal[i] - normal_true[i]).collect();
        checks.push(Check::new(
            format!("{id}: normal force from the suspension, RMS error (spikes in the log)"),
            rms(&dn),
            Bound::AtMost,
            3.0,
            "N",
        ));

        // the second curve's core, as the run's own sections give it
        let names = str_column(&sections, "section")?;
        let from = f64_column(&sections, "from_m")?;
        let to = f64_column(&sections, "to_m")?;
        let Some(core) = names.iter().position(|n| n == "second_curve_core") else {
            continue;
        };
        let rows: Vec<usize> = both.iter().copied().filter(|&i| s[i] >= from[core] && s[i] <= to[core]).collect();
        let pick = |est: &[Option<f64>]| mean(&rows.iter().map(|&i| est[i].unwrap_or(f64::NAN)).collect::<Vec<_>>());
        let truth_mean = mean(&rows.iter().map(|&i| lateral_true[i]).collect::<Vec<_>>());
        let (g, l) = (pick(&gauges), pick(&lasers));
        checks.push(Check::new(
            format!("{id}: second-curve mean lateral force, strain gauges minus truth ({truth_mean:.2} N)"),
            (g - truth_mean).abs(),
            Bound::AtMost,
            1.0,
            "N",
        ));
        checks.push(Check::new(
            format!("{id}: second-curve mean lateral force, lasers minus truth"),
            (l - truth_mean).abs(),
            Bound::AtMost,
            1.5,
            "N",
        ));
        let direction = str_column(&summary, "direction")?.first().cloned().unwrap_or_default();
        let speed = f64_column(&summary, "mean_speed_m_s")?.first().copied().unwrap_or(f64::NAN);
        // the measured means' standard errors, from the run's own samples (track_run)
        let se = |c: &str| -> Result<Option<f64>, ValidateError> { Ok(optional_f64_column(&summary, c)?.first().copied().flatten()) };
        table_6_2.push((
            direction,
            id.clone(),
            speed,
            (truth_mean, g, l),
            [se("table_6_2_gauges_se_n")?, se("table_6_2_lasers_se_n")?],
        ));
        // the run's single-run standard error against the scatter of the model that
        // made it: the 3D model's ensemble, at its calibrated params where it has them.
        // The single-run error also counts the force's response to the track along the
        // curve, which every member shares, so it bounds the scatter from above (the
        // reduced model, with members within 0.01 N, shows the same 0.2-0.8 N): the
        // check is that it does not understate the scatter (docs/conventions.md 8)
        let ensemble =
            lookup(&format!("simulation_3d_calibrated@{id}"), "summary").or_else(|| lookup(&format!("simulation_3d@{id}"), "summary"));
        if let (Some(truth_se), Some(ensemble)) = (se("table_6_2_truth_se_n")?, ensemble) {
            if let Some(sd) = optional_f64_column(&ensemble, "mean_lateral_sd_n")?.first().copied().flatten() {
                checks.push(Check::new(
                    format!(
                        "{id}: second-curve mean, the truth's single-run standard error ({truth_se:.3} N) over the 3D ensemble's sd ({sd:.3} N, {})",
                        ensemble.source
                    ),
                    truth_se / sd,
                    Bound::AtLeast,
                    0.5,
                    "ratio",
                ));
            }
        }
    }
    // Table 6.2's shape on each measured column: backward above forward, forward
    // falling with speed, backward rising (reported as how many of the three are
    // consistent with the values' uncertainties)
    for (column, pick) in [("strain gauges", 1usize), ("lasers", 2usize)] {
        let values: Vec<(&str, f64, f64, Option<f64>)> = table_6_2
            .iter()
            .map(|r| {
                if pick == 1 {
                    (r.0.as_str(), r.2, r.3 .1, r.4[0])
                } else {
                    (r.0.as_str(), r.2, r.3 .2, r.4[1])
                }
            })
            .collect();
        // a shape needs two runs of each direction
        if ["forward", "backward"]
            .iter()
            .any(|d| values.iter().filter(|r| r.0 == *d).count() < 2)
        {
            continue;
        }
        let Some([above, falling, rising]) = crate::simulation_summary::table_6_2_shape(&values) else {
            continue;
        };
        checks.push(Check::new(
            format!(
                "Table 6.2's shape on the {column} column (backward above forward, forward falling, backward rising): conditions consistent with the uncertainties"
            ),
            [above, falling, rising].iter().filter(|v| v.consistent()).count() as f64,
            Bound::AtLeast,
            3.0,
            "count",
        ));
    }
    Ok(())
}
