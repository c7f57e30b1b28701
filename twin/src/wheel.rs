//! The dynamometric wheelset of the twin (thesis 3, 4; docs/conventions.md): the web plate
//! seen through its instruments. From the plate it writes what the thesis had:
//! - the "FEM export" an ANSYS run would give (strain per unit load for every degree,
//!   the web deflection along the laser line, the lateral stiffness);
//! - the static bench records (balance, lateral sweeps at several vertical loads,
//!   contact points and wheel angles) read by the load cells, the six bridges through
//!   telemetry in volts and the three lateral lasers;
//! - the unloaded spin records the roughness is identified and checked on;
//! - the on-track weight test of the vertical (suspension) lasers.

// bridges, lasers and contact points are parallel fixed-size arrays: an index reads best
#![allow(clippy::needless_range_loop)]

use crate::config::WheelConfig;
use crate::meter::quantise;
use crate::plate::{Parity, PlateGeometry, Response, UnitResponses};
use crate::rng::Rng;
use stages::math;

pub const CONTACT_POINTS: [&str; 3] = ["P1", "P2", "P3"];
pub const LASERS: [&str; 3] = ["upper", "central", "lower"];
pub const BRIDGES: usize = 6;
/// The tread centre: the design contact point whose FEM coefficients the estimators use.
pub const DESIGN_POINT: usize = 1;

/// The plate and its unit responses at the three contact points, with the strain
/// harmonics at the gauge circle precomputed.
pub struct Wheel {
    pub plate: PlateGeometry,
    pub gauge_radius_m: f64,
    pub responses: Vec<UnitResponses>,
    /// [point][load x, y, z][k]: differential strain per N at the gauge circle.
    gauge_harmonics: Vec<[Vec<f64>; 3]>,
    /// [point][laser]: web deflection per N of Fy and Fz at the three lasers.
    laser_deflection: Vec<[[f64; 2]; 3]>,
    /// [point]: strain per unit Fx, Fy, Fz every `STRAIN_TABLE_STEP_DEG`, for the runs'
    /// hundreds of thousands of samples (built on first use).
    strain_table: std::sync::OnceLock<Vec<Vec<[f64; 3]>>>,
}

/// Step of the strain table: the influence functions are smooth (the tread spreads a
/// load over tens of degrees), so linear interpolation at 0.05 deg is exact to 1e-6.
const STRAIN_TABLE_STEP_DEG: f64 = 0.05;

impl Wheel {
    pub fn new(cfg: &WheelConfig) -> Wheel {
        let plate = PlateGeometry {
            youngs_modulus_pa: cfg.youngs_modulus_gpa * 1e9,
            poisson_ratio: cfg.poisson_ratio,
            thickness_m: cfg.web_thickness_mm * 1e-3,
            hub_radius_m: cfg.hub_radius_mm * 1e-3,
            rim_radius_m: cfg.rim_radius_mm * 1e-3,
            load_spread_rad: cfg.load_spread_deg.to_radians(),
            harmonics: cfg.harmonics,
        };
        let gauge_radius_m = cfg.gauge_radius_mm * 1e-3;
        let responses: Vec<UnitResponses> = cfg.contact_offsets_mm.iter().map(|e| plate.unit_responses(e * 1e-3)).collect();
        let gauge_harmonics = responses
            .iter()
            .map(|u| [&u.longitudinal, &u.lateral, &u.vertical].map(|r| r.strain_harmonics(plate.thickness_m, gauge_radius_m)))
            .collect();
        let mut wheel = Wheel {
            plate,
            gauge_radius_m,
            responses,
            gauge_harmonics,
            laser_deflection: Vec::new(),
            strain_table: std::sync::OnceLock::new(),
        };
        wheel.laser_deflection = (0..wheel.responses.len())
            .map(|p| std::array::from_fn(|i| wheel.deflection_per_n(p, cfg.laser_positions_mm[i] * 1e-3)))
            .collect();
        wheel
    }

    /// `strain_per_n` from the table, linear between its steps.
    pub fn strain_per_n_tabled(&self, point: usize, gamma_rad: f64) -> [f64; 3] {
        let table = self.strain_table.get_or_init(|| {
            let n = (360.0 / STRAIN_TABLE_STEP_DEG).round() as usize;
            (0..self.responses.len())
                .map(|p| {
                    (0..=n)
                        .map(|i| self.strain_per_n(p, (i as f64 * STRAIN_TABLE_STEP_DEG).to_radians()))
                        .collect()
                })
                .collect()
        });
        let u = gamma_rad.to_degrees().rem_euclid(360.0) / STRAIN_TABLE_STEP_DEG;
        let i = (u.floor() as usize).min(table[point].len() - 2);
        let f = u - i as f64;
        let (a, b) = (table[point][i], table[point][i + 1]);
        std::array::from_fn(|k| a[k] * (1.0 - f) + b[k] * f)
    }

