//! Stage `track_run` (thesis 6.1.1-6.1.4): one run of the instrumented bogie on the
//! track, from its logger's channels to position, speed and the three measurements of
//! the instrumented wheel's contact forces.
//!
//! - **Odometer** (6.1.1). The front (unpowered) axle's encoder, 360 PPR read in
//!   quadrature, gives the distance rolled; its index mark latches the count at the
//!   wheel angle alpha = 0. The beacon sensors under the rear bearing boxes read magnets
//!   at surveyed positions. Each pulse is matched to its magnet by the side it was read
//!   on and by the distance rolled since the first; between two matched magnets the
//!   track s is linear in the count, so each interval has its own effective rolling
//!   radius. That absorbs the radius as built and its change with the wheelset's
//!   lateral displacement (conicity 1/10) interval by interval. A missed magnet only
//!   makes one interval longer; a magnet read twice (the pulse broken in two) is one
//!   reading. The driven rear axle slips under traction: its encoder (40 CPR) only
//!   reports the slip against the front one. The run's direction decides whether s
//!   grows or falls; the vehicle is turned round for backward runs, so its counters
//!   always count up, and one that counts down is refused.
//! - **Forces of the instrumented wheel** (front wheelset, vehicle left), with this
//!   campaign's calibration:
//!   - normal force from the suspension: the front-left box's springs (their bench
//!     stiffness) compressed from the weight test's unloaded reading, plus the wheel's
//!     static load on level track;
//!     the spikes of the lasers' vibrating targets (6.1.4) are rejected first by a
//!     Hampel filter;
//!   - lateral force from the strain gauges: the six bridges' strains, their harmonic
//!     sums at the encoder's wheel angle, and the first row of Eq. 3.43 with that
//!     normal force (models/forces.rs);
//!   - lateral force from the lasers: Eqs. 4.1-4.3 with the roughness at the wheel's
//!     angle subtracted.
//!
//!   A bridge or laser at the end of its ADC's range is flagged and left out (null).
//! - The IMUs in units, their rest bias removed, on the same s axis.
//! - A summary per track section: the straights, the first and the second curve, and
//!   the second curve's core where Table 6.2 averages.

use serde::{Deserialize, Serialize};

use crate::api::{InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput, Table};
use crate::models::forces::{self, LaserGeometry};
use crate::models::run_track::Direction;
use crate::models::signal::median;
use crate::models::vehicle_params::{VehicleParams, GRAVITY_M_S2};
use crate::roughness::LASERS;
use crate::table::{self, bools, f64s, i64s, optional_f64s, strs};

pub struct TrackRun;

/// What a run's measurement needs of its experiment entry. The entry's other fields
/// (its simulated speed profile) are left out of this stage's params, so that changing
/// them reruns the simulation but not the measurement; the simulation checks the entry
/// whole.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct RunEntry {
    pub id: String,
    pub direction: Direction,
    pub log: Option<String>,
}

impl Default for RunEntry {
    fn default() -> Self {
        RunEntry {
            id: String::new(),
            direction: Direction::Forward,
            log: None,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// Filled in by the fan-out from the experiment entry.
    pub experiment: RunEntry,
    /// Front encoder pulses per revolution, read in quadrature (4 counts a pulse).
    pub front_encoder_ppr: i64,
    pub rear_encoder_cpr: i64,
    /// Nominal rolling radius: only for the first match of the beacons.
    pub nominal_radius_m: f64,
    /// The logger's nominal sample period; a gap over `max_gap_samples` of them fails.
    pub sample_period_s: f64,
    pub max_gap_samples: f64,
    /// The telemetry ADC of the bridges: counts over +-full scale with these bits.
    pub bridge_adc_full_scale_v: f64,
    pub bridge_adc_bits: u32,
    pub lateral_laser_resolution_um: f64,
    pub vertical_laser_resolution_um: f64,
    pub accel_lsb_m_s2: f64,
    pub gyro_lsb_rad_s: f64,
    /// Where the experiment runs (front wheelset), per direction: the log must cover it
    /// within `coverage_tolerance_m`.
    pub forward_run_s_m: [f64; 2],
    pub backward_run_s_m: [f64; 2],
    pub coverage_tolerance_m: f64,
    /// A beacon pulse within this distance of the one before on the same sensor is the
    /// same magnet read twice.
    pub beacon_merge_m: f64,
    /// A pulse farther than this from every magnet of its side is refused as a match.
    pub beacon_match_m: f64,
    /// Speed: central difference of s over this window.
    pub speed_window_s: f64,
    /// Spike rejection on the vertical lasers: the window of the signal's typical step,
    /// the longest spike (samples), and the threshold over that step.
    pub spike_half_window: usize,
    pub spike_max_samples: usize,
    pub spike_threshold_sigmas: f64,
    /// A jump of the bridges' lateral force above this from one sample to the next is a
    /// flange impact: the vertical laser's jump with it is real, no spike.
    pub impact_jump_n: f64,
    pub spike_floor_mm: f64,
    /// The bogie stands still this long at the start: the rest readings.
    pub rest_s: f64,
    /// The design contact point whose FEM coefficients the estimators take.
    pub design_contact_point: String,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            experiment: RunEntry::default(),
            front_encoder_ppr: 360,
            rear_encoder_cpr: 40,
            nominal_radius_m: 0.0635,
            sample_period_s: 0.002,
            max_gap_samples: 5.0,
            bridge_adc_full_scale_v: 5.0,
            bridge_adc_bits: 16,
            lateral_laser_resolution_um: 0.2,
            vertical_laser_resolution_um: 1.0,
            accel_lsb_m_s2: 0.0012,
            gyro_lsb_rad_s: 1.3e-4,
            forward_run_s_m: [0.0, 87.0],
            backward_run_s_m: [87.0, 0.0],
            coverage_tolerance_m: 2.0,
            beacon_merge_m: 0.03,
            beacon_match_m: 0.6,
            speed_window_s: 0.04,
            spike_half_window: 8,
            spike_max_samples: 3,
            spike_threshold_sigmas: 5.0,
            impact_jump_n: 8.0,
            spike_floor_mm: 0.05,
            rest_s: 0.2,
            design_contact_point: "P2".into(),
        }
    }
}

const BRIDGES: usize = 6;

