//! The twin's truth, as a config: every field has the default that makes the bundled
//! campaign, and a `--config FILE` (YAML) may override any of them.

use serde::{Deserialize, Serialize};

use stages::models::track::{HorizontalRow, VerticalRow};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TwinConfig {
    pub seed: u64,
    pub horizontal: Vec<HorizontalRow>,
    pub vertical: Vec<VerticalRow>,
    /// True mean gauge (thesis 2.6: 127.9 mm measured against 127 mm design).
    pub mean_gauge_mm: f64,
    pub irregularities: IrregularityConfig,
    pub survey: SurveyConfig,
    pub meter: MeterConfig,
}

/// The gauge and cant meter (thesis 2.4.2).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MeterConfig {
    pub step_m: f64,
    pub placement_jitter_mm: f64,
    pub calliper_resolution_mm: f64,
    pub calliper_error_mm: f64,
    pub lvdt_stroke_mm: f64,
    pub lvdt_accuracy_mm: f64,
    pub inclinometer_range_deg: f64,
    pub inclinometer_resolution_deg: f64,
    pub inclinometer_noise_deg: f64,
}

impl Default for MeterConfig {
    fn default() -> Self {
        MeterConfig {
            step_m: 0.05,
            placement_jitter_mm: 2.0,
            calliper_resolution_mm: 0.02,
            calliper_error_mm: 0.02,
            lvdt_stroke_mm: 10.0,
            lvdt_accuracy_mm: 0.05,
            inclinometer_range_deg: 10.0,
            inclinometer_resolution_deg: 0.01,
            inclinometer_noise_deg: 0.005,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IrregularityConfig {
    /// Spacing of the truth grid.
    pub grid_step_m: f64,
    pub shortest_wavelength_m: f64,
    pub longest_wavelength_m: f64,
    pub components: usize,
    /// Spectral slope: component amplitude ~ wavelength^exponent.
    pub amplitude_exponent: f64,
    pub alignment_rms_mm: f64,
    pub vertical_rms_mm: f64,
    pub gauge_rms_mm: f64,
    pub cross_level_rms_mm: f64,
    pub joint_spacing_m: f64,
    pub joint_first_m: f64,
    /// Gaussian half-width of a joint defect.
    pub joint_width_m: f64,
    pub joint_dip_mm: f64,
    pub joint_kink_mm: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SurveyConfig {
    pub sample_rate_hz: f64,
    pub step_m: f64,
    /// s ranges each set-up measures; consecutive ranges overlap.
    pub setup_ranges_m: Vec<[f64; 2]>,
    pub station_distance_m: f64,
    pub station_height_m: f64,
    /// Levelling residual of the instrument (standard deviation).
    pub station_tilt_deg: f64,
    pub hold_s: [f64; 2],
    pub move_s: [f64; 2],
    pub placement_jitter_mm: f64,
    pub settle_amplitude_mm: [f64; 2],
    pub settle_time_constant_s: f64,
    pub settle_frequency_hz: f64,
    /// A sample is labelled settling while the rocking amplitude exceeds this.
    pub settle_label_mm: f64,
    /// Per-sample white noise per coordinate: a + b * range.
    pub noise_mm: f64,
    pub noise_mm_per_m: f64,
    /// Per-stop error (centring, pointing), constant over a stop: a + b * range.
    pub stop_error_mm: f64,
    pub stop_error_mm_per_m: f64,
    pub early_move_probability: f64,
    pub early_hold_s: [f64; 2],
    pub reflector_lost_probability: f64,
    pub reflector_lost_s: [f64; 2],
    pub gross_probability: f64,
    pub gross_range_error_mm: [f64; 2],
    /// Sync bars per linked pair: vertical calibrated posts fixed to the track tables,
    /// at these offsets along the track from the middle of the overlap, alternately
    /// left and right of the centre line at `bar_lateral_m`, each with a seat for the
    /// prism at every height of `bar_seat_heights_m` (one sync point per seat).
    pub bar_offsets_m: Vec<f64>,
    pub bar_lateral_m: f64,
    pub bar_seat_heights_m: Vec<f64>,
    pub sync_samples: usize,
    pub sync_point_error_mm: f64,
}

impl Default for TwinConfig {
    fn default() -> Self {
        TwinConfig {
            seed: 2019,
            horizontal: stages::models::track::thesis_optimised_horizontal(),
            vertical: stages::models::track::thesis_optimised_vertical(),
            mean_gauge_mm: 127.9,
            irregularities: IrregularityConfig::default(),
            survey: SurveyConfig::default(),
            meter: MeterConfig::default(),
        }
    }
}

impl Default for IrregularityConfig {
    fn default() -> Self {
        IrregularityConfig {
            grid_step_m: 0.005,
            shortest_wavelength_m: 0.1,
            longest_wavelength_m: 8.0,
            components: 240,
            amplitude_exponent: 1.0,
            alignment_rms_mm: 0.8,
            vertical_rms_mm: 0.6,
            gauge_rms_mm: 0.3,
            cross_level_rms_mm: 0.25,
            joint_spacing_m: 3.0,
            joint_first_m: 1.5,
            joint_width_m: 0.03,
            joint_dip_mm: 0.3,
            joint_kink_mm: 0.15,
        }
    }
}

impl Default for SurveyConfig {
    fn default() -> Self {
        SurveyConfig {
            sample_rate_hz: 20.0,
            step_m: 0.05,
            setup_ranges_m: vec![[0.0, 31.0], [29.0, 61.0], [59.0, 89.957]],
            station_distance_m: 15.0,
            station_height_m: 0.6,
            station_tilt_deg: 0.01,
            hold_s: [2.5, 4.0],
            move_s: [0.8, 1.3],
            placement_jitter_mm: 2.0,
            settle_amplitude_mm: [0.3, 1.5],
            settle_time_constant_s: 0.1,
            settle_frequency_hz: 4.0,
            settle_label_mm: 0.05,
            noise_mm: 0.15,
            noise_mm_per_m: 0.012,
            stop_error_mm: 0.07,
            stop_error_mm_per_m: 0.002,
            early_move_probability: 0.004,
            early_hold_s: [0.3, 0.8],
            reflector_lost_probability: 0.01,
            reflector_lost_s: [0.5, 3.0],
            gross_probability: 1.0 / 1500.0,
            gross_range_error_mm: [20.0, 500.0],
            bar_offsets_m: vec![-7.5, -2.5, 2.5, 7.5],
            bar_lateral_m: 0.6,
            bar_seat_heights_m: vec![0.05, 0.55, 1.05],
            sync_samples: 200,
            sync_point_error_mm: 0.015,
        }
    }
}