    /// The six bridges' strains (ue) from the table: `bridge_strains_ue` for the runs.
    pub fn bridge_strains_ue_tabled(&self, point: usize, alpha_rad: f64, forces_n: [f64; 3]) -> [f64; BRIDGES] {
        std::array::from_fn(|j| {
            let s = self.strain_per_n_tabled(point, alpha_rad + j as f64 * std::f64::consts::TAU / BRIDGES as f64);
            1e6 * (s[0] * forces_n[0] + s[1] * forces_n[1] + s[2] * forces_n[2])
        })
    }

    /// Differential strain per unit Fx, Fy, Fz at angle gamma from the load line.
    pub fn strain_per_n(&self, point: usize, gamma_rad: f64) -> [f64; 3] {
        let h = &self.gauge_harmonics[point];
        let (mut x, mut y, mut z) = (0.0, 0.0, 0.0);
        for k in 0..h[1].len() {
            let (s, c) = math::sin_cos(k as f64 * gamma_rad);
            x += h[0][k] * s;
            y += h[1][k] * c;
            z += h[2][k] * c;
        }
        [x, y, z]
    }

    /// The six bridges' strains (ue) at wheel angle alpha under forces [Fx, Fy, Fz].
    pub fn bridge_strains_ue(&self, point: usize, alpha_rad: f64, forces_n: [f64; 3]) -> [f64; BRIDGES] {
        std::array::from_fn(|j| {
            let s = self.strain_per_n(point, alpha_rad + j as f64 * std::f64::consts::TAU / BRIDGES as f64);
            1e6 * (s[0] * forces_n[0] + s[1] * forces_n[1] + s[2] * forces_n[2])
        })
    }

    /// Fourier coefficients (strain per N) of harmonics 0..=kmax: A^Y, A^Z cosine, B^X sine.
    pub fn strain_coefficients(&self, point: usize, kmax: usize) -> Vec<[f64; 3]> {
        let h = &self.gauge_harmonics[point];
        (0..=kmax).map(|k| [h[1][k], h[2][k], h[0][k]]).collect()
    }

    /// Web deflection (m per N of Fy and of Fz) at a position on the vertical line
    /// through the axle (> 0 towards the contact point); the hub does not bend.
    pub fn deflection_per_n(&self, point: usize, position_m: f64) -> [f64; 2] {
        let r = position_m.abs();
        if r <= self.plate.hub_radius_m {
            return [0.0, 0.0];
        }
        let r = r.min(self.plate.rim_radius_m);
        let theta = if position_m > 0.0 { 0.0 } else { std::f64::consts::PI };
        let u = &self.responses[point];
        let w = |resp: &Response| resp.deflection(Parity::Even, r, theta);
        [w(&u.lateral), w(&u.vertical)]
    }

    /// Lateral stiffness at the contact point (Fy over the deflection it causes there).
    pub fn lateral_stiffness_n_per_m(&self) -> f64 {
        1.0 / self.deflection_per_n(DESIGN_POINT, self.plate.rim_radius_m)[0]
    }
}

/// What the telemetry and the lasers are, per channel, drawn once per campaign.
#[derive(Debug, Clone)]
pub struct Instruments {
    pub bridge_gain_v_per_ue: [f64; BRIDGES],
    pub bridge_offset_v: [f64; BRIDGES],
    pub laser_zero_um: [f64; 3],
    /// Roughness of each laser: cosine and sine amplitudes per harmonic (um), k from 0.
    pub roughness: [Vec<(f64, f64)>; 3],
    pub spring_n_per_mm: [f64; 2],
    pub vertical_laser_zero_mm: [f64; 2],
}

