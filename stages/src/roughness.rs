//! Stage `roughness` (thesis 4.4, Figs. 4.11-4.19; docs/conventions.md): the pattern each
//! lateral laser reads off the spinning, unloaded web (machining marks, the wheel's
//! wobble on its axle), identified per degree of wheel angle from many turns, averaged
//! and smoothed, then checked on an independent spin: raw against corrected RMS.
//!
//! Smoothing keeps Fourier harmonics 1..=n of the per-degree average: the pattern is
//! periodic in the wheel angle, so a truncated series smooths without edge effects.

use serde::{Deserialize, Serialize};

use crate::api::{ColumnDecl, InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput, Table};
use crate::models::fourier::PeriodicSeries;
use crate::models::signal;
use crate::table::{self, f64s, i64s, strs};

pub struct Roughness;

/// The three lateral lasers, in the order of the thesis's Fig. 4.2.
pub const LASERS: [&str; 3] = ["upper", "central", "lower"];

pub fn laser_column(laser: &str) -> String {
    format!("laser_{laser}_um")
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// Harmonics kept in the smoothed pattern.
    pub harmonics: usize,
    /// Every degree must be seen at least this often in the identification spin.
    pub min_turns: usize,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            harmonics: 24,
            min_turns: 20,
        }
    }
}

const PATTERN_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "angle_deg",
        doc: "wheel angle (front encoder)",
    },
    ColumnDecl {
        name: "average_*_um",
        doc: "the laser's per-degree average minus its zero (Fig. 4.14, blue): upper, central, lower",
    },
    ColumnDecl {
        name: "roughness_*_um",
        doc: "smoothed pattern rug(r, theta) that the force estimator subtracts (orange)",
    },
];
const ZERO_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "laser",
        doc: "upper, central or lower lateral laser",
    },
    ColumnDecl {
        name: "zero_um",
        doc: "mean reading over the identification spin",
    },
    ColumnDecl {
        name: "turns",
        doc: "fewest samples any degree had",
    },
];
const CHECK_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "laser",
        doc: "upper, central or lower lateral laser",
    },
    ColumnDecl {
        name: "raw_rms_um",
        doc: "validation spin about its mean, before correction",
    },
    ColumnDecl {
        name: "corrected_rms_um",
        doc: "after subtracting the pattern at each sample's angle",
    },
    ColumnDecl {
        name: "smoothing_rms_um",
        doc: "smoothed pattern minus per-degree average",
    },
];
const TRACE_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "sample",
        doc: "validation spin sample",
    },
    ColumnDecl {
        name: "angle_deg",
        doc: "wheel angle from the encoder index",
    },
    ColumnDecl {
        name: "raw_*_um",
        doc: "the laser's reading minus its zero (Figs. 4.17-4.19, blue): upper, central, lower",
    },
    ColumnDecl {
        name: "corrected_*_um",
        doc: "minus the pattern too (orange)",
    },
];