const ODOMETRY_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "t_s" => "logger time from the first sample",
    "s_m" => "track s of the front (instrumented) wheelset, from the encoder and the beacons",
    "speed_m_s" => "forward speed, central difference of s",
    "wheel_angle_deg" => "alpha of the instrumented wheel, from the index latch (null before the first index)",
    "rolling_radius_mm" => "effective rolling radius of the beacon interval the sample lies in",
    "rear_slip_pct" => "driven rear axle's rolled distance over the front one's, minus 1",
];
const FORCE_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "t_s" => "logger time from the first sample",
    "s_m" => "track s of the front wheelset",
    "normal_suspension_n" => "normal force from the front-left suspension, spikes rejected",
    "lateral_gauges_n" => "lateral force from the strain gauges (Eq. 3.43, first row), > 0 from the rail towards the track centre",
    "lateral_lasers_n" => "lateral force from the lasers (Eqs. 4.1-4.3)",
    "bearing_play_um" => "y of Eq. 4.1",
    "spike" => "the vertical laser read a vibration spike here, replaced by its neighbours' median",
    "saturated" => "a bridge or laser at the end of its range: its force is left out (null)",
];
const IMU_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "t_s" => "logger time from the first sample",
    "s_m" => "track s of the front wheelset",
    "box_*" => "front-left bearing box IMU, rest bias removed: specific force a (m/s^2), angular velocity w (rad/s)",
    "frame_*" => "frame-centre IMU, likewise",
];
const SECTION_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "section" => "straights, first_curve, second_curve, or second_curve_core (where Table 6.2 averages)",
    "from_m" => "start of the section (for the straights: of the track)",
    "to_m" => "end of the section",
    "samples" => "samples inside",
    "mean_lateral_gauges_n" => "mean lateral force from the strain gauges",
    "peak_lateral_gauges_n" => "largest",
    "mean_lateral_lasers_n" => "mean lateral force from the lasers",
    "peak_lateral_lasers_n" => "largest",
    "mean_normal_suspension_n" => "mean normal force from the suspension",
];
const BEACON_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "t_s" => "middle of the pulse",
    "sensor" => "left or right (the vehicle's sides)",
    "magnet" => "the magnet matched, from the surveyed list; null for a pulse no magnet explains",
    "s_m" => "the magnet's surveyed s (rear wheelset there)",
    "residual_m" => "the pulse's s by dead reckoning from the first match, minus the magnet's",
    "doubled" => "the magnet was read twice and the readings merged",
];
const SUMMARY_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "experiment" => "id of the experiments: entry",
    "direction" => "forward or backward",
    "mean_speed_m_s" => "mean speed over the run's middle (speed above half its largest)",
    "magnets_passed" => "magnets the rear wheelset passed over",
    "magnets_read" => "magnets matched to a pulse",
    "magnets_missed" => "magnets passed but not read: the odometer bridged them with the encoder",
    "doubled_readings" => "magnets read twice",
    "spikes" => "vertical laser samples rejected as spikes",
    "saturated_samples" => "samples whose force was left out for a saturated channel",
    "table_6_2_gauges_n" => "second-curve core mean of the gauges' lateral force",
    "table_6_2_lasers_n" => "second-curve core mean of the lasers' lateral force",
    "table_6_2_truth_n" => "the twin's true mean over the same samples, where the campaign has a truth; null otherwise",
    "table_6_2_gauges_se_n" => "standard error of the gauges' core mean from the run's own samples (the variance of a mean of correlated samples, models/signal.rs mean_standard_error): a run is one realisation",
    "table_6_2_lasers_se_n" => "the same for the lasers",
    "table_6_2_truth_se_n" => "the same for the twin's truth",
];