impl Instruments {
    pub fn draw(seed: u64, cfg: &WheelConfig) -> Instruments {
        let mut rng = Rng::fork(seed, "wheel instruments");
        let bridge_gain_v_per_ue = std::array::from_fn(|_| cfg.bridge_nominal_v_per_ue * (1.0 + cfg.bridge_gain_error_sd * rng.normal()));
        let bridge_offset_v = std::array::from_fn(|_| cfg.bridge_offset_sd_v * rng.normal());
        let laser_zero_um = std::array::from_fn(|_| rng.range(cfg.laser_zero_um[0], cfg.laser_zero_um[1]));
        let wobble_phase = rng.range(0.0, std::f64::consts::TAU);
        let roughness = std::array::from_fn(|i| {
            let n = cfg.roughness_harmonics.max(2);
            let mut terms = vec![(0.0, 0.0); n + 1];
            let mut power = 0.0;
            for (k, t) in terms.iter_mut().enumerate().skip(2) {
                let amp = rng.range(0.4, 1.0) / k as f64;
                let phase = rng.range(0.0, std::f64::consts::TAU);
                *t = (amp * math::cos(phase), amp * math::sin(phase));
                power += 0.5 * amp * amp;
            }
            let scale = cfg.roughness_rms_um[i] / power.sqrt();
            for t in terms.iter_mut() {
                t.0 *= scale;
                t.1 *= scale;
            }
            // the wheel wobbles on its axle: a tilt seen in proportion to the position
            let wobble = cfg.wobble_urad * 1e-6 * cfg.laser_positions_mm[i] * 1e3;
            terms[1] = (wobble * math::cos(wobble_phase), wobble * math::sin(wobble_phase));
            terms
        });
        let spring_n_per_mm = std::array::from_fn(|_| cfg.spring_nominal_n_per_mm * (1.0 + cfg.spring_sd * rng.normal()));
        let vertical_laser_zero_mm = std::array::from_fn(|_| cfg.vertical_laser_zero_mm + rng.range(-2.0, 2.0));
        Instruments {
            bridge_gain_v_per_ue,
            bridge_offset_v,
            laser_zero_um,
            roughness,
            spring_n_per_mm,
            vertical_laser_zero_mm,
        }
    }

    /// Roughness (um) laser i sees at wheel angle theta.
    pub fn roughness_um(&self, laser: usize, theta_rad: f64) -> f64 {
        self.roughness[laser]
            .iter()
            .enumerate()
            .map(|(k, (c, s))| {
                let (sn, cs) = math::sin_cos(k as f64 * theta_rad);
                c * cs + s * sn
            })
            .sum()
    }
}

/// One static bench test: a lateral sweep at a held vertical load, contact point and
/// wheel angle.
#[derive(Debug, Clone, Copy)]
pub struct BenchTest {
    pub test: i64,
    pub point: usize,
    pub wheel_angle_deg: f64,
    pub vertical_n: f64,
}

/// The samples of a bench file, as the bench's acquisition writes them.
#[derive(Debug, Default)]
pub struct BenchRecord {
    pub test: Vec<i64>,
    pub step: Vec<i64>,
    pub contact_point: Vec<String>,
    pub time_s: Vec<f64>,
    pub wheel_angle_deg: Vec<f64>,
    pub load_lateral_n: Vec<f64>,
    pub load_vertical_n: Vec<f64>,
    pub bridge_v: [Vec<f64>; BRIDGES],
    pub laser_um: [Vec<f64>; 3],
    /// truth per (test, step): the loads applied
    pub truth: Vec<AppliedLoad>,
}

#[derive(Debug, Clone, Copy)]
pub struct AppliedLoad {
    pub test: i64,
    pub step: i64,
    pub point: usize,
    pub wheel_angle_deg: f64,
    pub lateral_n: f64,
    pub vertical_n: f64,
}

/// The three lateral lasers' readings (um) under a static load at wheel angle theta.
pub fn laser_readings_um(
    wheel: &Wheel,
    inst: &Instruments,
    cfg: &WheelConfig,
    point: usize,
    theta_rad: f64,
    lateral_n: f64,
    vertical_n: f64,
) -> [f64; 3] {
    let play_um = cfg.bearing_play_um * math::tanh(lateral_n / cfg.bearing_play_force_n);
    let roll_rad = cfg.bearing_roll_urad_per_n * 1e-6 * lateral_n;
    std::array::from_fn(|i| {
        let x = cfg.laser_positions_mm[i] * 1e-3;
        let w = wheel.laser_deflection[point][i];
        inst.laser_zero_um[i]
            + play_um
            + x * roll_rad * 1e6
            + (w[0] * lateral_n + w[1] * vertical_n) * 1e6
            + inst.roughness_um(i, theta_rad)
    })
}

