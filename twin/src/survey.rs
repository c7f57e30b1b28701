//! The twin's track survey (thesis 2.4.1): three total-station set-ups, each with its
//! own frame, follow the plate meter as it is moved in 50 mm steps over their third
//! of the track and held still a few seconds; the 20 Hz stream is a staircase with
//! range-dependent noise and the faults of a real survey (reflector lost, plate moved
//! before the reading settled, gross range errors). The sync points on four
//! calibrated bars per linked pair are read from both set-ups.

use nalgebra::Vector3;
use stages::math;

use stages::models::rigid::{EulerZxy, RigidTransform};
use stages::models::track::Track;

use crate::config::SurveyConfig;
use crate::irregularities::Irregularities;
use crate::rng::Rng;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Label {
    Still,
    Settling,
    Moving,
    Gross,
    /// A sample of a stop the plate left before the reading settled.
    Unsettled,
}

impl Label {
    pub fn name(self) -> &'static str {
        match self {
            Label::Still => "still",
            Label::Settling => "settling",
            Label::Moving => "moving",
            Label::Gross => "gross",
            Label::Unsettled => "unsettled",
        }
    }
}

pub struct Stop {
    pub s_m: f64,
    /// True rail-centre point, global frame.
    pub centre: Vector3<f64>,
    pub t_arrive_s: f64,
    pub t_leave_s: f64,
    pub valid: bool,
}

pub struct Setup {
    pub station_id: i64,
    /// Station frame to global frame.
    pub pose: RigidTransform,
    pub stops: Vec<Stop>,
    pub t_s: Vec<f64>,
    /// Readings in the station frame.
    pub readings: Vec<Vector3<f64>>,
    pub labels: Vec<Label>,
    /// Stop each sample belongs to (None while moving).
    pub stop_of_sample: Vec<Option<usize>>,
}

pub struct SyncReading {
    pub point_id: String,
    pub bar_id: String,
    pub setup: i64,
    pub reading: Vector3<f64>,
    pub truth_global: Vector3<f64>,
}

pub struct Survey {
    pub setups: Vec<Setup>,
    /// One list per linked pair (k, k+1).
    pub sync: Vec<Vec<SyncReading>>,
}

/// The true rail-centre point at s: the ideal centre line shifted by the alignment
/// (left) and vertical irregularities in the track frame.
pub fn true_centre(track: &Track, irr: &Irregularities, s: f64) -> Vector3<f64> {
    let v = irr.at(s);
    let placed = track.placement(s);
    placed.position + placed.frame() * Vector3::new(0.0, v.alignment_mm * 1e-3, v.vertical_mm * 1e-3)
}

fn place_station(track: &Track, cfg: &SurveyConfig, range: [f64; 2], rng: &mut Rng) -> RigidTransform {
    let s_mid = 0.5 * (range[0] + range[1]);
    let p = track.position(s_mid);
    let h = track.heading(s_mid);
    let normal = Vector3::new(-math::sin(h), math::cos(h), 0.0);
    let samples: Vec<Vector3<f64>> = (0..=(track.length_m() / 0.5) as usize)
        .map(|i| track.position(track.s_start() + i as f64 * 0.5))
        .collect();
    let clearance = |c: &Vector3<f64>| samples.iter().map(|q| ((q - c).xy()).norm()).fold(f64::INFINITY, f64::min);
    let left = p + normal * cfg.station_distance_m;
    let right = p - normal * cfg.station_distance_m;
    let mut centre = if clearance(&left) >= clearance(&right) { left } else { right };
    centre.z += cfg.station_height_m;
    let tilt = cfg.station_tilt_deg.to_radians();
    let angles = EulerZxy {
        yaw: rng.range(-std::f64::consts::PI, std::f64::consts::PI),
        roll: tilt * rng.normal(),
        pitch: tilt * rng.normal(),
    };
    RigidTransform::from_euler(angles, centre)
}

fn sigma_mm(a: f64, b: f64, range_m: f64) -> f64 {
    a + b * range_m
}