impl Stage for TrackRun {
    const KIND: &'static str = "track_run";
    const DOC: &'static str = "one run on the track: odometry, the instrumented wheel's forces by three methods, IMUs, per section";
    const MODULE: &'static str = "track_run.rs";
    const INPUTS: &'static [InputDecl] = &[
        InputDecl {
            slot: "encoders",
            many: false,
            optional: false,
            doc: "logger: t_us, front_count, front_index_count, rear_count",
        },
        InputDecl {
            slot: "beacons",
            many: false,
            optional: false,
            doc: "logger: t_us, left, right (inductive sensors, 1 over a magnet)",
        },
        InputDecl {
            slot: "bridges",
            many: false,
            optional: false,
            doc: "logger: t_us, bridge_1_counts .. bridge_6_counts",
        },
        InputDecl {
            slot: "lasers",
            many: false,
            optional: false,
            doc: "logger: t_us, upper/central/lower_counts, vertical_left/right_counts",
        },
        InputDecl {
            slot: "imu_box",
            many: false,
            optional: false,
            doc: "logger: t_us, ax..wz_counts of the bearing box IMU",
        },
        InputDecl {
            slot: "imu_frame",
            many: false,
            optional: false,
            doc: "logger: t_us, ax..wz_counts of the frame IMU",
        },
        InputDecl {
            slot: "magnets",
            many: false,
            optional: false,
            doc: "the magnets' surveyed positions: magnet, side, s_m",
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
            slot: "coefficients",
            many: false,
            optional: false,
            doc: "fem_import.coefficients",
        },
        InputDecl {
            slot: "points",
            many: false,
            optional: false,
            doc: "fem_import.points (K_FEM)",
        },
        InputDecl {
            slot: "bridge_calibration",
            many: false,
            optional: false,
            doc: "bench_calibration.bridges",
        },
        InputDecl {
            slot: "laser_calibration",
            many: false,
            optional: false,
            doc: "bench_calibration.lasers",
        },
        InputDecl {
            slot: "springs",
            many: false,
            optional: false,
            doc: "bench_calibration.springs",
        },
        InputDecl {
            slot: "roughness",
            many: false,
            optional: false,
            doc: "roughness.pattern",
        },
        InputDecl {
            slot: "truth",
            many: false,
            optional: false,
            doc: "data/truth/runs/{id}.parquet? (a twin campaign's true forces: only shown beside the measured ones in the summary, never used)",
        },
        InputDecl {
            slot: "weight_test",
            many: false,
            optional: false,
            doc: "the weight test's record (its unloaded readings zero the vertical lasers)",
        },
        InputDecl {
            slot: "laser_zero",
            many: false,
            optional: false,
            doc: "roughness.zero (the lasers' zero from the unloaded spin)",
        },
    ];
    const OUTPUTS: &'static [OutputDecl] = &[
        OutputDecl {
            name: "odometry",
            doc: "position, speed and wheel angle per logger sample",
            columns: ODOMETRY_COLUMNS,
        },
        OutputDecl {
            name: "forces",
            doc: "the instrumented wheel's forces by the three methods",
            columns: FORCE_COLUMNS,
        },
        OutputDecl {
            name: "imu",
            doc: "both IMUs in units on the s axis",
            columns: IMU_COLUMNS,
        },
        OutputDecl {
            name: "sections",
            doc: "mean and peak lateral force per method and track section",
            columns: SECTION_COLUMNS,
        },
        OutputDecl {
            name: "beacons",
            doc: "every beacon pulse and the magnet it was matched to",
            columns: BEACON_COLUMNS,
        },
        OutputDecl {
            name: "summary",
            doc: "one row: the run, its beacons, its rejected samples, its Table 6.2 values",
            columns: SUMMARY_COLUMNS,
        },
    ];
    type Params = Params;

    fn run(params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        let e = &params.experiment;
        if e.id.is_empty() {
            return Err(StageError::Invalid {
                artifact: "params of track_run".into(),
                message: "no experiment: run the stage with `foreach: experiments`".into(),
            });
        }
        let sign = e.direction.sign();
        let enc = inputs.one("encoders")?;
        let t_us = read_time(enc, params)?;
        let n = t_us.len();
        let t_s: Vec<f64> = t_us.iter().map(|t| (t - t_us[0]) as f64 * 1e-6).collect();
        let front = table::i64_column(enc, "front_count")?;
        let index = table::i64_column(enc, "front_index_count")?;
        let rear = table::i64_column(enc, "rear_count")?;
        require_counting_up(enc, "front_count", &front, 4)?;
        require_counting_up(enc, "rear_count", &rear, 1)?;
        for (file, t) in [
            ("beacons", inputs.one("beacons")?),
            ("bridges", inputs.one("bridges")?),
            ("lasers", inputs.one("lasers")?),
        ] {
            let other = table::i64_column(t, "t_us")?;
            if other != t_us {
                return Err(StageError::Invalid {
                    artifact: t.source.clone(),
                    message: format!("the {file} log's t_us differs from the encoders': every 500 Hz channel shares the logger's clock"),
                });
            }
        }
        let counts_per_rev = (4 * params.front_encoder_ppr) as f64;
        let metres_per_count = std::f64::consts::TAU * params.nominal_radius_m / counts_per_rev;

        // --- odometer ---
        let magnets = read_magnets(inputs.one("magnets")?)?;
        let pulses = read_pulses(inputs.one("beacons")?, &front, &t_s, metres_per_count, params)?;
        let matched = match_pulses(&pulses, &magnets, sign, metres_per_count, params);
        let anchors: Vec<(f64, f64)> = matched.iter().filter_map(|m| m.magnet.map(|k| (m.count, magnets[k].s_m))).collect();
        if anchors.len() < 2 {
            return Err(StageError::Invalid {
                artifact: inputs.one("beacons")?.source.clone(),
                message: format!(
                    "{} beacon pulses matched a surveyed magnet: the odometer needs at least two",
                    anchors.len()
                ),
            });
        }
        let wheelbase = VehicleParams::default().wheelbase_m;
        // the beacons read the rear wheelset's s; the front one leads by the wheelbase
        let rear_s = |count: f64| interpolate_anchors(&anchors, count);
        let s_m: Vec<f64> = front.iter().map(|&c| rear_s(c as f64) + sign * wheelbase).collect();
        let radius_mm: Vec<f64> = front
            .iter()
            .map(|&c| anchor_scale(&anchors, c as f64) / (std::f64::consts::TAU / counts_per_rev) * 1e3)
            .collect();
        let half = ((params.speed_window_s / params.sample_period_s) / 2.0).round().max(1.0) as usize;
        let speed: Vec<f64> = (0..n)
            .map(|i| {
                let (a, b) = (i.saturating_sub(half), (i + half).min(n - 1));
                if t_s[b] > t_s[a] {
                    sign * (s_m[b] - s_m[a]) / (t_s[b] - t_s[a])
                } else {
                    0.0
                }
            })
            .collect();
        let slip = rear_slip_pct(&front, &rear, counts_per_rev, params.rear_encoder_cpr as f64, 50 * half);
        let alpha_deg: Vec<Option<f64>> = front
            .iter()
            .zip(&index)
            .map(|(&c, &i)| {
                (i >= 0)
                    .then(|| ((c - i) as f64 + 0.5) / counts_per_rev * 360.0)
                    .map(|a| a.rem_euclid(360.0))
            })
            .collect();
        // coverage: the log must span the experiment
        let [from, to] = match e.direction {
            Direction::Forward => params.forward_run_s_m,
            Direction::Backward => params.backward_run_s_m,
        };
        let (reach_lo, reach_hi) = (
            s_m.iter().copied().fold(f64::INFINITY, f64::min),
            s_m.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        );
        if reach_lo > from.min(to) + params.coverage_tolerance_m || reach_hi < from.max(to) - params.coverage_tolerance_m {
            return Err(StageError::Invalid {
                artifact: enc.source.clone(),
                message: format!(
                    "the log covers s {reach_lo:.2}..{reach_hi:.2} m; experiment `{}` runs from {from} to {to} m: the log is shorter than its experiment",
                    e.id
                ),
            });
        }

        // --- forces ---
        let bridge_table = inputs.one("bridges")?;
        let laser_table = inputs.one("lasers")?;
        let lsb_v = 2.0 * params.bridge_adc_full_scale_v / (1u64 << params.bridge_adc_bits) as f64;
        let full_counts = (1i64 << (params.bridge_adc_bits - 1)) - 1;
        let mut bridge_counts: Vec<Vec<i64>> = Vec::with_capacity(BRIDGES);
        for j in 0..BRIDGES {
            let name = format!("bridge_{}_counts", j + 1);
            let c = table::i64_column(bridge_table, &name)?;
            require_alive(bridge_table, &name, &c)?;
            bridge_counts.push(c);
        }
        let laser_counts: Vec<Vec<i64>> = LASERS
            .iter()
            .map(|l| {
                let name = format!("{l}_counts");
                let c = table::i64_column(laser_table, &name)?;
                require_alive(laser_table, &name, &c)?;
                Ok(c)
            })
            .collect::<Result<_, StageError>>()?;
        let vertical_left = table::i64_column(laser_table, "vertical_left_counts")?;
        require_alive(laser_table, "vertical_left_counts", &vertical_left)?;
        let cal = Calibration::read(inputs, params)?;
        let vertical_mm: Vec<f64> = vertical_left
            .iter()
            .map(|c| *c as f64 * params.vertical_laser_resolution_um * 1e-3)
            .collect();
        // the bridges' first harmonic per sample, and the saturated samples
        let laser_full = (500.0 / params.lateral_laser_resolution_um).round() as i64;
        let mut saturated = Vec::with_capacity(n);
        let mut sums: Vec<Option<forces::HarmonicSums>> = Vec::with_capacity(n);
        for i in 0..n {
            let sat =
                bridge_counts.iter().any(|c| c[i].abs() >= full_counts) || laser_counts.iter().any(|c| c[i] <= 0 || c[i] >= laser_full);
            saturated.push(sat);
            sums.push(match (alpha_deg[i], sat) {
                (Some(alpha), false) => {
                    let eps: [f64; BRIDGES] =
                        std::array::from_fn(|j| (bridge_counts[j][i] as f64 * lsb_v - cal.offset_v[j]) / cal.gain_v_per_ue[j]);
                    Some(forces::harmonic_sums(&eps, alpha.to_radians()).map_err(|e| StageError::Numerical(e.to_string()))?)
                }
                _ => None,
            });
        }
        // a flange impact jolts the wheel's lateral force as well as its normal force; a
        // vibrating laser target shows on that laser alone: where the bridges jump, the
        // vertical laser's jump is real and kept
        let lateral_first_row: Vec<f64> = sums.iter().map(|x| x.map_or(0.0, |x| x.e_s / cal.coefficients.a1_y)).collect();
        let jumps: Vec<f64> = (0..n)
            .map(|i| {
                if i == 0 {
                    0.0
                } else {
                    (lateral_first_row[i] - lateral_first_row[i - 1]).abs()
                }
            })
            .collect();
        let impact: Vec<bool> = (0..n)
            .map(|i| jumps[i.saturating_sub(2)..(i + 3).min(n)].iter().any(|j| *j > params.impact_jump_n))
            .collect();
        let (despiked_mm, spike) = despike(
            &vertical_mm,
            &impact,
            params.spike_half_window,
            params.spike_max_samples,
            params.spike_threshold_sigmas,
            params.spike_floor_mm,
        );
        let rest_reading = cal.vertical_zero_mm;
        let normal: Vec<f64> = despiked_mm
            .iter()
            .map(|r| forces::suspension_normal_force(cal.spring_n_per_m, 2, (rest_reading - r) * 1e-3, cal.rest_normal_n))
            .collect();
        let (mut gauges, mut lasers, mut play) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
        for i in 0..n {
            let (Some(alpha), Some(sums)) = (alpha_deg[i], sums[i]) else {
                gauges.push(None);
                lasers.push(None);
                play.push(None);
                continue;
            };
            let fy = forces::strain_gauge_lateral_force(&cal.coefficients, &sums, normal[i])
                .map_err(|e| StageError::Numerical(e.to_string()))?;
            gauges.push(Some(fy));
            let readings: [f64; 3] = std::array::from_fn(|l| laser_counts[l][i] as f64 * params.lateral_laser_resolution_um * 1e-6);
            let rough: [f64; 3] = std::array::from_fn(|l| (cal.laser_zero_um[l] + cal.pattern.at(l, alpha)) * 1e-6);
            let sol = forces::laser_force(&cal.geometry, readings, rough).map_err(|e| StageError::Numerical(e.to_string()))?;
            lasers.push(Some(sol.fy_n));
            play.push(Some(sol.play_m * 1e6));
        }

        // --- IMUs ---
        let mut imu_cols = Vec::new();
        let imu_t = table::i64_column(inputs.one("imu_box")?, "t_us")?;
        let frame_t = table::i64_column(inputs.one("imu_frame")?, "t_us")?;
        if frame_t != imu_t {
            return Err(StageError::Invalid {
                artifact: inputs.one("imu_frame")?.source.clone(),
                message: "the two IMUs' t_us differ: they share the logger's clock".into(),
            });
        }
        let imu_ts: Vec<f64> = imu_t.iter().map(|t| (t - t_us[0]) as f64 * 1e-6).collect();
        imu_cols.push(f64s("t_s", imu_ts.clone()));
        imu_cols.push(f64s("s_m", crate::models::signal::resample_linear(&t_s, &s_m, &imu_ts)));
        for (slot, prefix) in [("imu_box", "box"), ("imu_frame", "frame")] {
            let t = inputs.one(slot)?;
            let imu_rest = imu_ts.iter().take_while(|x| **x <= params.rest_s).count().max(1);
            for (k, q) in ["ax", "ay", "az", "wx", "wy", "wz"].iter().enumerate() {
                let name = format!("{q}_counts");
                let c = table::i64_column(t, &name)?;
                require_alive(t, &name, &c)?;
                let lsb = if k < 3 { params.accel_lsb_m_s2 } else { params.gyro_lsb_rad_s };
                let v: Vec<f64> = c.iter().map(|x| *x as f64 * lsb).collect();
                // at rest on the level start the IMU reads +g up and nothing else
                let expected = if k == 2 { GRAVITY_M_S2 } else { 0.0 };
                let bias = v[..imu_rest].iter().sum::<f64>() / imu_rest as f64 - expected;
                let unit = if k < 3 { "m_s2" } else { "rad_s" };
                imu_cols.push(f64s(&format!("{prefix}_{q}_{unit}"), v.iter().map(|x| x - bias).collect()));
            }
        }

        // --- sections and the summary ---
        let track = crate::track_tables::read_track(
            inputs.one("horizontal")?,
            inputs.one("vertical")?,
            crate::models::track::DESIGN_GAUGE_M,
        )?;
        let spans = crate::track_tables::curve_spans(&track);
        let core = crate::track_tables::curve_core(&track, 1.0);
        let in_curve = |s: f64| spans.iter().any(|(a, b, _)| s >= *a && s <= *b);
        let moving: Vec<bool> = speed.iter().map(|v| *v > 0.05).collect();
        let mut sections: Vec<(String, f64, f64, Vec<usize>)> = Vec::new();
        sections.push((
            "straights".into(),
            track.s_start(),
            track.s_end(),
            (0..n).filter(|&i| moving[i] && !in_curve(s_m[i])).collect(),
        ));
        for (k, (a, b, _)) in spans.iter().enumerate() {
            let name = match k {
                0 => "first_curve".to_owned(),
                1 => "second_curve".to_owned(),
                k => format!("curve_{}", k + 1),
            };
            sections.push((
                name,
                *a,
                *b,
                (0..n).filter(|&i| moving[i] && s_m[i] >= *a && s_m[i] <= *b).collect(),
            ));
        }
        sections.push((
            "second_curve_core".into(),
            core.0,
            core.1,
            (0..n).filter(|&i| moving[i] && s_m[i] >= core.0 && s_m[i] <= core.1).collect(),
        ));
        let stat = |v: &[Option<f64>], rows: &[usize]| -> (Option<f64>, Option<f64>) {
            let x: Vec<f64> = rows.iter().filter_map(|&i| v[i]).collect();
            if x.is_empty() {
                (None, None)
            } else {
                (
                    Some(x.iter().sum::<f64>() / x.len() as f64),
                    Some(x.iter().copied().fold(f64::NEG_INFINITY, f64::max)),
                )
            }
        };
        let normal_opt: Vec<Option<f64>> = normal.iter().map(|v| Some(*v)).collect();
        let section_stats: Vec<_> = sections
            .iter()
            .map(|(_, _, _, rows)| (stat(&gauges, rows), stat(&lasers, rows), stat(&normal_opt, rows).0))
            .collect();
        let table_6_2 = section_stats.last().map(|s| (s.0 .0, s.1 .0)).unwrap_or((None, None));
        // one run is one realisation: each core mean's standard error from its own
        // samples, in time order, their autocorrelation counted
        let core_se = |v: &[Option<f64>]| -> Option<f64> {
            let x: Vec<f64> = sections
                .last()
                .map_or_else(Vec::new, |sec| sec.3.iter().filter_map(|&i| v[i]).collect());
            crate::models::signal::mean_standard_error(&x)
        };
        let table_6_2_se = (core_se(&gauges), core_se(&lasers));
        // a twin campaign's true lateral force, averaged over the same samples as the
        // measurements: shown beside them, nothing computed from it
        let truth_mean = match inputs.optional("truth")? {
            Some(t) => {
                let lateral = table::f64_column(t, "lateral_n")?;
                if lateral.len() != n {
                    return Err(StageError::Invalid {
                        artifact: t.source.clone(),
                        message: format!("{} rows of truth for a log of {n} samples", lateral.len()),
                    });
                }
                let rows: Vec<usize> = sections
                    .last()
                    .map(|sec| {
                        sec.3
                            .iter()
                            .copied()
                            .filter(|&i| gauges[i].is_some() && lasers[i].is_some())
                            .collect()
                    })
                    .unwrap_or_default();
                let x: Vec<f64> = rows.iter().map(|&i| lateral[i]).collect();
                (!rows.is_empty()).then(|| {
                    (
                        x.iter().sum::<f64>() / x.len() as f64,
                        crate::models::signal::mean_standard_error(&x),
                    )
                })
            }
            None => None,
        };
        let (truth_mean, truth_se) = (truth_mean.map(|t| t.0), truth_mean.and_then(|t| t.1));
        let passed: Vec<usize> = (0..magnets.len())
            .filter(|&k| {
                let s = magnets[k].s_m;
                let (lo, hi) = (reach_lo - sign * wheelbase, reach_hi - sign * wheelbase);
                s > lo.min(hi) + 0.05 && s < lo.max(hi) - 0.05
            })
            .collect();
        let read: Vec<usize> = matched.iter().filter_map(|m| m.magnet).collect();
        let missed = passed.iter().filter(|k| !read.contains(k)).count();
        let doubled = matched.iter().filter(|m| m.doubled).count();
        let unmatched = matched.iter().filter(|m| m.magnet.is_none()).count();
        let vmax = speed.iter().copied().fold(0.0f64, f64::max);
        let cruise: Vec<f64> = speed.iter().copied().filter(|v| *v > 0.5 * vmax).collect();
        let mean_speed = cruise.iter().sum::<f64>() / cruise.len().max(1) as f64;
        let spikes = spike.iter().filter(|s| **s).count();
        let saturated_samples = saturated.iter().filter(|s| **s).count();

        let direction = e.direction.name();
        let mut out = StageOutput::default();
        out.summary.push(format!(
            "{} {direction}: s {:.2} -> {:.2} m in {:.1} s, mean speed {mean_speed:.2} m/s; magnets: {} passed, {} read, {missed} missed (bridged by the encoder), {doubled} read twice, {unmatched} pulses unexplained",
            e.id,
            s_m[0],
            s_m[n - 1],
            t_s[n - 1],
            passed.len(),
            read.len()
        ));
        out.summary.push(format!(
            "second curve core s {:.2}..{:.2} m: lateral force {} N (strain gauges), {} N (lasers); {spikes} spike samples rejected, {saturated_samples} saturated samples left out",
            core.0,
            core.1,
            table_6_2.0.map_or("-".into(), |v| format!("{v:.2}")),
            table_6_2.1.map_or("-".into(), |v| format!("{v:.2}"))
        ));
        out.tables.insert(
            "odometry".into(),
            table::frame(vec![
                f64s("t_s", t_s.clone()),
                f64s("s_m", s_m.clone()),
                f64s("speed_m_s", speed),
                optional_f64s("wheel_angle_deg", alpha_deg),
                f64s("rolling_radius_mm", radius_mm),
                f64s("rear_slip_pct", slip),
            ])?,
        );
        out.tables.insert(
            "forces".into(),
            table::frame(vec![
                f64s("t_s", t_s),
                f64s("s_m", s_m),
                f64s("normal_suspension_n", normal),
                optional_f64s("lateral_gauges_n", gauges),
                optional_f64s("lateral_lasers_n", lasers),
                optional_f64s("bearing_play_um", play),
                bools("spike", spike),
                bools("saturated", saturated),
            ])?,
        );
        out.tables.insert("imu".into(), table::frame(imu_cols)?);
        out.tables.insert(
            "sections".into(),
            table::frame(vec![
                strs("section", sections.iter().map(|s| s.0.clone()).collect()),
                f64s("from_m", sections.iter().map(|s| s.1).collect()),
                f64s("to_m", sections.iter().map(|s| s.2).collect()),
                i64s("samples", sections.iter().map(|s| s.3.len() as i64).collect()),
                optional_f64s("mean_lateral_gauges_n", section_stats.iter().map(|s| s.0 .0).collect()),
                optional_f64s("peak_lateral_gauges_n", section_stats.iter().map(|s| s.0 .1).collect()),
                optional_f64s("mean_lateral_lasers_n", section_stats.iter().map(|s| s.1 .0).collect()),
                optional_f64s("peak_lateral_lasers_n", section_stats.iter().map(|s| s.1 .1).collect()),
                optional_f64s("mean_normal_suspension_n", section_stats.iter().map(|s| s.2).collect()),
            ])?,
        );
        out.tables.insert(
            "beacons".into(),
            table::frame(vec![
                f64s("t_s", matched.iter().map(|m| m.t_s).collect()),
                strs("sensor", matched.iter().map(|m| m.sensor.to_owned()).collect()),
                crate::table::optional_i64s("magnet", matched.iter().map(|m| m.magnet.map(|k| magnets[k].id)).collect()),
                optional_f64s("s_m", matched.iter().map(|m| m.magnet.map(|k| magnets[k].s_m)).collect()),
                optional_f64s("residual_m", matched.iter().map(|m| m.residual_m).collect()),
                bools("doubled", matched.iter().map(|m| m.doubled).collect()),
            ])?,
        );
        out.tables.insert(
            "summary".into(),
            table::frame(vec![
                strs("experiment", vec![e.id.clone()]),
                strs("direction", vec![direction.into()]),
                f64s("mean_speed_m_s", vec![mean_speed]),
                i64s("magnets_passed", vec![passed.len() as i64]),
                i64s("magnets_read", vec![read.len() as i64]),
                i64s("magnets_missed", vec![missed as i64]),
                i64s("doubled_readings", vec![doubled as i64]),
                i64s("spikes", vec![spikes as i64]),
                i64s("saturated_samples", vec![saturated_samples as i64]),
                optional_f64s("table_6_2_gauges_n", vec![table_6_2.0]),
                optional_f64s("table_6_2_lasers_n", vec![table_6_2.1]),
                optional_f64s("table_6_2_truth_n", vec![truth_mean]),
                optional_f64s("table_6_2_gauges_se_n", vec![table_6_2_se.0]),
                optional_f64s("table_6_2_lasers_se_n", vec![table_6_2_se.1]),
                optional_f64s("table_6_2_truth_se_n", vec![truth_se]),
            ])?,
        );
        Ok(out)
    }
}