impl BenchRecord {
    /// Runs the tests: every lateral step held for `bench_samples_per_step` samples.
    pub fn run(wheel: &Wheel, inst: &Instruments, cfg: &WheelConfig, tests: &[BenchTest], rng: &mut Rng, steps_n: &[f64]) -> BenchRecord {
        let mut rec = BenchRecord::default();
        let dt = 1.0 / cfg.bench_sample_rate_hz;
        let mut t = 0.0;
        let clip = |v: f64, fs: f64| v.clamp(-fs, fs);
        for test in tests {
            let alpha = test.wheel_angle_deg.to_radians();
            for (step, &lateral) in steps_n.iter().enumerate() {
                rec.truth.push(AppliedLoad {
                    test: test.test,
                    step: step as i64,
                    point: test.point,
                    wheel_angle_deg: test.wheel_angle_deg,
                    lateral_n: lateral,
                    vertical_n: test.vertical_n,
                });
                let strains = wheel.bridge_strains_ue(test.point, alpha, [0.0, lateral, test.vertical_n]);
                let lasers = laser_readings_um(wheel, inst, cfg, test.point, alpha, lateral, test.vertical_n);
                for _ in 0..cfg.bench_samples_per_step {
                    rec.test.push(test.test);
                    rec.step.push(step as i64);
                    rec.contact_point.push(CONTACT_POINTS[test.point].to_owned());
                    rec.time_s.push(t);
                    rec.wheel_angle_deg.push(test.wheel_angle_deg);
                    rec.load_lateral_n
                        .push(clip(lateral + cfg.load_cell_noise_n * rng.normal(), cfg.load_cell_full_scale_n[0]));
                    rec.load_vertical_n.push(clip(
                        test.vertical_n + cfg.load_cell_noise_n * rng.normal(),
                        cfg.load_cell_full_scale_n[1],
                    ));
                    for j in 0..BRIDGES {
                        let ue = strains[j] + cfg.bridge_noise_ue * rng.normal();
                        rec.bridge_v[j].push(inst.bridge_offset_v[j] + inst.bridge_gain_v_per_ue[j] * ue);
                    }
                    for i in 0..3 {
                        rec.laser_um[i].push(quantise(lasers[i] + cfg.laser_noise_um * rng.normal(), cfg.laser_resolution_um));
                    }
                    t += dt;
                }
            }
        }
        rec
    }
}

/// An unloaded spin at one sample per degree of the front encoder.
#[derive(Debug, Default)]
pub struct SpinRecord {
    pub sample: Vec<i64>,
    pub wheel_angle_deg: Vec<i64>,
    pub laser_um: [Vec<f64>; 3],
}

impl SpinRecord {
    pub fn run(inst: &Instruments, cfg: &WheelConfig, turns: usize, rng: &mut Rng) -> SpinRecord {
        let start = (rng.uniform() * 360.0) as i64;
        let mut rec = SpinRecord::default();
        for n in 0..(turns * 360) as i64 {
            let deg = (start + n) % 360;
            rec.sample.push(n);
            rec.wheel_angle_deg.push(deg);
            let theta = (deg as f64).to_radians();
            for i in 0..3 {
                let noise = (cfg.laser_noise_um.powi(2) + cfg.spin_noise_um.powi(2)).sqrt() * rng.normal();
                rec.laser_um[i].push(quantise(
                    inst.laser_zero_um[i] + inst.roughness_um(i, theta) + noise,
                    cfg.laser_resolution_um,
                ));
            }
        }
        rec
    }
}

/// Known weights put on the bogie and taken off; the two vertical lasers read the
/// distance from the frame to the front bearing boxes.
#[derive(Debug, Default)]
pub struct WeightTest {
    pub time_s: Vec<f64>,
    pub added_weight_n: Vec<f64>,
    pub laser_mm: [Vec<f64>; 2],
}

/// Share of a weight centred on the bogie carried by one front bearing box.
pub const WEIGHT_SHARE_PER_BOX: f64 = 0.25;
pub const SPRINGS_PER_BOX: usize = 2;

impl WeightTest {
    pub fn run(inst: &Instruments, cfg: &WheelConfig, rng: &mut Rng) -> WeightTest {
        let mut rec = WeightTest::default();
        let dt = 1.0 / cfg.weight_sample_rate_hz;
        let per_level = (cfg.weight_hold_s * cfg.weight_sample_rate_hz).round() as usize;
        let mut t = 0.0;
        let mut previous = [0.0f64; 2];
        for &w in &cfg.weights_n {
            // each side's springs in parallel carry the box's share of the weight
            let deflection_mm: [f64; 2] =
                std::array::from_fn(|s| WEIGHT_SHARE_PER_BOX * w / (SPRINGS_PER_BOX as f64 * inst.spring_n_per_mm[s]));
            for n in 0..per_level {
                let since = n as f64 * dt;
                rec.time_s.push(t);
                rec.added_weight_n.push(w);
                for s in 0..2 {
                    // the bogie settles on its springs after a weight is put on or taken off
                    let step = deflection_mm[s] - previous[s];
                    let transient = -step * math::exp(-since / 0.15) * math::cos(2.0 * std::f64::consts::PI * 6.0 * since);
                    let reading =
                        inst.vertical_laser_zero_mm[s] - deflection_mm[s] - transient + cfg.vertical_laser_noise_um * 1e-3 * rng.normal();
                    rec.laser_mm[s].push(quantise(reading, 1e-3));
                }
                t += dt;
            }
            previous = deflection_mm;
        }
        rec
    }
}

/// The bench programme (thesis 3.3.1): which tests each file holds.
pub struct BenchProgramme {
    /// Bridge j at the load line in turn, P2, no vertical load: the gain calibration.
    pub gain: Vec<BenchTest>,
    /// Bridge 1 at the load line, P2, the vertical loads (Fig. 3.24).
    pub vertical: Vec<BenchTest>,
    /// Bridge 6 at the load line, P1, P2, P3 at the contact-point vertical load (Figs. 3.28, 4.9).
    pub contact_point: Vec<BenchTest>,
    /// Held out: other wheel angles, P2 at several vertical loads, P1 and P3.
    pub validation: Vec<BenchTest>,
}

