//! Stage `irregularities` (thesis 2.6, Eqs. 2.10-2.13 and 5.6; signs as docs/conventions.md 1
//! and 4): measured minus ideal, in the track frame.
//! - alignment and vertical profile: each centre-line point P projected onto the
//!   optimised centre line, Q with (R_P - R_Q) . t_Q = 0, r = A_t(s_Q)^T (R_P - R_Q);
//! - gauge: measured gauge minus the nominal gauge (a number, or the measured mean as
//!   the thesis does);
//! - cross level: measured minus ideal signed superelevation (> 0 with the left rail
//!   higher than the ideal);
//! - rail components (Eq. 5.6): y_left = alignment + gauge/2, y_right = alignment -
//!   gauge/2, z_left = vertical + cross level/2, z_right = vertical - cross level/2,
//!   on a uniform s grid for the simulation;
//! - a track-quality summary in the manner of EN 13848: standard deviation per
//!   wavelength band (defaults: D1 3-25 m and D2 25-70 m scaled 1:10) and the largest
//!   isolated peaks.
//!
//! Wavelengths under 100 mm are not resolved by the 50 mm steps (thesis 2.4.1.1).

use crate::math;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::api::{ColumnDecl, InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput};
use crate::models::meter;
use crate::models::rails;
use crate::models::signal;
use crate::table::{self, f64s, i64s, strs};

pub struct Irregularities;

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum NamedGauge {
    MeasuredMean,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum NominalGauge {
    Millimetres(f64),
    Named(NamedGauge),
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Band {
    pub name: String,
    pub min_wavelength_m: f64,
    pub max_wavelength_m: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// `measured_mean` (thesis 2.6: 127.9 mm) or a gauge in mm.
    pub nominal_gauge_mm: NominalGauge,
    pub grid_step_m: f64,
    pub bands: Vec<Band>,
    pub peak_count: usize,
    pub peak_separation_m: f64,
    /// The meter record may leave at most this much of the track uncovered.
    pub max_meter_gap_m: f64,
    /// The rails the simulations run on are each channel's Wiener estimate against the
    /// survey's own noise (docs/conventions.md 6), rather than the channel as measured.
    pub filter_survey_noise: bool,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            nominal_gauge_mm: NominalGauge::Named(NamedGauge::MeasuredMean),
            grid_step_m: 0.01,
            bands: vec![
                Band {
                    name: "D1".into(),
                    min_wavelength_m: 0.3,
                    max_wavelength_m: 2.5,
                },
                Band {
                    name: "D2".into(),
                    min_wavelength_m: 2.5,
                    max_wavelength_m: 7.0,
                },
            ],
            peak_count: 5,
            peak_separation_m: 1.0,
            max_meter_gap_m: 1.0,
            filter_survey_noise: true,
        }
    }
}

const POINT_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "order_index",
        doc: "centre-line point",
    },
    ColumnDecl {
        name: "s_m",
        doc: "arc length of its closest point Q on the optimised centre line",
    },
    ColumnDecl {
        name: "alignment_mm",
        doc: "r_y of Eq. 2.13, > 0 shifted left",
    },
    ColumnDecl {
        name: "vertical_mm",
        doc: "r_z of Eq. 2.13, > 0 up",
    },
    ColumnDecl {
        name: "gauge_mm",
        doc: "gauge irregularity (meter, interpolated at s)",
    },
    ColumnDecl {
        name: "cross_level_mm",
        doc: "cross-level irregularity (meter, interpolated at s), > 0 left rail higher",
    },
];
const NOISE_COLUMNS: &[ColumnDecl] = crate::columns![
    "channel" => "alignment, vertical, gauge or cross_level",
    "points" => "readings the channel is measured at",
    "spacing_m" => "median distance between them",
    "noise_sd_mm" => "white noise per reading, from the pseudo-residuals against the neighbours (Gasser et al. 1986)",
    "removed_rms_mm" => "RMS of the measured channel minus the rails' estimate",
    "estimate_error_sd_mm" => "the estimate's remaining error, from Wiener's gains (0 where not filtered)",
    "filtered" => "whether the rails carry the estimate (param filter_survey_noise)",
];
const RAIL_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "nominal_gauge_mm",
        doc: "the gauge the channels are relative to (the rails sit at +-nominal/2)",
    },
    ColumnDecl {
        name: "s_m",
        doc: "uniform grid",
    },
    ColumnDecl {
        name: "alignment_mm",
        doc: "measured minus ideal, lateral in the track frame, > 0 left",
    },
    ColumnDecl {
        name: "vertical_mm",
        doc: "measured minus ideal, vertical in the track frame, > 0 up",
    },
    ColumnDecl {
        name: "gauge_mm",
        doc: "measured gauge minus the nominal",
    },
    ColumnDecl {
        name: "cross_level_mm",
        doc: "measured minus ideal superelevation, > 0 left rail higher",
    },
    ColumnDecl {
        name: "y_left_mm",
        doc: "Eq. 5.6: alignment + gauge/2",
    },
    ColumnDecl {
        name: "y_right_mm",
        doc: "alignment - gauge/2",
    },
    ColumnDecl {
        name: "z_left_mm",
        doc: "vertical + cross level/2",
    },
    ColumnDecl {
        name: "z_right_mm",
        doc: "vertical - cross level/2",
    },
];
const QUALITY_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "channel",
        doc: "alignment, vertical, gauge or cross_level",
    },
    ColumnDecl {
        name: "band",
        doc: "wavelength band",
    },
    ColumnDecl {
        name: "min_wavelength_m",
        doc: "shortest wavelength of the band (EN 13848 scaled 1:10)",
    },
    ColumnDecl {
        name: "max_wavelength_m",
        doc: "longest wavelength of the band",
    },
    ColumnDecl {
        name: "std_mm",
        doc: "standard deviation of the band-passed channel",
    },
];
const PEAK_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "channel",
        doc: "alignment, vertical, gauge or cross_level",
    },
    ColumnDecl {
        name: "rank",
        doc: "1 for the largest",
    },
    ColumnDecl {
        name: "s_m",
        doc: "where the peak lies",
    },
    ColumnDecl {
        name: "value_mm",
        doc: "the peak, signed",
    },
];

