//! The gauge and cant meter's records (thesis 2.4.2) turned into gauge and signed
//! superelevation per reading: gauge = calliper first gauge + LVDT change, and
//! h = sin(alpha) * gauge (Eq. 2.10), > 0 with the left rail higher.

use crate::api::{StageError, Table};
use crate::math;
use crate::table;

#[derive(Debug, Clone)]
pub struct MeterPoints {
    pub s_m: Vec<f64>,
    pub gauge_mm: Vec<f64>,
    pub superelevation_mm: Vec<f64>,
}

/// LVDT stroke: a reading at either end means the gauge change left the range.
pub const LVDT_STROKE_MM: f64 = 10.0;
pub const INCLINOMETER_RANGE_DEG: f64 = 10.0;

pub fn read(meter: &Table, calliper: &Table) -> Result<MeterPoints, StageError> {
    table::require_rows(meter, 2)?;
    table::require_rows(calliper, 1)?;
    let s = table::f64_column(meter, "s_m")?;
    table::require_increasing(meter, "s_m", &s)?;
    table::require_magnitude(meter, "s_m", &s, 10_000.0, "metres")?;
    let lvdt = table::f64_column(meter, "lvdt_mm")?;
    let tilt = table::f64_column(meter, "tilt_deg")?;
    let first = table::f64_column(calliper, "gauge_mm")?[0];
    if !(50.0..=500.0).contains(&first) {
        return Err(table::bad(
            calliper,
            "gauge_mm",
            0,
            &format!("{first} mm is no gauge of a 1:10 track (expected about 127 mm)"),
        ));
    }
    for (row, v) in lvdt.iter().enumerate() {
        if *v <= 0.0 || *v >= LVDT_STROKE_MM {
            return Err(table::bad(
                meter,
                "lvdt_mm",
                row,
                &format!("{v} mm is at the end of the LVDT's {LVDT_STROKE_MM} mm stroke: the reading saturated"),
            ));
        }
    }
    for (row, v) in tilt.iter().enumerate() {
        if v.abs() >= INCLINOMETER_RANGE_DEG {
            return Err(table::bad(
                meter,
                "tilt_deg",
                row,
                &format!("{v} deg is outside the inclinometer's +-{INCLINOMETER_RANGE_DEG} deg"),
            ));
        }
    }
    let gauge_mm: Vec<f64> = lvdt.iter().map(|l| first + l - lvdt[0]).collect();
    let superelevation_mm = tilt.iter().zip(&gauge_mm).map(|(a, g)| math::sin(a.to_radians()) * g).collect();
    Ok(MeterPoints {
        s_m: s,
        gauge_mm,
        superelevation_mm,
    })
}

impl MeterPoints {
    pub fn mean_gauge_mm(&self) -> f64 {
        self.gauge_mm.iter().sum::<f64>() / self.gauge_mm.len() as f64
    }

    /// Refuses a record that leaves part of [s0, s1] uncovered (by more than `gap_m`).
    pub fn require_cover(&self, source: &str, s0: f64, s1: f64, gap_m: f64) -> Result<(), StageError> {
        let first = self.s_m[0];
        let last = self.s_m[self.s_m.len() - 1];
        let widest = self
            .s_m
            .windows(2)
            .map(|w| (w[1] - w[0], w[0]))
            .fold((0.0, 0.0), |a, b| if b.0 > a.0 { b } else { a });
        if first > s0 + gap_m || last < s1 - gap_m || widest.0 > gap_m {
            return Err(StageError::Invalid {
                artifact: source.to_owned(),
                message: format!(
                    "the meter record covers s {first:.2}..{last:.2} m with a widest gap of {:.2} m at s {:.2} m; the track runs {s0:.2}..{s1:.2} m (gaps up to {gap_m} m allowed)",
                    widest.0, widest.1
                ),
            });
        }
        Ok(())
    }
}