impl BenchProgramme {
    pub fn new(cfg: &WheelConfig) -> BenchProgramme {
        let mut next = 0i64;
        let mut test = |point: usize, wheel_angle_deg: f64, vertical_n: f64| {
            next += 1;
            BenchTest {
                test: next,
                point,
                wheel_angle_deg,
                vertical_n,
            }
        };
        // gamma_j = alpha + (j - 1) 60 deg is 0 for alpha = 360 - (j - 1) 60
        let gain = (0..BRIDGES)
            .map(|j| test(DESIGN_POINT, ((360 - 60 * j as i64) % 360) as f64, 0.0))
            .collect();
        let vertical = cfg.bench_vertical_loads_n.iter().map(|&v| test(DESIGN_POINT, 0.0, v)).collect();
        let contact_point = (0..3).map(|p| test(p, 60.0, cfg.contact_point_vertical_n)).collect();
        let mut validation = Vec::new();
        for &a in &cfg.validation_angles_deg {
            for &v in &cfg.validation_vertical_loads_n {
                validation.push(test(DESIGN_POINT, a, v));
            }
            for p in [0, 2] {
                validation.push(test(p, a, cfg.contact_point_vertical_n));
            }
        }
        BenchProgramme {
            gain,
            vertical,
            contact_point,
            validation,
        }
    }
}