/// The logger's timestamps (us): strictly increasing, without gaps.
fn read_time(t: &Table, params: &Params) -> Result<Vec<i64>, StageError> {
    table::require_rows(t, 10)?;
    let t_us = table::i64_column(t, "t_us")?;
    let period_us = params.sample_period_s * 1e6;
    for (i, w) in t_us.windows(2).enumerate() {
        let d = (w[1] - w[0]) as f64;
        if d <= 0.0 {
            return Err(table::bad(
                t,
                "t_us",
                i + 1,
                &format!("time goes back or stands still ({} -> {} us)", w[0], w[1]),
            ));
        }
        if d > params.max_gap_samples * period_us {
            return Err(table::bad(
                t,
                "t_us",
                i + 1,
                &format!(
                    "a gap of {:.1} ms in the log (the logger samples every {:.1} ms)",
                    d * 1e-3,
                    period_us * 1e-3
                ),
            ));
        }
    }
    Ok(t_us)
}

/// The vehicle always rolls forward in its own frame (it is turned round for backward
/// runs), so its counters only count up; a fall beyond a dither of `slack` counts is a
/// counter wired or read against the run's direction.
fn require_counting_up(t: &Table, column: &str, counts: &[i64], slack: i64) -> Result<(), StageError> {
    let mut high = i64::MIN;
    for (i, &c) in counts.iter().enumerate() {
        if c < high.saturating_sub(slack) {
            return Err(table::bad(
                t,
                column,
                i,
                &format!("the encoder counts down ({high} -> {c}): it counts against the run's direction"),
            ));
        }
        high = high.max(c);
    }
    if counts.last().copied().unwrap_or(0) <= counts.first().copied().unwrap_or(0) {
        return Err(table::bad(
            t,
            column,
            counts.len() - 1,
            "the encoder never counts up: the vehicle did not move",
        ));
    }
    Ok(())
}

