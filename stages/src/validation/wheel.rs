//! The dynamometric wheelset's checks against the twin's truth (issue 4): Fourier
//! coefficients, bridge gains, the lateral force of both methods on the held-out
//! bench sweeps, the suspension springs and the roughness correction.

use std::collections::BTreeMap;

use crate::api::Table;
use crate::table::{bool_column, f64_column, i64_column, str_column};

use crate::validation::{Bound, Check, ValidateError};

/// Coefficients within 0.5 % of the plate's for k <= 6, per load and contact point.
/// Each coefficient is compared with its own true value; harmonics whose true value is
/// below 1e-4 of the function's largest (B_0^X, which is zero by symmetry) are skipped.
pub fn coefficients(art: &Table, truth: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    let key = |t: &Table| -> Result<Vec<(String, i64)>, ValidateError> {
        Ok(str_column(t, "contact_point")?.into_iter().zip(i64_column(t, "k")?).collect())
    };
    let (ak, tk) = (key(art)?, key(truth)?);
    for (col, label) in [("a_y_ue_per_n", "A_k^Y"), ("a_z_ue_per_n", "A_k^Z"), ("b_x_ue_per_n", "B_k^X")] {
        let (a, t) = (f64_column(art, col)?, f64_column(truth, col)?);
        let truth_of: BTreeMap<&(String, i64), f64> = tk.iter().zip(t.iter().copied()).collect();
        let mut worst: f64 = 0.0;
        let mut compared = 0usize;
        for (i, k) in ak.iter().enumerate().filter(|(_, k)| k.1 <= 6) {
            let Some(&tv) = truth_of.get(k) else { continue };
            let largest = tk
                .iter()
                .zip(&t)
                .filter(|(q, _)| q.0 == k.0)
                .fold(0.0f64, |m, (_, v)| m.max(v.abs()));
            if tv.abs() < 1e-4 * largest {
                continue;
            }
            worst = worst.max((a[i] - tv).abs() / tv.abs());
            compared += 1;
        }
        checks.push(Check::new(
            format!("influence coefficients {label} (k <= 6), worst relative error"),
            if compared > 0 { 100.0 * worst } else { f64::INFINITY },
            Bound::AtMost,
            0.5,
            "%",
        ));
    }
    Ok(())
}

/// The worst |estimate / truth - 1| over keys; infinite when a key is missing on
/// either side.
fn worst_relative<K: PartialEq>(keys: &[K], values: &[f64], truth_keys: &[K], truth: &[f64]) -> f64 {
    if keys.len() != truth_keys.len() {
        return f64::INFINITY;
    }
    keys.iter()
        .zip(values)
        .fold(0.0f64, |worst, (key, v)| match truth_keys.iter().position(|t| t == key) {
            Some(j) => worst.max((v / truth[j] - 1.0).abs()),
            None => f64::INFINITY,
        })
}

pub fn gains(art: &Table, truth: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    let worst = worst_relative(
        &i64_column(art, "bridge")?,
        &f64_column(art, "gain_v_per_ue")?,
        &i64_column(truth, "bridge")?,
        &f64_column(truth, "gain_v_per_ue")?,
    );
    checks.push(Check::new(
        "bridge gains, worst relative error",
        100.0 * worst,
        Bound::AtMost,
        1.0,
        "%",
    ));
    Ok(())
}