/// Writes the wheelset's records under `wheel/` and its truth under `truth/`.
pub fn write_campaign(seed: u64, cfg: &WheelConfig, out: &std::path::Path) -> Result<crate::Summary, crate::TwinError> {
    use crate::write::{self, CsvColumn};
    use stages::table::{f64s, frame, i64s, strs};
    let wheel = Wheel::new(cfg);
    let inst = Instruments::draw(seed, cfg);
    let mut files = Vec::new();
    let mut lines = Vec::new();
    let table_err = |p: &std::path::Path, e: stages::api::StageError| crate::TwinError::Table(p.display().to_string(), e.to_string());

    // FEM export: strain per unit load at every degree, per contact point
    let (mut point, mut angle, mut sx, mut sy, mut sz) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for p in 0..3 {
        for deg in 0..360i64 {
            let s = wheel.strain_per_n(p, (deg as f64).to_radians());
            point.push(CONTACT_POINTS[p].to_owned());
            angle.push(deg);
            sx.push(s[0] * 1e6);
            sy.push(s[1] * 1e6);
            sz.push(s[2] * 1e6);
        }
    }
    let path = out.join("wheel/fem/strain_influence.csv");
    let text = write::csv(&[
        CsvColumn::Text("contact_point", &point),
        CsvColumn::Int("angle_deg", &angle),
        CsvColumn::Sci("strain_fx_ue_per_n", &sx, 6),
        CsvColumn::Sci("strain_fy_ue_per_n", &sy, 6),
        CsvColumn::Sci("strain_fz_ue_per_n", &sz, 6),
    ]);
    write::atomic_write(&path, text.as_bytes())?;
    files.push(path);

    // the web deflection along the laser line, hub to rim on both sides of the axle
    let (a, b) = (cfg.hub_radius_mm, cfg.rim_radius_mm);
    let n = ((b - a) / cfg.fem_deflection_step_mm).round() as usize;
    let radii: Vec<f64> = (0..=n).map(|i| a + (b - a) * i as f64 / n as f64).collect();
    let (mut point, mut pos, mut dy, mut dz) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for p in 0..3 {
        for x in radii.iter().rev().map(|r| -r).chain(radii.iter().copied()) {
            let d = wheel.deflection_per_n(p, x * 1e-3);
            point.push(CONTACT_POINTS[p].to_owned());
            pos.push(x * 1e-3);
            dy.push(d[0] * 1e6);
            dz.push(d[1] * 1e6);
        }
    }
    let path = out.join("wheel/fem/web_deflection.csv");
    let text = write::csv(&[
        CsvColumn::Text("contact_point", &point),
        CsvColumn::Float("position_m", &pos, 5),
        CsvColumn::Sci("deflection_fy_um_per_n", &dy, 6),
        CsvColumn::Sci("deflection_fz_um_per_n", &dz, 6),
    ]);
    write::atomic_write(&path, text.as_bytes())?;
    files.push(path);
    let k_fem = wheel.lateral_stiffness_n_per_m();
    let path = out.join("wheel/fem/lateral_stiffness.csv");
    let text = write::csv(&[
        CsvColumn::Text("contact_point", &CONTACT_POINTS.map(String::from)),
        CsvColumn::Float("contact_position_m", &[b * 1e-3; 3], 5),
        CsvColumn::Sci("stiffness_n_per_um", &[k_fem * 1e-6; 3], 6),
    ]);
    write::atomic_write(&path, text.as_bytes())?;
    files.push(path);
    lines.push(format!(
        "wheel web: hub {a} mm, rim {b} mm, lateral stiffness {:.3} N/um ({:.0} um under 150 N)",
        k_fem * 1e-6,
        150.0 / k_fem * 1e6
    ));

    // the static bench
    let programme = BenchProgramme::new(cfg);
    let mut truth_rows: Vec<(String, AppliedLoad)> = Vec::new();
    let balance_test = [BenchTest {
        test: 0,
        point: DESIGN_POINT,
        wheel_angle_deg: 0.0,
        vertical_n: 0.0,
    }];
    for (name, tests, steps) in [
        ("balance", &balance_test[..], &[0.0][..]),
        ("gain_sweeps", &programme.gain[..], &cfg.bench_lateral_steps_n[..]),
        ("vertical_sweeps", &programme.vertical[..], &cfg.bench_lateral_steps_n[..]),
        ("contact_point_sweeps", &programme.contact_point[..], &cfg.bench_lateral_steps_n[..]),
        ("validation_sweeps", &programme.validation[..], &cfg.bench_lateral_steps_n[..]),
    ] {
        let mut rng = Rng::fork(seed, &format!("bench {name}"));
        let rec = BenchRecord::run(&wheel, &inst, cfg, tests, &mut rng, steps);
        let path = out.join(format!("wheel/bench/{name}.csv"));
        let mut cols = vec![
            CsvColumn::Int("test", &rec.test),
            CsvColumn::Int("step", &rec.step),
            CsvColumn::Text("contact_point", &rec.contact_point),
            CsvColumn::Float("time_s", &rec.time_s, 2),
            CsvColumn::Float("wheel_angle_deg", &rec.wheel_angle_deg, 1),
            CsvColumn::Float("load_lateral_n", &rec.load_lateral_n, 2),
            CsvColumn::Float("load_vertical_n", &rec.load_vertical_n, 2),
        ];
        let bridge_names: Vec<String> = (1..=BRIDGES).map(|j| format!("bridge_{j}_v")).collect();
        let laser_names: Vec<String> = LASERS.iter().map(|l| format!("laser_{l}_um")).collect();
        for j in 0..BRIDGES {
            cols.push(CsvColumn::Float(&bridge_names[j], &rec.bridge_v[j], 5));
        }
        for i in 0..3 {
            cols.push(CsvColumn::Float(&laser_names[i], &rec.laser_um[i], 1));
        }
        write::atomic_write(&path, write::csv(&cols).as_bytes())?;
        files.push(path);
        truth_rows.extend(rec.truth.iter().map(|t| (name.to_owned(), *t)));
        lines.push(format!("bench {name}: {} tests, {} samples", tests.len(), rec.test.len()));
    }

    // unloaded spins
    for (name, turns) in [
        ("spin_identification", cfg.spin_turns),
        ("spin_validation", cfg.validation_spin_turns),
    ] {
        let mut rng = Rng::fork(seed, &format!("wheel {name}"));
        let rec = SpinRecord::run(&inst, cfg, turns, &mut rng);
        let path = out.join(format!("wheel/bench/{name}.csv"));
        let text = write::csv(&[
            CsvColumn::Int("sample", &rec.sample),
            CsvColumn::Int("wheel_angle_deg", &rec.wheel_angle_deg),
            CsvColumn::Float("laser_upper_um", &rec.laser_um[0], 1),
            CsvColumn::Float("laser_central_um", &rec.laser_um[1], 1),
            CsvColumn::Float("laser_lower_um", &rec.laser_um[2], 1),
        ]);
        write::atomic_write(&path, text.as_bytes())?;
        files.push(path);
    }

    // the weight test on the track
    let mut rng = Rng::fork(seed, "wheel weight test");
    let rec = WeightTest::run(&inst, cfg, &mut rng);
    let path = out.join("wheel/track/weight_test.csv");
    let text = write::csv(&[
        CsvColumn::Float("time_s", &rec.time_s, 2),
        CsvColumn::Float("added_weight_n", &rec.added_weight_n, 1),
        CsvColumn::Float("laser_left_mm", &rec.laser_mm[0], 3),
        CsvColumn::Float("laser_right_mm", &rec.laser_mm[1], 3),
    ]);
    write::atomic_write(&path, text.as_bytes())?;
    files.push(path);

    // truth
    let truth = out.join("truth");
    let path = truth.join("wheel_influence.parquet");
    let (mut point, mut k, mut ay, mut az, mut bx) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for p in 0..3 {
        for (kk, c) in wheel.strain_coefficients(p, 20).iter().enumerate() {
            point.push(CONTACT_POINTS[p].to_owned());
            k.push(kk as i64);
            ay.push(c[0] * 1e6);
            az.push(c[1] * 1e6);
            bx.push(c[2] * 1e6);
        }
    }
    let df = frame(vec![
        strs("contact_point", point),
        i64s("k", k),
        f64s("a_y_ue_per_n", ay),
        f64s("a_z_ue_per_n", az),
        f64s("b_x_ue_per_n", bx),
    ])
    .map_err(|e| table_err(&path, e))?;
    write::parquet(&path, &df)?;
    files.push(path);

    let path = truth.join("wheel_bridges.parquet");
    let df = frame(vec![
        i64s("bridge", (1..=BRIDGES as i64).collect()),
        f64s("gain_v_per_ue", inst.bridge_gain_v_per_ue.to_vec()),
        f64s("offset_v", inst.bridge_offset_v.to_vec()),
    ])
    .map_err(|e| table_err(&path, e))?;
    write::parquet(&path, &df)?;
    files.push(path);

    let path = truth.join("wheel_springs.parquet");
    let df = frame(vec![
        strs("side", vec!["left".into(), "right".into()]),
        f64s("stiffness_per_spring_n_per_mm", inst.spring_n_per_mm.to_vec()),
    ])
    .map_err(|e| table_err(&path, e))?;
    write::parquet(&path, &df)?;
    files.push(path);

    let path = truth.join("wheel_roughness.parquet");
    let degrees: Vec<i64> = (0..360).collect();
    let rough = |i: usize| {
        degrees
            .iter()
            .map(|d| inst.roughness_um(i, (*d as f64).to_radians()))
            .collect::<Vec<_>>()
    };
    let df = frame(vec![
        i64s("angle_deg", degrees.clone()),
        f64s("roughness_upper_um", rough(0)),
        f64s("roughness_central_um", rough(1)),
        f64s("roughness_lower_um", rough(2)),
    ])
    .map_err(|e| table_err(&path, e))?;
    write::parquet(&path, &df)?;
    files.push(path);

    let path = truth.join("wheel_lasers.parquet");
    let df = frame(vec![
        strs("laser", LASERS.map(String::from).to_vec()),
        f64s("position_m", cfg.laser_positions_mm.map(|x| x * 1e-3).to_vec()),
        f64s("zero_um", inst.laser_zero_um.to_vec()),
    ])
    .map_err(|e| table_err(&path, e))?;
    write::parquet(&path, &df)?;
    files.push(path);

    let path = truth.join("bench_loads.parquet");
    let df = frame(vec![
        strs("file", truth_rows.iter().map(|r| r.0.clone()).collect()),
        i64s("test", truth_rows.iter().map(|r| r.1.test).collect()),
        i64s("step", truth_rows.iter().map(|r| r.1.step).collect()),
        strs(
            "contact_point",
            truth_rows.iter().map(|r| CONTACT_POINTS[r.1.point].to_owned()).collect(),
        ),
        f64s("wheel_angle_deg", truth_rows.iter().map(|r| r.1.wheel_angle_deg).collect()),
        f64s("lateral_n", truth_rows.iter().map(|r| r.1.lateral_n).collect()),
        f64s("vertical_n", truth_rows.iter().map(|r| r.1.vertical_n).collect()),
    ])
    .map_err(|e| table_err(&path, e))?;
    write::parquet(&path, &df)?;
    files.push(path);

    let path = truth.join("wheel_plate.parquet");
    let df = frame(vec![
        f64s("lateral_stiffness_n_per_m", vec![k_fem]),
        f64s("gauge_radius_m", vec![wheel.gauge_radius_m]),
        f64s("hub_radius_m", vec![wheel.plate.hub_radius_m]),
        f64s("rim_radius_m", vec![wheel.plate.rim_radius_m]),
    ])
    .map_err(|e| table_err(&path, e))?;
    write::parquet(&path, &df)?;
    files.push(path);

    Ok(crate::Summary { files, lines })
}