/// A channel that reads one value throughout is a sensor stuck or unplugged.
fn require_alive(t: &Table, column: &str, counts: &[i64]) -> Result<(), StageError> {
    if counts.windows(2).all(|w| w[0] == w[1]) {
        return Err(table::bad(
            t,
            column,
            0,
            &format!(
                "the channel reads {} throughout: stuck or unplugged",
                counts.first().copied().unwrap_or(0)
            ),
        ));
    }
    Ok(())
}

struct Magnet {
    id: i64,
    /// +1 left of the centre line, -1 right.
    side: f64,
    s_m: f64,
}

fn read_magnets(t: &Table) -> Result<Vec<Magnet>, StageError> {
    table::require_rows(t, 2)?;
    let id = table::i64_column(t, "magnet")?;
    let side = table::str_column(t, "side")?;
    let s = table::f64_column(t, "s_m")?;
    table::require_increasing(t, "s_m", &s)?;
    (0..id.len())
        .map(|i| {
            let side = match side[i].as_str() {
                "left" => 1.0,
                "right" => -1.0,
                other => return Err(table::bad(t, "side", i, &format!("`{other}`: a magnet lies left or right"))),
            };
            Ok(Magnet {
                id: id[i],
                side,
                s_m: s[i],
            })
        })
        .collect()
}

