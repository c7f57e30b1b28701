//! The optimised track's tables (geometry_fit's horizontal and vertical outputs) read
//! back into a Track, and its placement in F1, for every stage that runs on the
//! fitted geometry.

use crate::api::{StageError, Table};
use nalgebra::Vector3;

use crate::models::rigid::{EulerZxy, RigidTransform};
use crate::models::track::{HorizontalRow, Track, VerticalRow};
use crate::table;

/// The optimised track from geometry_fit's tables.
pub fn read_track(h: &Table, v: &Table, gauge_m: f64) -> Result<Track, StageError> {
    table::require_rows(h, 2)?;
    table::require_rows(v, 1)?;
    let (hs, hk, hc) = (
        table::f64_column(h, "s_m")?,
        table::f64_column(h, "curvature_1_m")?,
        table::f64_column(h, "cant_mm")?,
    );
    let (vs, vr, vp) = (
        table::f64_column(v, "s_m")?,
        table::f64_column(v, "radius_m")?,
        table::f64_column(v, "slope_rad")?,
    );
    let horizontal: Vec<HorizontalRow> = (0..hs.len())
        .map(|i| HorizontalRow {
            s_m: hs[i],
            curvature_1_m: hk[i],
            cant_mm: hc[i],
        })
        .collect();
    let vertical: Vec<VerticalRow> = (0..vs.len())
        .map(|i| VerticalRow {
            s_m: vs[i],
            radius_m: vr[i],
            slope_rad: vp[i],
        })
        .collect();
    Track::new(&horizontal, &vertical, gauge_m).map_err(|e| StageError::Invalid {
        artifact: format!("{} / {}", h.source, v.source),
        message: e.to_string(),
    })
}

/// The core of the curve turning to `side` (+1 left, -1 right): where the curvature
/// exceeds half its largest value on that side. The second curve (left, R 5.9 m) is
/// where Table 6.2 averages. NaN where the track has no such curve.
pub fn curve_core(track: &Track, side: f64) -> (f64, f64) {
    let n = ((track.s_end() - track.s_start()) / 0.01) as usize;
    let s: Vec<f64> = (0..=n).map(|i| track.s_start() + 0.01 * i as f64).collect();
    let k: Vec<f64> = s.iter().map(|&x| side * track.curvature(x)).collect();
    let kmax = k.iter().fold(0.0f64, |m, v| m.max(*v));
    let inside: Vec<f64> = s
        .iter()
        .zip(&k)
        .filter(|(_, k)| **k >= 0.5 * kmax && kmax > 0.0)
        .map(|(s, _)| *s)
        .collect();
    (
        inside.first().copied().unwrap_or(f64::NAN),
        inside.last().copied().unwrap_or(f64::NAN),
    )
}

/// The curves of the track as the sections a run's summary reports: from the start of
/// each curve's entry transition to the end of its exit transition, with its side.
pub fn curve_spans(track: &Track) -> Vec<(f64, f64, f64)> {
    let rows = track.horizontal();
    let mut spans: Vec<(f64, f64, f64)> = Vec::new();
    let mut i = 0;
    while i + 1 < rows.len() {
        let curved = |r: &HorizontalRow| r.curvature_1_m != 0.0;
        if curved(&rows[i + 1]) && !curved(&rows[i]) {
            let side = rows[i + 1].curvature_1_m.signum();
            let mut j = i + 1;
            while j + 1 < rows.len() && curved(&rows[j]) && rows[j].curvature_1_m.signum() == side {
                j += 1;
            }
            spans.push((rows[i].s_m, rows[j].s_m, side));
            i = j;
        } else {
            i += 1;
        }
    }
    spans
}

/// The optimised track's placement in F1 (geometry_fit.placement).
pub fn read_placement(t: &Table) -> Result<RigidTransform, StageError> {
    table::require_rows(t, 1)?;
    let col = |n: &str| table::f64_column(t, n).map(|v| v[0]);
    let angles = EulerZxy {
        yaw: col("yaw_deg")?.to_radians(),
        roll: col("roll_deg")?.to_radians(),
        pitch: col("pitch_deg")?.to_radians(),
    };
    Ok(RigidTransform::from_euler(
        angles,
        Vector3::new(col("tx_m")?, col("ty_m")?, col("tz_m")?),
    ))
}