pub fn simulate(seed: u64, track: &Track, irr: &Irregularities, cfg: &SurveyConfig) -> Survey {
    let mut setups = Vec::new();
    for (k, range) in cfg.setup_ranges_m.iter().enumerate() {
        let station_id = k as i64 + 1;
        let mut rng = Rng::fork(seed, &format!("survey/station{station_id}"));
        let pose = place_station(track, cfg, *range, &mut rng);
        setups.push(simulate_setup(station_id, pose, *range, track, irr, cfg, &mut rng));
    }
    let mut sync = Vec::new();
    for k in 0..setups.len().saturating_sub(1) {
        let mut rng = Rng::fork(seed, &format!("survey/sync{k}"));
        let letter = (b'P' + k as u8) as char;
        let middle = 0.5 * (cfg.setup_ranges_m[k][1] + cfg.setup_ranges_m[k + 1][0]);
        let mut readings = Vec::new();
        let mut point = 0;
        for (b, offset) in cfg.bar_offsets_m.iter().enumerate() {
            let s = middle + offset;
            let base = track.position(s);
            let h = track.heading(s);
            let lateral = Vector3::new(-math::sin(h), math::cos(h), 0.0);
            let side = if b % 2 == 0 { 1.0 } else { -1.0 };
            for height in &cfg.bar_seat_heights_m {
                point += 1;
                let truth = base + lateral * (side * cfg.bar_lateral_m) + Vector3::new(0.0, 0.0, *height);
                for setup in [&setups[k], &setups[k + 1]] {
                    let local = setup.pose.inverse().apply(&truth);
                    let range_m = local.norm();
                    let white = sigma_mm(cfg.noise_mm, cfg.noise_mm_per_m, range_m) / (cfg.sync_samples.max(1) as f64).sqrt();
                    let sd = (white * white + cfg.sync_point_error_mm.powi(2)).sqrt() * 1e-3;
                    let noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * sd;
                    readings.push(SyncReading {
                        point_id: format!("{letter}{point}"),
                        bar_id: format!("{letter}bar{}", b + 1),
                        setup: setup.station_id,
                        reading: local + noise,
                        truth_global: truth,
                    });
                }
            }
        }
        sync.push(readings);
    }
    Survey { setups, sync }
}

enum Segment {
    Hold {
        stop: usize,
        t0: f64,
        t1: f64,
        settle_dir: Vector3<f64>,
        settle_mm: f64,
    },
    Move {
        from: usize,
        to: usize,
        t0: f64,
        t1: f64,
    },
}