/// One pulse of a beacon sensor.
struct Pulse {
    t_s: f64,
    /// Front encoder count at the middle of the pulse.
    count: f64,
    /// +1 the vehicle's left sensor, -1 its right.
    sensor_side: f64,
    doubled: bool,
}

fn read_pulses(t: &Table, front: &[i64], t_s: &[f64], metres_per_count: f64, params: &Params) -> Result<Vec<Pulse>, StageError> {
    let mut pulses: Vec<Pulse> = Vec::new();
    for (column, side) in [("left", 1.0), ("right", -1.0)] {
        let v = table::i64_column(t, column)?;
        if let Some(i) = v.iter().position(|x| *x != 0 && *x != 1) {
            return Err(table::bad(t, column, i, &format!("{}: a beacon sensor reads 0 or 1", v[i])));
        }
        let mut own: Vec<Pulse> = Vec::new();
        let mut i = 0;
        while i < v.len() {
            if v[i] == 1 {
                let start = i;
                while i < v.len() && v[i] == 1 {
                    i += 1;
                }
                let mid = (start + i - 1) as f64 / 2.0;
                let (a, b) = (mid.floor() as usize, mid.ceil() as usize);
                let count = 0.5 * (front[a] + front[b]) as f64;
                let t_mid = 0.5 * (t_s[a] + t_s[b]);
                match own.last_mut() {
                    // the same magnet read twice: one reading at the middle of both
                    Some(last) if (count - last.count) * metres_per_count < params.beacon_merge_m => {
                        last.count = 0.5 * (last.count + count);
                        last.t_s = 0.5 * (last.t_s + t_mid);
                        last.doubled = true;
                    }
                    _ => own.push(Pulse {
                        t_s: t_mid,
                        count,
                        sensor_side: side,
                        doubled: false,
                    }),
                }
            } else {
                i += 1;
            }
        }
        pulses.extend(own);
    }
    pulses.sort_by(|a, b| a.count.total_cmp(&b.count));
    Ok(pulses)
}

struct Match {
    t_s: f64,
    count: f64,
    sensor: &'static str,
    magnet: Option<usize>,
    residual_m: Option<f64>,
    doubled: bool,
}

/// Each pulse's magnet: the magnets on the track side the sensor runs over, in the order
/// the run meets them. Every magnet of that side is tried for the first pulse; the
/// assignment that explains the most pulses within `beacon_match_m`, with the smallest
/// residuals, wins.
fn match_pulses(pulses: &[Pulse], magnets: &[Magnet], sign: f64, metres_per_count: f64, params: &Params) -> Vec<Match> {
    // the run's own coordinate u = sign * s grows with the distance rolled
    let track_side = |p: &Pulse| p.sensor_side * sign;
    let nearest = |u: f64, side: f64| -> Option<(usize, f64)> {
        magnets
            .iter()
            .enumerate()
            .filter(|(_, m)| m.side == side)
            .map(|(k, m)| (k, sign * m.s_m - u))
            .min_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
    };
    // the run starts near the experiment's start: an assignment that puts the rear
    // wheelset there is preferred (magnets missed at the start would otherwise leave a
    // shift by two spacings as good as the right one)
    let nominal = if sign > 0.0 {
        params.forward_run_s_m[0]
    } else {
        params.backward_run_s_m[0]
    };
    let start_u = sign * (nominal - sign * VehicleParams::default().wheelbase_m);
    let mut best: Option<(bool, usize, f64, f64)> = None; // (near the start, explained, -residual sum, offset)
    if let Some(first) = pulses.first() {
        for m in magnets.iter().filter(|m| m.side == track_side(first)) {
            let offset = sign * m.s_m - first.count * metres_per_count;
            let near = (offset - start_u).abs() <= params.coverage_tolerance_m;
            let (mut explained, mut residual) = (0usize, 0.0f64);
            for p in pulses {
                if let Some((_, r)) = nearest(p.count * metres_per_count + offset, track_side(p)) {
                    if r.abs() < params.beacon_match_m {
                        explained += 1;
                        residual += r.abs();
                    }
                }
            }
            let better = best.is_none_or(|(n, e, r, _)| (near, explained, -residual) > (n, e, r));
            if better {
                best = Some((near, explained, -residual, offset));
            }
        }
    }
    let offset = best.map_or(0.0, |b| b.3);
    let mut taken: Vec<usize> = Vec::new();
    pulses
        .iter()
        .map(|p| {
            let hit = nearest(p.count * metres_per_count + offset, track_side(p))
                .filter(|(k, r)| r.abs() < params.beacon_match_m && !taken.contains(k));
            if let Some((k, _)) = hit {
                taken.push(k);
            }
            Match {
                t_s: p.t_s,
                count: p.count,
                sensor: if p.sensor_side > 0.0 { "left" } else { "right" },
                magnet: hit.map(|h| h.0),
                residual_m: hit.map(|h| -h.1),
                doubled: p.doubled,
            }
        })
        .collect()
}