/// Lateral force against the load truly applied, on the held-out sweeps. "Over P1-P3"
/// weighs each contact point alike: the RMS of the three points' RMS.
pub fn held_out_forces(est: &Table, truth: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    let file = str_column(est, "file")?;
    let (test, step) = (i64_column(est, "test")?, i64_column(est, "step")?);
    let point = str_column(est, "contact_point")?;
    let saturated = bool_column(est, "saturated")?;
    let gauges = f64_column(est, "fy_gauges_n")?;
    let lasers = f64_column(est, "fy_lasers_n")?;
    let (tf, tt, ts) = (str_column(truth, "file")?, i64_column(truth, "test")?, i64_column(truth, "step")?);
    let tl = f64_column(truth, "lateral_n")?;
    let applied: BTreeMap<(&str, i64, i64), f64> = (0..tf.len()).map(|i| ((tf[i].as_str(), tt[i], ts[i]), tl[i])).collect();
    let mut sq: BTreeMap<&str, [(f64, usize); 2]> = BTreeMap::new();
    for i in (0..file.len()).filter(|&i| file[i] == "validation_sweeps" && !saturated[i]) {
        let Some(&f) = applied.get(&(file[i].as_str(), test[i], step[i])) else {
            continue;
        };
        let e = sq.entry(point[i].as_str()).or_default();
        e[0].0 += (gauges[i] - f).powi(2);
        e[0].1 += 1;
        e[1].0 += (lasers[i] - f).powi(2);
        e[1].1 += 1;
    }
    let rms = |m: usize, p: &str| sq.get(p).map_or(f64::INFINITY, |e| (e[m].0 / e[m].1.max(1) as f64).sqrt());
    let over = |m: usize| {
        let points = ["P1", "P2", "P3"];
        (points.iter().map(|p| rms(m, p).powi(2)).sum::<f64>() / 3.0).sqrt()
    };
    checks.push(Check::new(
        "held-out Fy from the strain gauges at P2, RMS error",
        rms(0, "P2"),
        Bound::AtMost,
        1.5,
        "N",
    ));
    checks.push(Check::new(
        "held-out Fy from the strain gauges over P1-P3, RMS error",
        over(0),
        Bound::AtMost,
        2.5,
        "N",
    ));
    checks.push(Check::new(
        "held-out Fy from the lasers over P1-P3, RMS error",
        over(1),
        Bound::AtMost,
        2.5,
        "N",
    ));
    Ok(())
}

pub fn springs(art: &Table, truth: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    let column = "stiffness_per_spring_n_per_mm";
    let worst = worst_relative(
        &str_column(art, "side")?,
        &f64_column(art, column)?,
        &str_column(truth, "side")?,
        &f64_column(truth, column)?,
    );
    checks.push(Check::new(
        "suspension spring stiffness, worst relative error",
        100.0 * worst,
        Bound::AtMost,
        2.0,
        "%",
    ));
    Ok(())
}

/// Corrected residual at most 3 um where the raw signal is tens of um; the pattern
/// itself against the truth.
pub fn roughness(check: &Table, pattern: &Table, truth: &Table, checks: &mut Vec<Check>) -> Result<(), ValidateError> {
    let raw = f64_column(check, "raw_rms_um")?;
    let corrected = f64_column(check, "corrected_rms_um")?;
    let laser = str_column(check, "laser")?;
    let web: Vec<usize> = (0..laser.len()).filter(|&i| laser[i] != "central").collect();
    checks.push(Check::new(
        "roughness: raw RMS of the web lasers on the validation spin, smallest",
        web.iter().map(|&i| raw[i]).fold(f64::INFINITY, f64::min),
        Bound::AtLeast,
        10.0,
        "um",
    ));
    checks.push(Check::new(
        "roughness: corrected RMS on the validation spin, worst laser",
        corrected.iter().fold(0.0f64, |m, v| m.max(*v)),
        Bound::AtMost,
        3.0,
        "um",
    ));
    let mut worst: f64 = 0.0;
    for l in &laser {
        let (p, t) = (
            f64_column(pattern, &format!("roughness_{l}_um"))?,
            f64_column(truth, &format!("roughness_{l}_um"))?,
        );
        // both are zero-mean patterns up to the laser's zero, which the pattern drops
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let (mp, mt) = (mean(&p), mean(&t));
        let e: Vec<f64> = p.iter().zip(&t).map(|(a, b)| (a - mp) - (b - mt)).collect();
        worst = worst.max(crate::models::signal::rms(&e));
    }
    checks.push(Check::new(
        "roughness pattern against the truth, worst RMS",
        worst,
        Bound::AtMost,
        1.0,
        "um",
    ));
    Ok(())
}