impl Stage for Irregularities {
    const KIND: &'static str = "irregularities";
    const DOC: &'static str = "track irregularities against the optimised geometry, rail components for the simulation, track quality";
    const MODULE: &'static str = "irregularities.rs";
    const INPUTS: &'static [InputDecl] = &[
        InputDecl {
            slot: "centre_line",
            many: false,
            optional: false,
            doc: "station_sync.centre_line",
        },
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
            slot: "placement",
            many: false,
            optional: false,
            doc: "geometry_fit.placement",
        },
        InputDecl {
            slot: "meter",
            many: false,
            optional: false,
            doc: "gauge and cant meter readings",
        },
        InputDecl {
            slot: "calliper",
            many: false,
            optional: false,
            doc: "the calliper's first gauge",
        },
    ];
    const OUTPUTS: &'static [OutputDecl] = &[
        OutputDecl {
            name: "at_points",
            doc: "the four channels at the measured centre-line points",
            columns: POINT_COLUMNS,
        },
        OutputDecl {
            name: "rails",
            doc: "channels and rail components on a uniform s grid, the survey's noise filtered out (simulation input)",
            columns: RAIL_COLUMNS,
        },
        OutputDecl {
            name: "noise",
            doc: "each channel's measurement noise and what the rails' estimate removed",
            columns: NOISE_COLUMNS,
        },
        OutputDecl {
            name: "quality",
            doc: "standard deviation per channel and wavelength band",
            columns: QUALITY_COLUMNS,
        },
        OutputDecl {
            name: "peaks",
            doc: "largest isolated peaks per channel",
            columns: PEAK_COLUMNS,
        },
    ];
    type Params = Params;

    fn run(params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        if params.grid_step_m.is_nan() || params.grid_step_m <= 0.0 {
            return Err(StageError::Invalid {
                artifact: "params of irregularities".into(),
                message: "`grid_step_m` must be positive".into(),
            });
        }
        let meter_table = inputs.one("meter")?;
        let meter = meter::read(meter_table, inputs.one("calliper")?)?;
        let gauge_m = meter.mean_gauge_mm() * 1e-3;
        let track = crate::track_tables::read_track(inputs.one("horizontal")?, inputs.one("vertical")?, gauge_m)?;
        let placement = crate::track_tables::read_placement(inputs.one("placement")?)?;
        meter.require_cover(&meter_table.source, track.s_start(), track.s_end(), params.max_meter_gap_m)?;

        // alignment and vertical at the centre-line points
        let centre = inputs.one("centre_line")?;
        table::require_rows(centre, 2)?;
        let order = table::i64_column(centre, "order_index")?;
        let (x, y, z) = (
            table::f64_column(centre, "x_m")?,
            table::f64_column(centre, "y_m")?,
            table::f64_column(centre, "z_m")?,
        );
        let to_track = placement.inverse();
        let mut hint = None;
        let (mut s, mut alignment, mut vertical) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..x.len() {
            let q = track.project(&to_track.apply(&Vector3::new(x[i], y[i], z[i])), hint);
            hint = Some(q.s_m);
            s.push(q.s_m);
            alignment.push(q.local.y * 1e3);
            vertical.push(q.local.z * 1e3);
        }
        if let Some(i) = s.windows(2).position(|w| w[1] <= w[0]) {
            return Err(table::bad(
                centre,
                "x_m, y_m, z_m",
                i + 1,
                "the point projects behind the one before it on the optimised centre line",
            ));
        }
        // gauge and cross level at the meter readings
        let nominal = match params.nominal_gauge_mm {
            NominalGauge::Millimetres(v) => v,
            NominalGauge::Named(NamedGauge::MeasuredMean) => meter.mean_gauge_mm(),
        };
        let gauge_irr: Vec<f64> = meter.gauge_mm.iter().map(|g| g - nominal).collect();
        let cross: Vec<f64> = meter
            .s_m
            .iter()
            .zip(&meter.superelevation_mm)
            .map(|(s, h)| h - math::sin(track.roll(*s)) * track.gauge_m() * 1e3)
            .collect();

        let gauge_at_points = signal::resample_linear(&meter.s_m, &gauge_irr, &s);
        let cross_at_points = signal::resample_linear(&meter.s_m, &cross, &s);

        // the uniform grid over what both records cover
        let s0 = s[0].max(meter.s_m[0]);
        let s1 = s[s.len() - 1].min(meter.s_m[meter.s_m.len() - 1]);
        let grid = signal::grid(s0, s1, params.grid_step_m);
        let n_grid = grid.len();
        let ga = signal::resample_linear(&s, &alignment, &grid);
        let gv = signal::resample_linear(&s, &vertical, &grid);
        let gg = signal::resample_linear(&meter.s_m, &gauge_irr, &grid);
        let gc = signal::resample_linear(&meter.s_m, &cross, &grid);
        // the rails: each channel's estimate against the noise of its own readings
        let noise_sources: [NoiseSource; 4] = [
            ("alignment", &s, &alignment, &ga),
            ("vertical", &s, &vertical, &gv),
            ("gauge", &meter.s_m, &gauge_irr, &gg),
            ("cross_level", &meter.s_m, &cross, &gc),
        ];
        let mut noise = NoiseRows::default();
        let [ea, ev, eg, ec] = noise_sources.map(|(name, at, values, on_grid)| {
            let spacing = signal::median(at.windows(2).map(|w| w[1] - w[0]).collect());
            let sd = signal::difference_noise_sd(at, values).unwrap_or(0.0);
            let (estimate, error_sd) = if params.filter_survey_noise && sd > 0.0 {
                signal::wiener_estimate(on_grid, params.grid_step_m, |f| {
                    signal::interpolated_white_noise_density(sd, spacing, f)
                })
            } else {
                (on_grid.clone(), 0.0)
            };
            let removed: Vec<f64> = on_grid.iter().zip(&estimate).map(|(a, b)| a - b).collect();
            noise.push(
                name,
                at.len(),
                spacing,
                sd,
                signal::rms(&removed),
                error_sd,
                params.filter_survey_noise,
            );
            estimate
        });
        let rails = rails::rail_components(&ea, &ev, &eg, &ec);

        let channels: [(&str, &Vec<f64>); 4] = [("alignment", &ga), ("vertical", &gv), ("gauge", &gg), ("cross_level", &gc)];
        let mut q = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut pk = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut summary = vec![format!(
            "{} points on s {:.2}..{:.2} m, grid of {} at {} m; nominal gauge {nominal:.3} mm",
            s.len(),
            s[0],
            s[s.len() - 1],
            grid.len(),
            params.grid_step_m
        )];
        summary.push(noise.line());
        for (name, v) in channels {
            let mut line = format!("{name:<12} std {:.3} mm", signal::std_dev(v));
            for band in &params.bands {
                let filtered = signal::band_pass(v, params.grid_step_m, band.min_wavelength_m, band.max_wavelength_m);
                let sd = signal::std_dev(&filtered);
                line.push_str(&format!(", {} {sd:.3} mm", band.name));
                q.0.push(name.to_owned());
                q.1.push(band.name.clone());
                q.2.push(band.min_wavelength_m);
                q.3.push(band.max_wavelength_m);
                q.4.push(sd);
            }
            let peaks = signal::peaks(&grid, v, params.peak_count, params.peak_separation_m);
            if let Some((ps, pv)) = peaks.first() {
                line.push_str(&format!(", largest {pv:+.3} mm at s {ps:.2} m"));
            }
            for (rank, (ps, pv)) in peaks.into_iter().enumerate() {
                pk.0.push(name.to_owned());
                pk.1.push(rank as i64 + 1);
                pk.2.push(ps);
                pk.3.push(pv);
            }
            summary.push(line);
        }

        let mut out = StageOutput {
            summary,
            ..Default::default()
        };
        out.tables.insert(
            "at_points".into(),
            table::frame(vec![
                i64s("order_index", order),
                f64s("s_m", s),
                f64s("alignment_mm", alignment),
                f64s("vertical_mm", vertical),
                f64s("gauge_mm", gauge_at_points),
                f64s("cross_level_mm", cross_at_points),
            ])?,
        );
        out.tables.insert(
            "rails".into(),
            table::frame(vec![
                f64s("y_left_mm", rails.y_left_mm),
                f64s("y_right_mm", rails.y_right_mm),
                f64s("z_left_mm", rails.z_left_mm),
                f64s("z_right_mm", rails.z_right_mm),
                f64s("s_m", grid),
                f64s("alignment_mm", ea),
                f64s("vertical_mm", ev),
                f64s("gauge_mm", eg),
                f64s("cross_level_mm", ec),
                f64s("nominal_gauge_mm", vec![nominal; n_grid]),
            ])?
            .select([
                "s_m",
                "alignment_mm",
                "vertical_mm",
                "gauge_mm",
                "cross_level_mm",
                "y_left_mm",
                "y_right_mm",
                "z_left_mm",
                "z_right_mm",
                "nominal_gauge_mm",
            ])?,
        );
        out.tables.insert("noise".into(), noise.frame()?);
        out.tables.insert(
            "quality".into(),
            table::frame(vec![
                strs("channel", q.0),
                strs("band", q.1),
                f64s("min_wavelength_m", q.2),
                f64s("max_wavelength_m", q.3),
                f64s("std_mm", q.4),
            ])?,
        );
        out.tables.insert(
            "peaks".into(),
            table::frame(vec![
                strs("channel", pk.0),
                i64s("rank", pk.1),
                f64s("s_m", pk.2),
                f64s("value_mm", pk.3),
            ])?,
        );
        Ok(out)
    }
}