fn simulate_setup(
    station_id: i64,
    pose: RigidTransform,
    range: [f64; 2],
    track: &Track,
    irr: &Irregularities,
    cfg: &SurveyConfig,
    rng: &mut Rng,
) -> Setup {
    // stops at the 50 mm marks within the set-up's range, placed with a small jitter
    let first = (range[0] / cfg.step_m).ceil() as i64;
    let last = ((range[1] - 1e-9) / cfg.step_m).floor() as i64;
    let mut stops = Vec::new();
    let mut segments = Vec::new();
    let mut t = 5.0 + rng.range(0.0, 1.0);
    for mark in first..=last {
        let jitter = cfg.placement_jitter_mm * 1e-3 * rng.range(-1.0, 1.0);
        let s = (mark as f64 * cfg.step_m + jitter).clamp(track.s_start(), track.s_end());
        let early = rng.chance(cfg.early_move_probability);
        let hold = if early {
            rng.range(cfg.early_hold_s[0], cfg.early_hold_s[1])
        } else {
            rng.range(cfg.hold_s[0], cfg.hold_s[1])
        };
        let index = stops.len();
        if index > 0 {
            let m = rng.range(cfg.move_s[0], cfg.move_s[1]);
            segments.push(Segment::Move {
                from: index - 1,
                to: index,
                t0: t,
                t1: t + m,
            });
            t += m;
        }
        let angle = rng.range(0.0, std::f64::consts::TAU);
        segments.push(Segment::Hold {
            stop: index,
            t0: t,
            t1: t + hold,
            settle_dir: Vector3::new(math::cos(angle), math::sin(angle), 0.0),
            settle_mm: rng.range(cfg.settle_amplitude_mm[0], cfg.settle_amplitude_mm[1]),
        });
        stops.push(Stop {
            s_m: s,
            centre: true_centre(track, irr, s),
            t_arrive_s: t,
            t_leave_s: t + hold,
            valid: !early,
        });
        t += hold;
    }
    let t_end = t;
    // reflector losses
    let mut lost: Vec<(f64, f64)> = Vec::new();
    for stop in &stops {
        if rng.chance(cfg.reflector_lost_probability) {
            let start = rng.range(stop.t_arrive_s - 0.5, stop.t_leave_s);
            lost.push((start, start + rng.range(cfg.reflector_lost_s[0], cfg.reflector_lost_s[1])));
        }
    }
    // per-stop systematic error, in the station frame
    let stop_errors: Vec<Vector3<f64>> = stops
        .iter()
        .map(|stop| {
            let r = (pose.inverse().apply(&stop.centre)).norm();
            Vector3::new(rng.normal(), rng.normal(), rng.normal()) * sigma_mm(cfg.stop_error_mm, cfg.stop_error_mm_per_m, r) * 1e-3
        })
        .collect();
    let to_station = pose.inverse();
    let dt = 1.0 / cfg.sample_rate_hz;
    let n = ((t_end - segments_start(&segments)) / dt).floor() as usize;
    let t0 = segments_start(&segments);
    let mut out = Setup {
        station_id,
        pose,
        stops: Vec::new(),
        t_s: Vec::new(),
        readings: Vec::new(),
        labels: Vec::new(),
        stop_of_sample: Vec::new(),
    };
    let mut seg = 0;
    let tau = cfg.settle_time_constant_s;
    for i in 0..n {
        let ti = t0 + i as f64 * dt;
        while seg + 1 < segments.len() && ti >= seg_end(&segments[seg]) {
            seg += 1;
        }
        if lost.iter().any(|(a, b)| ti >= *a && ti < *b) {
            continue;
        }
        let (position, mut label, stop_index, error) = match &segments[seg] {
            Segment::Hold {
                stop,
                t0,
                settle_dir,
                settle_mm,
                ..
            } => {
                let u = ti - t0;
                let envelope = settle_mm * math::exp(-u / tau);
                let rock = settle_dir * envelope * math::cos(std::f64::consts::TAU * cfg.settle_frequency_hz * u) * 1e-3;
                let label = if !stops[*stop].valid {
                    Label::Unsettled
                } else if envelope > cfg.settle_label_mm {
                    Label::Settling
                } else {
                    Label::Still
                };
                (stops[*stop].centre + rock, label, Some(*stop), stop_errors[*stop])
            }
            Segment::Move { from, to, t0, t1 } => {
                let f = 0.5 * (1.0 - math::cos(std::f64::consts::PI * (ti - t0) / (t1 - t0)));
                let p = stops[*from].centre + (stops[*to].centre - stops[*from].centre) * f;
                let e = stop_errors[*from] + (stop_errors[*to] - stop_errors[*from]) * f;
                (p, Label::Moving, None, e)
            }
        };
        let local = to_station.apply(&position);
        let range_m = local.norm();
        let sd = sigma_mm(cfg.noise_mm, cfg.noise_mm_per_m, range_m) * 1e-3;
        let mut reading = local + error + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * sd;
        if rng.chance(cfg.gross_probability) {
            let e = rng.range(cfg.gross_range_error_mm[0], cfg.gross_range_error_mm[1]) * 1e-3;
            let sign = if rng.chance(0.5) { 1.0 } else { -1.0 };
            reading += local.normalize() * e * sign;
            label = Label::Gross;
        }
        out.t_s.push(ti);
        out.readings.push(reading);
        out.labels.push(label);
        out.stop_of_sample.push(stop_index);
    }
    out.stops = stops;
    out
}

fn segments_start(segments: &[Segment]) -> f64 {
    match segments.first() {
        Some(Segment::Hold { t0, .. }) | Some(Segment::Move { t0, .. }) => *t0,
        None => 0.0,
    }
}

fn seg_end(s: &Segment) -> f64 {
    match s {
        Segment::Hold { t1, .. } | Segment::Move { t1, .. } => *t1,
    }
}