impl Stage for Roughness {
    const KIND: &'static str = "roughness";
    const DOC: &'static str = "web roughness pattern of each lateral laser from unloaded spins, with its check";
    const MODULE: &'static str = "roughness.rs";
    const INPUTS: &'static [InputDecl] = &[
        InputDecl {
            slot: "identification",
            many: false,
            optional: false,
            doc: "unloaded spin, many turns, one sample per degree",
        },
        InputDecl {
            slot: "validation",
            many: false,
            optional: false,
            doc: "an independent unloaded spin",
        },
    ];
    const OUTPUTS: &'static [OutputDecl] = &[
        OutputDecl {
            name: "pattern",
            doc: "per-degree average and smoothed pattern of each laser",
            columns: PATTERN_COLUMNS,
        },
        OutputDecl {
            name: "zero",
            doc: "each laser's zero",
            columns: ZERO_COLUMNS,
        },
        OutputDecl {
            name: "check",
            doc: "raw and corrected RMS on the validation spin",
            columns: CHECK_COLUMNS,
        },
        OutputDecl {
            name: "validation_trace",
            doc: "the validation spin, raw and corrected",
            columns: TRACE_COLUMNS,
        },
    ];
    type Params = Params;

    fn run(params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        if params.harmonics == 0 || params.harmonics > 180 || params.min_turns == 0 {
            return Err(StageError::Invalid {
                artifact: "params of roughness".into(),
                message: "`harmonics` must be 1..=180 and `min_turns` at least 1".into(),
            });
        }
        let ident = Spin::read(inputs.one("identification")?, params.min_turns)?;
        let valid = Spin::read(inputs.one("validation")?, 1)?;
        let mut out = StageOutput::default();
        let mut pattern_cols = vec![i64s("angle_deg", (0..360).collect())];
        let mut smoothed = Vec::new();
        let (mut z_laser, mut z_zero, mut z_turns) = (Vec::new(), Vec::new(), Vec::new());
        let (mut c_laser, mut c_raw, mut c_corr, mut c_smooth) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut trace_cols = vec![i64s("sample", valid.sample.clone()), i64s("angle_deg", valid.angle_deg.clone())];
        let mut trace_corrected = Vec::new();
        for (i, laser) in LASERS.iter().enumerate() {
            let zero = ident.readings[i].iter().sum::<f64>() / ident.readings[i].len() as f64;
            let average = ident.per_degree_average(i, zero);
            let series = PeriodicSeries::fit_uniform(&average, params.harmonics);
            let series = PeriodicSeries {
                cos: std::iter::once(0.0).chain(series.cos.iter().skip(1).copied()).collect(),
                sin: series.sin,
            };
            let pattern: Vec<f64> = (0..360).map(|d| series.eval((d as f64).to_radians())).collect();
            let diff: Vec<f64> = pattern.iter().zip(&average).map(|(p, a)| p - a).collect();
            // validation: about the spin's own mean, so a re-zeroed laser still checks
            let raw: Vec<f64> = valid.readings[i].iter().map(|v| v - zero).collect();
            let corrected: Vec<f64> = raw.iter().zip(&valid.angle_deg).map(|(v, d)| v - pattern[*d as usize]).collect();
            c_laser.push((*laser).to_owned());
            c_raw.push(signal::std_dev(&raw));
            c_corr.push(signal::std_dev(&corrected));
            c_smooth.push(signal::rms(&diff));
            z_laser.push((*laser).to_owned());
            z_zero.push(zero);
            z_turns.push(ident.turns as i64);
            pattern_cols.push(f64s(&format!("average_{laser}_um"), average));
            smoothed.push(f64s(&format!("roughness_{laser}_um"), pattern));
            trace_cols.push(f64s(&format!("raw_{laser}_um"), raw));
            trace_corrected.push(f64s(&format!("corrected_{laser}_um"), corrected));
        }
        pattern_cols.extend(smoothed);
        trace_cols.extend(trace_corrected);
        out.summary.push(format!(
            "{} turns identified; validation spin ({} turns) raw -> corrected RMS: {}",
            ident.turns,
            valid.turns,
            LASERS
                .iter()
                .enumerate()
                .map(|(i, l)| format!("{l} {:.1} -> {:.1} um", c_raw[i], c_corr[i]))
                .collect::<Vec<_>>()
                .join(", ")
        ));
        out.tables.insert("pattern".into(), table::frame(pattern_cols)?);
        out.tables.insert(
            "zero".into(),
            table::frame(vec![strs("laser", z_laser), f64s("zero_um", z_zero), i64s("turns", z_turns)])?,
        );
        out.tables.insert(
            "check".into(),
            table::frame(vec![
                strs("laser", c_laser),
                f64s("raw_rms_um", c_raw),
                f64s("corrected_rms_um", c_corr),
                f64s("smoothing_rms_um", c_smooth),
            ])?,
        );
        out.tables.insert("validation_trace".into(), table::frame(trace_cols)?);
        Ok(out)
    }
}

struct Spin {
    sample: Vec<i64>,
    angle_deg: Vec<i64>,
    readings: [Vec<f64>; 3],
    turns: usize,
}

impl Spin {
    fn read(t: &Table, min_turns: usize) -> Result<Spin, StageError> {
        table::require_rows(t, 1)?;
        let sample = table::i64_column(t, "sample")?;
        let angle_deg = table::i64_column(t, "wheel_angle_deg")?;
        if let Some(row) = angle_deg.iter().position(|a| !(0..360).contains(a)) {
            return Err(table::bad(
                t,
                "wheel_angle_deg",
                row,
                &format!(
                    "{} deg is outside 0..359: the encoder angle is read modulo one turn",
                    angle_deg[row]
                ),
            ));
        }
        if let Some(i) = sample.windows(2).position(|w| w[1] <= w[0]) {
            return Err(table::bad(t, "sample", i + 1, "samples must increase"));
        }
        let readings = [
            table::f64_column(t, &laser_column(LASERS[0]))?,
            table::f64_column(t, &laser_column(LASERS[1]))?,
            table::f64_column(t, &laser_column(LASERS[2]))?,
        ];
        let mut count = [0usize; 360];
        for a in &angle_deg {
            count[*a as usize] += 1;
        }
        let seen = count.iter().filter(|c| **c > 0).count();
        if seen < 360 {
            return Err(StageError::Invalid {
                artifact: t.source.clone(),
                message: format!(
                    "the spin covers {seen} of 360 degrees ({} samples): shorter than one turn, so no pattern per degree",
                    sample.len()
                ),
            });
        }
        let turns = *count.iter().min().unwrap_or(&0);
        if turns < min_turns {
            return Err(StageError::Invalid {
                artifact: t.source.clone(),
                message: format!("some degree is seen only {turns} times; the identification needs at least {min_turns} turns"),
            });
        }
        Ok(Spin {
            sample,
            angle_deg,
            readings,
            turns,
        })
    }

    fn per_degree_average(&self, laser: usize, zero: f64) -> Vec<f64> {
        let mut sum = [0.0f64; 360];
        let mut count = [0usize; 360];
        for (a, v) in self.angle_deg.iter().zip(&self.readings[laser]) {
            sum[*a as usize] += v - zero;
            count[*a as usize] += 1;
        }
        (0..360).map(|d| sum[d] / count[d] as f64).collect()
    }
}