/// A channel for its noise estimate: its name, where it was read and what, and its
/// values on the grid.
type NoiseSource<'a> = (&'a str, &'a [f64], &'a [f64], &'a Vec<f64>);

/// The `noise` table's rows, one per channel.
#[derive(Default)]
struct NoiseRows {
    channel: Vec<String>,
    points: Vec<i64>,
    spacing_m: Vec<f64>,
    noise_sd_mm: Vec<f64>,
    removed_rms_mm: Vec<f64>,
    estimate_error_sd_mm: Vec<f64>,
    filtered: Vec<bool>,
}

impl NoiseRows {
    #[allow(clippy::too_many_arguments)]
    fn push(&mut self, channel: &str, points: usize, spacing_m: f64, sd: f64, removed: f64, error_sd: f64, filtered: bool) {
        self.channel.push(channel.to_owned());
        self.points.push(points as i64);
        self.spacing_m.push(spacing_m);
        self.noise_sd_mm.push(sd);
        self.removed_rms_mm.push(removed);
        self.estimate_error_sd_mm.push(error_sd);
        self.filtered.push(filtered);
    }

    fn line(&self) -> String {
        let parts: Vec<String> = (0..self.channel.len())
            .map(|i| {
                format!(
                    "{} {:.3} mm (removed {:.3} mm)",
                    self.channel[i], self.noise_sd_mm[i], self.removed_rms_mm[i]
                )
            })
            .collect();
        let verb = if self.filtered.iter().all(|f| *f) {
            "filtered out of the rails"
        } else {
            "left in the rails"
        };
        format!("survey noise per reading, {verb}: {}", parts.join(", "))
    }

    fn frame(self) -> Result<polars_core::prelude::DataFrame, StageError> {
        table::frame(vec![
            strs("channel", self.channel),
            i64s("points", self.points),
            f64s("spacing_m", self.spacing_m),
            f64s("noise_sd_mm", self.noise_sd_mm),
            f64s("removed_rms_mm", self.removed_rms_mm),
            f64s("estimate_error_sd_mm", self.estimate_error_sd_mm),
            table::bools("filtered", self.filtered),
        ])
    }
}