#[cfg(test)]
mod tests {
    use super::*;
    use stages::models::forces;

    fn wheel() -> (Wheel, WheelConfig) {
        let cfg = WheelConfig::default();
        (Wheel::new(&cfg), cfg)
    }

    fn coefficients(w: &Wheel) -> forces::HarmonicCoefficients {
        let c = w.strain_coefficients(DESIGN_POINT, 2);
        forces::HarmonicCoefficients {
            a1_y: c[1][0] * 1e6,
            a1_z: c[1][1] * 1e6,
            a2_y: c[2][0] * 1e6,
            a2_z: c[2][1] * 1e6,
            b1_x: c[1][2] * 1e6,
            b2_x: c[2][2] * 1e6,
        }
    }

    #[test]
    fn the_web_has_the_thesis_order_of_stiffness_and_vertical_blindness() {
        let (w, cfg) = wheel();
        // Table 3.1: 180 um under 100 N normal and 150 N lateral
        let rim = cfg.rim_radius_mm * 1e-3;
        let d = w.deflection_per_n(DESIGN_POINT, rim);
        let um = (150.0 * d[0] + 100.0 * d[1]) * 1e6;
        assert!((150.0..210.0).contains(&um), "{um} um");
        // vertical load 0-700 N at the tread centre changes a bridge by at most ~5 ue
        let z = w.bridge_strains_ue(DESIGN_POINT, 0.0, [0.0, 0.0, 700.0]);
        assert!(z.iter().all(|v| v.abs() < 6.0), "{z:?}");
        let y = w.bridge_strains_ue(DESIGN_POINT, 0.0, [0.0, 1.0, 0.0]);
        let ratio = w.bridge_strains_ue(DESIGN_POINT, 0.0, [0.0, 0.0, 1.0])[0] / y[0];
        assert!((3e-4..3e-3).contains(&ratio.abs()), "Fz/Fy strain ratio {ratio}");
    }