/// The driven rear axle's slip against the free front one (%): the distance each
/// rolled over `half` samples either side, from their counts (same wheels, so the same
/// radius), 0 where the vehicle barely moves.
fn rear_slip_pct(front: &[i64], rear: &[i64], front_per_rev: f64, rear_per_rev: f64, half: usize) -> Vec<f64> {
    let n = front.len();
    (0..n)
        .map(|i| {
            let (a, b) = (i.saturating_sub(half), (i + half).min(n - 1));
            let df = (front[b] - front[a]) as f64 / front_per_rev;
            if df > 10.0 / 360.0 {
                100.0 * ((rear[b] - rear[a]) as f64 / rear_per_rev / df - 1.0)
            } else {
                0.0
            }
        })
        .collect()
}

/// Track s at an encoder count: linear between the matched magnets, extended past the
/// first and the last with the nearest interval's scale.
fn interpolate_anchors(anchors: &[(f64, f64)], count: f64) -> f64 {
    let i = anchors.partition_point(|a| a.0 <= count).clamp(1, anchors.len() - 1);
    let (a, b) = (anchors[i - 1], anchors[i]);
    a.1 + (count - a.0) * (b.1 - a.1) / (b.0 - a.0)
}

/// Metres per count of the interval holding `count` (its sign removed).
fn anchor_scale(anchors: &[(f64, f64)], count: f64) -> f64 {
    let i = anchors.partition_point(|a| a.0 <= count).clamp(1, anchors.len() - 1);
    let (a, b) = (anchors[i - 1], anchors[i]);
    ((b.1 - a.1) / (b.0 - a.0)).abs()
}

/// Spike rejection: a spike of the vertical lasers (their targets vibrating, thesis
/// 6.1.4) is a jump away from the signal and back within a few samples. A run of one to
/// `longest` samples is one when every sample of it lies off the line between the
/// samples just before and just after it by more than `floor` and more than `sigmas`
/// times the typical step of the signal around it (the median absolute difference of
/// neighbouring samples, which spikes hardly move), while those two samples agree with
/// each other within that step. The suspension's own motion, however fast, moves
/// step by step and is kept; a spike is replaced by the line.
/// Samples marked in `keep` are never taken for a spike.
fn despike(v: &[f64], keep: &[bool], half: usize, longest: usize, sigmas: f64, floor: f64) -> (Vec<f64>, Vec<bool>) {
    let n = v.len();
    let mut out = v.to_vec();
    let mut flagged = vec![false; n];
    let steps: Vec<f64> = v.windows(2).map(|w| (w[1] - w[0]).abs()).collect();
    let mut i = 1;
    while i + 1 < n {
        let (a, b) = (i.saturating_sub(half), (i + half).min(steps.len()));
        let typical = 1.4826 * median(steps[a..b].to_vec());
        let limit = (sigmas * typical).max(floor);
        let mut found = None;
        for k in 1..=longest {
            let after = i + k;
            if after >= n {
                break;
            }
            let (before_v, after_v) = (out[i - 1], v[after]);
            if (after_v - before_v).abs() > limit {
                continue;
            }
            let line = |j: usize| before_v + (after_v - before_v) * (j - (i - 1)) as f64 / (k + 1) as f64;
            if (i..after).all(|j| (v[j] - line(j)).abs() > limit && !keep[j]) {
                found = Some((k, line(i), (after_v - before_v) / (k + 1) as f64));
                break;
            }
        }
        match found {
            Some((k, start, slope)) => {
                for (m, j) in (i..i + k).enumerate() {
                    out[j] = start + slope * m as f64;
                    flagged[j] = true;
                }
                i += k;
            }
            None => i += 1,
        }
    }
    (out, flagged)
}

/// The left vertical laser's mean reading before any weight is added in the weight
/// test (thesis 4.3): the springs' length under the bogie's own weight on level track.
fn weight_test_zero(t: &Table) -> Result<f64, StageError> {
    table::require_rows(t, 2)?;
    let added = table::f64_column(t, "added_weight_n")?;
    let left = table::f64_column(t, "laser_left_mm")?;
    let unloaded: Vec<f64> = added.iter().zip(&left).take_while(|(w, _)| **w == 0.0).map(|(_, l)| *l).collect();
    if unloaded.is_empty() {
        return Err(table::bad(
            t,
            "added_weight_n",
            0,
            "the weight test must start unloaded: its first readings zero the vertical lasers",
        ));
    }
    Ok(median(unloaded))
}

/// This campaign's calibration of the instrumented wheel.
struct Calibration {
    offset_v: [f64; BRIDGES],
    gain_v_per_ue: [f64; BRIDGES],
    coefficients: forces::HarmonicCoefficients,
    geometry: LaserGeometry,
    laser_zero_um: [f64; 3],
    pattern: crate::wheel_calibration::Pattern,
    spring_n_per_m: f64,
    rest_normal_n: f64,
    /// The left vertical laser with the bogie on level track and no added weight.
    vertical_zero_mm: f64,
}

