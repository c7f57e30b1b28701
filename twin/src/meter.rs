//! The twin's gauge and cant meter (thesis 2.4.2): moved along the track in 50 mm
//! steps like the plate meter. The first gauge is read with a vernier calliper; then an
//! LVDT (10 mm stroke, 0.05 mm accuracy) reads the change of gauge and an
//! inclinometer (+-10 deg, 0.01 deg resolution) the tilt of the line joining the rails,
//! from the true rails: gauge = mean gauge + gauge irregularity, signed superelevation
//! (left rail higher > 0) = design cant on the outer rail + cross-level irregularity.

use stages::math;
use stages::models::track::Track;

use crate::config::MeterConfig;
use crate::irregularities::Irregularities;
use crate::rng::Rng;

pub struct MeterRecord {
    pub step: Vec<i64>,
    /// The mark the meter was set on (nominal s).
    pub s_mark_m: Vec<f64>,
    pub lvdt_mm: Vec<f64>,
    pub tilt_deg: Vec<f64>,
    pub calliper_gauge_mm: f64,
    /// Truth at each reading: where the meter really stood, the true gauge and signed
    /// superelevation there.
    pub s_true_m: Vec<f64>,
    pub gauge_true_mm: Vec<f64>,
    pub superelevation_true_mm: Vec<f64>,
}

/// Signed superelevation of the ideal track (mm, > 0 with the left rail higher).
pub fn ideal_superelevation_mm(track: &Track, s: f64) -> f64 {
    math::sin(track.roll(s)) * track.gauge_m() * 1e3
}

/// Rounds to an instrument's resolution (none when `step` is 0).
pub(crate) fn quantise(v: f64, step: f64) -> f64 {
    if step > 0.0 {
        (v / step).round() * step
    } else {
        v
    }
}

pub fn simulate(seed: u64, track: &Track, irr: &Irregularities, mean_gauge_mm: f64, cfg: &MeterConfig) -> MeterRecord {
    let mut rng = Rng::fork(seed, "meter");
    let first = (track.s_start() / cfg.step_m).ceil() as i64;
    let last = (track.s_end() / cfg.step_m - 1e-9).floor() as i64;
    let mut rec = MeterRecord {
        step: Vec::new(),
        s_mark_m: Vec::new(),
        lvdt_mm: Vec::new(),
        tilt_deg: Vec::new(),
        calliper_gauge_mm: 0.0,
        s_true_m: Vec::new(),
        gauge_true_mm: Vec::new(),
        superelevation_true_mm: Vec::new(),
    };
    let mut lvdt_zero = 0.0;
    for (k, mark) in (first..=last).enumerate() {
        let s_mark = mark as f64 * cfg.step_m;
        let s = (s_mark + cfg.placement_jitter_mm * 1e-3 * rng.range(-1.0, 1.0)).clamp(track.s_start(), track.s_end());
        let v = irr.at(s);
        let gauge = mean_gauge_mm + v.gauge_mm;
        let h = ideal_superelevation_mm(track, s) + v.cross_level_mm;
        if k == 0 {
            // the calliper reads the first gauge; the LVDT is set near mid-stroke there
            rec.calliper_gauge_mm = quantise(gauge + cfg.calliper_error_mm * rng.normal(), cfg.calliper_resolution_mm);
            lvdt_zero = 0.5 * cfg.lvdt_stroke_mm + rng.range(-0.5, 0.5);
        }
        let first_gauge = rec.gauge_true_mm.first().copied().unwrap_or(gauge);
        let lvdt = (lvdt_zero + gauge - first_gauge + 0.5 * cfg.lvdt_accuracy_mm * rng.normal()).clamp(0.0, cfg.lvdt_stroke_mm);
        let tilt = math::asin(h / gauge).to_degrees() + cfg.inclinometer_noise_deg * rng.normal();
        rec.step.push(k as i64);
        rec.s_mark_m.push(s_mark);
        rec.lvdt_mm.push(quantise(lvdt, 0.001));
        rec.tilt_deg.push(quantise(
            tilt.clamp(-cfg.inclinometer_range_deg, cfg.inclinometer_range_deg),
            cfg.inclinometer_resolution_deg,
        ));
        rec.s_true_m.push(s);
        rec.gauge_true_mm.push(gauge);
        rec.superelevation_true_mm.push(h);
    }
    rec
}