    #[test]
    fn strain_gauges_recover_the_lateral_force_from_the_plates_strains() {
        // every harmonic of the plate, not only the two the method keeps
        let (w, _) = wheel();
        let c = coefficients(&w);
        let mut worst: f64 = 0.0;
        for deg in 0..360 {
            let alpha = (deg as f64).to_radians();
            for (fy, fz) in [(150.0, 0.0), (60.0, 700.0), (-40.0, 300.0)] {
                let eps = w.bridge_strains_ue(DESIGN_POINT, alpha, [5.0, fy, fz]);
                let sums = forces::harmonic_sums(&eps, alpha).unwrap();
                let est = forces::strain_gauge_lateral_force(&c, &sums, fz).unwrap();
                worst = worst.max((est - fy).abs());
            }
        }
        // the aliased harmonics 5 and 7 leave a 60-degree ripple well under 1 N
        assert!(worst < 0.6, "worst error {worst} N");
    }

    #[test]
    fn lasers_recover_the_lateral_force_from_the_plates_deflection() {
        let (w, cfg) = wheel();
        let inst = Instruments::draw(7, &cfg);
        let x: [f64; 3] = std::array::from_fn(|i| cfg.laser_positions_mm[i] * 1e-3);
        let k = w.lateral_stiffness_n_per_m();
        let rim = cfg.rim_radius_mm * 1e-3;
        let v = |p: f64| w.deflection_per_n(DESIGN_POINT, p)[0] / w.deflection_per_n(DESIGN_POINT, rim)[0];
        let g = forces::LaserGeometry {
            radius_m: x,
            shape: x.map(v),
            k_fem_n_per_m: k,
        };
        for (deg, fy) in [(0.0, 0.0), (33.0, 80.0), (200.0, 150.0)] {
            let theta = f64::to_radians(deg);
            let u = laser_readings_um(&w, &inst, &cfg, DESIGN_POINT, theta, fy, 60.0);
            let unloaded = laser_readings_um(&w, &inst, &cfg, DESIGN_POINT, theta, 0.0, 0.0);
            let rough: [f64; 3] = std::array::from_fn(|i| (inst.laser_zero_um[i] + inst.roughness_um(i, theta)) * 1e-6);
            let s = forces::laser_force(&g, u.map(|v| v * 1e-6), rough).unwrap();
            assert!((s.fy_n - fy).abs() < 0.3, "at {deg} deg: {} vs {fy}", s.fy_n);
            assert!((unloaded[1] - inst.laser_zero_um[1] - inst.roughness_um(1, theta)).abs() < 1e-9);
        }
    }

    #[test]
    fn the_weight_test_deflects_each_side_by_its_share_over_its_springs() {
        let (_, cfg) = wheel();
        let inst = Instruments::draw(3, &cfg);
        let mut rng = Rng::new(1);
        let rec = WeightTest::run(&inst, &cfg, &mut rng);
        // last sample of the 200 N level: settled
        let i = rec.added_weight_n.iter().rposition(|w| *w == 200.0).unwrap();
        for s in 0..2 {
            let expected = inst.vertical_laser_zero_mm[s] - 0.25 * 200.0 / (2.0 * inst.spring_n_per_mm[s]);
            assert!((rec.laser_mm[s][i] - expected).abs() < 0.01);
            // the suspension estimator gives the share back
            let n = forces::suspension_normal_force(
                inst.spring_n_per_mm[s] * 1e3,
                2,
                (inst.vertical_laser_zero_mm[s] - expected) * 1e-3,
                0.0,
            );
            assert!((n - 50.0).abs() < 1e-9);
        }
    }
}
