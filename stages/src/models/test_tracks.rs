//! Short test tracks and speed profiles for the vehicle models' tests.

use crate::models::motion::SpeedProfile;
use crate::models::run_track::{Direction, RunTrack};
use crate::models::track::{HorizontalRow, Track, VerticalRow};

/// The measured mean gauge (thesis 2.6).
pub const GAUGE: f64 = 0.1279;

pub fn track(rows: &[(f64, f64, f64)]) -> Track {
    let end = rows.last().unwrap().0;
    Track::new(
        &HorizontalRow::table(rows),
        &VerticalRow::table(&[(0.0, 0.0, 0.0), (end, 0.0, 0.0)]),
        GAUGE,
    )
    .unwrap()
}

pub fn profile(v: f64, ramp_m: f64, distance: f64) -> SpeedProfile {
    SpeedProfile {
        cruise_m_s: v,
        ramp_up_m: ramp_m,
        ramp_down_m: ramp_m,
        distance_m: distance,
    }
}

pub fn run_track(t: &Track, direction: Direction, start: f64) -> RunTrack {
    RunTrack::new(t, None, direction, start, -0.5, t.length_m() - 0.5, 0.005)
}

/// The mean distance between upward zero crossings of `v` over `x` (a time or a
/// distance): the first and the last crossing's span over their count.
pub fn crossing_period(x: &[f64], v: &[f64]) -> f64 {
    let ups: Vec<f64> = (1..v.len())
        .filter(|&i| v[i - 1] < 0.0 && v[i] >= 0.0)
        .map(|i| x[i - 1] + (x[i] - x[i - 1]) * (-v[i - 1] / (v[i] - v[i - 1])))
        .collect();
    assert!(ups.len() >= 3, "{} crossings", ups.len());
    (ups[ups.len() - 1] - ups[0]) / (ups.len() - 1) as f64
}