impl Calibration {
    fn read(inputs: &Inputs, params: &Params) -> Result<Calibration, StageError> {
        let b = inputs.one("bridge_calibration")?;
        table::require_rows(b, BRIDGES)?;
        let off = table::f64_column(b, "offset_v")?;
        let gain = table::f64_column(b, "gain_v_per_ue")?;
        let l = inputs.one("laser_calibration")?;
        table::require_rows(l, 3)?;
        let pos = table::f64_column(l, "position_m")?;
        let shape = table::f64_column(l, "shape_v")?;
        // the lasers' zero from the 100 unloaded turns of the spin (tens of thousands
        // of samples over every angle), not from the bench's balance at one angle: on
        // the twin the balance zero is 0.1-0.2 um off, which the three-laser solve
        // turns into 0.6 N on the lateral force (the web deflection is read by one
        // laser, 0.48 of the contact point's)
        let z = inputs.one("laser_zero")?;
        let zero_lasers = table::str_column(z, "laser")?;
        let zero_values = table::f64_column(z, "zero_um")?;
        let zero = LASERS
            .iter()
            .map(|l| {
                zero_lasers
                    .iter()
                    .position(|n| n == l)
                    .map(|i| zero_values[i])
                    .ok_or_else(|| StageError::Invalid {
                        artifact: z.source.clone(),
                        message: format!("no zero for the {l} laser"),
                    })
            })
            .collect::<Result<Vec<f64>, StageError>>()?;
        let pts = inputs.one("points")?;
        let names = table::str_column(pts, "contact_point")?;
        let kf = table::f64_column(pts, "k_fem_n_per_m")?;
        let point = &params.design_contact_point;
        let k_fem = names
            .iter()
            .position(|n| n == point)
            .map(|i| kf[i])
            .ok_or_else(|| StageError::Invalid {
                artifact: pts.source.clone(),
                message: format!("no K_FEM for the design contact point {point}"),
            })?;
        let springs = inputs.one("springs")?;
        let side = table::str_column(springs, "side")?;
        let k = table::f64_column(springs, "stiffness_per_spring_n_per_mm")?;
        let left = side.iter().position(|s| s == "left").ok_or_else(|| StageError::Invalid {
            artifact: springs.source.clone(),
            message: "no stiffness for the left (instrumented) side".into(),
        })?;
        // the instrumented wheel's static load: its wheelset's half weight and the
        // frame's share on the front axle, by the frame's centre of gravity
        let p = VehicleParams::default();
        let frame_front = p.frame_mass_kg * GRAVITY_M_S2 * p.frame_cg_x_m / p.wheelbase_m;
        let rest_normal_n = 0.5 * (frame_front + p.wheelset_mass_kg[1] * GRAVITY_M_S2);
        Ok(Calibration {
            offset_v: std::array::from_fn(|j| off[j]),
            gain_v_per_ue: std::array::from_fn(|j| gain[j]),
            coefficients: crate::wheel_calibration::harmonic_coefficients(inputs.one("coefficients")?, point)?,
            geometry: LaserGeometry {
                radius_m: std::array::from_fn(|i| pos[i]),
                shape: std::array::from_fn(|i| shape[i]),
                k_fem_n_per_m: k_fem,
            },
            laser_zero_um: std::array::from_fn(|i| zero[i]),
            pattern: crate::wheel_calibration::read_pattern(inputs.one("roughness")?)?,
            spring_n_per_m: k[left] * 1e3,
            rest_normal_n,
            vertical_zero_mm: weight_test_zero(inputs.one("weight_test")?)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math;

    #[test]
    fn spikes_are_rejected_on_a_steady_signal_and_on_a_moving_one() {
        let mut v: Vec<f64> = (0..200)
            .map(|i| if i < 100 { 45.0 } else { 44.5 } + 0.001 * ((i * 7) % 5) as f64)
            .collect();
        v[40] += 1.5;
        v[41] += 1.4;
        v[150] -= 0.8;
        let (out, flagged) = despike(&v, &[false; 200], 8, 3, 5.0, 0.05);
        assert!(flagged[40] && flagged[41] && flagged[150]);
        assert!((out[40] - 45.0).abs() < 0.01 && (out[150] - 44.5).abs() < 0.01);
        // a suspension moving 0.2 mm a sample, as over a rail joint, with a spike of 2 mm
        // for three samples on its way: the motion stays, the spike goes
        let mut moving: Vec<f64> = (0..200)
            .map(|i| 45.0 + 1.5 * math::sin(i as f64 * 0.13) + 0.001 * ((i * 7) % 5) as f64)
            .collect();
        let clean = moving.clone();
        for v in moving.iter_mut().take(123).skip(120) {
            *v -= 2.0;
        }
        let (out, flagged) = despike(&moving, &[false; 200], 8, 3, 5.0, 0.05);
        assert!((120..123).all(|k| flagged[k]), "{:?}", &flagged[115..128]);
        assert!((120..123).all(|k| (out[k] - clean[k]).abs() < 0.05), "{:?}", &out[118..125]);
        // where the bridges saw a flange impact the same jump is real and stays
        let mut impact = [false; 200];
        impact[120..123].iter_mut().for_each(|k| *k = true);
        let (kept, kept_flags) = despike(&moving, &impact, 8, 3, 5.0, 0.05);
        assert!((120..123).all(|k| !kept_flags[k] && kept[k] == moving[k]));
        let wrongly: Vec<usize> = (0..200).filter(|&k| flagged[k] && !(120..123).contains(&k)).collect();
        assert!(wrongly.len() <= 5, "the motion itself is no spike: {wrongly:?}");
    }

    #[test]
    fn the_rear_axle_s_slip_is_read_against_the_front_one() {
        // 3 % slip under traction for the first half, none after; 40 counts a turn are
        // coarse, so the window spans some 600 of them
        let front: Vec<i64> = (0..40_000).map(|i| (i as f64 * 3.0) as i64).collect();
        let mut rolled = 0.0f64;
        let rear: Vec<i64> = (0..40_000)
            .map(|i| {
                if i > 0 {
                    rolled += 3.0 / 1440.0 * 40.0 * if i < 20_000 { 1.03 } else { 1.0 };
                }
                rolled.floor() as i64
            })
            .collect();
        let slip = rear_slip_pct(&front, &rear, 1440.0, 40.0, 4000);
        assert!((slip[10_000] - 3.0).abs() < 0.3, "{}", slip[10_000]);
        assert!(slip[30_000].abs() < 0.3, "{}", slip[30_000]);
    }

    #[test]
    fn the_odometer_recovers_s_from_counts_with_a_known_radius_both_ways_and_a_missed_beacon() {
        // a synthetic run: true radius 63.3 mm, magnets every 5 m alternately left and
        // right, one missed, one read twice; the rear axle slips 1 %
        let radius = 0.0633;
        let counts_per_rev = 1440.0;
        let params = Params::default();
        let mpc = std::f64::consts::TAU * params.nominal_radius_m / counts_per_rev;
        let magnets: Vec<Magnet> = (0..17)
            .map(|k| Magnet {
                id: k + 1,
                side: if k % 2 == 0 { 1.0 } else { -1.0 },
                s_m: 2.5 + 5.0 * k as f64,
            })
            .collect();
        for (sign, start) in [(1.0, 0.4), (-1.0, 87.0)] {
            let true_count = |s_rear: f64| (sign * (s_rear - (start - sign * 0.185))) / (std::f64::consts::TAU * radius) * counts_per_rev;
            let mut pulses: Vec<Pulse> = magnets
                .iter()
                .enumerate()
                .filter(|(k, _)| *k != 6)
                .map(|(_, m)| Pulse {
                    t_s: 0.0,
                    count: true_count(m.s_m),
                    sensor_side: m.side * sign,
                    doubled: false,
                })
                .filter(|p| p.count > 0.0)
                .collect();
            pulses.sort_by(|a, b| a.count.total_cmp(&b.count));
            let matched = match_pulses(&pulses, &magnets, sign, mpc, &params);
            assert!(matched.iter().all(|m| m.magnet.is_some()));
            let anchors: Vec<(f64, f64)> = matched.iter().map(|m| (m.count, magnets[m.magnet.unwrap()].s_m)).collect();
            for s in [10.0, 31.0, 33.0, 60.0] {
                let got = interpolate_anchors(&anchors, true_count(s));
                assert!((got - s).abs() < 1e-9, "sign {sign}: s {s} -> {got}");
                let r = anchor_scale(&anchors, true_count(s)) * counts_per_rev / std::f64::consts::TAU;
                assert!((r - radius).abs() < 1e-12, "radius {r}");
            }
        }
    }
}
