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
    pub wheel: WheelConfig,
    /// The runs of the instrumented bogie on the track (thesis 6.1).
    pub runs: crate::runs::RunsConfig,
}

/// The dynamometric wheelset (thesis 3, 4; docs/conventions.md): the web plate standing in for
/// the ANSYS model, the instruments, the static test bench, the spin tests and the
/// on-track weight test of the vertical lasers.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WheelConfig {
    // the web (an annular Kirchhoff plate, twin/src/plate.rs)
    /// Marine stainless steel (AISI 316).
    pub youngs_modulus_gpa: f64,
    pub poisson_ratio: f64,
    pub web_thickness_mm: f64,
    /// Clamped edge; chosen so the lateral stiffness has the thesis's order (Table 3.1).
    pub hub_radius_mm: f64,
    /// Free edge, where the tread loads enter: the nominal rolling radius.
    pub rim_radius_mm: f64,
    /// Standard deviation of the tread ring's spreading of a contact load along the rim.
    pub load_spread_deg: f64,
    pub harmonics: usize,
    /// The six half-bridges sit on this circle, near the hub (thesis 3.2.2).
    pub gauge_radius_mm: f64,
    /// Lateral offset of the contact points P1, P2, P3 from the web mid-plane: the lever
    /// of the vertical and longitudinal forces. P2, the tread centre, is nearly on it.
    pub contact_offsets_mm: [f64; 3],
    /// Where P1, P2, P3 lie across the 12 mm tread, from its centre, outwards > 0: a
    /// running wheel's contact between them has the lever interpolated between theirs.
    pub contact_points_tread_mm: [f64; 3],
    /// Spacing of the FEM export's deflection along the laser line.
    pub fem_deflection_step_mm: f64,
    // telemetry of the six bridges
    pub bridge_nominal_v_per_ue: f64,
    pub bridge_gain_error_sd: f64,
    pub bridge_offset_sd_v: f64,
    pub bridge_noise_ue: f64,
    // the three lateral lasers on the front-left bearing box (thesis 4.2)
    /// Positions along the vertical line through the axle, > 0 towards the contact
    /// point: upper laser on the web, central on the axle, lower on the web.
    pub laser_positions_mm: [f64; 3],
    pub laser_zero_um: [f64; 2],
    pub laser_noise_um: f64,
    pub laser_resolution_um: f64,
    /// Bearing play: y = play tanh(Fy / force), roll = roll_per_n Fy.
    pub bearing_play_um: f64,
    pub bearing_play_force_n: f64,
    pub bearing_roll_urad_per_n: f64,
    /// Web roughness seen by each laser spinning unloaded (RMS), harmonics 2..=n, plus
    /// a wobble of the wheel on its axle (harmonic 1, proportional to the position).
    pub roughness_rms_um: [f64; 3],
    pub roughness_harmonics: usize,
    pub wobble_urad: f64,
    /// Spin vibration seen on top of the laser noise.
    pub spin_noise_um: f64,
    pub spin_turns: usize,
    pub validation_spin_turns: usize,
    // the static test bench (thesis 3.3.1)
    pub bench_lateral_steps_n: Vec<f64>,
    pub bench_samples_per_step: usize,
    pub bench_sample_rate_hz: f64,
    pub bench_vertical_loads_n: Vec<f64>,
    /// Vertical load of the contact-point tests (thesis Figs. 3.28, 4.9).
    pub contact_point_vertical_n: f64,
    /// Held-out sweeps: wheel angles, and vertical loads at P2.
    pub validation_angles_deg: Vec<f64>,
    pub validation_vertical_loads_n: Vec<f64>,
    pub load_cell_noise_n: f64,
    pub load_cell_full_scale_n: [f64; 2],
    // primary suspension and its weight test on the track (thesis 4.3)
    pub spring_nominal_n_per_mm: f64,
    pub spring_sd: f64,
    pub weights_n: Vec<f64>,
    pub weight_hold_s: f64,
    pub weight_sample_rate_hz: f64,
    pub vertical_laser_noise_um: f64,
    pub vertical_laser_zero_mm: f64,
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
            wheel: WheelConfig::default(),
            runs: crate::runs::RunsConfig::default(),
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

impl Default for WheelConfig {
    fn default() -> Self {
        WheelConfig {
            youngs_modulus_gpa: 193.0,
            poisson_ratio: 0.3,
            web_thickness_mm: 2.0,
            hub_radius_mm: 29.0,
            rim_radius_mm: 63.5,
            load_spread_deg: 30.0,
            harmonics: 1000,
            gauge_radius_mm: 32.0,
            contact_offsets_mm: [-0.96, 0.04, 1.04],
            contact_points_tread_mm: [-5.0, 0.0, 5.0],
            fem_deflection_step_mm: 0.5,
            bridge_nominal_v_per_ue: 0.002,
            bridge_gain_error_sd: 0.04,
            bridge_offset_sd_v: 0.3,
            bridge_noise_ue: 1.0,
            laser_positions_mm: [-50.0, 0.0, 50.0],
            laser_zero_um: [200.0, 300.0],
            laser_noise_um: 0.3,
            laser_resolution_um: 0.2,
            bearing_play_um: 12.0,
            bearing_play_force_n: 15.0,
            bearing_roll_urad_per_n: 0.15,
            roughness_rms_um: [22.0, 6.0, 18.0],
            roughness_harmonics: 12,
            wobble_urad: 250.0,
            spin_noise_um: 1.2,
            spin_turns: 100,
            validation_spin_turns: 5,
            bench_lateral_steps_n: vec![0.0, 25.0, 50.0, 75.0, 100.0, 125.0, 150.0],
            bench_samples_per_step: 20,
            bench_sample_rate_hz: 10.0,
            bench_vertical_loads_n: vec![0.0, 175.0, 350.0, 525.0, 700.0],
            contact_point_vertical_n: 60.0,
            validation_angles_deg: vec![23.0, 97.0, 151.0, 208.0, 277.0, 331.0],
            validation_vertical_loads_n: vec![0.0, 350.0, 700.0],
            load_cell_noise_n: 0.2,
            load_cell_full_scale_n: [250.0, 1000.0],
            spring_nominal_n_per_mm: 17.21,
            spring_sd: 0.02,
            weights_n: vec![0.0, 50.0, 100.0, 150.0, 200.0, 150.0, 100.0, 50.0, 0.0],
            weight_hold_s: 10.0,
            weight_sample_rate_hz: 20.0,
            vertical_laser_noise_um: 2.0,
            vertical_laser_zero_mm: 45.0,
        }
    }
}
